"""brax compatibility: hand a goal env to brax's trainers (`brax.training.agents.ppo/sac`).

    env = envs_mjx.make("pusher", observation="state", render_images=False)
    ppo.train(environment=BraxGoalEnv(env), wrap_env_fn=wrap_for_brax_training, ...)

`BraxGoalEnv` makes a `GoalEnv` a `brax.envs.Env` (the states are `GoalEnvState`, whose
first fields are brax `State`'s, so brax's wrappers read and replace them as their own).
`GoalAutoResetWrapper` restarts finished episodes with a NEW goal each (brax's own
AutoResetWrapper restores a cached first state and would repeat one goal forever).
The rest of the project never imports this module.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training

from envs_mjx.base import GoalEnv, GoalEnvState, GoalSource, start_next_episode


class BraxGoalEnv(brax_base.Env):
    """A `brax.envs.Env` view of goal_env (reset, step, sizes); other attributes pass through."""

    def __init__(self, goal_env: GoalEnv):
        if isinstance(goal_env, BraxGoalEnv):
            goal_env = goal_env.goal_env
        if not isinstance(goal_env, GoalEnv):
            raise ValueError(f"goal_env={goal_env!r}: need an envs_mjx.base.GoalEnv")
        self.goal_env = goal_env

    def reset(self, rng: jax.Array) -> GoalEnvState:
        return self.goal_env.reset(rng)

    def step(self, state: GoalEnvState, action: jax.Array) -> GoalEnvState:
        return self.goal_env.step(state, action)

    @property
    def observation_size(self):
        return self.goal_env.observation_size

    @property
    def action_size(self) -> int:
        return self.goal_env.action_size

    @property
    def backend(self) -> str:
        return "mjx"

    def __getattr__(self, name):
        if name in ("__setstate__", "goal_env"):
            raise AttributeError(name)
        return getattr(self.goal_env, name)


def _goal_env_under(env: brax_base.Env) -> GoalEnv:
    innermost = env
    while isinstance(innermost, brax_base.Wrapper):
        innermost = innermost.env
    if not isinstance(innermost, BraxGoalEnv):
        raise ValueError(f"env={env!r}: need a BraxGoalEnv underneath (wrap the GoalEnv in BraxGoalEnv first)")
    return innermost.goal_env


class GoalAutoResetWrapper(brax_base.Wrapper):
    """Auto-reset for BATCHED states (wrap a VmapWrapper of a BraxGoalEnv): every finished
    episode starts a new one with a goal freshly drawn from goal_source (default: the
    task's goal_source).

    Brax conventions: the state returned with done = 1 already holds the new episode (its
    obs, image, goal, simulator), while reward and metrics are those of the final step; done
    is cleared at the start of the next step. Reset-free tasks keep their simulator state.
    The new-episode work runs under lax.cond only when some env finished (episodes of a
    batch usually end together), so it costs nothing on the other steps.
    """

    def __init__(self, env: brax_base.Env, goal_source: GoalSource | None = None):
        super().__init__(env)
        self._goal_env = _goal_env_under(env)
        self._goal_source = self._goal_env.goal_source if goal_source is None else goal_source

    def step(self, state: GoalEnvState, action: jax.Array) -> GoalEnvState:
        if "steps" in state.info:  # brax EpisodeWrapper's counter
            state.info["steps"] = jnp.where(state.done > 0, jnp.zeros_like(state.info["steps"]), state.info["steps"])
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)

        def restart_finished(finished_state: GoalEnvState) -> GoalEnvState:
            restarted = jax.vmap(lambda s: start_next_episode(self._goal_env, s, self._goal_source))(finished_state)
            done = finished_state.done > 0

            def select(new, old):
                return jnp.where(jnp.reshape(done, done.shape + (1,) * (new.ndim - done.ndim)), new, old)

            merged = jax.tree.map(select, restarted, finished_state)
            return merged.replace(reward=finished_state.reward, done=finished_state.done,
                                  metrics=finished_state.metrics, info=finished_state.info)

        return jax.lax.cond(jnp.any(state.done > 0), restart_finished, lambda s: s, state)


def wrap_for_brax_training(env, episode_length: int, action_repeat: int = 1,
                           randomization_fn=None) -> brax_base.Wrapper:
    """Drop-in for brax.envs.training.wrap (pass as wrap_env_fn= to brax's ppo/sac train;
    env: a GoalEnv or a BraxGoalEnv): BraxGoalEnv -> VmapWrapper -> brax EpisodeWrapper
    (steps, truncation, episode metrics) -> GoalAutoResetWrapper."""
    env = BraxGoalEnv(env)
    if episode_length != env.goal_env.config.episode_length:
        raise ValueError(f"episode_length={episode_length!r}: must equal env.config.episode_length="
                         f"{env.goal_env.config.episode_length} (the env's own time limit)")
    if action_repeat != 1:
        raise ValueError(f"action_repeat={action_repeat!r}: only 1 is supported (the env sets its own control period)")
    if randomization_fn is not None:
        raise ValueError("randomization_fn: domain randomisation is not supported by these envs (pass None)")
    wrapped = brax_training.VmapWrapper(env)
    wrapped = brax_training.EpisodeWrapper(wrapped, episode_length, action_repeat)
    return GoalAutoResetWrapper(wrapped)
