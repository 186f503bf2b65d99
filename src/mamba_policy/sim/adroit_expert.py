"""Experts for the Adroit tasks: planners that use privileged simulator state, and (by name, ``EXPERTS``) the
scripted controllers of ``sim.adroit_scripted``, door's and hammer's defaults.

No Adroit demos or policies can be fetched here (docs/adroit.md, "Experts"), so the experts plan with the
simulator itself, over copies of the episode's MuJoCo state rolled out by ``mujoco.rollout`` (the same
model, so the same door position, nail height or pen goal as the episode).

* Door and hammer: sampling-based model-predictive control (MPPI). Every policy step it rolls out K
  perturbed copies of its current action plan for H policy steps, scores them with a shaped task cost and
  moves the plan towards the low-cost samples (weights ``exp(-(cost - min) / (temperature * spread))``).
  It executes the plan's first action and shifts the plan by one step (warm start).
* Pen: the episode is one second long (50 policy steps) and the pen must be turned by up to ~120°; a
  short receding horizon tilts the pen until it slides off the fingers. The physics is deterministic, so
  :class:`ShootingPlanner` optimises the whole episode's action sequence at reset instead (a few knots,
  linearly interpolated; the same sample-and-reweight update as MPPI, iterated) and plays it back. It
  knows from its own rollout whether the plan ends in success and keeps iterating until it does.

Demos must be imitable (DP3 notes that noisy demos hurt): MPPI's perturbations are low-pass filtered along
the horizon (AR(1) noise), the zero-noise plan is always one of the samples, and the executed action is
the plan's mean, never a raw sample; the shooting plans are piecewise linear between knots. The costs use
simulator state the policy never sees (site positions, joint angles of the door, nail and pen); success is
still judged by the env's own rule.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from .adroit_scripted import DoorScript, DoorScriptConfig, HammerScript, HammerScriptConfig, check_execute_noise
from .adroit import (
    ACTION_REPEAT, CAMERA, DEFAULT_CROP, IMAGE_SIZE, PEN_ORIENTATION_GOAL, TASKS, AdroitEnv, pen_dropped,
    pen_orientation_similarity, task_name,
)
from ..data.episode import Episode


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
    # Fraction of the way the plan moves to the samples' weighted mean each step (1: all the way, the
    # original expert). Below 1 the executed action changes less from one step to the next: each replan's
    # few effective samples no longer set the action alone (docs/adroit.md, "Why policies learn little here").
    step_size: float = 1.0
    # Demos only (DemoRunner): > 1 plays the episode's executed actions back, filtered by a centred moving
    # average of this many steps, from the same seed, and stores that replay (kept if it still succeeds).
    # 0 stores the executed actions as they were (the original demos).
    smooth_window: int = 0
    # Demos only (DemoRunner), DART (Laskey et al. 2017): > 0 executes the plan's action plus N(0, execute_noise^2)
    # noise (clipped to [-1, 1]) and stores the plan's own action, so the demos show the expert recovering from
    # states off its own path, the states an imperfect imitator reaches. 0 executes what it stores (the original).
    execute_noise: float = 0.0
    # Demos only: > 1 stores the mean of the plan's first `label_window` actions (now and the next ones planned)
    # instead of its first action; what is executed is unchanged. 0 stores the first action (the original).
    label_window: int = 0

    def __post_init__(self) -> None:
        check_execute_noise(self.execute_noise)
        if self.execute_noise and self.smooth_window:
            raise ValueError("execute_noise and smooth_window cannot be combined: the filtered replay would "
                             "replay the stored labels, not the noisy actions the episode executed")
        if self.label_window < 0 or self.label_window == 1 or self.label_window > self.horizon:
            raise ValueError(f"label_window must be 0 (off) or 2 .. horizon ({self.horizon}), got {self.label_window}")
        if not 0 < self.step_size <= 1:
            raise ValueError(f"step_size must be in (0, 1], got {self.step_size}")
        if self.smooth_window < 0 or self.smooth_window == 1:
            raise ValueError(f"smooth_window must be 0 (off) or at least 2 steps, got {self.smooth_window}")
        if self.samples < 2 or self.horizon < 1 or self.eval_points < 1 or self.threads < 1:
            raise ValueError(f"bad MPPI settings: {self}")
        if self.eval_points > self.horizon:
            raise ValueError(f"eval_points ({self.eval_points}) cannot exceed the horizon ({self.horizon})")
        if self.spread not in ("range", "median"):
            raise ValueError(f"spread must be 'range' or 'median', got {self.spread!r}")
        if not (self.sigma > 0 and self.temperature > 0 and 0 <= self.smoothing < 1):
            raise ValueError(f"sigma and temperature must be positive and 0 <= smoothing < 1: {self}")


@dataclass(frozen=True)
class ShootingConfig:
    """Whole-episode plan optimised at reset: knots of the action sequence, iterated sample-and-reweight."""

    samples: int = 64
    knots: int = 11  # evenly spaced over the episode (every 5 policy steps), actions linear in between
    min_iterations: int = 8
    max_iterations: int = 60  # stop earlier once the best plan's own rollout ends in success
    restart_every: int = 15  # no success yet after this many iterations: start again from the held pose
    sigma: float = 0.5  # initial perturbation of the knots in the [-1, 1] action space ...
    sigma_decay: float = 0.85  # ... times this per iteration ...
    sigma_min: float = 0.05  # ... down to this
    temperature: float = 0.05  # relative to median - min of the sample costs
    threads: int = 1  # MjData threads for mujoco.rollout
    # -1: the search's noise depends on the episode's seed. >= 0: every episode draws the same noise, so
    # episodes whose goals are alike take alike searches (and plans).
    noise_seed: int = -1
    # > 0: closed loop. Every replan_every policy steps the rest of the plan is searched again from the state
    # the episode is in (replan_iterations rounds of `samples` perturbations of sigma_min) and replaced only
    # by a rest predicted to cost less, so the planner corrects what executed-action noise did to the state.
    # 0: the plan made at reset, played back open loop.
    replan_every: int = 0
    replan_iterations: int = 3
    # Demos only (DemoRunner), DART: as MPPIConfig.execute_noise. With replan_every > 0 the planner corrects
    # what the noise did; open loop it cannot.
    execute_noise: float = 0.0

    def __post_init__(self) -> None:
        check_execute_noise(self.execute_noise)
        if self.replan_every < 0 or self.replan_iterations < 1:
            raise ValueError(f"replan_every must be >= 0 (0: open loop) and replan_iterations >= 1: {self}")
        if self.noise_seed < -1:
            raise ValueError(f"noise_seed must be -1 (the episode's seed) or >= 0, got {self.noise_seed}")
        if (self.samples < 2 or self.knots < 2 or self.threads < 1 or self.min_iterations < 1
                or self.restart_every < 1):
            raise ValueError(f"bad shooting settings: {self}")
        if self.max_iterations < self.min_iterations:
            raise ValueError(f"max_iterations ({self.max_iterations}) < min_iterations ({self.min_iterations})")
        if not (self.sigma > 0 and self.sigma_min > 0 and 0 < self.sigma_decay <= 1 and self.temperature > 0):
            raise ValueError(f"sigma, sigma_min, temperature must be positive and 0 < sigma_decay <= 1: {self}")


# -- task costs: functions of an MjData whose kinematics are up to date ---------------------------------------
class DoorCost:
    """Reach the handle, turn the latch, swing the door open."""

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
        self.suite = suite
        self.pen, self.ball = suite.obj_body_id, suite.eps_ball_site_id
        m = suite.model
        first = m.jnt_dofadr[m.joint("OBJTx").id]
        self.pen_vel = slice(int(first), int(first) + 3)

    def __call__(self, d: Any) -> float:
        cos = pen_orientation_similarity(self.suite, d)
        pos = d.xpos[self.pen]
        offset = np.linalg.norm(pos - d.site_xpos[self.ball])
        drop = max(0.0, 0.21 - pos[2])
        speed = np.linalg.norm(d.qvel[self.pen_vel])  # a pen sliding off the fingers, seen before it falls
        w = self.weights
        return float(w["orientation"] * (1.0 - cos) + w["offset"] * offset
                     + w["stray"] * max(0.0, offset - self.margin) + w["drop"] * drop + w["speed"] * speed)


class PenEpisodeCost:
    """Cost of a whole pen episode, from the states after each env step (two per policy step).

    The goal only counts on the last two policy steps, so the orientation term grows towards the end and
    is heaviest there; the pen may leave its resting point a little (turning it needs that) but not fall.
    """

    offset_weight, margin = 5.0, 0.03
    sag_weight, sag_height = 50.0, 0.15  # the pen sinking towards the drop height (0.075)
    drop_penalty = 100.0

    def __init__(self, suite: Any, policy_steps: int) -> None:
        self.suite = suite
        self.pen, self.ball = suite.obj_body_id, suite.eps_ball_site_id
        w = np.linspace(0.1, 1.0, policy_steps) ** 4
        w[-2:] = 5.0
        self.orientation_weights = w

    def step(self, d: Any, policy_step: int | None) -> tuple[float, bool, float | None]:
        """Cost of one env step's state, whether the pen dropped, and (when the state ends policy step
        `policy_step`) the pen's orientation cosine."""
        z = float(d.xpos[self.pen][2])
        dropped = pen_dropped(self.suite, d)
        cost = self.sag_weight * max(0.0, self.sag_height - z) + (self.drop_penalty if dropped else 0.0)
        if policy_step is None:
            return cost, dropped, None
        cos = pen_orientation_similarity(self.suite, d)
        offset = float(np.linalg.norm(d.xpos[self.pen] - d.site_xpos[self.ball]))
        cost += self.orientation_weights[policy_step] * (1.0 - cos)
        cost += self.offset_weight * max(0.0, offset - self.margin)
        return cost, dropped, cos


COSTS: dict[str, Callable[[Any], Callable[[Any], float]]] = {"door": DoorCost, "hammer": HammerCost, "pen": PenCost}

ExpertConfig = MPPIConfig | ShootingConfig | DoorScriptConfig | HammerScriptConfig

# Every task's experts by name (measured in docs/adroit.md); `collect --expert NAME` picks one, and a demo file
# records which it was (its `expert` and `expert_config` attributes), so older demos stay reproducible.
EXPERTS: dict[str, dict[str, ExpertConfig]] = {
    "door": {"mppi": MPPIConfig(samples=32, horizon=12), "script": DoorScriptConfig()},
    # "direct": the script with no aim phase and one strike that never ends: after the grasp the head goes
    # straight for 2 cm past the nail head, so every action is one function of the state (docs/adroit.md).
    "hammer": {"mppi": MPPIConfig(samples=32, horizon=12, spread="median"), "script": HammerScriptConfig(),
               "direct": HammerScriptConfig(strike_gain=0.25, strike_steps=100, aim_tolerance=1.0, through=0.02)},
    "pen": {"shooting": ShootingConfig()},
}
# The expert each task's demos use unless told otherwise. Door's and hammer's are the scripted controllers: the
# state MLP of docs/adroit.md imitates their demos and not the MPPI planner's (`collect --expert mppi` makes those);
# hammer's is the direct strike, which the paper-size policy learns where it does not learn the aimed one.
CONFIGS: dict[str, ExpertConfig] = {
    "door": EXPERTS["door"]["script"],
    "hammer": EXPERTS["hammer"]["direct"],
    "pen": EXPERTS["pen"]["shooting"],
}


def expert_config(task: str, expert: str = "") -> ExpertConfig:
    """The settings of `task`'s expert `expert`: "" (the task's default), a name of ``EXPERTS[task]``, or
    ``NAME:KEY=VALUE,...`` for that expert with some settings changed (e.g. ``script:execute_noise=0.1``)."""
    name = task_name(task) if "/" in task else task
    if not expert:
        return CONFIGS[name]
    base, _, changes = expert.partition(":")
    if base not in EXPERTS[name]:
        raise ValueError(f"adroit/{name} has no expert {base!r}; its experts: {', '.join(EXPERTS[name])}")
    cfg = EXPERTS[name][base]
    if not changes:
        return cfg
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    updates: dict[str, Any] = {}
    for item in changes.split(","):
        key, eq, value = (part.strip() for part in item.partition("="))
        if not eq or key not in fields:
            raise ValueError(f"--expert {expert}: {item!r} is not KEY=VALUE with KEY a setting of {base} "
                             f"({', '.join(fields)})")
        kind = type(getattr(cfg, key))
        if kind not in (int, float):
            raise ValueError(f"--expert {expert}: {key} is not a number setting")
        try:
            updates[key] = kind(float(value)) if kind is float else int(value)
        except ValueError:
            raise ValueError(f"--expert {expert}: {key} must be a{'n integer' if kind is int else ' number'}, "
                             f"got {value!r}") from None
    return replace(cfg, **updates)  # __post_init__ checks the values


def expert_name(task: str, config: ExpertConfig) -> str:
    """The name under which `config` is one of `task`'s experts, else ``NAME:KEY=VALUE,...``: the first of
    its experts of the same kind, and the settings `config` changes, else "custom"."""
    for k, v in EXPERTS[task].items():
        if v == config:
            return k
    for k, v in EXPERTS[task].items():
        if type(v) is type(config):
            changed = [f"{f.name}={getattr(config, f.name)}" for f in dataclasses.fields(v)
                       if getattr(config, f.name) != getattr(v, f.name)]
            return f"{k}:{','.join(changed)}"
    return "custom"


class _SimPlanner:
    """What both planners share: the episode's model, action <-> servo-target mapping, batched rollouts."""

    def __init__(self, env: AdroitEnv, threads: int) -> None:
        import mujoco

        self.env = env
        self.name = env.name
        suite = env.suite
        self.model = suite.model
        self.act_mean = np.asarray(suite.act_mean, dtype=np.float64)
        self.act_rng = np.asarray(suite.act_rng, dtype=np.float64)
        self.substeps = int(suite.frame_skip)  # physics steps per env step
        self.frame_skip = self.substeps * ACTION_REPEAT  # physics steps per policy step
        self.nu = self.model.nu
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.nstate = mujoco.mj_stateSize(self.model, self.spec)
        self._datas = [mujoco.MjData(self.model) for _ in range(threads)]
        self._kin = mujoco.MjData(self.model)
        # Adroit's actuators are position servos on single joints: ctrl = target joint angle.
        self._act_qpos = np.asarray(self.model.jnt_qposadr[self.model.actuator_trnid[:, 0]])
        self.rng = np.random.default_rng(0)
        self.plan_seconds = 0.0

    def hold_action(self) -> np.ndarray:
        """The action that keeps every actuated joint where it is now (servo targets = current angles)."""
        q = np.asarray(self.env.data.qpos)[self._act_qpos]
        return np.clip((q - self.act_mean) / self.act_rng, -1.0, 1.0)

    def _seed(self, seed: int) -> None:
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xAD201]))
        self.plan_seconds = 0.0

    def _rollout(self, actions: np.ndarray, out: np.ndarray) -> None:
        """Roll (K, steps, nu) policy actions out from the env's current state into `out` (K, physics steps, state)."""
        import mujoco
        from mujoco import rollout

        d = self.env.data
        state0 = np.empty(self.nstate)
        mujoco.mj_getState(self.model, d, state0, self.spec)
        ctrl = np.repeat(self.act_mean + actions * self.act_rng, self.frame_skip, axis=1)  # piecewise constant
        rollout.rollout(
            self.model, self._datas if len(self._datas) > 1 else self._datas[0], state0[None],
            np.ascontiguousarray(ctrl), initial_warmstart=np.asarray(d.qacc_warmstart)[None].copy(), state=out,
        )

    @staticmethod
    def _weights(costs: np.ndarray, temperature: float, top: float) -> np.ndarray:
        """MPPI's sample weights exp(-(cost - min) / (temperature * (top - min))), normalised."""
        spread = float(top - costs.min())
        w = np.exp(-(costs - costs.min()) / (temperature * spread + 1e-12))
        return w / w.sum()

    def _load(self, state: np.ndarray) -> Any:
        """An MjData holding `state` with its kinematics (site and body positions) up to date."""
        import mujoco

        mujoco.mj_setState(self.model, self._kin, state, self.spec)
        mujoco.mj_kinematics(self.model, self._kin)
        return self._kin


class MPPIPlanner(_SimPlanner):
    """MPPI over copies of one env's MuJoCo state; call :meth:`reset` at every episode start."""

    def __init__(self, env: AdroitEnv, config: MPPIConfig | None = None, seed: int = 0) -> None:
        self.config = c = config or CONFIGS[env.name]  # type: ignore[assignment]
        super().__init__(env, c.threads)
        self.cost = COSTS[self.name](env.suite)
        self._state_out = np.empty((c.samples, c.horizon * self.frame_skip, self.nstate))
        at = np.linspace(0, c.horizon, c.eval_points + 1)[1:].round().astype(int)
        self._eval_idx = at * self.frame_skip - 1  # physics-step index of each evaluated state
        self.plan = np.zeros((c.horizon, self.nu))
        self.chosen = self.plan
        self._seed(seed)

    def reset(self, seed: int) -> None:
        """Fresh plan (hold the initial pose) and a noise stream that depends on `seed` only."""
        self.plan = np.tile(self.hold_action(), (self.config.horizon, 1))
        self._seed(seed)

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
        t0 = time.perf_counter()
        c = self.config
        actions = np.clip(self.plan[None] + self._noise(), -1.0, 1.0)  # (K, H, nu)
        self._rollout(actions, self._state_out)
        costs = c.action_cost * np.mean(np.sum(actions**2, axis=2), axis=1)
        for k in range(c.samples):
            total = sum(self.cost(self._load(self._state_out[k, idx])) for idx in self._eval_idx)
            costs[k] += total / len(self._eval_idx)
        w = self._weights(costs, c.temperature, costs.max() if c.spread == "range" else np.median(costs))
        mean = np.einsum("k,khu->hu", w, actions)
        # step_size 1 takes the mean itself (not plan + 1 * (mean - plan)): the original expert bit for bit
        self.plan = mean if c.step_size == 1.0 else self.plan + c.step_size * (mean - self.plan)
        action = self.plan[0].copy()
        self.chosen = self.plan  # the whole plan this step chose (label_window labels average its first actions)
        self.plan = np.concatenate([self.plan[1:], self.plan[-1:]], axis=0)  # warm start for the next step
        self.plan_seconds += time.perf_counter() - t0
        return action.astype(np.float32)


class ShootingPlanner(_SimPlanner):
    """Optimises a whole episode's actions at :meth:`reset`, then plays them back one per call."""

    def __init__(self, env: AdroitEnv, config: ShootingConfig | None = None, seed: int = 0) -> None:
        self.config = c = config or CONFIGS[env.name]  # type: ignore[assignment]
        if env.name != "pen":
            raise ValueError(f"the shooting planner has an episode cost for pen only, not {env.name!r}")
        super().__init__(env, c.threads)
        if self.substeps < 2:
            raise ValueError("the shooting planner scores the state before each env step's last physics step")
        self.steps = env.episode_steps
        self.cost = PenEpisodeCost(env.suite, self.steps)
        knots = np.linspace(0, self.steps - 1, c.knots)
        # (steps, knots) linear interpolation weights: actions = interp @ knot values
        self.interp = np.stack([np.interp(np.arange(self.steps), knots, np.eye(c.knots)[k])
                                for k in range(c.knots)], axis=1)
        self._state_out = np.empty((c.samples, self.steps * self.frame_skip, self.nstate))
        self.plan = np.zeros((self.steps, self.nu))
        self._t = 0
        self.iterations = 0  # of the last reset, restarts included
        self.predicted_success = False
        self.predicted_cosine = float("nan")
        self.predicted_final_state = np.full(self.nstate, np.nan)  # full physics state after the last step
        self._seed(seed)

    def _evaluate(self, actions: np.ndarray, states: np.ndarray, start: int = 0
                  ) -> tuple[np.ndarray, list[tuple[float, bool, float]], int]:
        """Roll (K, steps - start, nu) actions out from the current state into `states` and score each: the
        actions as rolled out, their scores and the cheapest's index. They are rounded to float32 first, as
        the env receives them (collect stores float32): the rollout is then the episode, bit for bit."""
        actions = actions.astype(np.float32).astype(np.float64)
        self._rollout(actions, states)
        scores = [self._score(k, start, states) for k in range(len(actions))]
        return actions, scores, int(np.argmin([sc[0] for sc in scores]))

    def _score(self, k: int, start: int, states: np.ndarray) -> tuple[float, bool, float]:
        """Cost of sample k's rollout (of the policy steps from `start` on), whether it ends in success by
        the env's rule, its final cosine."""
        total, ok, dropped, cos = 0.0, True, False, float("nan")
        env_steps = (self.steps - start) * ACTION_REPEAT
        for e in range(env_steps):
            # The env judges an env step by the site positions mj_step leaves behind, which are those of the
            # state before its last physics step: score that state, so the prediction is the env's verdict.
            d = self._load(states[k, (e + 1) * self.substeps - 2])
            ends_policy_step = (e + 1) % ACTION_REPEAT == 0
            p = start + (e + 1) // ACTION_REPEAT - 1 if ends_policy_step else None
            cost, drop, step_cos = self.cost.step(d, p)
            total += cost
            dropped |= drop
            if p is not None and p >= self.steps - 2:
                cos = step_cos
                ok &= cos > PEN_ORIENTATION_GOAL
        return total, ok and not dropped, cos

    def reset(self, seed: int) -> None:
        """Plan the episode from the env's current (just reset) state; the noise depends on `seed` only."""
        t0 = time.perf_counter()
        c = self.config
        self._seed(seed if c.noise_seed < 0 else c.noise_seed)
        hold = np.tile(self.hold_action(), (c.knots, 1))
        knots, sigma = hold, c.sigma
        best: tuple[float, np.ndarray, bool, float] | None = None
        for it in range(c.max_iterations):
            if it > 0 and it % c.restart_every == 0:  # stuck short of the goal: another basin
                knots, sigma = hold, c.sigma
            eps = sigma * self.rng.standard_normal((c.samples, c.knots, self.nu))
            eps[0] = 0.0  # the current mean plan is always a candidate
            samples = np.clip(knots[None] + eps, -1.0, 1.0)
            actions, scores, kb = self._evaluate(np.einsum("tk,skn->stn", self.interp, samples), self._state_out)
            costs = np.array([sc[0] for sc in scores])
            if best is None or costs[kb] < best[0]:
                best = (float(costs[kb]), actions[kb].copy(), scores[kb][1], scores[kb][2])
                self.predicted_final_state = self._state_out[kb, -1].copy()
            knots = np.einsum("s,skn->kn", self._weights(costs, c.temperature, np.median(costs)), samples)
            sigma = max(c.sigma_min, sigma * c.sigma_decay)
            self.iterations = it + 1
            if self.iterations >= c.min_iterations and best[2]:
                break
        assert best is not None
        self.plan = best[1]
        self.predicted_success, self.predicted_cosine = best[2], best[3]
        self._t = 0
        self.plan_seconds = time.perf_counter() - t0

    def _replan(self) -> None:
        """Search the rest of the plan again from the current state; keep the cheaper of old and new."""
        c, t = self.config, self._t
        states = np.empty((c.samples, (self.steps - t) * self.frame_skip, self.nstate))
        interp = self.interp[t:]  # perturbations of the knots move only the actions still to come
        best_cost, best_plan, best_ok, best_cos = float("inf"), self.plan[t:], False, float("nan")
        for it in range(c.replan_iterations):
            eps = c.sigma_min * self.rng.standard_normal((c.samples, c.knots, self.nu))
            eps[0] = 0.0  # the plan as it stands is always a candidate
            actions, scores, kb = self._evaluate(
                np.clip(best_plan[None] + np.einsum("tk,skn->stn", interp, eps), -1.0, 1.0), states, t)
            if scores[kb][0] < best_cost:
                best_cost, best_plan, best_ok, best_cos = scores[kb][0], actions[kb].copy(), *scores[kb][1:]
                self.predicted_final_state = states[kb, -1].copy()
        self.plan = np.concatenate([self.plan[:t], best_plan])
        self.predicted_success, self.predicted_cosine = best_ok, best_cos

    def __call__(self) -> np.ndarray:
        """The plan's next action (its last one again past the planned length)."""
        every = self.config.replan_every
        if every and 0 < self._t < self.steps and self._t % every == 0:
            t0 = time.perf_counter()
            self._replan()
            self.plan_seconds += time.perf_counter() - t0
        action = self.plan[min(self._t, self.steps - 1)]
        self._t += 1
        return action.astype(np.float32)


class AdroitExpert:
    """The expert of one Adroit task, bound to the env it acts in (it reads that env's simulator state)."""

    def __init__(self, env: AdroitEnv, config: ExpertConfig | None = None, **overrides: Any) -> None:
        cfg = config or CONFIGS[env.name]
        if overrides:
            cfg = replace(cfg, **overrides)
        scripts = {DoorScriptConfig: ("door", DoorScript), HammerScriptConfig: ("hammer", HammerScript)}
        if type(cfg) in scripts and env.name != scripts[type(cfg)][0]:
            raise ValueError(f"the scripted {scripts[type(cfg)][0]} expert cannot act in adroit/{env.name}")
        self.planner: MPPIPlanner | ShootingPlanner | DoorScript | HammerScript = (
            ShootingPlanner(env, cfg) if isinstance(cfg, ShootingConfig)
            else scripts[type(cfg)][1](env, cfg) if type(cfg) in scripts else MPPIPlanner(env, cfg)
        )

    @property
    def config(self) -> ExpertConfig:
        return self.planner.config

    def reset(self, seed: int) -> None:
        """Call after ``env.reset(seed=seed)``."""
        self.planner.reset(seed)

    def __call__(self) -> np.ndarray:
        """The action for the env's current state."""
        return self.planner()

    def describe(self) -> str:
        """One line for dataset attributes."""
        return describe(self.planner.name, self.config)


def smooth_actions(actions: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average of `window` steps along time (shorter at the ends): a low-pass filter with no lag,
    so the filtered actions stay aligned with the states they were planned for."""
    t = len(actions)
    csum = np.concatenate([np.zeros((1, actions.shape[1])), np.cumsum(actions, axis=0, dtype=np.float64)])
    lo = np.clip(np.arange(t) - window // 2, 0, t)
    hi = np.clip(np.arange(t) + (window - 1) // 2 + 1, 0, t)
    return ((csum[hi] - csum[lo]) / (hi - lo)[:, None]).astype(actions.dtype)


def describe(task: str, c: ExpertConfig) -> str:
    """One line saying which planner, cost and settings a task's expert uses."""
    dart = (f"; demos: executed with N(0, {c.execute_noise}^2) noise added (DART), the script's actions stored"
            if getattr(c, "execute_noise", 0.0) else "")
    if isinstance(c, DoorScriptConfig):
        return (f"scripted door controller on privileged MuJoCo state (mamba_policy.sim.adroit_scripted): "
                f"IK onto the handle, grasp, turn the latch to {c.latch_goal} rad, pull, let go at {c.release_at} rad"
                + dart)
    if isinstance(c, HammerScriptConfig):
        head = ("scripted hammer controller on privileged MuJoCo state (mamba_policy.sim.adroit_scripted): IK "
                "over the handle, grasp, then ")
        if c.aim_tolerance >= 1.0 and c.strike_steps >= TASKS["hammer"].episode_steps:  # no aim phase, one strike
            return head + f"drive the head straight to {c.through} m past the nail head (gain {c.strike_gain})" + dart
        return (head + f"aim the head {c.back} m behind the nail and strike {c.through} m through it, "
                f"{c.strike_steps} steps a strike" + dart)
    if isinstance(c, ShootingConfig):
        return (f"whole-episode shooting on privileged MuJoCo state (mamba_policy.sim.adroit_expert, "
                f"PenEpisodeCost): {c.samples} samples, {c.knots} knots, {c.min_iterations}-{c.max_iterations} "
                f"iterations, sigma {c.sigma} x {c.sigma_decay}/iteration (min {c.sigma_min}), temperature "
                f"{c.temperature} x cost spread"
                + (f", the same search noise every episode (seed {c.noise_seed})" if c.noise_seed >= 0 else "")
                + (f"; closed loop: the rest of the plan searched again every {c.replan_every} steps "
                   f"({c.replan_iterations} rounds at sigma {c.sigma_min})" if c.replan_every else "")
                + dart.replace("script's", "plan's"))
    return (f"MPPI on privileged MuJoCo state (mamba_policy.sim.adroit_expert, {COSTS[task].__name__}): "
            f"{c.samples} samples, horizon {c.horizon} policy steps, sigma {c.sigma}, temperature {c.temperature} "
            f"x cost spread, AR(1) noise {c.smoothing}, cost at {c.eval_points} points, action cost {c.action_cost}"
            + (f", step size {c.step_size}" if c.step_size != 1.0 else "")
            + (f"; demos: the executed actions filtered ({c.smooth_window}-step centred moving average) and replayed"
               if c.smooth_window else "")
            + (f"; demos: executed with N(0, {c.execute_noise}^2) noise added (DART), the plan's actions stored"
               if c.execute_noise else "")
            + (f"; demos: labels the mean of the plan's first {c.label_window} actions" if c.label_window else ""))


DART_STREAM = 0xDA27  # seeds the executed-action noise of `execute_noise` apart from the planner's samples


# -- the demonstrations of `sim.suites` (Suite.demos): the expert drives the env, never the reverse ----------
class DemoRunner:
    """The planner expert on a seeded env: one demonstration episode per :meth:`run`.

    Episodes always run their full length (the success rule looks at the last two steps) and are kept
    when the env's end-of-episode success holds.
    """

    def __init__(self, settings: Any) -> None:  # a collect.CollectSettings
        self.settings = settings
        self.env = AdroitEnv(
            settings.task, settings.points, use_rgb=settings.use_rgb, fps=settings.fps,
            observe_point_cloud=settings.observe_point_cloud, render_mode=None,
        )
        self.expert = AdroitExpert(self.env, expert_config(settings.task, getattr(settings, "expert", "")))
        self.executed = np.zeros((0, self.env.action_space.shape[0]), np.float32)  # the last episode's

    def run(self, seed: int) -> Episode:
        """A full-length episode from ``reset(seed=seed)`` (with ``smooth_window``: its filtered replay)."""
        t0 = time.perf_counter()
        episode = self._episode(seed, None)
        window = getattr(self.expert.config, "smooth_window", 0)
        if window:
            smoothed = smooth_actions(episode.action, window)
            episode = self._episode(seed, lambda t: smoothed[min(t, len(smoothed) - 1)])
        episode.seconds = time.perf_counter() - t0
        return episode

    def _episode(self, seed: int, replay: Callable[[int], np.ndarray] | None) -> Episode:
        """One episode acted by the expert (`replay` None) or by replay(t). With the expert's ``execute_noise``
        the env executes the plan's action plus seeded noise (kept in :attr:`executed`) and the episode
        stores the plan's action; with ``label_window`` it stores the mean of the plan's first actions."""
        env = self.env
        obs, _ = env.reset(seed=seed)
        if replay is None:
            self.expert.reset(seed)
        cfg = self.expert.config
        sigma = getattr(cfg, "execute_noise", 0.0) if replay is None else 0.0
        window = getattr(cfg, "label_window", 0) if replay is None else 0
        noise = np.random.default_rng(np.random.SeedSequence([int(seed), DART_STREAM]))  # not the planner's
        pcs, states, fulls, actions, executed = [], [], [], [], []
        successes = 0
        while True:
            action = self.expert() if replay is None else replay(len(actions))
            pcs.append(obs["point_cloud"])
            states.append(obs["agent_pos"])
            fulls.append(obs["full_state"])
            label = self.expert.planner.chosen[:window].mean(axis=0) if window else action
            actions.append(np.clip(label, -1.0, 1.0).astype(np.float32))
            if sigma:
                action = np.clip(action + sigma * noise.standard_normal(action.shape), -1.0, 1.0).astype(np.float32)
            executed.append(np.clip(action, -1.0, 1.0).astype(np.float32))
            obs, _, terminated, truncated, info = env.step(action)
            successes += int(info["success"])
            if terminated or truncated:
                break
        self.executed = np.stack(executed)
        return Episode(seed, np.stack(pcs), np.stack(states), np.stack(fulls), np.stack(actions), successes,
                       bool(info["episode_success"]))

    def close(self) -> None:
        self.env.close()


def keep_rule(settings: Any) -> str:  # noqa: ARG001 - the rule does not depend on the settings
    """The keep rule in a few words, for collect's error message."""
    return "success at the end"


def demo_attrs(settings: Any, kept: list) -> dict[str, Any]:
    """What an Adroit demo file records beyond the attributes every suite writes."""
    name = task_name(settings.task)
    cfg = expert_config(settings.task, getattr(settings, "expert", ""))
    return {
        "camera": {"name": CAMERA, "image_size": IMAGE_SIZE},
        "crop_box": DEFAULT_CROP.to_list(),
        "state": "24 hand joint positions (WRJ1 .. THJ0)",
        "full_state": f"gymnasium-robotics {TASKS[name].env_id} observation vector",
        "action_repeat": ACTION_REPEAT,
        "expert": describe(name, cfg),
        "expert_name": expert_name(name, cfg),
        "expert_config": dataclasses.asdict(cfg),
        "keep_rule": "goal achieved on both of the last two steps (env info['episode_success'])"
        + (" of the noisy execution (execute_noise)" if getattr(cfg, "execute_noise", 0.0) else ""),
        "episode_end": f"full episode ({TASKS[name].episode_steps} steps) or pen drop",
        "expert_seconds_per_episode": float(np.mean([e.seconds for e in kept])),
    }
