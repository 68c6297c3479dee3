"""The schedule of one iteration, read from the shared `Clock`, and how a phase is skipped.

Which phases the iteration that starts at a clock runs (`phase_flags`; `batches_due`: the
VAE batches the paper's schedule owes, `learner_config.VAESchedule`), whether a chunk is
evaluated (`evaluation_due`), the clock's advance (`advance_clock`); a phase under the
schedule's `lax.cond` (`phase_if`, whose skipped branch gives zero metrics from the phase's
own trace) and the one trace of an env's step and episode start (`traced_once`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from skewfit_jax.learner.carry import Clock, LearnerSpec, named
from skewfit_jax.learner_config import LearnerConfig


def vae_batches_due(schedule, max_epoch_ends: int, env_steps_before, env_steps_after, epochs_start: int = 0):
    """VAE batches due for the epochs ending in (env_steps_before, env_steps_after]. [] int32.

    Epoch n (1-based) ends at `epochs_start + n · epoch_env_steps` (epochs_start: the
    pre-collection). Array version of `VAESchedule.batches_at_epoch_end`, summed over at
    most `max_epoch_ends` (static) epoch ends."""
    period = schedule.epoch_env_steps
    first_epoch = (env_steps_before - epochs_start) // period + 1
    total = jnp.zeros((), jnp.int32)
    for offset in range(max_epoch_ends):
        epoch = first_epoch + offset
        if schedule.slow_after_epoch is None:
            trains = jnp.ones((), bool)
        else:
            trains = ((epoch <= schedule.slow_after_epoch)
                      | ((epoch - schedule.slow_epoch_phase) % schedule.slow_every_epochs == 0))
        batches = jnp.where(epoch <= schedule.mle_epochs, schedule.mle_batches,
                            jnp.where(trains, schedule.skew_batches, 0))
        ends_in_range = (epoch >= 1) & (epochs_start + epoch * period <= env_steps_after)
        total = total + jnp.where(ends_in_range, batches, 0).astype(jnp.int32)
    return total


def batches_due(spec: LearnerSpec, clock: Clock) -> jax.Array:
    """[] int32 VAE batches at the end of the iteration that starts at `clock`."""
    config = spec.config
    return vae_batches_due(config.vae_schedule, config.max_epoch_ends_per_iteration, clock.env_steps,
                           clock.env_steps + config.env_steps_per_iteration, config.pre_collection_env_steps)


def phase_flags(spec: LearnerSpec, clock: Clock) -> dict[str, jax.Array]:
    """Which phases the iteration starting at `clock` runs: [] bools "sac", "vae", "skew", and
    one per round of the method (`Method.rounds`, e.g. "gan": the goal GAN's label round)."""
    config = spec.config
    steps_after = clock.env_steps + config.env_steps_per_iteration
    vae = batches_due(spec, clock) > 0
    sac = (steps_after >= config.min_env_steps_before_training) & (steps_after > config.pre_collection_env_steps)
    flags = {"sac": sac, "vae": vae, "skew": vae & (steps_after >= config.skew_start_env_steps)}
    for method_round in spec.config.method.rounds:
        flags[method_round.flag] = method_round.due(spec, clock)
    return flags


def advance_clock(spec: LearnerSpec, clock: Clock) -> Clock:
    flags = phase_flags(spec, clock)
    return clock.replace(
        iteration=clock.iteration + 1,
        env_steps=clock.env_steps + spec.config.env_steps_per_iteration,
        vae_phases=clock.vae_phases + flags["vae"].astype(jnp.int32),
    )


def evaluation_due(config: LearnerConfig, env_steps):
    """Whether a chunk that ends at `env_steps` (an int, or a traced [] int32) is evaluated:
    not during the pre-collection."""
    return env_steps >= config.pre_collection_env_steps


def evaluation_index(config: LearnerConfig, env_steps: int) -> int:
    """The number (0, 1, ...) of the evaluation at env step `env_steps` (an evaluated chunk's
    end, or 0 for the untrained policy's): the first is at the pre-collection's end (env step
    0 without one), then one per chunk. It picks the evaluation's goals (`evaluation_goals`)."""
    steps_per_chunk = config.env_steps_per_iteration * config.iterations_per_evaluation
    return (int(env_steps) - config.pre_collection_env_steps) // steps_per_chunk


@functools.lru_cache(maxsize=64)
def _jit_memoised(fn: Callable) -> Callable:
    return jax.jit(fn)


def traced_once(fn: Callable) -> Callable:
    """`jax.jit(fn)`, memoised on fn (two bound methods of one object are equal): every use
    of an env's step or episode start in the chunk, exploration and evaluation alike, shares
    one trace of it (a vmapped use batches that trace instead of tracing MJX again). An env
    that is not hashable (a dataclass with eq and no hash) gets a fresh jit per use: the
    same program, traced once per use as before."""
    try:
        hash(fn)
    except TypeError:
        return jax.jit(fn)
    return _jit_memoised(fn)


def zeros_of(shapes):
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def phase_if(name: str, pred, phase, state, *args):
    """`lax.cond(pred, phase, skip, state, *args)` for phase(state, *args) -> (state, metrics),
    where skip keeps the state and gives zero metrics of phase's structure. `name` names the
    phase's program (`jit(name)` in the HLO's op names, so profiles and
    `experiments.diagnostics.program_census` attribute its operations).

    The phase is traced once: it is wrapped in `jax.jit`, whose trace cache serves both the
    shape query for skip's zeros and the branch itself (a plain `jax.eval_shape` would trace
    the whole phase a second time, which made up about half of the chunk's tracing).
    """
    phase = jax.jit(named(name, phase))
    metric_shapes = jax.eval_shape(phase, state, *args)[1]
    return jax.lax.cond(pred, phase, lambda s, *_: (s, zeros_of(metric_shapes)), state, *args)
