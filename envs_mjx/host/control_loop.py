"""`FixedRateLoop`: a robot driver stepped at a fixed control rate, with what it does when the
rate cannot be kept or a frame does not arrive.

    env = FixedRateLoop(driver, period_s=0.1)      # 10 Hz; a HostEnv itself

- Rate: a step's action is sent no earlier than one period after the previous step's was
  (the loop sleeps the rest). When it comes later than the period plus `late_tolerance_s`
  (the policy, the driver or the learner's program took longer), the step counts as late
  (metric `late_steps`, per episode) and the loop prints a line saying by how much, at most
  once per episode. A new episode restarts the clock: the learner trains between episodes
  (as the paper's robot did), and that pause is not a late step.
- Dropped frame: when the driver raises `FrameDropped`, the step keeps the previous frame
  and true state (metric `dropped_frames`, per episode) and the learner acts on it; more
  than `max_consecutive_drops` in a row stop the run (`TooManyDroppedFrames`).
- Any other exception of the driver stops the run with the driver's message (the learner's
  newest checkpoint stays; `--resume DIR` continues from it).

Metrics: the driver's, then `late_steps` and `dropped_frames` (counts in the current
episode: the final step's values are per-episode totals) and `step_period_s` (the time from
the previous step's action to this one's).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from envs_mjx.host.interface import FrameDropped, HostEnv, Observation, is_settable


class TooManyDroppedFrames(RuntimeError):
    """More frames in a row did not arrive than the loop tolerates."""


class FixedRateLoop:
    """A `HostEnv` that steps `driver` at `1 / period_s` Hz (module docstring)."""

    def __init__(self, driver: HostEnv, period_s: float, late_tolerance_s: float | None = None,
                 max_consecutive_drops: int = 2, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, report: Callable[[str], None] = print):
        if not 0.0 < period_s <= 10.0:
            raise ValueError(f"period_s={period_s!r}: allowed range (0, 10]")
        if not isinstance(max_consecutive_drops, int) or max_consecutive_drops < 0:
            raise ValueError(f"max_consecutive_drops={max_consecutive_drops!r}: need an int >= 0")
        self.driver, self.period_s = driver, float(period_s)
        self.late_tolerance_s = 0.1 * self.period_s if late_tolerance_s is None else float(late_tolerance_s)
        self.max_consecutive_drops = max_consecutive_drops
        self._clock, self._sleep, self._report = clock, sleep, report
        self.observation_shape = tuple(driver.observation_shape)
        self.observation_dtype = driver.observation_dtype
        self.action_size, self.sim_state_size = driver.action_size, driver.sim_state_size
        self.metric_names = tuple(driver.metric_names) + ("late_steps", "dropped_frames", "step_period_s")
        self.reset_free = driver.reset_free
        self.control_period_s = self.period_s
        self.steps = 0  # over the loop's life
        self.total_late_steps = self.total_dropped_frames = 0
        self._last: Observation | None = None  # the newest frame, held when one is dropped
        self._new_episode_counters()
        if is_settable(driver):  # a real-time loop is not a function of a state: never replayed
            self.get_state = self.set_state = None

    def _new_episode_counters(self) -> None:
        self._last_sent: float | None = None
        self._late = self._dropped = self._consecutive_drops = 0
        self._period = 0.0
        self._said_late = False

    # ----- HostEnv ----------------------------------------------------------------------
    def reset(self) -> Observation:
        self._new_episode_counters()
        self._last = self.driver.reset()
        return self._last

    def begin_episode(self) -> Observation:
        self._new_episode_counters()
        self._last = self.driver.begin_episode()
        return self._last

    def step(self, action: np.ndarray) -> Observation:
        now = self._clock()
        if self._last_sent is not None:
            due = self._last_sent + self.period_s
            if now < due:
                self._sleep(due - now)
                now = self._clock()
            elif now > due + self.late_tolerance_s:
                self._late += 1
                self.total_late_steps += 1
                if not self._said_late:
                    self._said_late = True
                    self._report(f"[control loop] step {self.steps + 1} started {1e3 * (now - due):.0f} ms late "
                                 f"(period {1e3 * self.period_s:.0f} ms): the policy and driver take longer than "
                                 f"one period; counted in late_steps")
            self._period = now - self._last_sent
        self._last_sent = now
        self.steps += 1
        try:
            observation = self.driver.step(action)
            self._consecutive_drops = 0
        except FrameDropped as dropped:
            self._dropped += 1
            self.total_dropped_frames += 1
            self._consecutive_drops += 1
            if self._consecutive_drops > self.max_consecutive_drops:
                raise TooManyDroppedFrames(f"{self._consecutive_drops} frames in a row did not arrive (at step "
                                           f"{self.steps}; the loop holds at most {self.max_consecutive_drops}): "
                                           f"{dropped}") from dropped
            self._report(f"[control loop] step {self.steps}: frame dropped ({dropped}); holding the previous frame")
            observation = self._last
        self._last = observation
        return observation

    def metrics(self, sim_state, goal_sim_state) -> dict[str, float]:
        return {**self.driver.metrics(sim_state, goal_sim_state), "late_steps": float(self._late),
                "dropped_frames": float(self._dropped), "step_period_s": float(self._period)}

    def goals(self, num_goals: int, seed: int):
        return self.driver.goals(num_goals, seed)

    def close(self) -> None:
        self.driver.close()
