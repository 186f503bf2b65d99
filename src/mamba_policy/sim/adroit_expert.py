"""Experts for the Adroit tasks: sampling-based model-predictive control (MPPI) on privileged simulator state.

No Adroit demos or policies can be fetched here (feasibility-sim §4), so the expert plans with the
simulator itself. Every policy step it copies the full MuJoCo state, rolls out K perturbed copies of its
current action plan for H policy steps with ``mujoco.rollout`` (the same model, so the same door position,
nail height or pen goal as the episode), scores them with a shaped task cost and moves the plan towards
the low-cost samples (weights ``exp(-(cost - min) / (temperature * spread))``). It then executes the
plan's first action and shifts the plan by one step (warm start).

Demos must be imitable (DP3 notes that noisy demos hurt): the perturbations are low-pass filtered along
the horizon (AR(1) noise), the zero-noise plan is always one of the samples, and the executed action is
the plan's mean, never a raw sample. The costs use simulator state the policy never sees (site
positions, joint angles of the door, nail and pen); success is still judged by the env's own rule.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from .adroit import ACTION_REPEAT, AdroitEnv


@dataclass(frozen=True)
class MPPIConfig:
    """Planner settings; horizon and evaluation points count policy steps (ACTION_REPEAT env steps)."""

    samples: int = 32
    horizon: int = 12
    sigma: float = 0.5  # perturbation scale in the [-1, 1] action space
    temperature: float = 0.1  # relative to the spread of the sample costs
    # Spread the temperature is relative to: "range" (max - min) or "median" (median - min). One dropped
    # pen makes the range huge and every other sample equally good; the median is robust to that.
    spread: str = "range"
    smoothing: float = 0.8  # AR(1) coefficient of the perturbations along the horizon
    eval_points: int = 3  # states along the horizon the task cost is evaluated at (evenly spaced)
    action_cost: float = 0.01
    threads: int = 1  # MjData threads for mujoco.rollout

    def __post_init__(self) -> None:
        if self.samples < 2 or self.horizon < 1 or self.eval_points < 1 or self.threads < 1:
            raise ValueError(f"bad MPPI settings: {self}")
        if self.eval_points > self.horizon:
            raise ValueError(f"eval_points ({self.eval_points}) cannot exceed the horizon ({self.horizon})")
        if self.spread not in ("range", "median"):
            raise ValueError(f"spread must be 'range' or 'median', got {self.spread!r}")
        if not (self.sigma > 0 and self.temperature > 0 and 0 <= self.smoothing < 1):
            raise ValueError(f"sigma and temperature must be positive and 0 <= smoothing < 1: {self}")


# -- task costs: functions of an MjData whose kinematics are up to date ---------------------------------------
class DoorCost:
    """Reach the handle, turn the latch, swing the door open (the prototype of feasibility-sim §4)."""

    def __init__(self, suite: Any) -> None:
        self.palm, self.handle = suite.grasp_site_id, suite.handle_site_id
        self.hinge = int(suite.door_hinge_addrs)
        self.latch = suite.model.nq - 1

    def __call__(self, d: Any) -> float:
        reach = np.linalg.norm(d.site_xpos[self.palm] - d.site_xpos[self.handle])
        return float(6.0 * reach - min(d.qpos[self.latch], 1.0) - 10.0 * min(d.qpos[self.hinge], 1.6))


class HammerCost:
    """Grasp the handle, lift the hammer, bring its head onto the nail, drive the nail to its goal."""

    weights = {"reach": 4.0, "head": 2.0, "nail": 100.0, "lift": 10.0}

    def __init__(self, suite: Any) -> None:
        self.palm, self.hammer = suite.S_grasp_site_id, suite.obj_body_id
        self.head, self.nail, self.goal = suite.tool_site_id, suite.target_obj_site_id, suite.goal_site_id

    def __call__(self, d: Any) -> float:
        w = self.weights
        palm = d.site_xpos[self.palm]
        hammer = d.xpos[self.hammer]
        head, nail = d.site_xpos[self.head], d.site_xpos[self.nail]
        depth = np.linalg.norm(nail - d.site_xpos[self.goal])
        lift = min(hammer[2], 0.1)
        return float(w["reach"] * np.linalg.norm(palm - hammer) + w["head"] * np.linalg.norm(head - nail)
                     + w["nail"] * depth - w["lift"] * lift)


class PenCost:
    """Turn the pen's axis onto the goal's while keeping the pen in the palm (not dropped)."""

    weights = {"orientation": 10.0, "offset": 10.0, "stray": 300.0, "drop": 200.0, "speed": 1.0}
    margin = 0.04  # the pen's centre may move this far from its resting point freely

    def __init__(self, suite: Any) -> None:
        self.top, self.bottom = suite.obj_t_site_id, suite.obj_b_site_id
        self.goal_top, self.goal_bottom = suite.tar_t_site_id, suite.tar_b_site_id
        self.pen, self.ball = suite.obj_body_id, suite.eps_ball_site_id
        m = suite.model
        first = m.jnt_dofadr[m.joint("OBJTx").id]
        self.pen_vel = slice(int(first), int(first) + 3)

    def __call__(self, d: Any) -> float:
        axis = d.site_xpos[self.top] - d.site_xpos[self.bottom]
        goal = d.site_xpos[self.goal_top] - d.site_xpos[self.goal_bottom]
        cos = float(np.dot(axis, goal) / (np.linalg.norm(axis) * np.linalg.norm(goal)))
        pos = d.xpos[self.pen]
        offset = np.linalg.norm(pos - d.site_xpos[self.ball])
        drop = max(0.0, 0.21 - pos[2])
        speed = np.linalg.norm(d.qvel[self.pen_vel])  # a pen sliding off the fingers, seen before it falls
        w = self.weights
        return float(w["orientation"] * (1.0 - cos) + w["offset"] * offset
                     + w["stray"] * max(0.0, offset - self.margin) + w["drop"] * drop + w["speed"] * speed)


COSTS: dict[str, Callable[[Any], Callable[[Any], float]]] = {"door": DoorCost, "hammer": HammerCost, "pen": PenCost}

# Per-task planner settings (measured in docs/adroit.md).
CONFIGS: dict[str, MPPIConfig] = {
    "door": MPPIConfig(samples=32, horizon=12),
    "hammer": MPPIConfig(samples=32, horizon=12, spread="median"),
    "pen": MPPIConfig(samples=48, horizon=12, sigma=0.3, smoothing=0.9, spread="median"),
}


class MPPIPlanner:
    """MPPI over copies of one env's MuJoCo state; call :meth:`reset` at every episode start."""

    def __init__(self, env: AdroitEnv, config: MPPIConfig | None = None, seed: int = 0) -> None:
        import mujoco

        self.env = env
        self.name = env.name
        self.config = config or CONFIGS[self.name]
        suite = env.suite
        self.model = suite.model
        self.cost = COSTS[self.name](suite)
        self.act_mean = np.asarray(suite.act_mean, dtype=np.float64)
        self.act_rng = np.asarray(suite.act_rng, dtype=np.float64)
        self.frame_skip = int(suite.frame_skip) * ACTION_REPEAT  # physics steps per policy step
        self.nu = self.model.nu
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.nstate = mujoco.mj_stateSize(self.model, self.spec)
        self._datas = [mujoco.MjData(self.model) for _ in range(self.config.threads)]
        self._kin = mujoco.MjData(self.model)
        c = self.config
        n_phys = c.horizon * self.frame_skip
        self._state_out = np.empty((c.samples, n_phys, self.nstate))
        self._sensor_out = np.empty((c.samples, n_phys, self.model.nsensordata))
        at = np.linspace(0, c.horizon, c.eval_points + 1)[1:].round().astype(int)
        self._eval_idx = at * self.frame_skip - 1  # physics-step index of each evaluated state
        # Adroit's actuators are position servos on single joints: ctrl = target joint angle.
        self._act_qpos = np.asarray(self.model.jnt_qposadr[self.model.actuator_trnid[:, 0]])
        self.plan = np.zeros((c.horizon, self.nu))
        self.rng = np.random.default_rng(seed)
        self.plan_seconds = 0.0

    def hold_action(self) -> np.ndarray:
        """The action that keeps every actuated joint where it is now (servo targets = current angles)."""
        q = np.asarray(self.env.data.qpos)[self._act_qpos]
        return np.clip((q - self.act_mean) / self.act_rng, -1.0, 1.0)

    def reset(self, seed: int) -> None:
        """Fresh plan (hold the initial pose) and a noise stream that depends on `seed` only."""
        self.plan = np.tile(self.hold_action(), (self.config.horizon, 1))
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xAD201]))
        self.plan_seconds = 0.0

    def _noise(self) -> np.ndarray:
        c = self.config
        white = self.rng.standard_normal((c.samples, c.horizon, self.nu))
        eps = np.empty_like(white)
        eps[:, 0] = white[:, 0]
        k = np.sqrt(1.0 - c.smoothing**2)
        for t in range(1, c.horizon):
            eps[:, t] = c.smoothing * eps[:, t - 1] + k * white[:, t]
        eps[0] = 0.0  # the current plan itself is always a candidate
        return c.sigma * eps

    def __call__(self) -> np.ndarray:
        """Plan from the env's current state and return the action to take now, in [-1, 1]."""
        import time

        import mujoco
        from mujoco import rollout

        t0 = time.perf_counter()
        c, d = self.config, self.env.data
        state0 = np.empty(self.nstate)
        mujoco.mj_getState(self.model, d, state0, self.spec)
        actions = np.clip(self.plan[None] + self._noise(), -1.0, 1.0)  # (K, H, nu)
        ctrl = self.act_mean + actions * self.act_rng
        ctrl = np.repeat(ctrl, self.frame_skip, axis=1)  # (K, H * frame_skip, nu), piecewise constant
        rollout.rollout(
            self.model, self._datas if c.threads > 1 else self._datas[0], state0[None],
            np.ascontiguousarray(ctrl), initial_warmstart=np.asarray(d.qacc_warmstart)[None].copy(),
            state=self._state_out, sensordata=self._sensor_out,
        )
        costs = c.action_cost * np.mean(np.sum(actions**2, axis=2), axis=1)
        kin = self._kin
        for k in range(c.samples):
            total = 0.0
            for idx in self._eval_idx:
                mujoco.mj_setState(self.model, kin, self._state_out[k, idx], self.spec)
                mujoco.mj_kinematics(self.model, kin)
                total += self.cost(kin)
            costs[k] += total / len(self._eval_idx)
        top = costs.max() if c.spread == "range" else np.median(costs)
        spread = float(top - costs.min())
        w = np.exp(-(costs - costs.min()) / (c.temperature * spread + 1e-12))
        w /= w.sum()
        self.plan = np.einsum("k,khu->hu", w, actions)
        action = self.plan[0].copy()
        self.plan = np.concatenate([self.plan[1:], self.plan[-1:]], axis=0)  # warm start for the next step
        self.plan_seconds += time.perf_counter() - t0
        return action.astype(np.float32)


class AdroitExpert:
    """The expert of one Adroit task, bound to the env it acts in (it reads that env's simulator state)."""

    def __init__(self, env: AdroitEnv, config: MPPIConfig | None = None, **overrides: Any) -> None:
        cfg = config or CONFIGS[env.name]
        if overrides:
            cfg = replace(cfg, **overrides)
        self.planner = MPPIPlanner(env, cfg)

    @property
    def config(self) -> MPPIConfig:
        return self.planner.config

    def reset(self, seed: int) -> None:
        """Call after ``env.reset(seed=seed)``."""
        self.planner.reset(seed)

    def __call__(self) -> np.ndarray:
        """The action for the env's current state."""
        return self.planner()

    def describe(self) -> str:
        """One line for dataset attributes."""
        c = self.config
        return (f"MPPI on privileged MuJoCo state (mamba_policy.sim.adroit_expert, {type(self.planner.cost).__name__}): "
                f"{c.samples} samples, horizon {c.horizon} policy steps, sigma {c.sigma}, temperature {c.temperature} "
                f"x cost spread, AR(1) noise {c.smoothing}, cost at {c.eval_points} points, action cost {c.action_cost}")
