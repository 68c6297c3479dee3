"""The paper's convolutional VAE for 48×48×3 images and its density estimate (docs/settings.md, 'VAE',
'Density estimate').

Shapes (B images, Z = latent_dim, K importance samples, D = 48·48·3 = 6912):
    images (input)          [B, 48, 48, 3] uint8, converted to float in [0, 1] inside
                            every function here (`uint8_to_unit_float`: x / 255)
    encoder                 conv 5×5 s3 (16) → conv 3×3 s2 (32) → conv 3×3 s2 (64), ReLU,
                            VALID padding: 48 → 15 → 7 → 3; flatten 3·3·64 = 576;
                            linear 576 (no activation)
    posterior               mean [B, Z] = linear(576 → Z)
                            log_var [B, Z] = log(1e-3) + |linear(576 → Z)|   (variance ≥ 1e-3)
    decoder                 linear Z → 576 + ReLU, reshape [B, 3, 3, 64],
                            deconv 3×3 s2 (32) + ReLU → deconv 3×3 s2 (16) + ReLU →
                            deconv 6×6 s3 (3), VALID padding: 3 → 7 → 15 → 48
    decoded images          [B, 48, 48, 3] float in [0, 1]
    log-density             [N] float32

ConvTranspose sizes. flax's `nn.ConvTranspose(padding="VALID")` (lax.conv_transpose) gives
`out = in·stride + max(kernel − stride, 0)`; for kernel ≥ stride that equals PyTorch's
`ConvTranspose2d(padding=0)` size `(in − 1)·stride + kernel` used by the release:
3·2 + 1 = 7, 7·2 + 1 = 15, 15·3 + 3 = 48. `tests/test_vae_conv.py` checks every stage.

Decoder output. `decoder_output="sigmoid"` (default) squashes the last deconv's output
into (0, 1). `decoder_output="clamp"` is the release's `gaussian_identity_variance`
decoder: a linear last deconv clipped to [0, 1] (`jnp.clip`: zero gradient outside the
interval, as `torch.clamp`). Measured on Pusher frames (`experiments.diagnostics.vae_check`, CPU, 300
and 2,000 batches of 128): with the clamp, output pixels whose raw value leaves [0, 1]
get no gradient and stay dead, a dot pattern over the table, and the reconstruction error
stayed above that of the mean image (0.0080 vs 0.0044 after 2,000 batches); with the
sigmoid the background is right after 300 batches (0.0044). Either way decoded images
lie in [0, 1].

Training loss (one reparameterised posterior sample per image; KL summed over the Z
latent dims, averaged over the batch; B images per batch, SSE_b = Σ_D (x − x̂)² of image b):
    "release_as_run" (default)  loss = Σ_b SSE_b                      + beta · KL
    "per_pixel_mean"            loss = mean over batch and D of (x − x̂)² + beta · KL
    "gaussian_sum"              loss = −mean_b Σ_D log N(x; x̂, σ²)     + beta · KL
                                with a fixed decoder log-variance log σ² =
                                `gaussian_sum_decoder_log_var` (default 0, σ² = 1).
Which one the release trained with. Its code reads `-F.mse_loss(inputs, decoded,
reduction="elementwise_mean")` (rlkit `ConvVAE.logprob`), which is "per_pixel_mean" in
today's PyTorch. But the release pins PyTorch 0.4.1 (rlkit `environment/linux-gpu-env.yml`),
where `mse_loss` SUMS over all elements whenever its second argument requires grad
(pytorch/pytorch#10148). In the release that argument is the decoder output, so the
training loss that actually ran was "release_as_run": the squared error summed over the
batch and the pixels, plus beta times the batch-mean KL (rlkit issue #119 reports the
swapped arguments). Per image that is SSE + (beta / B) · KL: with beta = 20 and B = 128,
0.156 · KL, i.e. a Gaussian decoder with σ² = beta / (2B) = 0.078 at unit KL weight.
"per_pixel_mean" with beta = 20 weighs the KL 6912 · 128 ≈ 885,000 times more: measured
on env frames it collapses the posterior (KL < 0.05 nats, every prior sample the same
image; `python -m experiments.diagnostics.vae_check`, BENCHMARKS.md), so it is offered only to
reproduce the code as it reads.
The three are the same objective up to a positive factor and a constant
(`equivalent_gaussian_sum_beta`):
    L_gaussian_sum(beta_g) = D / (2σ²) · L_per_pixel_mean(beta) + c   iff beta_g = beta · D / (2σ²)
    L_gaussian_sum(beta_g) = 1 / (2σ²B) · L_release_as_run(beta) + c  iff beta_g = beta / (2σ²B)
with c = D/2 · log(2πσ²).
Adam is invariant to a constant loss scale (up to its epsilon), so equivalent settings
give the same training run.

Density (docs/settings.md, 'Density estimate'; paper E.7): with z_k ~ q(z|x), k = 1..K,
    log w_k = log N(z_k; 0, I) + log N(x; decoder(z_k), exp(decoder_log_var)) − log q(z_k|x)
reduced by `skew.importance_log_density` ("logmeanexp", the paper, is the default;
"mean_log_weight" is the release's K-sample ELBO). The release feeds a log-variance
tensor of ones, i.e. decoder variance e: `RELEASE_DENSITY_DECODER_LOG_VAR = 1.0`. The paper
states only "a fixed variance", so the release's value is the default here too.
The estimate is computed in chunks of `chunk_size` images with `lax.map(batch_size=...)`
(a scan over full chunks, each vmapped, plus one vmapped remainder chunk when N is not a
multiple of chunk_size), so a 100k-image buffer needs memory for one chunk only. Each
image's K latent samples come from `fold_in(rng, image_index)`, so the result does not
depend on chunk_size (chunked == unchunked, up to float rounding).

Parameters use flax's default initialisers (lecun-normal kernels, zero biases), not the
release's; matmul/conv precision is whatever `skewfit_jax.runtime.configure_jax` set
(the experiments default to "highest": full float32, no TF32 on H100).

Public entry point: `make_conv_vae(config) -> ConvVAEFunctions`, a bundle of pure,
jit-able closures over a static, validated `ConvVAEConfig`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from skewfit_jax import conv_layers
from skewfit_jax._validate import check_bool, check_choice, check_float, check_int
from skewfit_jax.distributions import (
    diag_gaussian_kl_to_standard_normal,
    diag_gaussian_log_prob,
    reparameterised_sample,
    standard_normal_log_prob,
)
from skewfit_jax.skew import DENSITY_ESTIMATORS, DensityEstimator, importance_log_density

IMAGE_SHAPE: tuple[int, int, int] = (48, 48, 3)
NUM_PIXEL_VALUES: int = math.prod(IMAGE_SHAPE)  # D = 6912
ENCODER_FEATURE_SHAPE: tuple[int, int, int] = (3, 3, 64)  # flattened: 576
ENCODER_FEATURE_SIZE: int = math.prod(ENCODER_FEATURE_SHAPE)
POSTERIOR_LOG_VAR_FLOOR: float = math.log(1e-3)
RELEASE_DENSITY_DECODER_LOG_VAR: float = 1.0  # the release's tensor of ones: variance e

LossConvention = Literal["release_as_run", "per_pixel_mean", "gaussian_sum"]
LOSS_CONVENTIONS: tuple[str, ...] = ("release_as_run", "per_pixel_mean", "gaussian_sum")
DecoderOutput = Literal["clamp", "sigmoid"]
DECODER_OUTPUTS: tuple[str, ...] = ("clamp", "sigmoid")
ConvImplementation = Literal["matmul", "lax"]
CONV_IMPLEMENTATIONS: tuple[str, ...] = ("matmul", "lax")
# The encoder and decoder arithmetic of the density pass (`image_log_density`): float32, or
# bfloat16 parameters and activations (GPU tensor cores; the log-densities and importance
# weights stay float32). `experiments.diagnostics.density_precision` measures what bfloat16 changes.
DENSITY_DTYPES: tuple[str, ...] = ("float32", "bfloat16")

Params = Any  # flax parameter pytree: {"params": {...}}


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class ConvVAEConfig:
    """Static configuration of the conv VAE and its training step.

    latent_dim: Z (Door 16, Pusher 4, Pickup 16).
    beta: weight of the KL term, in the units of `loss_convention` (release: 20 Door /
      Pusher, 30 Pickup, under "release_as_run").
    loss_convention: "release_as_run" (squared error summed over batch and pixels, what
      the release computed on PyTorch 0.4.1), "per_pixel_mean" (the release's code as it
      reads today) or "gaussian_sum" (summed Gaussian negative log-likelihood with
      variance exp(gaussian_sum_decoder_log_var)); module docstring.
    gaussian_sum_decoder_log_var: fixed decoder log-variance of the "gaussian_sum" loss.
    decoder_output: "sigmoid" (default) or "clamp" (the release); module docstring.
    learning_rate: Adam step size (1e-3).
    conv_implementation: "matmul" (default: strided slices + matrix products,
      `skewfit_jax.conv_layers`; a kernel batched over runs becomes a batched matmul) or
      "lax" (flax's nn.Conv / nn.ConvTranspose: cuDNN on the GPU, grouped convs under
      vmap). Same function and same parameters either way.
    flat_optimizer_state: False (default): Adam's moments are a pytree like the parameters
      (one small update per leaf); True: `optax.flatten`, the gradient raveled into one
      [P] vector, Adam on it, the update unraveled (fewer, larger kernels per step; the
      same arithmetic, so the same numbers up to float rounding).
    """

    latent_dim: int = 16
    beta: float = 20.0
    loss_convention: LossConvention = "release_as_run"
    gaussian_sum_decoder_log_var: float = 0.0
    decoder_output: DecoderOutput = "sigmoid"
    learning_rate: float = 1e-3
    conv_implementation: ConvImplementation = "matmul"
    flat_optimizer_state: bool = False

    def __post_init__(self):
        owner = "ConvVAEConfig"
        check_bool(owner, "flat_optimizer_state", self.flat_optimizer_state)
        check_int(owner, "latent_dim", self.latent_dim)
        check_float(owner, "beta", self.beta, 0.0)
        check_choice(owner, "loss_convention", self.loss_convention, LOSS_CONVENTIONS)
        check_float(owner, "gaussian_sum_decoder_log_var", self.gaussian_sum_decoder_log_var)
        check_choice(owner, "decoder_output", self.decoder_output, DECODER_OUTPUTS)
        check_float(owner, "learning_rate", self.learning_rate, 0.0, low_open=True)
        check_choice(owner, "conv_implementation", self.conv_implementation, CONV_IMPLEMENTATIONS)


def equivalent_gaussian_sum_beta(beta: float, loss_convention: str, decoder_log_var: float = 0.0,
                                 batch_size: int | None = None, num_pixel_values: int = NUM_PIXEL_VALUES) -> float:
    """The "gaussian_sum" beta (decoder variance exp(decoder_log_var)) whose objective equals
    `loss_convention` at `beta` up to a positive factor and a constant (module docstring):
        per_pixel_mean: beta · D / (2σ²)       release_as_run: beta / (2σ² · batch_size)"""
    variance = math.exp(decoder_log_var)
    if loss_convention == "per_pixel_mean":
        return float(beta) * num_pixel_values / (2.0 * variance)
    if loss_convention == "release_as_run":
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size={batch_size!r} must be an int >= 1 for loss_convention='release_as_run'")
        return float(beta) / (2.0 * variance * batch_size)
    if loss_convention == "gaussian_sum":
        return float(beta)
    raise ValueError(f"loss_convention={loss_convention!r} is not one of {LOSS_CONVENTIONS}")


# ----------------------------------------------------------------------------- images


def uint8_to_unit_float(images: jax.Array) -> jax.Array:
    """[..., 48, 48, 3] uint8 -> float32 in [0, 1] (x / 255). Raises on any other dtype."""
    if images.dtype != jnp.uint8:
        raise TypeError(f"images.dtype={images.dtype} must be uint8 (stored frames); got shape {images.shape}")
    return images.astype(jnp.float32) / 255.0


def unit_float_to_uint8(images: jax.Array) -> jax.Array:
    """float in [0, 1] -> uint8 (round(x · 255)); values outside [0, 1] are clipped first."""
    return jnp.round(jnp.clip(images, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def _check_image_shape(images: jax.Array, name: str = "images") -> None:
    if images.ndim < 4 or tuple(images.shape[-3:]) != IMAGE_SHAPE:
        raise ValueError(f"{name}.shape={images.shape} must be [B, 48, 48, 3]")


# ----------------------------------------------------------------------------- network


def _conv(implementation: str, features: int, size: int, stride: int, name: str) -> nn.Module:
    if implementation == "lax":
        return nn.Conv(features, (size, size), strides=(stride, stride), padding="VALID", name=name)
    return conv_layers.MatmulConv(features, size, stride, name=name)


def _conv_transpose(implementation: str, features: int, size: int, stride: int, name: str) -> nn.Module:
    if implementation == "lax":
        return nn.ConvTranspose(features, (size, size), strides=(stride, stride), padding="VALID", name=name)
    return conv_layers.MatmulConvTranspose(features, size, stride, name=name)


class ConvEncoder(nn.Module):
    """[B, 48, 48, 3] float -> (mean [B, Z], log_var [B, Z])."""

    latent_dim: int
    conv_implementation: ConvImplementation = "matmul"

    @nn.compact
    def __call__(self, images: jax.Array) -> tuple[jax.Array, jax.Array]:
        impl = self.conv_implementation
        h = nn.relu(_conv(impl, 16, 5, 3, "conv_5x5_s3")(images))  # 15×15×16
        h = nn.relu(_conv(impl, 32, 3, 2, "conv_3x3_s2_a")(h))  # 7×7×32
        h = nn.relu(_conv(impl, 64, 3, 2, "conv_3x3_s2_b")(h))  # 3×3×64
        h = h.reshape(h.shape[:-3] + (ENCODER_FEATURE_SIZE,))  # 576
        h = nn.Dense(ENCODER_FEATURE_SIZE, name="features")(h)  # no activation (release)
        mean = nn.Dense(self.latent_dim, name="mean")(h)
        log_var = POSTERIOR_LOG_VAR_FLOOR + jnp.abs(nn.Dense(self.latent_dim, name="log_var_above_floor")(h))
        return mean, log_var


class ConvDecoder(nn.Module):
    """[B, Z] -> [B, 48, 48, 3] float in [0, 1]."""

    decoder_output: DecoderOutput
    conv_implementation: ConvImplementation = "matmul"

    @nn.compact
    def __call__(self, latents: jax.Array) -> jax.Array:
        impl = self.conv_implementation
        h = nn.relu(nn.Dense(ENCODER_FEATURE_SIZE, name="features")(latents))
        h = h.reshape(h.shape[:-1] + ENCODER_FEATURE_SHAPE)  # 3×3×64
        h = nn.relu(_conv_transpose(impl, 32, 3, 2, "deconv_3x3_s2_a")(h))  # 7
        h = nn.relu(_conv_transpose(impl, 16, 3, 2, "deconv_3x3_s2_b")(h))  # 15
        raw = _conv_transpose(impl, 3, 6, 3, "deconv_6x6_s3")(h)  # 48
        if self.decoder_output == "clamp":
            return jnp.clip(raw, 0.0, 1.0)
        return nn.sigmoid(raw)


class ConvVAE(nn.Module):
    """Encoder + decoder. `__call__` (used for init) encodes and decodes the posterior mean."""

    latent_dim: int
    decoder_output: DecoderOutput
    conv_implementation: ConvImplementation = "matmul"

    def setup(self):
        self.encoder = ConvEncoder(self.latent_dim, self.conv_implementation)
        self.decoder = ConvDecoder(self.decoder_output, self.conv_implementation)

    def encode(self, images: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.encoder(images)

    def decode(self, latents: jax.Array) -> jax.Array:
        return self.decoder(latents)

    def __call__(self, images: jax.Array) -> jax.Array:
        mean, _ = self.encoder(images)
        return self.decoder(mean)


# ----------------------------------------------------------------------------- functions


class ConvVAEFunctions(NamedTuple):
    """Pure closures over one `ConvVAEConfig`. Images are always uint8 [B, 48, 48, 3].

    init(rng) -> params
    encode(params, images) -> (mean [B, Z], log_var [B, Z])
    encode_mean(params, images) -> [B, Z] float32         (latent observations / goals)
    decode(params, latents [B, Z]) -> [B, 48, 48, 3] float in [0, 1]
    sample_prior_images(params, rng, n, as_uint8=False) -> [n, 48, 48, 3] float or uint8
    loss(params, images, rng, beta=config.beta) -> (loss [], metrics dict of [])
    optimizer: optax.GradientTransformation (Adam, config.learning_rate)
    vae_train_step(params, opt_state, images, rng, beta=config.beta) -> (params, opt_state, metrics)
    image_log_density(params, images [N, ...], rng, num_latent_samples=10,
                      estimator="logmeanexp", decoder_log_var=1.0, chunk_size=1024,
                      compute_dtype="float32") -> [N]
    posterior_log_density(params, images [c, ...], means [c, Z], log_vars [c, Z], indices [c], rng,
                          num_latent_samples=10, estimator=..., decoder_log_var=1.0,
                          compute_dtype="float32") -> [c]   (the posterior given: no encoder pass)
    """

    config: ConvVAEConfig
    module: ConvVAE
    init: Callable
    encode: Callable
    encode_mean: Callable
    decode: Callable
    sample_prior_images: Callable
    loss: Callable
    optimizer: optax.GradientTransformation
    vae_train_step: Callable
    image_log_density: Callable
    posterior_log_density: Callable


def make_conv_vae(config: ConvVAEConfig) -> ConvVAEFunctions:
    """Build the pure functions of the conv VAE for a validated static config."""
    if not isinstance(config, ConvVAEConfig):
        raise TypeError(f"config must be a ConvVAEConfig, got {type(config).__name__}")
    module = ConvVAE(latent_dim=config.latent_dim, decoder_output=config.decoder_output,
                     conv_implementation=config.conv_implementation)
    optimizer = optax.adam(config.learning_rate)
    if config.flat_optimizer_state:
        optimizer = optax.flatten(optimizer)

    def init(rng: jax.Array) -> Params:
        return module.init(rng, jnp.zeros((1,) + IMAGE_SHAPE, jnp.float32))

    def encode(params: Params, images: jax.Array) -> tuple[jax.Array, jax.Array]:
        _check_image_shape(images)
        return module.apply(params, uint8_to_unit_float(images), method=ConvVAE.encode)

    def encode_mean(params: Params, images: jax.Array) -> jax.Array:
        return encode(params, images)[0]

    def decode(params: Params, latents: jax.Array) -> jax.Array:
        if latents.shape[-1] != config.latent_dim:
            raise ValueError(f"latents.shape={latents.shape} must end in latent_dim={config.latent_dim}")
        return module.apply(params, latents, method=ConvVAE.decode)

    def sample_prior_images(params: Params, rng: jax.Array, n: int, as_uint8: bool = False) -> jax.Array:
        """Decode n latents drawn from N(0, I). [n, 48, 48, 3] float in [0, 1] (or uint8)."""
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n={n!r} must be a Python int >= 1")
        latents = jax.random.normal(rng, (n, config.latent_dim), jnp.float32)
        images = decode(params, latents)
        return unit_float_to_uint8(images) if as_uint8 else images

    def loss(params: Params, images: jax.Array, rng: jax.Array, beta=None):
        """Training loss on one batch (see module docstring). beta may be a traced array
        (for vmapped sweeps); None means config.beta."""
        beta = config.beta if beta is None else beta
        _check_image_shape(images)
        targets = uint8_to_unit_float(images)
        mean, log_var = module.apply(params, targets, method=ConvVAE.encode)
        latents = reparameterised_sample(rng, mean, log_var, 1)[0]
        reconstructions = module.apply(params, latents, method=ConvVAE.decode)
        squared_error = jnp.square(targets - reconstructions).reshape(targets.shape[0], -1)  # [B, D]
        kl = jnp.mean(diag_gaussian_kl_to_standard_normal(mean, log_var))
        mse = jnp.mean(squared_error)
        if config.loss_convention == "release_as_run":
            reconstruction_loss = jnp.sum(squared_error)
        elif config.loss_convention == "per_pixel_mean":
            reconstruction_loss = mse
        else:
            log_var_x = jnp.full_like(squared_error, config.gaussian_sum_decoder_log_var)
            reconstruction_loss = -jnp.mean(
                diag_gaussian_log_prob(targets.reshape(targets.shape[0], -1),
                                       reconstructions.reshape(targets.shape[0], -1), log_var_x)
            )
        total = reconstruction_loss + beta * kl
        metrics = {
            "vae_loss": total,
            "vae_reconstruction_loss": reconstruction_loss,
            "vae_reconstruction_mse": mse,
            "vae_kl": kl,
            "vae_posterior_log_var_mean": jnp.mean(log_var),
        }
        return total, metrics

    def vae_train_step(params: Params, opt_state, images: jax.Array, rng: jax.Array, beta=None):
        """One Adam step on the batch [B, 48, 48, 3] uint8. Returns (params, opt_state, metrics).
        beta: None (config.beta) or a [] array, e.g. swept under vmap."""
        (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(params, images, rng, beta)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        metrics = dict(metrics, vae_grad_norm=optax.tree.norm(grads))
        return params, opt_state, metrics

    def _check_density_options(num_latent_samples, estimator, compute_dtype) -> None:
        if not isinstance(num_latent_samples, int) or num_latent_samples < 1:
            raise ValueError(f"num_latent_samples={num_latent_samples!r} must be a Python int >= 1")
        if estimator not in DENSITY_ESTIMATORS:
            raise ValueError(f"estimator={estimator!r} is not one of {DENSITY_ESTIMATORS}")
        if compute_dtype not in DENSITY_DTYPES:
            raise ValueError(f"compute_dtype={compute_dtype!r} is not one of {DENSITY_DTYPES}")

    def _check_density_images(images: jax.Array) -> None:
        _check_image_shape(images)
        if images.ndim != 4:
            raise ValueError(f"images.shape={images.shape} must be [N, 48, 48, 3]")
        if images.dtype != jnp.uint8:
            raise TypeError(f"images.dtype={images.dtype} must be uint8")

    def _one_image_posterior_log_density(compute_params, image, mean, log_var, key, num_latent_samples,
                                         estimator, decoder_log_var):
        """One image [48, 48, 3] uint8 and its posterior (mean [Z], log_var [Z] float32) -> log p̂ []:
        K latents from `key`, decoded with compute_params (the dtype of its leaves)."""
        dtype = jax.tree.leaves(compute_params)[0].dtype
        target = uint8_to_unit_float(image)
        latents = reparameterised_sample(key, mean, log_var, num_latent_samples)  # [K, Z]
        reconstructions = module.apply(compute_params, latents.astype(dtype),
                                       method=ConvVAE.decode).astype(jnp.float32)  # [K, 48, 48, 3]
        flat_target = target.reshape(1, NUM_PIXEL_VALUES)
        flat_reconstructions = reconstructions.reshape(num_latent_samples, NUM_PIXEL_VALUES)
        log_likelihood = diag_gaussian_log_prob(
            flat_target, flat_reconstructions, jnp.broadcast_to(decoder_log_var, flat_reconstructions.shape)
        )  # [K]
        log_importance_weights = (
            standard_normal_log_prob(latents) + log_likelihood - diag_gaussian_log_prob(latents, mean, log_var)
        )  # [K]
        return importance_log_density(log_importance_weights, estimator)

    def image_log_density(
        params: Params,
        images: jax.Array,
        rng: jax.Array,
        num_latent_samples: int = 10,
        estimator: DensityEstimator = "logmeanexp",
        decoder_log_var=RELEASE_DENSITY_DECODER_LOG_VAR,
        chunk_size: int | None = 1024,
        compute_dtype: str = "float32",
    ) -> jax.Array:
        """Importance-sampled log p̂(x) of every image. [N, 48, 48, 3] uint8 -> [N] float32.

        num_latent_samples (K), estimator, chunk_size and compute_dtype are static.
        chunk_size=None evaluates all N images at once (one vmap); otherwise `lax.map` runs
        N // chunk_size full chunks in a scan and one vmapped remainder chunk of
        N % chunk_size images (no divisibility requirement, no padding). Image n uses the
        key fold_in(rng, n). compute_dtype (`DENSITY_DTYPES`): the encoder and decoder run
        on parameters and inputs of that dtype; their outputs (the posterior's mean and
        log-variance, the reconstructions) are cast to float32 before the latents are
        sampled and the log-probabilities taken. Encodes each image itself; the learner's
        density pass takes the refresh's posterior instead (`posterior_log_density`).
        """
        _check_density_images(images)
        _check_density_options(num_latent_samples, estimator, compute_dtype)
        if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
            raise ValueError(f"chunk_size={chunk_size!r} must be None or a Python int >= 1")
        dtype = jnp.dtype(compute_dtype)
        compute_params = jax.tree.map(lambda leaf: leaf.astype(dtype), params)

        def one_image_log_density(image_and_index):
            image, index = image_and_index  # [48, 48, 3] uint8, [] int32
            target = uint8_to_unit_float(image)
            mean, log_var = module.apply(compute_params, target[None].astype(dtype), method=ConvVAE.encode)  # [1, Z]
            return _one_image_posterior_log_density(
                compute_params, image, mean[0].astype(jnp.float32), log_var[0].astype(jnp.float32),
                jax.random.fold_in(rng, index), num_latent_samples, estimator, decoder_log_var)

        indices = jnp.arange(images.shape[0], dtype=jnp.int32)
        if chunk_size is None:
            return jax.vmap(one_image_log_density)((images, indices))
        return jax.lax.map(one_image_log_density, (images, indices), batch_size=chunk_size)

    def posterior_log_density(
        params: Params,
        images: jax.Array,
        means: jax.Array,
        log_vars: jax.Array,
        indices: jax.Array,
        rng: jax.Array,
        num_latent_samples: int = 10,
        estimator: DensityEstimator = "logmeanexp",
        decoder_log_var=RELEASE_DENSITY_DECODER_LOG_VAR,
        compute_dtype: str = "float32",
    ) -> jax.Array:
        """`image_log_density` of c images whose posterior q(z|x) the caller already has (the
        latent refresh's encoder pass): images [c, 48, 48, 3] uint8, means / log_vars [c, Z]
        float32, indices [c] int32 -> [c] float32. Image n's K latents come from
        fold_in(rng, indices[n]), so with indices = the images' positions, the posterior of
        `encode` and the same rng this equals `image_log_density` up to float rounding (the
        encoder ran on a batch of c, not of 1). All c images in one vmap (the caller chunks).
        compute_dtype: the decoder's arithmetic; the posterior is taken as given."""
        _check_density_images(images)
        _check_density_options(num_latent_samples, estimator, compute_dtype)
        count = images.shape[0]
        for name, value in (("means", means), ("log_vars", log_vars)):
            if value.shape != (count, config.latent_dim):
                raise ValueError(f"{name}.shape={value.shape} must be [{count}, {config.latent_dim}] "
                                 f"(one posterior per image)")
        if indices.shape != (count,):
            raise ValueError(f"indices.shape={indices.shape} must be [{count}]")
        dtype = jnp.dtype(compute_dtype)
        compute_params = jax.tree.map(lambda leaf: leaf.astype(dtype), params)
        keys = jax.vmap(lambda index: jax.random.fold_in(rng, index))(indices)
        return jax.vmap(lambda image, mean, log_var, key: _one_image_posterior_log_density(
            compute_params, image, mean, log_var, key, num_latent_samples, estimator, decoder_log_var))(
            images, means.astype(jnp.float32), log_vars.astype(jnp.float32), keys)

    return ConvVAEFunctions(
        config=config,
        module=module,
        init=init,
        encode=encode,
        encode_mean=encode_mean,
        decode=decode,
        sample_prior_images=sample_prior_images,
        loss=loss,
        optimizer=optimizer,
        vae_train_step=vae_train_step,
        image_log_density=image_log_density,
        posterior_log_density=posterior_log_density,
    )
