"""Adroit hand tasks (door, hammer, pen) as gymnasium environments that observe world-frame point clouds.

Every task is ``adroit/<door|hammer|pen>`` on gymnasium-robotics' ``AdroitHand<Task>-v1`` (MuJoCo
bindings). Settings follow the reference (docs/reference.md §6.3, §7.1) where this simulator allows:

* **action repeat 2**: one policy step runs the underlying env twice (2 x 5 physics steps of 2 ms), and an
  episode is 100 policy steps (pen 50), i.e. the suites' 200 / 100 underlying steps;
* actions of 28 / 26 / 24 values in [-1, 1] (the suite's own normalised actuator range);
* ``agent_pos`` = the 24 hand joint positions (WRJ1 .. THJ0), the reference's qpos slices;
* success: the reference scores an episode by ``goal_achieved`` on its **last two** steps. We report
  ``info["score"]`` (0, 0.5 or 1, the reference's number) and ``info["episode_success"]`` = both last steps
  achieved the goal (score 1), set on the final step only, so a boolean success rate can only understate
  the reference's score. Pen's goal is orientation similarity > 0.95 alone (the reference's edit; the
  suite also asks for the pen to be within 7.5 cm of a point) and a pen that falls below z = 0.075 ends
  the episode (reference: early termination on a drop);
* camera: the reference's ``top`` camera (door, hammer) is not in these models; all three use the
  models' ``fixed`` camera (0, -0.7, 0.7), 45 degrees down, at 84 x 84 as the reference. ``vil_camera``
  (the reference's pen camera) sits 1.7 m away, where hand and pen fill a small patch of an 84 x 84 image.
  The cloud is in the true world frame, cropped to the space above the table, 512 points by FPS.

``reset(seed=s)`` reproduces an episode exactly: the suites draw their variation (door position, nail
height, pen goal orientation) from the env's seeded generator.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable

import numpy as np

from ..geometry.points import CropBox, FpsMethod
from .pointcloud import CameraSpec, PointCloudCamera, camera_kwargs_from_attrs, ensure_gl_backend
from .render import RenderedEnv

ensure_gl_backend()  # before gymnasium imports mujoco anywhere below

import gymnasium as gym  # noqa: E402
from gymnasium import spaces  # noqa: E402

SUITE = "adroit"
CAMERA = "fixed"
IMAGE_SIZE = 84
ACTION_REPEAT = 2
STATE_DIM = 24
NUM_POINTS = 512

# Table top at z = 0 spanning x, y in [-0.45, 0.45]; everything else in view (floor, background) lies
# below it. The box keeps what stands on the table (hand, forearm, door, hammer, nail board, pen and its
# goal marker) and drops the table top itself (5 mm above it).
DEFAULT_CROP = CropBox(low=(-0.5, -0.5, 0.005), high=(0.5, 0.5, 1.0))

PEN_DROP_HEIGHT = 0.075  # pen body below this height: dropped (the suite's own threshold)
PEN_ORIENTATION_GOAL = 0.95


@dataclass(frozen=True)
class AdroitTask:
    """What differs between the three tasks."""

    name: str
    env_id: str
    action_dim: int
    episode_steps: int  # policy steps (each = ACTION_REPEAT underlying env steps)
    full_state_dim: int  # the suite's own observation vector, kept for state-based baselines
    hand_qpos: slice  # the 24 hand joints inside qpos


TASKS: dict[str, AdroitTask] = {
    "door": AdroitTask("door", "AdroitHandDoor-v1", 28, 100, 39, slice(4, 28)),
    "hammer": AdroitTask("hammer", "AdroitHandHammer-v1", 26, 100, 46, slice(2, 26)),
    "pen": AdroitTask("pen", "AdroitHandPen-v1", 24, 50, 45, slice(0, 24)),
}


def task_name(task_id: str) -> str:
    """``adroit/door`` -> ``door`` after checking that the task exists."""
    prefix = f"{SUITE}/"
    name = task_id[len(prefix):] if task_id.startswith(prefix) else task_id
    if name not in TASKS:
        raise ValueError(f"unknown Adroit task {task_id!r}; use one of {', '.join(prefix + t for t in TASKS)}")
    return name


def make_suite_env(name: str):  # noqa: ANN201 - the unwrapped gymnasium-robotics env
    """The unwrapped gymnasium-robotics env of a task (no TimeLimit: episodes are counted here)."""
    ensure_gl_backend()
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        # gymnasium-robotics 1.4.2 prints on import that the dense rewards changed; we never use them.
        warnings.simplefilter("ignore")
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        env = gym.make(TASKS[name].env_id, render_mode=None)
    return env.unwrapped


def goal_achieved(name: str, suite_env: Any) -> bool:
    """The task's goal test on the current state (pen: orientation only, as the reference)."""
    d = suite_env.data
    if name == "door":
        return bool(d.qpos[suite_env.door_hinge_addrs] >= 1.35)
    if name == "hammer":
        nail = d.site_xpos[suite_env.target_obj_site_id]
        goal = d.site_xpos[suite_env.goal_site_id]
        return bool(np.linalg.norm(nail - goal) < 0.01)
    return bool(pen_orientation_similarity(suite_env) > PEN_ORIENTATION_GOAL)


def pen_orientation_similarity(suite_env: Any, data: Any = None) -> float:
    """Cosine between the pen's axis and the goal pen's axis (in `data`, default the env's own state)."""
    d = suite_env.data if data is None else data
    obj = d.site_xpos[suite_env.obj_t_site_id] - d.site_xpos[suite_env.obj_b_site_id]
    tar = d.site_xpos[suite_env.tar_t_site_id] - d.site_xpos[suite_env.tar_b_site_id]
    return float(np.dot(obj, tar) / (np.linalg.norm(obj) * np.linalg.norm(tar)))


def pen_dropped(suite_env: Any, data: Any = None) -> bool:
    """Whether the pen fell out of the hand (in `data`, default the env's own state)."""
    d = suite_env.data if data is None else data
    return bool(d.xpos[suite_env.obj_body_id][2] < PEN_DROP_HEIGHT)


@dataclass(frozen=True)
class AdroitSettings:
    """Everything that changes what the env observes; stored with datasets so eval can match it."""

    num_points: int = NUM_POINTS
    use_rgb: bool = False
    image_size: int = IMAGE_SIZE
    fps: FpsMethod = "bucket"
    crop: CropBox | None = None  # None: DEFAULT_CROP


class AdroitEnv(RenderedEnv, gym.Env):
    """One Adroit task observed as a point cloud.

    Observations (float32): ``point_cloud`` (P, 3) world xyz in metres, or (P, 6) with rgb 0..255;
    ``agent_pos`` (24) hand joint positions; ``full_state`` = the suite's observation vector (39 / 46 / 45),
    for state-based baselines. ``info["success"]``: goal achieved after this step; ``info["score"]`` and
    ``info["episode_success"]`` on the final step as described in the module docstring (False before).

    Picklable as a factory: ``gymnasium.vector.AsyncVectorEnv([env_factory(task) ...])``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}  # 2 x 5 physics steps of 2 ms per step

    def __init__(
        self,
        task: str,
        num_points: int = NUM_POINTS,
        *,
        use_rgb: bool = False,
        image_size: int = IMAGE_SIZE,
        fps: FpsMethod = "bucket",
        crop: CropBox | None = None,
        episode_steps: int | None = None,
        render_mode: str | None = "rgb_array",
        render_size: tuple[int, int] = (256, 256),
        observe_point_cloud: bool = True,
    ) -> None:
        super().__init__()
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.name = task_name(task)
        self.task_id = f"{SUITE}/{self.name}"
        self.task_spec = TASKS[self.name]
        if episode_steps is None:
            episode_steps = self.task_spec.episode_steps
        if episode_steps <= 0:
            raise ValueError(f"episode_steps must be positive, got {episode_steps}")
        self.episode_steps = int(episode_steps)
        self.settings = AdroitSettings(num_points, use_rgb, image_size, fps, crop)
        self.crop = crop if crop is not None else DEFAULT_CROP
        self.render_mode = render_mode
        self.render_size = render_size
        self.observe_point_cloud = observe_point_cloud

        self.suite = make_suite_env(self.name)
        self.suite.model.vis.quality.offsamples = 0  # no MSAA: faster on the CPU; depth is unchanged
        self._camera = (
            PointCloudCamera(
                self.suite.model, CameraSpec(CAMERA, image_size, image_size, self.crop, num_points, use_rgb, fps)
            )
            if observe_point_cloud
            else None
        )
        self._frames = None

        channels = 6 if use_rgb else 3
        self.observation_space = spaces.Dict(
            {
                "point_cloud": spaces.Box(-np.inf, np.inf, (num_points, channels), np.float32),
                "agent_pos": spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
                "full_state": spaces.Box(-np.inf, np.inf, (self.task_spec.full_state_dim,), np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (self.task_spec.action_dim,), np.float32)
        self._suite_obs: np.ndarray | None = None
        self._steps = 0
        self._history: list[bool] = []
        self._done = True
        self.last_num_cropped = 0

    # -- gymnasium API -------------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; with `seed` the variation depends on the seed only, not on earlier episodes."""
        super().reset(seed=seed)
        obs, _ = self.suite.reset(seed=None if seed is None else int(seed))
        self._suite_obs = obs
        self._steps = 0
        self._history = []
        self._done = False
        return self._observe(), {"success": False, "episode_success": False, "score": 0.0, "step": 0}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply one action for ACTION_REPEAT underlying steps; returns (obs, reward, terminated, truncated, info).

        The reward is the suite's sparse one summed over the sub-steps (10 per goal-achieved sub-step,
        -0.1 otherwise); the dense rewards of gymnasium-robotics 1.4.2 are not used (door's has a sign error).
        """
        if self._done:
            raise RuntimeError("the episode is over; call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.task_spec.action_dim,):
            raise ValueError(
                f"adroit/{self.name} actions have {self.task_spec.action_dim} values, got shape {np.shape(action)}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a}")
        a = np.clip(a, -1.0, 1.0)
        reward, substeps_achieved = 0.0, 0
        dropped = False
        for _ in range(ACTION_REPEAT):
            self._suite_obs, _, _, _, _ = self.suite.step(a)
            ok = goal_achieved(self.name, self.suite)
            substeps_achieved += int(ok)
            reward += 10.0 if ok else -0.1
            if self.name == "pen" and pen_dropped(self.suite):
                dropped = True
                break
        self._steps += 1
        success = goal_achieved(self.name, self.suite)
        self._history.append(success)
        terminated = dropped
        truncated = not terminated and self._steps >= self.episode_steps
        self._done = terminated or truncated
        # A dropped pen fails the episode even if it happens to point the right way as it falls.
        score = float(np.mean(self._history[-2:])) if self._done and not dropped else 0.0
        info = {
            "success": success,
            "goal_achieved_substeps": substeps_achieved,
            "score": score,
            "episode_success": bool(self._done and score == 1.0),
            "step": self._steps,
        }
        if self.name == "pen":
            info["dropped"] = dropped
        return self._observe(), reward, terminated, truncated, info

    _resources = ("_camera", "_frames", "suite")

    def _frame_source(self):
        return self.suite.model, self.suite.data, CAMERA, False

    # -- helpers -------------------------------------------------------------------------------------------
    @property
    def model(self):  # noqa: ANN201 - mujoco.MjModel
        """The MuJoCo model (its body poses hold this episode's variation)."""
        return self.suite.model

    @property
    def data(self):  # noqa: ANN201
        """The MuJoCo data of the current state."""
        return self.suite.data

    @property
    def camera(self) -> PointCloudCamera | None:
        """The depth camera that makes the clouds (None with observe_point_cloud=False)."""
        return self._camera

    @property
    def steps(self) -> int:
        """Policy steps taken in the current episode."""
        return self._steps

    def agent_pos(self) -> np.ndarray:
        """The 24 hand joint positions."""
        return np.asarray(self.suite.data.qpos[self.task_spec.hand_qpos], dtype=np.float32)

    def _observe(self) -> dict[str, np.ndarray]:
        if self._camera is not None:
            frame = self._camera.capture(self.suite.data)
            self.last_num_cropped = frame.num_cropped
            points = frame.points
        else:
            points = np.zeros(self.observation_space["point_cloud"].shape, np.float32)
        return {
            "point_cloud": points,
            "agent_pos": self.agent_pos(),
            "full_state": np.asarray(self._suite_obs, dtype=np.float32),
        }


# -- the suite interface of `sim.suites` (the demo runner is the expert's: `sim.adroit_expert`) -------------
EVAL_ENV_KWARGS: dict[str, Any] = {}  # success is judged at the episode's end: run it to the end


def crop_for(task_id: str) -> CropBox:
    """The world-frame crop box used for a task (the same for all three)."""
    task_name(task_id)
    return DEFAULT_CROP


def env_kwargs_from_attrs(attrs: dict[str, Any]) -> dict[str, Any]:
    """Env keyword arguments that reproduce the observations of a demo file (from its attributes)."""
    return camera_kwargs_from_attrs(attrs, SUITE, "an Adroit")


def make_env(task: str, **kwargs: Any) -> AdroitEnv:
    """Build the env for ``adroit/<task>``; keyword arguments as for :class:`AdroitEnv`."""
    return AdroitEnv(task, **kwargs)


def env_factory(task: str, **kwargs: Any) -> Callable[[], AdroitEnv]:
    """A picklable zero-argument constructor, as gymnasium's vector envs want."""
    task_name(task)  # fail early, in the parent process
    return partial(AdroitEnv, task, **kwargs)
