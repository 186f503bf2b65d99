"""MetaWorld v3 tasks as gymnasium environments that observe world-frame point clouds.

Every task is ``metaworld/<task>`` (see `mamba_policy.tasks`). Settings follow DP3 (docs/reference.md §6.2):
goal-observable envs, a new random variation at every reset, camera ``corner2`` moved to (0.6, 0.295, 0.8),
128x128 depth, 200-step episodes, success = ``info["success"]`` at any step. Unlike DP3 the cloud is in the
true world frame and the variation is drawn from the env's seeded generator, so ``reset(seed=s)``
reproduces an episode exactly.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable

import numpy as np

from ..geometry.noise import DepthNoise
from ..geometry.points import CropBox, FpsMethod
from ..tasks import METAWORLD_TASKS
from ..data.episode import Episode
from .pointcloud import CameraSpec, PointCloudCamera, camera_kwargs_from_attrs, ensure_gl_backend
from .render import RenderedEnv

ensure_gl_backend()  # before gymnasium/metaworld import mujoco anywhere below

import gymnasium as gym  # noqa: E402
from gymnasium import spaces  # noqa: E402

SUITE = "metaworld"
CAMERA = "corner2"
CAMERA_POS = (0.6, 0.295, 0.8)  # DP3's override of corner2's position
IMAGE_SIZE = 128
EPISODE_STEPS = 200
STATE_DIM = 9
FULL_STATE_DIM = 39
ACTION_DIM = 4

# World frame: table top at z = 0 spanning x in [-0.7, 0.7], y in [0.2, 1.0]; 12 cm retaining walls on its
# border (inner faces at x = +-0.68, y = 0.22 and y = 0.98); floor at z = -0.913; robot base at the origin.
# The box keeps the arm and the objects above the table and drops the floor, the walls, the robot's
# pedestal and the table top itself (3 mm above it), so farthest point sampling spends its points on
# what moves rather than on a flat plane. DP3's hand-tuned box (in its own frame) also ends at the table
# plane. Fixtures standing beyond y = 0.97 (coffee machine, door frame, button box, drawer case) lose
# their backs. `benchmarks/metaworld_crop.py` measures, for every task, what the box keeps.
DEFAULT_CROP = CropBox(low=(-0.67, 0.23, 0.003), high=(0.67, 0.97, 1.0))
# Two tasks use a scene whose table top (with a hole) is at z = 0.05.
_RAISED_TABLE = CropBox(low=(-0.67, 0.23, 0.053), high=(0.67, 0.97, 1.0))
TASK_CROPS: dict[str, CropBox] = {"hand-insert": _RAISED_TABLE, "sweep-into": _RAISED_TABLE}


def task_name(task_id: str) -> str:
    """``metaworld/assembly`` -> ``assembly`` after checking that MetaWorld has the task."""
    prefix = f"{SUITE}/"
    name = task_id[len(prefix):] if task_id.startswith(prefix) else task_id
    if name not in METAWORLD_TASKS:
        close = [t for t in METAWORLD_TASKS if name in t or t in name]
        hint = f" Did you mean: {', '.join(prefix + c for c in close[:5])}?" if close else ""
        raise ValueError(f"unknown MetaWorld task {task_id!r}; ids look like 'metaworld/assembly'.{hint}")
    return name


def crop_for(task_id: str) -> CropBox:
    """The world-frame crop box used for a task."""
    return TASK_CROPS.get(task_name(task_id), DEFAULT_CROP)


@dataclass(frozen=True)
class MetaWorldSettings:
    """Everything that changes what the env observes; stored with datasets so eval can match it."""

    num_points: int = 512
    use_rgb: bool = False
    image_size: int = IMAGE_SIZE
    episode_steps: int = EPISODE_STEPS
    fps: FpsMethod = "bucket"
    crop: CropBox | None = None  # None: the task's box from TASK_CROPS / DEFAULT_CROP


class MetaWorldEnv(RenderedEnv, gym.Env):
    """One MetaWorld task observed as a point cloud.

    Observations (all float32): ``point_cloud`` (P, 3) world xyz in metres, or (P, 6) with rgb 0..255;
    ``agent_pos`` (9) = tool-centre point, right finger pad, left finger pad (xyz each); ``full_state`` (39)
    = MetaWorld's goal-observable state, for the scripted expert only. Actions: 4 values in [-1, 1]
    (xyz delta, gripper), clipped to that range. An episode truncates after `episode_steps` steps;
    ``info["success"]`` is this step's success flag and ``info["episode_success"]`` whether any step so far
    succeeded (the suite's success criterion). With `terminate_on_success` the episode terminates at the
    first success, which saves time in evaluation without changing success rates.

    Picklable as a factory: ``gymnasium.vector.AsyncVectorEnv([env_factory(task, seed=s) ...])``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}  # 5 physics steps of 2.5 ms per env step

    def __init__(
        self,
        task: str,
        num_points: int = 512,
        *,
        seed: int | None = None,
        use_rgb: bool = False,
        image_size: int = IMAGE_SIZE,
        episode_steps: int = EPISODE_STEPS,
        fps: FpsMethod = "bucket",
        crop: CropBox | None = None,
        terminate_on_success: bool = False,
        render_mode: str | None = "rgb_array",
        render_size: tuple[int, int] = (256, 256),
        observe_point_cloud: bool = True,
        camera_noise: Any = None,
        min_neighbours: int | None = None,
    ) -> None:
        super().__init__()
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        if episode_steps <= 0 or episode_steps > 500:
            raise ValueError(f"episode_steps must be in 1..500 (MetaWorld's limit), got {episode_steps}")
        self.name = task_name(task)
        self.task_id = f"{SUITE}/{self.name}"
        self.settings = MetaWorldSettings(num_points, use_rgb, image_size, episode_steps, fps, crop)
        self.crop = crop if crop is not None else crop_for(self.task_id)
        self.terminate_on_success = terminate_on_success
        self.render_mode = render_mode
        self.render_size = render_size
        # False skips the depth render and returns zeros: for baselines that ignore observations.
        self.observe_point_cloud = observe_point_cloud

        env_cls = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{self.name}-v3-goal-observable"]
        self._mw = env_cls(seed=seed)
        self._mw._freeze_rand_vec = False  # a new object/goal variation at every reset
        self._mw.seeded_rand_vec = True  # drawn from the env's seeded generator, not global np.random
        model = self._mw.model
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
        model.cam_pos[cam_id] = CAMERA_POS
        model.vis.quality.offsamples = 0  # no MSAA: faster on the CPU; depth is unchanged
        mujoco.mj_forward(model, self._mw.data)
        # With a noise model the camera behaves like a real depth sensor (docs/real-data.md).
        self.camera_noise = DepthNoise.from_value(camera_noise)
        # A noisy sensor scatters table pixels above the crop's floor; the speckle filter drops them.
        self.min_neighbours = default_min_neighbours(self.camera_noise) if min_neighbours is None else min_neighbours
        self._camera = PointCloudCamera(
            model,
            CameraSpec(CAMERA, image_size, image_size, self.crop, num_points, use_rgb, fps, self.camera_noise,
                       self.min_neighbours),
        )
        self._frames = None  # video renderer, made on first render()

        channels = 6 if use_rgb else 3
        self.observation_space = spaces.Dict(
            {
                "point_cloud": spaces.Box(-np.inf, np.inf, (num_points, channels), np.float32),
                "agent_pos": spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
                "full_state": spaces.Box(-np.inf, np.inf, (FULL_STATE_DIM,), np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._full_state: np.ndarray | None = None
        self._steps = 0
        self._episode_success = False
        self._done = True
        self.last_num_cropped = 0  # points inside the crop box before sampling, for diagnostics

    # -- gymnasium API -------------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; with `seed` the variation depends on the seed only, not on earlier episodes."""
        super().reset(seed=seed)
        if seed is not None:
            self._mw.seed(int(seed))
            self._camera.seed_noise(int(seed))
        full_state, _ = self._mw.reset()
        self._full_state = full_state
        self._steps = 0
        self._episode_success = False
        self._done = False
        return self._observe(), {"success": False, "episode_success": False, "step": 0}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply one 4-d action; returns (obs, reward, terminated, truncated, info)."""
        if self._done:
            raise RuntimeError("the episode is over; call reset() before step()")
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"MetaWorld actions have {ACTION_DIM} values, got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a}")
        a = np.clip(a, -1.0, 1.0)
        full_state, reward, _, _, mw_info = self._mw.step(a)
        self._full_state = full_state
        self._steps += 1
        success = bool(mw_info["success"])
        self._episode_success = self._episode_success or success
        terminated = self.terminate_on_success and success
        truncated = self._steps >= self.settings.episode_steps
        self._done = terminated or truncated
        info = {k: float(v) for k, v in mw_info.items() if k != "success"}
        info.update(success=success, episode_success=self._episode_success, step=self._steps)
        return self._observe(), float(reward), terminated, truncated, info

    _resources = ("_camera", "_frames", "_mw")

    def _frame_source(self):
        return self._mw.model, self._mw.data, CAMERA, True  # corner2 is mounted upside down

    # -- helpers -------------------------------------------------------------------------------------------
    @property
    def model(self):  # noqa: ANN201 - mujoco.MjModel, imported lazily
        """The MuJoCo model, e.g. for pictures."""
        return self._mw.model

    @property
    def data(self):  # noqa: ANN201
        """The MuJoCo data of the current state."""
        return self._mw.data

    @property
    def camera(self) -> PointCloudCamera:
        """The corner2 depth camera that makes the clouds (render_depth, world_points, capture)."""
        return self._camera

    @property
    def steps(self) -> int:
        """Steps taken in the current episode."""
        return self._steps

    def agent_pos(self) -> np.ndarray:
        """Tool-centre point, right pad, left pad: the low-dimensional state the policy sees."""
        mw = self._mw
        right = mw.data.site("rightEndEffector").xpos
        left = mw.data.site("leftEndEffector").xpos
        return np.concatenate([mw.tcp_center, right, left]).astype(np.float32)

    def _observe(self) -> dict[str, np.ndarray]:
        if self.observe_point_cloud:
            frame = self._camera.capture(self._mw.data)
            self.last_num_cropped = frame.num_cropped
            points = frame.points
        else:
            points = np.zeros(self.observation_space["point_cloud"].shape, np.float32)
        return {
            "point_cloud": points,
            "agent_pos": self.agent_pos(),
            "full_state": np.asarray(self._full_state, dtype=np.float32),
        }

    def expert_state(self) -> np.ndarray:
        """The unrounded 39-d state (float64) the scripted expert should act on."""
        return np.array(self._full_state, dtype=np.float64)


class ScriptedExpert:
    """MetaWorld's own scripted policy for a task, acting on the 39-d goal-observable state."""

    def __init__(self, task: str) -> None:
        ensure_gl_backend()
        from metaworld.policies import ENV_POLICY_MAP

        self.name = task_name(task)
        self._policy = ENV_POLICY_MAP[f"{self.name}-v3"]()

    def __call__(self, full_state: np.ndarray) -> np.ndarray:
        """4-d action for one state."""
        with warnings.catch_warnings():
            # The policies warn whenever an action exceeds [-1, 1]; the env clips it, as intended.
            warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
            action = self._policy.get_action(np.asarray(full_state, dtype=np.float64))
        return np.asarray(action, dtype=np.float32)


# -- the suite interface of `sim.suites` ----------------------------------------------------------------------
EVAL_ENV_KWARGS: dict[str, Any] = {"terminate_on_success": True}  # success is sticky: stop there


class DemoRunner:
    """The scripted expert on a seeded env: one demonstration episode per :meth:`run`.

    An episode ends after the `success_steps`-th success step (or at step 200, or always at step 200
    with `full_episodes`) and is kept when it had that many success steps (DP3's rule).
    """

    def __init__(self, settings: Any) -> None:  # a collect.CollectSettings
        self.settings = settings
        self.env = MetaWorldEnv(
            settings.task, settings.points, use_rgb=settings.use_rgb, fps=settings.fps,
            observe_point_cloud=settings.observe_point_cloud, camera_noise=getattr(settings, "camera_noise", None),
        )
        self.expert = ScriptedExpert(settings.task)

    def run(self, seed: int) -> Episode:
        """Roll the expert out from ``reset(seed=seed)`` until the stop rule or the episode's end."""
        t0 = time.perf_counter()
        env, s = self.env, self.settings
        obs, _ = env.reset(seed=seed)
        pcs, states, fulls, actions = [], [], [], []
        successes = 0
        while True:
            full = env.expert_state()
            action = self.expert(full)
            pcs.append(obs["point_cloud"])
            states.append(obs["agent_pos"])
            fulls.append(full.astype(np.float32))
            actions.append(np.clip(action, -1.0, 1.0).astype(np.float32))
            obs, _, terminated, truncated, info = env.step(action)
            successes += int(info["success"])
            if terminated or truncated or (not s.full_episodes and successes >= s.success_steps):
                break
        return Episode(seed, np.stack(pcs), np.stack(states), np.stack(fulls), np.stack(actions), successes,
                       successes >= s.success_steps, time.perf_counter() - t0)

    def close(self) -> None:
        self.env.close()


def keep_rule(settings: Any) -> str:
    """The keep rule in a few words, for collect's error message."""
    return f">= {settings.success_steps} success steps"


def demo_attrs(settings: Any, kept: list) -> dict[str, Any]:  # noqa: ARG001 - every suite gets the episodes
    """What a MetaWorld demo file records beyond the attributes every suite writes."""
    name = task_name(settings.task)
    return {
        "camera": {"name": CAMERA, "pos": list(CAMERA_POS), "image_size": IMAGE_SIZE},
        "crop_box": crop_for(settings.task).to_list(),
        "state": "tcp_center, rightEndEffector, leftEndEffector (xyz each)",
        "expert": f"metaworld.policies.ENV_POLICY_MAP['{name}-v3']",
        "keep_rule": f"info['success'] on >= {settings.success_steps} steps",
        "episode_end": f"full {EPISODE_STEPS} steps" if settings.full_episodes
        else f"after the {settings.success_steps}th success step (or {EPISODE_STEPS} steps)",
        **_noise_attrs(settings),
    }


def default_min_neighbours(noise: Any) -> int:
    """The speckle filter's default: 3 of 8 neighbours with a noise model (docs/real-data.md), off without."""
    return 0 if noise is None else 3


def _noise_attrs(settings: Any) -> dict[str, Any]:
    noise = DepthNoise.from_value(getattr(settings, "camera_noise", None))
    if noise is None:
        return {}
    return {"camera_noise": noise.to_dict(), "min_neighbours": default_min_neighbours(noise)}


def env_kwargs_from_attrs(attrs: dict[str, Any]) -> dict[str, Any]:
    """Env keyword arguments that reproduce the observations of a demo file (from its attributes).

    Evaluate a policy with the same point count, colour channels, FPS method and crop box as its demos:
    ``MetaWorldEnv(attrs["task_id"], **env_kwargs_from_attrs(attrs))``.
    """
    return camera_kwargs_from_attrs(attrs, SUITE, "a MetaWorld")


def make_env(task: str, **kwargs: Any) -> MetaWorldEnv:
    """Build the env for ``metaworld/<task>``; keyword arguments as for :class:`MetaWorldEnv`."""
    return MetaWorldEnv(task, **kwargs)


def env_factory(task: str, **kwargs: Any) -> Callable[[], MetaWorldEnv]:
    """A picklable zero-argument constructor, as gymnasium's vector envs want."""
    task_name(task)  # fail early, in the parent process
    return partial(MetaWorldEnv, task, **kwargs)
