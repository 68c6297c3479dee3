"""Conv VAE (docs/settings.md, 'VAE') and its importance-sampled image density ('Density estimate')."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skewfit_jax.distributions import diag_gaussian_log_prob, reparameterised_sample, standard_normal_log_prob
from skewfit_jax.vae_conv import (
    NUM_PIXEL_VALUES,
    POSTERIOR_LOG_VAR_FLOOR,
    RELEASE_DENSITY_DECODER_LOG_VAR,
    ConvVAEConfig,
    equivalent_gaussian_sum_beta,
    make_conv_vae,
    uint8_to_unit_float,
    unit_float_to_uint8,
)

LATENT_DIM = 4


def squares_batch(batch_size: int, seed: int = 0) -> jnp.ndarray:
    """[B, 48, 48, 3] uint8: one coloured 16×16 square per image on black."""
    rs = np.random.RandomState(seed)
    images = np.zeros((batch_size, 48, 48, 3), np.uint8)
    for i in range(batch_size):
        x, y = rs.randint(0, 32, 2)
        images[i, x:x + 16, y:y + 16] = rs.randint(64, 256, 3)
    return jnp.asarray(images)


@pytest.fixture(scope="module")
def vae():
    return make_conv_vae(ConvVAEConfig(latent_dim=LATENT_DIM))


@pytest.fixture(scope="module")
def params(vae):
    return jax.jit(vae.init)(jax.random.key(0))


@pytest.fixture(scope="module")
def log_density(vae):
    """The density estimate, jitted once per (num_latent_samples, estimator, chunk_size)."""
    return jax.jit(vae.image_log_density,
                   static_argnames=("num_latent_samples", "estimator", "chunk_size", "compute_dtype"))


def test_every_stage_has_the_paper_shape(vae, params):
    images = squares_batch(2)
    _, state = vae.module.apply(params, uint8_to_unit_float(images), capture_intermediates=True)
    enc = state["intermediates"]["encoder"]
    dec = state["intermediates"]["decoder"]
    assert enc["conv_5x5_s3"]["__call__"][0].shape == (2, 15, 15, 16)
    assert enc["conv_3x3_s2_a"]["__call__"][0].shape == (2, 7, 7, 32)
    assert enc["conv_3x3_s2_b"]["__call__"][0].shape == (2, 3, 3, 64)
    assert enc["features"]["__call__"][0].shape == (2, 576)
    assert dec["features"]["__call__"][0].shape == (2, 576)
    assert dec["deconv_3x3_s2_a"]["__call__"][0].shape == (2, 7, 7, 32)
    assert dec["deconv_3x3_s2_b"]["__call__"][0].shape == (2, 15, 15, 16)
    assert dec["deconv_6x6_s3"]["__call__"][0].shape == (2, 48, 48, 3)

    kernels = jax.tree.map(lambda x: x.shape, params)["params"]
    assert kernels["encoder"]["conv_5x5_s3"]["kernel"] == (5, 5, 3, 16)
    assert kernels["encoder"]["conv_3x3_s2_a"]["kernel"] == (3, 3, 16, 32)
    assert kernels["encoder"]["conv_3x3_s2_b"]["kernel"] == (3, 3, 32, 64)
    assert kernels["encoder"]["features"]["kernel"] == (576, 576)
    assert kernels["encoder"]["mean"]["kernel"] == (576, LATENT_DIM)
    assert kernels["decoder"]["features"]["kernel"] == (LATENT_DIM, 576)
    assert kernels["decoder"]["deconv_6x6_s3"]["kernel"] == (6, 6, 16, 3)

    mean, log_var = vae.encode(params, images)
    assert mean.shape == log_var.shape == (2, LATENT_DIM)
    assert vae.encode_mean(params, images).shape == (2, LATENT_DIM)
    assert vae.decode(params, mean).shape == (2, 48, 48, 3)


def test_posterior_variance_floor_and_decoder_range(vae, params):
    # Scale every parameter up so raw activations are large: the floor and the [0, 1] range must still hold.
    big = jax.tree.map(lambda x: 50.0 * x, params)  # kernels of both signs: raw log-variances of both signs
    _, log_var = jax.jit(vae.encode)(big, squares_batch(3))
    assert bool(jnp.all(log_var >= POSTERIOR_LOG_VAR_FLOOR))
    latents = 30.0 * jax.random.normal(jax.random.key(1), (5, LATENT_DIM))
    clamp_decode = jax.jit(make_conv_vae(ConvVAEConfig(latent_dim=LATENT_DIM, decoder_output="clamp")).decode)
    sigmoid_decode = jax.jit(make_conv_vae(ConvVAEConfig(latent_dim=LATENT_DIM, decoder_output="sigmoid")).decode)
    clamped, squashed = clamp_decode(big, latents), sigmoid_decode(big, latents)
    for decoded in (clamped, squashed):
        assert float(decoded.min()) >= 0.0 and float(decoded.max()) <= 1.0
    assert float(clamped.max()) == 1.0 and float(clamped.min()) == 0.0  # clamping reaches both bounds
    # Same raw output, two squashings: where the clamp is inactive, sigmoid(clamped) is the sigmoid output.
    clamped, squashed = clamp_decode(params, latents / 30.0), sigmoid_decode(params, latents / 30.0)
    inside = (clamped > 0.0) & (clamped < 1.0)
    assert int(inside.sum()) > 100
    np.testing.assert_allclose(np.asarray(jax.nn.sigmoid(clamped))[inside], np.asarray(squashed)[inside], rtol=1e-5)


def test_uint8_float_round_trip_is_exact():
    all_values = jnp.arange(256, dtype=jnp.uint8)
    as_float = uint8_to_unit_float(all_values)
    assert as_float.dtype == jnp.float32
    assert float(as_float[0]) == 0.0 and float(as_float[-1]) == 1.0
    assert bool(jnp.all(jnp.diff(as_float) > 0))
    np.testing.assert_array_equal(np.asarray(unit_float_to_uint8(as_float)), np.arange(256, dtype=np.uint8))
    with pytest.raises(TypeError, match="uint8"):
        uint8_to_unit_float(as_float)


def test_model_functions_reject_float_images(vae, params):
    with pytest.raises(TypeError, match="uint8"):
        vae.encode_mean(params, jnp.zeros((2, 48, 48, 3), jnp.float32))
    with pytest.raises(ValueError, match="48, 48, 3"):
        vae.encode_mean(params, jnp.zeros((2, 32, 32, 3), jnp.uint8))


def test_sample_prior_images(vae, params):
    as_float = vae.sample_prior_images(params, jax.random.key(3), 5)
    as_bytes = vae.sample_prior_images(params, jax.random.key(3), 5, as_uint8=True)
    assert as_float.shape == as_bytes.shape == (5, 48, 48, 3)
    assert as_bytes.dtype == jnp.uint8
    assert float(as_float.min()) >= 0.0 and float(as_float.max()) <= 1.0
    np.testing.assert_array_equal(np.asarray(as_bytes), np.asarray(unit_float_to_uint8(as_float)))


@pytest.fixture(scope="module")
def jitted_training(vae):
    """(train step, loss), each compiled once; beta is a traced argument of both."""
    return jax.jit(vae.vae_train_step), jax.jit(vae.loss)


def train_on_fixed_batch(vae, params, jitted_training, beta, num_steps):
    step, loss = jitted_training
    images, eval_key, beta = squares_batch(8), jax.random.key(99), jnp.float32(beta)
    opt_state = vae.optimizer.init(params)
    initial = loss(params, images, eval_key, beta)
    for i in range(num_steps):
        params, opt_state, metrics = step(params, opt_state, images, jax.random.key(i), beta)
    return initial, loss(params, images, eval_key, beta), metrics


def test_release_loss_decreases_on_a_fixed_batch(vae, params, jitted_training):
    assert vae.config.loss_convention == "release_as_run"
    (initial_loss, initial), (final_loss, final), metrics = train_on_fixed_batch(
        vae, params, jitted_training, beta=20.0, num_steps=30)
    assert set(metrics) >= {"vae_loss", "vae_kl", "vae_reconstruction_mse", "vae_grad_norm"}
    assert float(final_loss) < 0.5 * float(initial_loss)
    assert float(final["vae_reconstruction_mse"]) < 0.8 * float(initial["vae_reconstruction_mse"])


@pytest.mark.slow
def test_reconstruction_improves_without_kl_pressure(vae, params, jitted_training):
    (_, initial), (_, final), _ = train_on_fixed_batch(vae, params, jitted_training, beta=0.0, num_steps=40)
    assert float(final["vae_reconstruction_mse"]) < 0.8 * float(initial["vae_reconstruction_mse"])


def _reference_terms(vae, params, images, key):
    mean, log_var = jax.jit(vae.encode)(params, images)
    latents = reparameterised_sample(key, mean, log_var, 1)[0]
    x, x_hat = uint8_to_unit_float(images), jax.jit(vae.decode)(params, latents)
    squared_error = jnp.square(x - x_hat)
    kl_per_image = 0.5 * jnp.sum(jnp.exp(log_var) + jnp.square(mean) - 1.0 - log_var, axis=-1)  # over latents
    return float(jnp.sum(squared_error)), float(jnp.mean(squared_error)), float(jnp.mean(kl_per_image))


def test_release_as_run_loss_is_summed_squared_error_plus_beta_times_batch_mean_kl(vae, params, jitted_training):
    images, key = squares_batch(8), jax.random.key(8)
    loss, metrics = jitted_training[1](params, images, key, None)  # None: config.beta = 20
    sse, mse, kl = _reference_terms(vae, params, images, key)  # sse over batch and all 6912 values
    assert float(metrics["vae_reconstruction_mse"]) == pytest.approx(mse, rel=1e-5)
    assert float(metrics["vae_reconstruction_loss"]) == pytest.approx(sse, rel=1e-5)
    assert float(metrics["vae_kl"]) == pytest.approx(kl, rel=1e-5)
    assert float(loss) == pytest.approx(sse + 20.0 * kl, rel=1e-5)


def test_per_pixel_mean_loss_is_mean_squared_error_plus_beta_times_kl(params):
    vae = make_conv_vae(ConvVAEConfig(latent_dim=LATENT_DIM, loss_convention="per_pixel_mean"))
    images, key = squares_batch(8), jax.random.key(8)
    loss, _ = vae.loss(params, images, key)
    _, mse, kl = _reference_terms(vae, params, images, key)
    assert float(loss) == pytest.approx(mse + 20.0 * kl, rel=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("convention", ["per_pixel_mean", "release_as_run"])
def test_gaussian_sum_with_the_equivalent_beta_is_the_same_objective_scaled(params, convention):
    beta, log_var, batch = 20.0, math.log(0.5), 4
    gaussian_beta = equivalent_gaussian_sum_beta(beta, convention, log_var, batch_size=batch)
    scale = NUM_PIXEL_VALUES / (2 * 0.5) if convention == "per_pixel_mean" else 1.0 / (2 * 0.5 * batch)
    assert gaussian_beta == pytest.approx(beta * scale)
    original = make_conv_vae(ConvVAEConfig(latent_dim=LATENT_DIM, beta=beta, loss_convention=convention))
    gaussian = make_conv_vae(ConvVAEConfig(latent_dim=LATENT_DIM, beta=gaussian_beta,
                                           loss_convention="gaussian_sum", gaussian_sum_decoder_log_var=log_var))
    images, key = squares_batch(batch), jax.random.key(7)
    original_loss, _ = original.loss(params, images, key)
    gaussian_loss, _ = gaussian.loss(params, images, key)
    constant = 0.5 * NUM_PIXEL_VALUES * (math.log(2 * math.pi) + log_var)
    assert float(gaussian_loss) == pytest.approx(scale * float(original_loss) + constant, rel=1e-5)
    with pytest.raises(ValueError, match="batch_size=None"):
        equivalent_gaussian_sum_beta(beta, "release_as_run")


def test_config_errors_name_field_and_value():
    with pytest.raises(ValueError, match=r"loss_convention='mse'"):
        ConvVAEConfig(loss_convention="mse")
    with pytest.raises(ValueError, match=r"latent_dim=0"):
        ConvVAEConfig(latent_dim=0)
    with pytest.raises(ValueError, match=r"beta=-1"):
        ConvVAEConfig(beta=-1.0)
    with pytest.raises(ValueError, match=r"decoder_output='tanh'"):
        ConvVAEConfig(decoder_output="tanh")
    with pytest.raises(ValueError, match=r"conv_implementation='cudnn'"):
        ConvVAEConfig(conv_implementation="cudnn")


@pytest.mark.slow
def test_matmul_and_lax_convs_are_the_same_vae(params):
    """conv_implementation changes how the convs are computed, not the model: the same
    parameters give the same encoding, loss, gradient and density."""
    images = squares_batch(6, seed=5)
    key = jax.random.PRNGKey(11)
    matmul = make_conv_vae(ConvVAEConfig(latent_dim=LATENT_DIM, conv_implementation="matmul"))
    lax = make_conv_vae(ConvVAEConfig(latent_dim=LATENT_DIM, conv_implementation="lax"))
    assert jax.tree.structure(matmul.init(key)) == jax.tree.structure(lax.init(key))
    with jax.default_matmul_precision("highest"):
        np.testing.assert_allclose(matmul.encode_mean(params, images), lax.encode_mean(params, images),
                                   rtol=1e-4, atol=1e-5)
        grads = [jax.grad(lambda p, f=f: f.loss(p, images, key)[0])(params) for f in (matmul, lax)]
        for a, b in zip(*map(jax.tree.leaves, grads)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-3 * float(jnp.abs(b).max()))
        np.testing.assert_allclose(matmul.image_log_density(params, images, key, 3, chunk_size=None),
                                   lax.image_log_density(params, images, key, 3, chunk_size=None), rtol=1e-5)


@pytest.fixture(scope="module")
def density_images():
    return squares_batch(7, seed=3)


NUM_SAMPLES = 5  # one K for all density tests: each (K, estimator, chunk_size) is one compile


@pytest.mark.slow
def test_chunked_density_equals_unchunked_including_remainder(params, log_density, density_images):
    key = jax.random.key(11)
    unchunked = log_density(params, density_images, key, num_latent_samples=NUM_SAMPLES, chunk_size=None)
    assert unchunked.shape == (7,) and bool(jnp.all(jnp.isfinite(unchunked)))
    for chunk_size in (3,):  # 7 = 2·3 + a remainder of 1
        chunked = log_density(params, density_images, key, num_latent_samples=NUM_SAMPLES, chunk_size=chunk_size)
        np.testing.assert_allclose(np.asarray(chunked), np.asarray(unchunked), rtol=1e-5)
    # A different key gives different samples (the key is really used).
    other = log_density(params, density_images, jax.random.key(12), num_latent_samples=NUM_SAMPLES, chunk_size=None)
    assert not np.allclose(np.asarray(other), np.asarray(unchunked))


def _reference_log_weights(vae, params, image, key, decoder_log_var):
    """[K] log p(z) + log N(x; x̂(z), exp(decoder_log_var)) - log q(z|x), written out by hand."""
    mean, log_var = vae.encode(params, image)
    eps = jax.random.normal(key, (NUM_SAMPLES, LATENT_DIM))
    latents = mean + jnp.exp(0.5 * log_var) * eps
    x = uint8_to_unit_float(image).reshape(1, -1)
    x_hat = vae.decode(params, latents).reshape(NUM_SAMPLES, -1)
    log_px_given_z = -0.5 * jnp.sum(
        math.log(2 * math.pi) + decoder_log_var + jnp.square(x - x_hat) / math.exp(decoder_log_var), axis=-1
    )
    return standard_normal_log_prob(latents) + log_px_given_z - diag_gaussian_log_prob(latents, mean, log_var)


def test_density_matches_the_importance_sampling_formula(vae, params, log_density, density_images):
    key, image_index = jax.random.key(5), 2
    assert RELEASE_DENSITY_DECODER_LOG_VAR == 1.0  # the release's tensor of ones: variance e
    image = density_images[image_index:image_index + 1]
    for decoder_log_var in (RELEASE_DENSITY_DECODER_LOG_VAR, -2.0):
        log_w = _reference_log_weights(vae, params, image, jax.random.fold_in(key, image_index), decoder_log_var)
        paper = log_density(params, density_images, key, num_latent_samples=NUM_SAMPLES,
                            decoder_log_var=decoder_log_var, chunk_size=None)
        release = log_density(params, density_images, key, num_latent_samples=NUM_SAMPLES,
                              estimator="mean_log_weight", decoder_log_var=decoder_log_var, chunk_size=None)
        expected_paper = jax.nn.logsumexp(log_w) - math.log(NUM_SAMPLES)
        assert float(paper[image_index]) == pytest.approx(float(expected_paper), rel=1e-5)
        assert float(release[image_index]) == pytest.approx(float(jnp.mean(log_w)), rel=1e-5)


def test_density_argument_errors(vae, params, log_density, density_images):
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="estimator='mean'"):
        log_density(params, density_images, key, estimator="mean")
    with pytest.raises(ValueError, match="chunk_size=0"):
        log_density(params, density_images, key, chunk_size=0)
    with pytest.raises(ValueError, match="compute_dtype='float16'"):
        log_density(params, density_images, key, compute_dtype="float16")
    with pytest.raises(TypeError, match="uint8"):
        log_density(params, density_images.astype(jnp.float32), key)


def test_bfloat16_density_pass_runs_its_matmuls_in_bfloat16_and_stays_close(vae, params, log_density,
                                                                             density_images):
    """compute_dtype="bfloat16": every matrix product of the pass takes bfloat16 operands; the
    log-densities stay float32 and move by a small fraction of a nat (the estimate's own
    noise between two keys is nats), keeping the images' order."""
    key = jax.random.key(3)

    def dot_operand_dtypes(compute_dtype):
        jaxpr = jax.make_jaxpr(lambda p, x: vae.image_log_density(p, x, key, NUM_SAMPLES, compute_dtype=compute_dtype,
                                                                   chunk_size=None))(params, density_images)
        found = set()

        def walk(inner):
            for eqn in inner.eqns:
                if eqn.primitive.name == "dot_general":
                    found.add(tuple(str(var.aval.dtype) for var in eqn.invars))
                for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                    walk(sub)

        walk(jaxpr.jaxpr)
        return found

    assert dot_operand_dtypes("float32") == {("float32", "float32")}
    assert dot_operand_dtypes("bfloat16") == {("bfloat16", "bfloat16")}
    exact = np.asarray(log_density(params, density_images, key, num_latent_samples=NUM_SAMPLES, chunk_size=None))
    reduced = log_density(params, density_images, key, num_latent_samples=NUM_SAMPLES, chunk_size=None,
                          compute_dtype="bfloat16")
    assert reduced.dtype == jnp.float32
    difference = np.abs(np.asarray(reduced) - exact)
    assert 0.0 < difference.max() < 0.5, difference
    noise = np.abs(np.asarray(log_density(params, density_images, jax.random.key(4), num_latent_samples=NUM_SAMPLES,
                                          chunk_size=None)) - exact)
    assert difference.mean() < 0.1 * noise.mean(), (difference, noise)
