"""Skew-Fit with an oracle goal reacher on the point-mass corridor (paper appendix E.3, Fig. 6).

One iteration t, as a pure function of one carry (Algorithm 1 with the policy
replaced by the oracle):
  1. sample N goals from p_phi_t (decoder means of z ~ N(0, I));
  2. the oracle lands on the closest valid point to goal + N(0, 0.05^2): N states, the
     empirical distribution of this iteration (paper Eq. 2 and E.3: p_phi_{t+1} is fit on
     the states of iteration t). `buffer_capacity` = N (the default) is exactly that; a
     multiple of N keeps a FIFO of the last buffer_capacity / N iterations instead (an
     option, not the paper's algorithm);
  3. score the buffer with p_phi_t (importance-sampled log p̂, K latents) and build
     p_skewed ∝ p̂^alpha over it (alpha = 0: uniform, i.e. MLE);
  4. fit p_phi_{t+1}: `epochs * N / batch` Adam steps on batches drawn from p_skewed.
The metric is the entropy of the N states visited in iteration t on a 60 x 60 grid.

Standardisation (our addition; the paper is silent): the VAE sees states
standardised by the mean/std of the skewed buffer (the distribution it is about to
fit), refit at the start of every fit
and stored with the model, so p_phi(x) = p_vae((x - shift) / scale) / prod(scale).
Without it the VAE collapses on the initial corner blob (data std ~0.04 is below a
usable decoder std), its thin tails make p̂^alpha explode on outliers (measured:
effective sample fraction 1e-5) and Skew-Fit oscillates between corners instead of
covering the corridor.

Decoder std (also ours): 0.25 in standardised units. Gaussian tails that are too thin
make p̂ of a state just outside the model's support astronomically small and its
weight p̂^alpha astronomically large; with 0.1 we measured runs whose skewed buffer
collapsed onto a few outliers (entropy falling back to ~4-5 nats), with 0.25 all
seeds were stable (effective sample fraction 0.45 -> 0.95 as coverage grows).

`alpha` is an array in the carry, so `jax.vmap` sweeps it (and seeds) in one program.

Shapes: N states per iteration, C buffer capacity (a multiple of N), [C, 2] float32
buffer, B batch.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from skewfit_jax import skew, vae_mlp
from skewfit_jax._validate import check_bool, check_choice, check_float, check_int


class OracleProblem(NamedTuple):
    """The environment side of the oracle experiment (the point-mass corridor supplies
    it: `experiments.pointmass_oracle.corridor_problem`).

    start: [2] the state the initial model outputs (the paper's bottom-left corner).
    reach: (rng, goals [N, 2], noise_std) -> states [N, 2], the oracle goal reacher.
    entropy: (states [M, 2], weights [M] or None) -> [] nats, the coverage metric.
    """

    start: tuple[float, float]
    reach: Callable
    entropy: Callable


@dataclasses.dataclass(frozen=True)
class OracleConfig:
    num_states: int = 10_000
    buffer_capacity: int = 10_000
    epochs_per_iteration: int = 100
    batch_size: int = 500
    num_latent_samples: int = 10
    density_estimator: str = "logmeanexp"
    oracle_noise_std: float = 0.05
    goals_with_decoder_noise: bool = True
    min_state_scale: float = 1e-2
    vae: vae_mlp.MLPVAEConfig = vae_mlp.MLPVAEConfig(decoder_std=0.25)

    def __post_init__(self):
        owner = "OracleConfig"
        for name in ("num_states", "buffer_capacity", "epochs_per_iteration", "batch_size", "num_latent_samples"):
            check_int(owner, name, getattr(self, name))
        if self.batch_size > self.num_states:
            raise ValueError(f"{owner}.batch_size={self.batch_size} must be <= num_states={self.num_states}")
        if self.buffer_capacity % self.num_states:
            raise ValueError(f"{owner}.buffer_capacity={self.buffer_capacity} must be a multiple of "
                             f"num_states={self.num_states}")
        check_choice(owner, "density_estimator", self.density_estimator, skew.DENSITY_ESTIMATORS)
        check_float(owner, "oracle_noise_std", self.oracle_noise_std, 0.0)
        check_bool(owner, "goals_with_decoder_noise", self.goals_with_decoder_noise)
        check_float(owner, "min_state_scale", self.min_state_scale, 0.0, low_open=True)
        if self.vae.data_dim != 2:
            raise ValueError(f"OracleConfig.vae.data_dim={self.vae.data_dim} must be 2 (planar states)")

    @property
    def steps_per_iteration(self) -> int:
        """Adam steps per iteration: `epochs` passes' worth of batches over the N states."""
        return self.epochs_per_iteration * math.ceil(self.num_states / self.batch_size)


@flax.struct.dataclass
class OracleCarry:
    vae_params: dict
    opt_state: tuple
    rng: jax.Array
    buffer_states: jax.Array  # [C, 2] float32, the visited states of the last C / N iterations
    buffer_valid: jax.Array  # [C] bool, slots written so far
    state_shift: jax.Array  # [2] the model's input standardisation: x_model = (x - shift) / scale
    state_scale: jax.Array  # [2]
    alpha: jax.Array  # [] float32 in [-1, 0]
    iteration: jax.Array  # [] int32


@flax.struct.dataclass
class IterationOutputs:
    visited_entropy: jax.Array  # [] entropy of the N visited states on the grid (nats)
    skewed_entropy: jax.Array  # [] entropy on the grid of the buffer reweighted by p_skewed
    visited_states: jax.Array  # [N, 2]
    vae_loss: jax.Array  # [] mean -ELBO over the iteration's training steps
    nonfinite_log_density: jax.Array  # [] int32, must be 0
    effective_sample_fraction: jax.Array  # [] 1 / (n_valid sum w^2) of the skew weights, 1 = uniform


def init_carry(rng: jax.Array, alpha, config: OracleConfig, problem: OracleProblem) -> OracleCarry:
    """A model that outputs only the start corner (the paper's initial p_phi_1)."""
    skew.validate_alpha(alpha)
    k_params, k_run = jax.random.split(rng)
    # Decoder output 0 in standardised coordinates with shift = START: the start corner.
    params = vae_mlp.init_params(k_params, config.vae, constant_output=jnp.zeros((2,)))
    opt_state = vae_mlp.make_optimizer(config.vae).init(params)
    return OracleCarry(
        vae_params=params,
        opt_state=opt_state,
        rng=k_run,
        buffer_states=jnp.zeros((config.buffer_capacity, 2), jnp.float32),
        buffer_valid=jnp.zeros((config.buffer_capacity,), bool),
        state_shift=jnp.asarray(problem.start, jnp.float32),
        state_scale=jnp.ones((2,), jnp.float32),
        alpha=jnp.asarray(alpha, jnp.float32),
        iteration=jnp.zeros((), jnp.int32),
    )


def make_iteration(config: OracleConfig, problem: OracleProblem):
    """Returns the pure `iteration(carry) -> (carry, IterationOutputs)`."""

    def fit_vae(params, opt_state, states, cdf, rng):
        step_keys = jax.vmap(jax.random.split)(jax.random.split(rng, config.steps_per_iteration))  # [T, 2]
        indices = skew.sample_index_blocks(step_keys[:, 0], cdf, config.batch_size)  # [T, B], one search

        def step(train_carry, inputs):
            params, opt_state = train_carry
            batch_indices, k_elbo = inputs
            params, opt_state, metrics = vae_mlp.train_step(params, opt_state, states[batch_indices], k_elbo,
                                                            config.vae)
            return (params, opt_state), metrics["vae_loss"]

        (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), (indices, step_keys[:, 1]))
        return params, opt_state, jnp.mean(losses)

    def iteration(carry: OracleCarry):
        rng, k_goal, k_reach, k_density, k_fit = jax.random.split(carry.rng, 5)
        goals = carry.state_shift + carry.state_scale * vae_mlp.sample_model(
            carry.vae_params, k_goal, config.num_states, config.vae, config.goals_with_decoder_noise
        )
        states = problem.reach(k_reach, goals, config.oracle_noise_std)
        write_at = (carry.iteration * config.num_states) % config.buffer_capacity
        buffer_states = jax.lax.dynamic_update_slice(carry.buffer_states, states, (write_at, 0))
        buffer_valid = jax.lax.dynamic_update_slice(
            carry.buffer_valid, jnp.ones((config.num_states,), bool), (write_at,)
        )
        log_density = vae_mlp.log_density(
            carry.vae_params, (buffer_states - carry.state_shift) / carry.state_scale, k_density, config.vae,
            config.num_latent_samples, config.density_estimator,
        ) - jnp.sum(jnp.log(carry.state_scale))
        log_weights = skew.skew_log_weights(log_density, carry.alpha, buffer_valid)
        weights = jnp.exp(log_weights)
        state_shift, state_scale = _weighted_standardisation(buffer_states, weights, config.min_state_scale)
        params, opt_state, vae_loss = fit_vae(
            carry.vae_params, carry.opt_state, (buffer_states - state_shift) / state_scale,
            skew.skew_cdf(log_weights), k_fit,
        )
        num_valid = jnp.sum(buffer_valid)
        outputs = IterationOutputs(
            visited_entropy=problem.entropy(states, None),
            skewed_entropy=problem.entropy(buffer_states, weights),
            visited_states=states,
            vae_loss=vae_loss,
            nonfinite_log_density=skew.count_nonfinite(log_density, buffer_valid),
            effective_sample_fraction=1.0 / (num_valid * jnp.sum(weights**2)),
        )
        new_carry = carry.replace(
            vae_params=params,
            opt_state=opt_state,
            rng=rng,
            buffer_states=buffer_states,
            buffer_valid=buffer_valid,
            state_shift=state_shift,
            state_scale=state_scale,
            iteration=carry.iteration + 1,
        )
        return new_carry, outputs

    return iteration


def _weighted_standardisation(states: jax.Array, weights: jax.Array, min_scale: float):
    """Mean and per-axis std of states [C, 2] under p_skewed weights [C] (sum 1), std floored at min_scale."""
    mean = jnp.sum(weights[:, None] * states, axis=0)
    std = jnp.sqrt(jnp.sum(weights[:, None] * jnp.square(states - mean), axis=0))
    return mean, jnp.maximum(std, min_scale)


def make_run_chunk(config: OracleConfig, problem: OracleProblem, num_iterations: int):
    """`num_iterations` iterations as one `lax.scan`, vmapped over a leading [A, S] (alpha, seed) grid.

    Returns a jitted `run_chunk(carry[A, S]) -> (carry, IterationOutputs[A, S, T, ...])`
    whose input carry is donated.
    """
    iteration = make_iteration(config, problem)

    def run_one(carry):
        carry, outputs = jax.lax.scan(lambda c, _: iteration(c), carry, None, length=num_iterations)
        return carry, outputs

    return jax.jit(jax.vmap(jax.vmap(run_one)), donate_argnums=0)


def init_grid(rng: jax.Array, alphas, num_seeds: int, config: OracleConfig, problem: OracleProblem) -> OracleCarry:
    """Carry for every (alpha, seed) pair: leaves [A, S, ...]. Seed s uses the same key for every alpha."""
    skew.validate_alpha(alphas)
    if not isinstance(num_seeds, int) or num_seeds < 1:
        raise ValueError(f"num_seeds={num_seeds!r} must be an int >= 1")
    alphas = jnp.asarray(alphas, jnp.float32).reshape(-1)
    seed_keys = jax.random.split(rng, num_seeds)
    return jax.vmap(lambda a: jax.vmap(lambda k: init_carry(k, a, config, problem))(seed_keys))(alphas)
