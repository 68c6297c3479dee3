"""What a method adds to the learner's iteration: a `Method`, a value of pure functions.

A method is chosen once, when the program is built (`skewfit_jax.baselines.registry.method_of`
reads it from the `LearnerConfig`), and the learner reaches it through its spec
(`LearnerSpec.method`). Every field is optional: None (the default) adds nothing, so
`SKEW_FIT` (every field None) is RIG + Skew-Fit, RIG and RIG + HER, whose goals come from the
skewed buffer or the VAE prior (`skewfit_jax.goal_distribution`) and whose reward is the
latent distance. A comparison method (`skewfit_jax.baselines`) fills the fields it needs;
`combine` joins the parts a configuration selects (a goal source, an exploration bonus, a
reward) into one Method.

Where each field runs in one iteration (`skewfit_jax.learner.iteration`); `spec` is the
`LearnerSpec`, `run` one run's `RunState`, whose `baseline` dict holds the methods' state:

    init_state(spec, model_state, rng) -> dict           the run's `baseline` entries at the start;
                                                         rng: the run's baseline key (`stream_key`)
    exploration_goals(spec, run, rng, n)                 an episode's goals (latents [n, Z],
        -> (latents, observations, available [])         observations [n, *O]); the VAE prior
                                                         replaces them while not available and
                                                         during the pre-collection
    relabel_goals(spec, run, rng, n) -> [n, Z]           the 50 % "sampled" relabelled goals under
                                                         relabel_goal_source="exploration"
    after_episode(spec, run, clock, distances) -> run    after each episode, with the latent
                                                         distance to the goal after each action
                                                         [H, E] (tracked only when this is set)
    after_rollout(spec, run, clock, rng)                 after the rollout; metrics of []
        -> (run, metrics)
    rounds: tuple[Round, ...]                            phases the schedule runs now and then
                                                         after the rollout (`Round`)
    base_reward(spec, run) -> (state, batches) -> [...]  the reward before the bonus (default:
                                                         −‖z_goal − z_next‖, `batches.reward`);
                                                         state: the `baseline` dict as the SAC
                                                         phase carries it
    bonus(spec, run) -> (state, batches) -> [...]        an exploration bonus added to it
    train_on_block(spec, run, state, batches, rng)       after each block of SAC updates, on the
        -> (state, metrics)                              same batches [k, B]; metrics of []
    refresh_latents(spec, run, encode) -> run            after a VAE phase: the latents the
                                                         method holds, re-encoded (encode:
                                                         observations [n, *O] -> [n, Z])
    validate(config) -> None                             raises ValueError on settings the
                                                         method cannot run with
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax

Fn = Callable | None

BASELINE_STREAMS = 5  # the run's baseline key is split in 5 (`stream_key`)


def stream_key(rng: jax.Array, stream: int) -> jax.Array:
    """Key `stream` of the BASELINE_STREAMS keys the run's baseline key splits into: every
    method's `init_state` draws from its own streams (count 0, ICM 1, DISCERN 2, goal GAN 3
    and 4), so a method's initial state does not depend on what else is combined with it."""
    return jax.random.split(rng, BASELINE_STREAMS)[stream]


class Round(NamedTuple):
    """A phase a method runs at some iterations, after the rollout, under the schedule's
    `lax.cond` (`learner.schedule.phase_if`: skipped, it gives zero metrics).

    flag: its key in the iteration's phase flags (`schedule.phase_flags`), which says when
      the metrics `<flag>_*` were measured.
    name: the program's name (profiles, `experiments.diagnostics.program_census`).
    due(spec, clock) -> [] bool: whether the iteration that starts at `clock` runs it.
    run(spec, run, clock, state, rng) -> (state, metrics of []): state is run's `baseline`
      dict (the cond's operand; run is there to read).
    """

    flag: str
    name: str
    due: Callable
    run: Callable


@dataclasses.dataclass(frozen=True)
class Method:
    """The functions a method adds (module docstring); None: nothing."""

    name: str = "skewfit"
    init_state: Fn = None
    exploration_goals: Fn = None
    relabel_goals: Fn = None
    after_episode: Fn = None
    after_rollout: Fn = None
    rounds: tuple[Round, ...] = ()
    base_reward: Fn = None
    bonus: Fn = None
    train_on_block: Fn = None
    refresh_latents: Fn = None
    validate: Fn = None

    @property
    def tracks_episode_distances(self) -> bool:
        """Whether the rollout measures the latent distance to the goal after each action."""
        return self.after_episode is not None


SKEW_FIT = Method()

SINGLE_FIELDS = ("exploration_goals", "relabel_goals", "after_episode", "base_reward", "bonus")


def _sequence(functions: list[Callable], kind: str) -> Fn:
    """One function doing each of `functions` in turn (kind: how they chain), or None."""
    if not functions:
        return None
    if len(functions) == 1:
        return functions[0]
    if kind == "state":  # init_state: the union of the dicts
        return lambda spec, model_state, rng: {key: value for fn in functions
                                               for key, value in fn(spec, model_state, rng).items()}
    if kind == "run_metrics":  # after_rollout
        def after_rollout(spec, run, clock, rng):
            metrics = {}
            for fn in functions:
                run, more = fn(spec, run, clock, rng)
                metrics.update(more)
            return run, metrics
        return after_rollout
    if kind == "state_metrics":  # train_on_block
        def train_on_block(spec, run, state, batches, rng):
            metrics = {}
            for fn in functions:
                state, more = fn(spec, run, state, batches, rng)
                metrics.update(more)
            return state, metrics
        return train_on_block
    if kind == "run":  # refresh_latents
        def refresh_latents(spec, run, encode):
            for fn in functions:
                run = fn(spec, run, encode)
            return run
        return refresh_latents
    if kind == "check":  # validate
        def validate(config):
            for fn in functions:
                fn(config)
        return validate
    raise ValueError(f"kind={kind!r}")


def combine(*parts: Method) -> Method:
    """One Method doing what every part does, in the order given (parts that are SKEW_FIT add
    nothing). A field of SINGLE_FIELDS may be set by one part only; the others chain."""
    parts = tuple(part for part in parts if part != SKEW_FIT)
    if not parts:
        return SKEW_FIT
    if len(parts) == 1:
        return parts[0]
    fields = {"name": "+".join(part.name for part in parts),
              "rounds": tuple(r for part in parts for r in part.rounds)}
    for field in SINGLE_FIELDS:
        given = [getattr(part, field) for part in parts if getattr(part, field) is not None]
        if len(given) > 1:
            raise ValueError(f"methods {[part.name for part in parts]} each set {field}: combine one of them only")
        fields[field] = given[0] if given else None
    for field, kind in (("init_state", "state"), ("after_rollout", "run_metrics"),
                        ("train_on_block", "state_metrics"), ("refresh_latents", "run"), ("validate", "check")):
        fields[field] = _sequence([getattr(part, field) for part in parts if getattr(part, field) is not None], kind)
    return Method(**fields)
