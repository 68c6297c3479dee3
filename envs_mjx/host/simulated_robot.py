"""`SimulatedDoorRobot`: a stand-in for a robot's driver, to exercise the paths a real one takes.

Visual Door on MuJoCo's C simulator (`envs_mjx.host.mujoco_scene.MuJoCoDoor`) behind a driver's
interface: no access to its state (as a robot gives none, so the learner treats it as
stateful), a round-trip latency on every step, chosen steps that take far longer (a stalled
network or camera), chosen steps whose frame does not arrive (`FrameDropped`), and one driver
fault (`RobotFault`) at a chosen step. Steps are counted over the driver's life.

The fault happens once: with `fault_file`, the driver writes that file when it faults and a
later driver (a resumed run) that finds it does not fault again, as a fixed robot would not.
"""

from __future__ import annotations

import os
import time

import numpy as np

from envs_mjx.door import DoorConfig
from envs_mjx.host.interface import FrameDropped, Observation
from envs_mjx.host.mujoco_scene import MuJoCoDoor


class RobotFault(RuntimeError):
    """The simulated driver's unrecoverable fault (a joint error, a lost connection)."""


class SimulatedDoorRobot:
    """A `HostEnv` without get_state / set_state (module docstring)."""

    metric_names = MuJoCoDoor.metric_names
    sim_state_size = MuJoCoDoor.sim_state_size
    action_size = MuJoCoDoor.action_size
    reset_free = True
    control_period_s = None  # FixedRateLoop sets the rate
    observation_dtype = np.uint8

    def __init__(self, config: DoorConfig | None = None, latency_s: float = 0.0, slow_steps: tuple[int, ...] = (),
                 slow_step_s: float = 0.25, drop_frames_at: tuple[int, ...] = (), fault_at_step: int | None = None,
                 fault_file: str | None = None):
        for name, value in (("latency_s", latency_s), ("slow_step_s", slow_step_s)):
            if not 0.0 <= value <= 5.0:
                raise ValueError(f"{name}={value!r}: allowed range [0, 5]")
        self._door = MuJoCoDoor(config)
        self.observation_shape = self._door.observation_shape
        self.latency_s, self.slow_step_s = float(latency_s), float(slow_step_s)
        self.slow_steps, self.drop_frames_at = frozenset(slow_steps), frozenset(drop_frames_at)
        self.fault_at_step, self.fault_file = fault_at_step, fault_file
        self.steps = 0

    def reset(self) -> Observation:
        return self._door.reset()

    def begin_episode(self) -> Observation:
        return self._door.begin_episode()

    def step(self, action: np.ndarray) -> Observation:
        self.steps += 1
        if self.steps == self.fault_at_step and not (self.fault_file and os.path.exists(self.fault_file)):
            if self.fault_file:
                with open(self.fault_file, "w") as f:
                    f.write(f"simulated fault at driver step {self.steps}\n")
            raise RobotFault(f"simulated driver fault at driver step {self.steps} (joint controller stopped)")
        time.sleep(self.slow_step_s if self.steps in self.slow_steps else self.latency_s)
        observation = self._door.step(action)
        if self.steps in self.drop_frames_at:
            raise FrameDropped(f"simulated camera timeout at driver step {self.steps}")
        return observation

    def metrics(self, sim_state, goal_sim_state) -> dict[str, float]:
        return self._door.metrics(sim_state, goal_sim_state)

    def goals(self, num_goals: int, seed: int):
        return self._door.goals(num_goals, seed)

    def close(self) -> None:
        self._door.close()
