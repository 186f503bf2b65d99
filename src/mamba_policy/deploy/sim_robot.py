"""A simulated arm behind the :class:`~mamba_policy.deploy.runner.Robot` protocol, on a wall-clock rate.

The env advances one step per control period of real time: a tick the runner spends waiting for the
network is a tick the arm spends holding, as on hardware. If the caller comes back more than half a period
late the missed periods are stepped with the hold action first (and counted), so a slow loop cannot slow
the world down. A stop before the episode is over ends it as a failure (a real arm that stops has failed
the task), so a loop waiting for ``done`` never waits on a stopped robot.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from .runner import Observation
from .safety import SafetyConfig


class SimRobot:
    """A task's simulator (``mamba_policy.sim.make_env``) as a robot at ``control_hz``.

    Holding keeps the last gripper command and moves nowhere (MetaWorld actions are position deltas); on
    suites with absolute targets (Adroit) it repeats the last action. ``stop`` holds, marks the robot
    stopped and, before the episode is over, ends it as a failure (``safety_stopped``)."""

    def __init__(self, task: str, control_hz: float = 10.0, num_points: int = 512,
                 clock: Callable[[], float] = time.monotonic, **env_kwargs) -> None:
        from ..sim import make_env

        if task.startswith("metaworld/"):
            env_kwargs.setdefault("terminate_on_success", True)
        self.env = make_env(task, num_points=num_points, **env_kwargs)
        self.delta_actions = task.startswith("metaworld/")
        self.control_period = 1.0 / control_hz
        self.clock = clock
        self.action_dim = int(self.env.action_space.shape[0])
        self.reset()

    def reset(self, seed: int | None = None) -> Observation:
        obs, _ = self.env.reset(seed=seed)
        self.frame_id, self.steps, self.missed_steps, self.holds = 0, 0, 0, 0
        self.commands_outside = 0  # commands outside the action space that reached the arm (checked here too)
        self.success = self.done = self.stopped = self.safety_stopped = False
        self.reward = 0.0
        self._last_action = np.zeros(self.action_dim, np.float32)
        self._obs = self._observation(obs)
        self._t_last = self.clock()
        return self._obs

    def _observation(self, obs: dict) -> Observation:
        self.frame_id += 1
        data = {k: np.asarray(obs[k], np.float32) for k in ("point_cloud", "agent_pos")}
        return Observation(data, self.clock(), self.frame_id)

    def _hold_action(self) -> np.ndarray:
        if not self.delta_actions:
            return self._last_action.copy()
        a = np.zeros(self.action_dim, np.float32)
        a[-1] = self._last_action[-1]
        return a

    def _step(self, action: np.ndarray) -> None:
        if self.done:
            return
        obs, r, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        self.reward += float(r)
        self.success = self.success or bool(info.get("episode_success", info.get("success", False)))
        self.done = bool(terminated or truncated)
        self._obs = self._observation(obs)

    def _catch_up(self) -> None:
        now = self.clock()
        missed = round((now - self._t_last) / self.control_period) - 1
        for _ in range(max(0, missed)):
            self.missed_steps += 1
            self._step(self._hold_action())
        self._t_last = now

    def safety_config(self, max_delta: float = 1.0, **kw) -> SafetyConfig:
        """The simulated arm's own limits: its action space, a change per tick of ``max_delta`` (of a range of 2),
        and its action mode (MetaWorld moves by deltas, Adroit to absolute targets)."""
        space = self.env.action_space
        return SafetyConfig(np.asarray(space.low, np.float64).tolist(), np.asarray(space.high, np.float64).tolist(),
                            max_delta, "delta" if self.delta_actions else "absolute", **kw)

    def resync(self) -> None:
        """Start the wall clock afresh (after a pause that is not part of the episode, e.g. runner.start)."""
        self._t_last = self.clock()

    # ------------------------------------------------------------------ the Robot protocol

    def get_observation(self) -> Observation:
        """A camera frame now: the world is as the last step left it (a still arm's camera keeps sending
        frames of the same scene, each with its own capture time and number)."""
        self.frame_id += 1
        return Observation(self._obs.data, self.clock(), self.frame_id)

    def send_action(self, action: np.ndarray) -> None:
        self._catch_up()
        if self.stopped:
            return self._step(self._hold_action())
        space = self.env.action_space
        a = np.asarray(action, np.float32)
        if a.shape != space.shape or not np.isfinite(a).all() or (a < space.low - 1e-6).any() \
                or (a > space.high + 1e-6).any():
            self.commands_outside += 1
        self._last_action = a
        self._step(self._last_action)

    def hold(self) -> None:
        self._catch_up()
        self.holds += 1
        self._step(self._hold_action())

    def current_action(self) -> np.ndarray:
        return self._hold_action()

    def stop(self) -> None:
        """Marks the arm stopped and the episode over; it steps nothing, because the safety watchdog may call
        it from its own thread, and the simulator (its renderer's GL context above all) belongs to the
        control loop's. Later commands from the loop step the hold action."""
        if not self.done:
            self.safety_stopped = True
        self.stopped = True
        self.done = True

    def close(self) -> None:
        self.env.close()
