"""`HostGoalEnv`: an env that steps outside JAX (`envs_mjx.host.interface.HostEnv`) as a
`GoalEnvProtocol` env the learner jits, vmaps and scans like the MJX tasks.

Its reset, step and episode start are host callbacks inside the jitted program: the learner's
rollout scan reaches `step`, JAX hands the action to Python, the driver steps (a simulator,
a robot), and its frame and true state come back as arrays. Everything else in an iteration
(SAC, VAE training, latent refresh, density pass, skew weights, relabelling, evaluation
bookkeeping) is the learner's own jitted code, unchanged.

Two kinds of driver (`interface.is_settable`):
- settable (`get_state` / `set_state`, e.g. MuJoCo's C simulator): each env slot's state is
  the driver's state, held bit for bit in the carry (`HostHandle.state`, the float64 words as
  uint32), and one driver computes every slot's step as a pure function of that state
  (`jax.pure_callback`). Checkpoints hold the simulator; --resume is bit-identical; a
  repeated evaluation (videos, `experiments.evaluate`) replays exactly.
- stateful (a robot): every env slot is a driver of its own, made by `make_driver` the first
  time the slot is reset (`HostHandle.instance` numbers them in the order the learner resets
  its envs), stepped through `jax.experimental.io_callback`. A driver that exists once (one
  robot) serves a run of one env that evaluates on its exploration env.

Every driver call runs on one thread of its own (OpenGL contexts and most robot SDKs belong to
the thread that made them). A driver's exception stops the jitted program; `failure` keeps
what raised it and where, for the run's last line (`experiments.runner.host_loop`).

Shapes per env slot (the learner vmaps over [E]): state.obs [*O] (the frame), state.sim_state
[S], state.goal Goal(sim_state [S], image [*O]), state.metrics {name: []} from the driver's
`metrics` against state.goal.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import dataclasses
import threading
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.experimental import io_callback

from envs_mjx.base import Goal, GoalEnvState, goal_set_source
from envs_mjx.host.interface import HostEnv, check_observation, is_settable


@struct.dataclass
class HostHandle:
    """An env slot's handle on its driver: instance [] int32 (stateful drivers: which one;
    settable: 0) and state [2K] uint32 (settable: `get_state()`'s float64 words; else [0])."""

    instance: jax.Array
    state: jax.Array


@dataclasses.dataclass(frozen=True)
class HostEnvConfig:
    """What the learner reads of an env's config."""

    episode_length: int
    observation: str = "image"
    control_period_s: float | None = None

    def __post_init__(self):
        if isinstance(self.episode_length, bool) or not isinstance(self.episode_length, (int, np.integer)) \
                or self.episode_length < 1:
            raise ValueError(f"episode_length={self.episode_length!r}: need an int >= 1")


def _bits(state: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(state, np.float64).reshape(-1)).view(np.uint32)


def _float64(bits: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(bits, np.uint32)).view(np.float64)


class HostGoalEnv:
    """`make_driver() -> HostEnv` as a GoalEnvProtocol env (module docstring).

    episode_length: steps per episode. goal_pool_size: goals (from the driver's `goals`, seed
    `goal_pool_seed`) that `sample_goal` draws from (the env's own goal; the learner picks its
    exploration goals itself). max_drivers: stateful drivers only, how many `make_driver` can
    make (None: no limit); a run that needs more stops before training with the count."""

    def __init__(self, make_driver: Callable[[], HostEnv], episode_length: int, goal_pool_size: int = 64,
                 goal_pool_seed: int = 0, max_drivers: int | None = None):
        self._thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="host-env")
        self._make_driver, self._max_drivers = make_driver, max_drivers
        self._lock = threading.Lock()
        self.failure: str | None = None
        self._closed = False
        prototype = self._on_driver_thread("construction", make_driver)
        if not isinstance(prototype, HostEnv):
            raise ValueError(f"make_driver() returned {type(prototype).__name__}, which lacks parts of HostEnv "
                             f"(envs_mjx.host.interface)")
        self.prototype = prototype
        self.settable = is_settable(prototype)
        self._drivers: dict[int, HostEnv] = {}  # stateful: slot -> driver (slot 0 drives the prototype)
        self.config = HostEnvConfig(episode_length=episode_length, control_period_s=prototype.control_period_s)
        self.observation_shape = tuple(int(n) for n in prototype.observation_shape)
        self.observation_dtype = np.dtype(prototype.observation_dtype)
        self.sim_state_size = int(prototype.sim_state_size)
        self.metric_names = tuple(prototype.metric_names)
        self.reset_free = bool(prototype.reset_free)
        self._action_size = int(prototype.action_size)
        state_words = 0
        if self.settable:
            state_words = self._on_driver_thread("get_state", lambda: _bits(prototype.get_state()).size)
        self._state_words = state_words
        self.goal_records: list[dict] = []  # one per goal set made: use, count, seed, the driver's `last_goals`
        sim_states, frames = self._goals(goal_pool_size, goal_pool_seed, "goal_pool")
        self._sample_goal = goal_set_source(Goal(sim_state=jnp.asarray(sim_states), image=jnp.asarray(frames)))
        atexit.register(self.close)

    # ----- GoalEnvProtocol ------------------------------------------------------------------
    @property
    def action_size(self) -> int:
        return self._action_size

    def sample_goal(self, rng: jax.Array) -> Goal:
        return self._sample_goal(rng)

    def eval_goal_set(self, rng: jax.Array, num_goals: int) -> Goal:
        """The driver's goals [num_goals], seeded from rng (called outside jit)."""
        seed = int(np.asarray(jax.random.randint(rng, (), 0, 2**31 - 1)))
        sim_states, frames = self._goals(num_goals, seed, "eval_goal_set")
        return Goal(sim_state=jnp.asarray(sim_states), image=jnp.asarray(frames))

    def reset(self, rng: jax.Array) -> GoalEnvState:
        rng, goal_key = jax.random.split(rng)
        goal = self.sample_goal(goal_key)
        empty = HostHandle(instance=jnp.zeros((), jnp.int32), state=jnp.zeros((self._state_words,), jnp.uint32))
        handle, frame, sim_state, metrics = self._call("reset", empty, jnp.zeros((self.action_size,), jnp.float32),
                                                       goal.sim_state, rng)
        return GoalEnvState(pipeline_state=handle, obs=frame, reward=-metrics[self.metric_names[0]],
                            done=jnp.zeros((), jnp.float32), metrics=metrics, info={}, image=frame,
                            sim_state=sim_state, goal=goal, step_count=jnp.zeros((), jnp.int32),
                            episode_id=jnp.zeros((), jnp.int32), rng=rng)

    def begin_episode(self, state: GoalEnvState, goal: Goal) -> GoalEnvState:
        handle, frame, sim_state, metrics = self._call("begin_episode", state.pipeline_state,
                                                       jnp.zeros((self.action_size,), jnp.float32), goal.sim_state,
                                                       state.rng)
        return state.replace(pipeline_state=handle, obs=frame, image=frame, sim_state=sim_state, goal=goal,
                             metrics={**state.metrics, **metrics}, reward=jnp.zeros((), jnp.float32),
                             done=jnp.zeros((), jnp.float32), step_count=jnp.zeros((), jnp.int32),
                             episode_id=state.episode_id + 1)

    def step(self, state: GoalEnvState, action: jax.Array) -> GoalEnvState:
        action = jnp.clip(action.astype(jnp.float32), -1.0, 1.0)
        handle, frame, sim_state, metrics = self._call("step", state.pipeline_state, action, state.goal.sim_state,
                                                       state.rng)
        step_count = state.step_count + 1
        return state.replace(pipeline_state=handle, obs=frame, image=frame, sim_state=sim_state,
                             metrics={**state.metrics, **metrics}, reward=-metrics[self.metric_names[0]],
                             done=(step_count >= self.config.episode_length).astype(jnp.float32),
                             step_count=step_count)

    def close(self) -> None:
        """Close every driver (also at interpreter exit); a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        drivers = list({id(d): d for d in (self.prototype, *self._drivers.values())}.values())
        self._drivers = {}
        for driver in drivers:
            try:
                self._on_driver_thread("close", driver.close)
            except Exception:  # noqa: BLE001 - closing at exit must not raise over the run's own error
                pass
        self._thread.shutdown(wait=True)

    # ----- the callbacks --------------------------------------------------------------------
    def _call(self, operation: str, handle: HostHandle, action, goal_sim_state, rng):
        shapes = (jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((self._state_words,), jnp.uint32),
                  jax.ShapeDtypeStruct(self.observation_shape, self.observation_dtype),
                  jax.ShapeDtypeStruct((self.sim_state_size,), jnp.float32),
                  jax.ShapeDtypeStruct((len(self.metric_names),), jnp.float32))

        def host(instance, state, action, goal_sim_state, _rng):
            return self._on_driver_thread(operation, lambda: self._host(operation, instance, state, action,
                                                                        goal_sim_state))

        args = (handle.instance, handle.state, action, goal_sim_state, jax.random.key_data(rng)
                if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key) else rng)
        if self.settable:
            out = jax.pure_callback(host, shapes, *args, vmap_method="sequential")
        else:
            out = io_callback(host, shapes, *args, ordered=False)
        instance, state, frame, sim_state, metric_values = out
        metrics = {name: metric_values[i] for i, name in enumerate(self.metric_names)}
        return HostHandle(instance=instance, state=state), frame, sim_state, metrics

    def _host(self, operation: str, instance, state, action, goal_sim_state):
        instance = int(np.asarray(instance))
        if self.settable:
            driver = self.prototype
            if operation != "reset":
                driver.set_state(_float64(state))
        elif operation == "reset":
            instance, driver = self._new_driver()
        else:
            driver = self._driver(instance)
        if operation == "reset":
            observation = driver.reset()
        elif operation == "begin_episode":
            observation = driver.begin_episode()
        else:
            observation = driver.step(np.asarray(action, np.float32))
        observation = check_observation(driver, observation, operation)
        values = driver.metrics(observation.sim_state, np.asarray(goal_sim_state, np.float32))
        if set(values) != set(self.metric_names):
            raise ValueError(f"{type(driver).__name__}.metrics returned keys {sorted(values)}, declared "
                             f"metric_names {list(self.metric_names)}")
        metric_values = np.asarray([values[name] for name in self.metric_names], np.float32)
        new_state = _bits(driver.get_state()) if self.settable else np.zeros((0,), np.uint32)
        return (np.asarray(instance, np.int32), new_state, observation.frame, observation.sim_state, metric_values)

    def _new_driver(self) -> tuple[int, HostEnv]:
        with self._lock:
            instance = len(self._drivers)
            if self._max_drivers is not None and instance >= self._max_drivers:
                raise RuntimeError(f"the run needs more than max_drivers={self._max_drivers} env drivers: give it "
                                   f"one alpha, --seeds 1, --num-envs 1 and evaluation on the exploration env, "
                                   f"or more drivers")
            driver = self.prototype if instance == 0 else self._make_driver()
            self._drivers[instance] = driver
            return instance, driver

    def _driver(self, instance: int) -> HostEnv:
        """Driver `instance`; after --resume the slots' drivers are made again in order."""
        while instance not in self._drivers:
            self._new_driver()
        return self._drivers[instance]

    def _goals(self, num_goals: int, seed: int, use: str) -> tuple[np.ndarray, np.ndarray]:
        """The driver's goals: states [G, S] float32, frames [G, *O]; recorded in goal_records
        with `use` (goal_pool: what sample_goal draws from; eval_goal_set)."""
        sim_states, frames = self._on_driver_thread("goals", lambda: self.prototype.goals(num_goals, seed))
        sim_states, frames = np.asarray(sim_states, np.float32), np.asarray(frames)
        if sim_states.shape != (num_goals, self.sim_state_size) or frames.shape != (num_goals, *self.observation_shape):
            raise ValueError(f"{type(self.prototype).__name__}.goals({num_goals}, {seed}) gave states "
                             f"{sim_states.shape} and frames {frames.shape}; need ({num_goals}, "
                             f"{self.sim_state_size}) and ({num_goals}, *{self.observation_shape})")
        record = getattr(self.prototype, "last_goals", None)
        self.goal_records.append({"use": use, "num_goals": int(num_goals), "seed": int(seed), **(record or {})})
        return sim_states, frames.astype(self.observation_dtype)

    def _on_driver_thread(self, operation: str, fn: Callable):
        """fn() on the driver thread; an exception is kept in `failure` and raised again.
        At interpreter exit (the thread pool already shut down) fn runs on the calling thread."""
        try:
            try:
                future = self._thread.submit(fn)
            except RuntimeError:  # cannot schedule new futures after interpreter shutdown
                return fn()
            return future.result()
        except Exception as error:
            if self.failure is None:
                self.failure = f"{type(error).__name__} in the driver's {operation}: {error}"
            raise
