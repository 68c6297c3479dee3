"""The paper's MLP VAE for low-dimensional states (appendix E.3: point-mass).

Encoder and decoder are MLPs with ReLU hidden layers (2 × 32 units), latent 16,
Gaussian decoder with a FIXED variance `decoder_std**2` (the paper trains it with a
mean-squared error, which is this Gaussian log-likelihood up to constants).

Shapes: x [B, D] float32 states, z [B, Z] latents, K importance samples.

Loss convention (stated, since it fixes the meaning of beta): per example
    -ELBO = sum_d (x_d - mu_d)^2 / (2 sigma^2) + D/2 log(2 pi sigma^2) + beta * KL(q(z|x) || N(0, I))
averaged over the batch; beta = 1 by default (a true ELBO, so the importance-sampled
density below is a density of the same model).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from skewfit_jax import distributions, skew
from skewfit_jax._validate import check_float, check_int, check_sizes

# Posterior log-variance range: numerical safety only (std 2.5e-3 .. 20 in standardised units).
POSTERIOR_LOG_VAR_MIN = -12.0
POSTERIOR_LOG_VAR_MAX = 6.0


@dataclasses.dataclass(frozen=True)
class MLPVAEConfig:
    data_dim: int = 2
    latent_dim: int = 16
    hidden_sizes: tuple[int, ...] = (32, 32)
    decoder_std: float = 0.05
    learn_decoder_std: bool = False
    beta: float = 1.0
    learning_rate: float = 1e-3

    def __post_init__(self):
        owner = "MLPVAEConfig"
        check_int(owner, "data_dim", self.data_dim)
        check_int(owner, "latent_dim", self.latent_dim)
        check_sizes(owner, "hidden_sizes", tuple(self.hidden_sizes))
        for name in ("decoder_std", "beta", "learning_rate"):
            check_float(owner, name, getattr(self, name), 0.0, low_open=True)

    @property
    def decoder_log_var(self) -> float:
        return 2.0 * math.log(self.decoder_std)


class MLPEncoder(nn.Module):
    latent_dim: int
    hidden_sizes: Sequence[int]

    @nn.compact
    def __call__(self, x):
        """[B, D] -> (mean [B, Z], log_var [B, Z])."""
        h = x
        for size in self.hidden_sizes:
            h = nn.relu(nn.Dense(size)(h))
        log_var = jnp.clip(nn.Dense(self.latent_dim, name="log_var")(h), POSTERIOR_LOG_VAR_MIN, POSTERIOR_LOG_VAR_MAX)
        return nn.Dense(self.latent_dim, name="mean")(h), log_var


class MLPDecoder(nn.Module):
    data_dim: int
    hidden_sizes: Sequence[int]

    @nn.compact
    def __call__(self, z):
        """[B, Z] -> decoded mean [B, D] (no output activation)."""
        h = z
        for size in self.hidden_sizes:
            h = nn.relu(nn.Dense(size)(h))
        return nn.Dense(self.data_dim, name="out")(h)


class MLPVAE(nn.Module):
    config: MLPVAEConfig

    def setup(self):
        self.encoder = MLPEncoder(self.config.latent_dim, self.config.hidden_sizes)
        self.decoder = MLPDecoder(self.config.data_dim, self.config.hidden_sizes)
        if self.config.learn_decoder_std:
            self.decoder_log_var_param = self.param(
                "decoder_log_var", lambda _: jnp.full((self.config.data_dim,), self.config.decoder_log_var)
            )

    def decoder_log_var(self):
        """[D] log-variance of the Gaussian decoder (fixed, or a learned global parameter)."""
        if self.config.learn_decoder_std:
            return self.decoder_log_var_param
        return jnp.full((self.config.data_dim,), self.config.decoder_log_var)

    def __call__(self, x):
        mean, log_var = self.encoder(x)
        return self.decoder(mean), self.decoder_log_var()

    def encode(self, x):
        return self.encoder(x)

    def decode(self, z):
        return self.decoder(z)


def init_params(rng: jax.Array, config: MLPVAEConfig, constant_output=None):
    """Initial parameters; with `constant_output` [D] the decoder outputs that point for every z.

    The paper's point-mass experiment starts from "a model that outputs only the
    bottom-left corner": the decoder's last layer gets zero weights and that bias.
    """
    model = MLPVAE(config)
    params = model.init(rng, jnp.zeros((1, config.data_dim), jnp.float32))["params"]
    if constant_output is not None:
        constant_output = jnp.asarray(constant_output, jnp.float32)
        if constant_output.shape != (config.data_dim,):
            raise ValueError(
                f"constant_output has shape {constant_output.shape}, expected ({config.data_dim},)"
            )
        out = params["decoder"]["out"]
        params = {
            **params,
            "decoder": {**params["decoder"], "out": {"kernel": jnp.zeros_like(out["kernel"]), "bias": constant_output}},
        }
    return params


def negative_elbo(params, x: jax.Array, rng: jax.Array, config: MLPVAEConfig) -> tuple[jax.Array, dict]:
    """Batch-mean -ELBO of states x [B, D] with one reparameterised latent each."""
    model = MLPVAE(config)
    mean, log_var = model.apply({"params": params}, x, method=MLPVAE.encode)
    z = distributions.reparameterised_sample(rng, mean, log_var, 1)[0]
    decoded = model.apply({"params": params}, z, method=MLPVAE.decode)
    decoder_log_var = model.apply({"params": params}, method=MLPVAE.decoder_log_var)
    log_lik = distributions.diag_gaussian_log_prob(x, decoded, jnp.broadcast_to(decoder_log_var, x.shape))
    kl = distributions.diag_gaussian_kl_to_standard_normal(mean, log_var)
    loss = jnp.mean(-log_lik + config.beta * kl)
    return loss, {"vae_loss": loss, "vae_kl": jnp.mean(kl), "vae_mse": jnp.mean(jnp.sum((x - decoded) ** 2, -1))}


def make_optimizer(config: MLPVAEConfig) -> optax.GradientTransformation:
    return optax.adam(config.learning_rate)


def train_step(params, opt_state, x: jax.Array, rng: jax.Array, config: MLPVAEConfig):
    """One Adam step on the -ELBO of x [B, D]. Returns (params, opt_state, metrics)."""
    (_, metrics), grads = jax.value_and_grad(negative_elbo, has_aux=True)(params, x, rng, config)
    updates, opt_state = make_optimizer(config).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, metrics


def sample_model(params, rng: jax.Array, num: int, config: MLPVAEConfig, with_decoder_noise: bool = True) -> jax.Array:
    """Samples of p_phi: z ~ N(0, I), x = decoder(z) (+ decoder_std * eps). Returns [num, D].

    With `with_decoder_noise` these are exact samples of the density that
    `log_density` estimates; without it they are decoder means (what RIG does with
    images, where per-pixel noise is meaningless).
    """
    k_z, k_noise = jax.random.split(rng)
    z = jax.random.normal(k_z, (num, config.latent_dim), jnp.float32)
    model = MLPVAE(config)
    decoded = model.apply({"params": params}, z, method=MLPVAE.decode)
    if not with_decoder_noise:
        return decoded
    decoder_std = jnp.exp(0.5 * model.apply({"params": params}, method=MLPVAE.decoder_log_var))
    return decoded + decoder_std * jax.random.normal(k_noise, decoded.shape, decoded.dtype)


def log_importance_weights(params, x: jax.Array, rng: jax.Array, num_latent_samples: int, config: MLPVAEConfig) -> jax.Array:
    """log p(z_k) + log p(x|z_k) - log q(z_k|x) for K posterior samples. [N, D] -> [N, K]."""
    model = MLPVAE(config)
    mean, log_var = model.apply({"params": params}, x, method=MLPVAE.encode)
    z = distributions.reparameterised_sample(rng, mean, log_var, num_latent_samples)  # [K, N, Z]
    decoded = model.apply({"params": params}, z, method=MLPVAE.decode)  # [K, N, D]
    decoder_log_var = model.apply({"params": params}, method=MLPVAE.decoder_log_var)
    log_lik = distributions.diag_gaussian_log_prob(x[None], decoded, jnp.broadcast_to(decoder_log_var, decoded.shape))
    log_prior = distributions.standard_normal_log_prob(z)
    log_posterior = distributions.diag_gaussian_log_prob(z, mean[None], log_var[None])
    return jnp.transpose(log_prior + log_lik - log_posterior)


def log_density(
    params, x: jax.Array, rng: jax.Array, config: MLPVAEConfig, num_latent_samples: int = 10,
    estimator: skew.DensityEstimator = "logmeanexp",
) -> jax.Array:
    """Importance-sampled log p̂(x) for states x [N, D] -> [N] (docs/settings.md, 'Density estimate')."""
    return skew.importance_log_density(
        log_importance_weights(params, x, rng, num_latent_samples, config), estimator
    )
