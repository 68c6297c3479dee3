"""The MLP VAE for 2-D states: corner initialisation, learning, and a density that integrates to 1."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skewfit_jax import vae_mlp


def test_corner_initialisation_outputs_only_the_corner():
    config = vae_mlp.MLPVAEConfig()
    params = vae_mlp.init_params(jax.random.key(0), config, constant_output=jnp.array([-1.0, -1.0]))
    means = vae_mlp.sample_model(params, jax.random.key(1), 1000, config, with_decoder_noise=False)
    np.testing.assert_array_equal(means, -1.0)


def _train(config, data, steps, seed=0):
    params = vae_mlp.init_params(jax.random.key(seed), config)
    opt_state = vae_mlp.make_optimizer(config).init(params)

    @jax.jit
    def run(params, opt_state, rng):
        def step(carry, key):
            p, s = carry
            k_idx, k_elbo = jax.random.split(key)
            batch = data[jax.random.randint(k_idx, (256,), 0, data.shape[0])]
            p, s, metrics = vae_mlp.train_step(p, s, batch, k_elbo, config)
            return (p, s), metrics["vae_loss"]

        return jax.lax.scan(step, (params, opt_state), jax.random.split(rng, steps))

    (params, _), losses = run(params, opt_state, jax.random.key(seed + 1))
    return params, np.asarray(losses)


def test_training_lowers_the_loss_and_samples_match_the_data():
    config = vae_mlp.MLPVAEConfig(decoder_std=0.1)
    data = jnp.array([0.5, -0.3]) + jnp.array([1.0, 0.4]) * jax.random.normal(jax.random.key(2), (4096, 2))
    params, losses = _train(config, data, 1500)
    assert losses[-100:].mean() < losses[:100].mean() - 0.5
    samples = vae_mlp.sample_model(params, jax.random.key(3), 4000, config)
    np.testing.assert_allclose(samples.mean(0), [0.5, -0.3], atol=0.1)
    np.testing.assert_allclose(samples.std(0), [1.0, 0.4], rtol=0.2)


@pytest.mark.parametrize("learn_std", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_importance_sampled_density_integrates_to_one(learn_std):
    config = vae_mlp.MLPVAEConfig(decoder_std=0.3, learn_decoder_std=learn_std)
    data = jax.random.normal(jax.random.key(4), (4096, 2)) * jnp.array([0.8, 0.5])
    params, _ = _train(config, data, 600)
    side = np.linspace(-5.0, 5.0, 161)
    grid = jnp.asarray(np.stack(np.meshgrid(side, side), -1).reshape(-1, 2), jnp.float32)
    log_p = vae_mlp.log_density(params, grid, jax.random.key(5), config, num_latent_samples=64)
    integral = float(jnp.sum(jnp.exp(log_p)) * (side[1] - side[0]) ** 2)
    assert abs(integral - 1.0) < 0.1, integral


def test_both_estimators_reduce_the_same_importance_weights():
    """The two estimators are the log-mean-exp (paper) and the mean (release) of the SAME K
    log-weights log p(z_k) + log p(x|z_k) - log q(z_k|x) of each state."""
    config = vae_mlp.MLPVAEConfig(decoder_std=0.2)
    data = jax.random.normal(jax.random.key(6), (2048, 2))
    params, _ = _train(config, data, 300)
    x, key = data[:500], jax.random.key(7)
    log_w = vae_mlp.log_importance_weights(params, x, key, 10, config)  # [N, K]
    paper = vae_mlp.log_density(params, x, key, config, 10, "logmeanexp")
    release = vae_mlp.log_density(params, x, key, config, 10, "mean_log_weight")
    np.testing.assert_allclose(paper, jax.nn.logsumexp(log_w, axis=-1) - jnp.log(10.0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(release, jnp.mean(log_w, axis=-1), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "field, value", [("latent_dim", 0), ("decoder_std", -0.1), ("beta", 0.0), ("hidden_sizes", ()), ("learning_rate", float("nan"))]
)
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"MLPVAEConfig.{field}="):
        vae_mlp.MLPVAEConfig(**{field: value})
