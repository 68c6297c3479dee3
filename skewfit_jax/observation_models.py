"""Pluggable observation models for the fused learner: encoder + goal/density model.

The learner needs five things of the model that turns observations into the latents the
policy acts on and that supplies p_phi (goal sampling, density for skew weights):

    init(rng)                               -> model state (a pytree; params + optimiser)
    encode(state, obs [B, *O])              -> z [B, Z] float32       latent obs / goals
    prepare_fit(state, obs [N, *O], written [N] bool) -> state         before a VAE phase
    train_step(state, obs [B, *O], rng)     -> (state, metrics of [])  one Adam step
    log_density(state, obs [N, *O], rng)    -> [N] float32            log p̂_phi (docs/settings.md, 'Density estimate')
    sample_prior_goals(state, rng, n)       -> [n, Z] float32         goals from p_phi
    decode_goals(state, z [n, Z])           -> [n, *O]                a goal's observation
                                                                       (stored with the episode,
                                                                       re-encoded at refreshes)
    sample_goal_observations(state, rng, n) -> [n, *O]                for the goal-grid figure

and, where the encoder the policy sees is also the density model's posterior (the conv VAE),
two more that let the density pass reuse the latent refresh's encoder pass (None otherwise):

    encode_posterior(state, obs [B, *O])    -> (mean [B, Z], log_var [B, Z]) float32;
                                               mean == encode(state, obs)
    posterior_log_density(state, obs [c, *O], mean [c, Z], log_var [c, Z], indices [c], rng)
                                            -> [c] float32: log_density with q(z|x) given,
                                               image n's samples from fold_in(rng, indices[n])

Two implementations:

(a) `make_conv_observation_model`: the conv VAE on 48×48×3 uint8 images (docs/settings.md, 'VAE', paper E.7).
    encode = encoder mean; density = importance-sampled `image_log_density`; goals from
    the prior are latents z ~ N(0, I) (RIG's Pusher setting); `decode_goals` is the decoder
    mean as a uint8 image (what the release stores with a prior goal).

(b) `make_state_observation_model`: 2-D states [2] float32 with the IDENTITY encoder
    (z = the state, so the RL reward is the Euclidean distance) and the MLP VAE of
    `vae_mlp` as p_phi. Goals from the prior are samples of p_phi in state space (decoder
    means of z ~ N(0, I), plus decoder noise by default). As in `skewfit_jax.oracle`, the
    VAE sees states standardised by the mean / std of the written buffer, refit by
    `prepare_fit` before every training phase and stored with the model, so
    p_phi(x) = p_vae((x - shift) / scale) / prod(scale). The initial model outputs only
    the start corner (paper E.2: "we initialize the VAE to only output points in the
    bottom left corner").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from skewfit_jax import skew, vae_conv, vae_mlp
from skewfit_jax._validate import check_bool, check_choice, check_float, check_int


class ObservationModel(NamedTuple):
    """Pure functions over one static model config; see the module docstring."""

    name: str
    latent_dim: int
    observation_shape: tuple[int, ...]
    observation_dtype: Any
    init: Callable
    encode: Callable
    prepare_fit: Callable
    train_step: Callable
    log_density: Callable
    sample_prior_goals: Callable
    decode_goals: Callable
    sample_goal_observations: Callable
    encode_posterior: Callable | None = None
    posterior_log_density: Callable | None = None


# ----------------------------------------------------------------------------- (a) images


@struct.dataclass
class ConvModelState:
    params: Any
    opt_state: Any


def make_conv_observation_model(
    config: vae_conv.ConvVAEConfig,
    num_latent_samples: int = 10,
    density_estimator: str = "logmeanexp",
    density_decoder_log_var: float = vae_conv.RELEASE_DENSITY_DECODER_LOG_VAR,
    density_chunk_size: int = 1024,
    density_dtype: str = "float32",
) -> ObservationModel:
    """The conv VAE on [48, 48, 3] uint8 images. Density options: docs/settings.md, 'Density estimate';
    density_dtype: the density's decoder arithmetic (`vae_conv.DENSITY_DTYPES`), and its
    encoder's in `log_density` (the learner's density pass takes the refresh's float32
    posterior, `posterior_log_density`). density_chunk_size: `log_density`'s chunks only (the
    learner's pass is chunked by `LearnerConfig.full_buffer_chunk_size`)."""
    owner = "make_conv_observation_model"
    check_int(owner, "num_latent_samples", num_latent_samples)
    check_int(owner, "density_chunk_size", density_chunk_size)
    check_choice(owner, "density_estimator", density_estimator, skew.DENSITY_ESTIMATORS)
    check_choice(owner, "density_dtype", density_dtype, vae_conv.DENSITY_DTYPES)
    vae = vae_conv.make_conv_vae(config)

    def init(rng):
        params = vae.init(rng)
        return ConvModelState(params=params, opt_state=vae.optimizer.init(params))

    def encode(state: ConvModelState, images):
        return vae.encode_mean(state.params, images)

    def prepare_fit(state, observations, written):
        return state

    def train_step(state: ConvModelState, images, rng):
        params, opt_state, metrics = vae.vae_train_step(state.params, state.opt_state, images, rng)
        return ConvModelState(params=params, opt_state=opt_state), metrics

    def log_density(state: ConvModelState, images, rng):
        return vae.image_log_density(state.params, images, rng, num_latent_samples, density_estimator,
                                     density_decoder_log_var, density_chunk_size, density_dtype)

    def encode_posterior(state: ConvModelState, images):
        return vae.encode(state.params, images)

    def posterior_log_density(state: ConvModelState, images, means, log_vars, indices, rng):
        return vae.posterior_log_density(state.params, images, means, log_vars, indices, rng, num_latent_samples,
                                         density_estimator, density_decoder_log_var, density_dtype)

    def sample_prior_goals(state, rng, n):
        return jax.random.normal(rng, (n, config.latent_dim), jnp.float32)

    def decode_goals(state: ConvModelState, latents):
        return vae_conv.unit_float_to_uint8(vae.decode(state.params, latents))

    def sample_goal_observations(state: ConvModelState, rng, n):
        return vae.sample_prior_images(state.params, rng, n, as_uint8=True)

    return ObservationModel(
        name="conv_vae", latent_dim=config.latent_dim, observation_shape=vae_conv.IMAGE_SHAPE,
        observation_dtype=jnp.uint8, init=init, encode=encode, prepare_fit=prepare_fit,
        train_step=train_step, log_density=log_density, sample_prior_goals=sample_prior_goals,
        decode_goals=decode_goals, sample_goal_observations=sample_goal_observations,
        encode_posterior=encode_posterior, posterior_log_density=posterior_log_density,
    )


# ----------------------------------------------------------------------------- (b) states


@struct.dataclass
class StateModelState:
    vae_params: Any
    opt_state: Any
    shift: jax.Array  # [D] the VAE sees (x - shift) / scale
    scale: jax.Array  # [D]


@dataclasses.dataclass(frozen=True)
class StateModelConfig:
    """vae: the MLP VAE (paper E.2: 2 × 32 ReLU, latent 16). initial_output: the state the
    initial decoder outputs for every z ([D] tuple; the start corner). goals_with_decoder_noise:
    prior goals are exact samples of p_phi (True) or decoder means. min_scale: floor of the
    standardisation scale. num_latent_samples / density_estimator / density_chunk_size: docs/settings.md,
    'Density estimate'."""

    vae: vae_mlp.MLPVAEConfig = vae_mlp.MLPVAEConfig(decoder_std=0.1)
    initial_output: tuple[float, ...] = (-1.0, -1.0)
    goals_with_decoder_noise: bool = True
    min_scale: float = 1e-2
    num_latent_samples: int = 10
    density_estimator: str = "logmeanexp"
    density_chunk_size: int = 4096

    def __post_init__(self):
        owner = "StateModelConfig"
        if len(self.initial_output) != self.vae.data_dim:
            raise ValueError(f"{owner}.initial_output={self.initial_output!r} must have "
                             f"vae.data_dim={self.vae.data_dim} entries")
        check_float(owner, "min_scale", self.min_scale, 0.0, low_open=True)
        check_bool(owner, "goals_with_decoder_noise", self.goals_with_decoder_noise)
        check_int(owner, "num_latent_samples", self.num_latent_samples)
        check_int(owner, "density_chunk_size", self.density_chunk_size)
        check_choice(owner, "density_estimator", self.density_estimator, skew.DENSITY_ESTIMATORS)


def make_state_observation_model(config: StateModelConfig = StateModelConfig()) -> ObservationModel:
    """Identity encoder on [D] float32 states, MLP VAE as p_phi (module docstring (b))."""
    vae_config = config.vae
    data_dim = vae_config.data_dim
    optimizer = vae_mlp.make_optimizer(vae_config)

    def init(rng):
        # Decoder output 0 in standardised coordinates with shift = initial_output.
        params = vae_mlp.init_params(rng, vae_config, constant_output=jnp.zeros((data_dim,)))
        return StateModelState(vae_params=params, opt_state=optimizer.init(params),
                               shift=jnp.asarray(config.initial_output, jnp.float32),
                               scale=jnp.ones((data_dim,), jnp.float32))

    def encode(state, observations):
        return observations.astype(jnp.float32)

    def prepare_fit(state: StateModelState, observations, written):
        weights = written.astype(jnp.float32) / jnp.maximum(jnp.sum(written), 1)
        mean = jnp.sum(weights[:, None] * observations, axis=0)
        std = jnp.sqrt(jnp.sum(weights[:, None] * jnp.square(observations - mean), axis=0))
        return state.replace(shift=mean, scale=jnp.maximum(std, config.min_scale))

    def train_step(state: StateModelState, observations, rng):
        standardised = (observations - state.shift) / state.scale
        params, opt_state, metrics = vae_mlp.train_step(state.vae_params, state.opt_state, standardised, rng,
                                                        vae_config)
        return state.replace(vae_params=params, opt_state=opt_state), metrics

    def log_density(state: StateModelState, observations, rng):
        def one(observation_and_index):
            observation, index = observation_and_index
            standardised = ((observation - state.shift) / state.scale)[None]
            return vae_mlp.log_density(state.vae_params, standardised, jax.random.fold_in(rng, index), vae_config,
                                       config.num_latent_samples, config.density_estimator)[0]

        indices = jnp.arange(observations.shape[0], dtype=jnp.int32)
        log_density_standardised = jax.lax.map(one, (observations, indices), batch_size=config.density_chunk_size)
        return log_density_standardised - jnp.sum(jnp.log(state.scale))

    def sample_prior_goals(state: StateModelState, rng, n):
        samples = vae_mlp.sample_model(state.vae_params, rng, n, vae_config, config.goals_with_decoder_noise)
        return state.shift + state.scale * samples

    def decode_goals(state, latents):  # the identity encoder: a goal latent IS the goal state
        return latents.astype(jnp.float32)

    return ObservationModel(
        name="identity_mlp_vae", latent_dim=data_dim, observation_shape=(data_dim,),
        observation_dtype=jnp.float32, init=init, encode=encode, prepare_fit=prepare_fit,
        train_step=train_step, log_density=log_density, sample_prior_goals=sample_prior_goals,
        decode_goals=decode_goals, sample_goal_observations=sample_prior_goals,
    )
