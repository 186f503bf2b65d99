"""One episode of a demonstration file in rerun: per step the cloud (its RGB, or coloured by height), the crop
box and, for recorded or imported data, the depth image and the camera frustum in the base frame; the
``agent_pos`` and action series beside it, all on the dataset's own timeline.

Works for every dataset this package writes: simulator demos (`mamba-policy collect`, quickstart), imported
bags, LeRobot datasets, frame folders and :class:`~mamba_policy.real.recorder.Recorder` output. The
timeline is ``tick`` (the step in the episode) and ``time`` (seconds from the episode's first step:
``data/timestamp`` where the data has it, else its ``control_hz`` attribute, else the simulator's step).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from . import require_rerun
from .stream import cloud_colours, log_box, log_series_names, real_points, series_names

# seconds per step of a suite's demos when the file records no rate: MetaWorld steps its MuJoCo model
# frame_skip=5 times at timestep 0.0025 s (metaworld's SawyerXYZEnv and its scene XML)
SIM_STEP_SECONDS = {"metaworld": 5 * 0.0025}
WANTED = ("point_cloud", "state", "action", "timestamp", "depth", "extrinsics", "rgb")


def load_episode(path: str | os.PathLike, episode: int = 0) -> tuple[dict[str, np.ndarray], dict[str, Any], int]:
    """The arrays of one episode the viewer draws, the file's attributes and the episode's index."""
    from ..data.replay_buffer import ReplayBuffer

    keys = _present(path)
    buf = ReplayBuffer.load(path, keys=keys)  # names any missing array, a damaged chunk, NaN
    for need in ("point_cloud", "state", "action"):
        if need not in buf.data:
            raise ValueError(f"{path} has no array data/{need}: the viewer draws clouds, states and actions")
    cloud = buf.data["point_cloud"]
    if cloud.ndim != 3 or cloud.shape[2] not in (3, 6):
        raise ValueError(f"{path}: data/point_cloud must be (steps, points, 3 or 6), got shape {cloud.shape}")
    arrays = buf.episode(episode)  # names the episode count when there is no such episode
    return arrays, buf.attrs, episode % buf.n_episodes


def _present(path: str | os.PathLike) -> list[str] | None:
    """The arrays of ``data/`` worth loading (None: let the loader report what is wrong with the file)."""
    try:
        import zarr

        names = {name for name, _ in zarr.open_group(str(path), mode="r")["data"].arrays()}
    except Exception:  # noqa: BLE001 - not a dataset: ReplayBuffer.load says why
        return None
    return [k for k in WANTED if k in names]


def step_seconds(ep: dict[str, np.ndarray], attrs: dict[str, Any]) -> np.ndarray | None:
    """Seconds of each step from the episode's first one, or None when the data knows no rate."""
    n = len(ep["action"])
    if "timestamp" in ep:
        stamps = np.asarray(ep["timestamp"], np.float64).reshape(n, -1)[:, 0]
        if np.all(np.diff(stamps) > 0):
            return stamps - stamps[0]
    hz = attrs.get("control_hz")
    if isinstance(hz, (int, float)) and not isinstance(hz, bool) and np.isfinite(hz) and hz > 0:
        return np.arange(n) / float(hz)
    step = SIM_STEP_SECONDS.get(str(attrs.get("suite")))
    if step is not None:
        return np.arange(n) * step * float(attrs.get("action_repeat") or 1)
    return None


def time_columns(rr: Any, n: int, seconds: np.ndarray | None) -> list[Any]:
    """The ``tick`` (and, when known, ``time``) index columns of ``n`` steps."""
    cols = [rr.TimeColumn("tick", sequence=np.arange(n, dtype=np.int64))]
    if seconds is not None:
        cols.append(rr.TimeColumn("time", duration=np.asarray(seconds, np.float64)))
    return cols


def log_episode(rec: Any, ep: dict[str, np.ndarray], attrs: dict[str, Any], name: str = "") -> dict[str, Any]:
    """Log one episode's arrays into ``rec``; returns what was drawn (steps, points per step, entities)."""
    rr = require_rerun()
    n = len(ep["action"])
    seconds = step_seconds(ep, attrs)
    idx = time_columns(rr, n, seconds)
    camera = _camera(attrs)
    in_camera = camera is not None and camera.frame == "camera"
    root = "world/camera" if in_camera else "world"  # an egocentric cloud sits in the camera's frame
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    crop = attrs.get("crop_box") or (camera.crop.to_list() if camera is not None and camera.crop else None)
    log_box(rec, f"{root}/crop_box", crop)
    clouds = [real_points(c) for c in ep["point_cloud"]]
    z_range = _z_range(clouds, crop)
    lengths = [len(c) for c in clouds]
    flat = np.concatenate(clouds) if sum(lengths) else np.zeros((0, ep["point_cloud"].shape[2]), np.float32)
    colours = cloud_colours(flat, z_range)
    rec.send_columns(f"{root}/cloud", indexes=idx, columns=rr.Points3D.columns(
        positions=flat[:, :3].astype(np.float32), colors=colours).partition(lengths))
    rec.log(f"{root}/cloud", rr.Points3D.from_fields(radii=0.004), static=True)
    entities = [f"{root}/cloud", "plots/agent_pos", "plots/action"] + ([f"{root}/crop_box"] if crop else [])
    for key, what in (("state", "agent_pos"), ("action", "action")):
        values = np.asarray(ep[key], np.float64).reshape(n, -1)
        log_series_names(rec, f"plots/{what}", series_names(what, values.shape[1], attrs))
        rec.send_columns(f"plots/{what}", indexes=idx, columns=rr.Scalars.columns(scalars=values))
    if camera is not None and "depth" in ep:
        entities += _log_camera(rec, rr, ep, camera, idx, seconds)
    rec.log("info", rr.TextDocument(_summary(attrs, name, n, lengths, seconds), media_type="text/markdown"),
            static=True)
    return {"steps": n, "points": lengths, "entities": sorted(entities), "seconds": seconds is not None}


def _camera(attrs: dict[str, Any]) -> Any:
    """The dataset's CameraConfig (recorded and imported data), or None for simulator demos."""
    if "camera_config" not in attrs:
        return None
    from ..real.camera import CameraConfig

    return CameraConfig.from_attrs(attrs)


def _z_range(clouds: list[np.ndarray], crop: Any) -> tuple[float, float]:
    """One height scale for the whole episode (the crop box's when there is one), so colours compare."""
    if crop is not None:
        return float(crop[0][2]), float(crop[1][2])
    zs = [c[:, 2] for c in clouds if len(c)]
    if not zs:
        return 0.0, 1.0
    z = np.concatenate(zs)
    return float(z.min()), float(z.max())


def _log_camera(rec: Any, rr: Any, ep: dict[str, np.ndarray], camera: Any, idx: list,
                seconds: np.ndarray | None) -> list[str]:
    """The camera's pose per step (``data/extrinsics``, else the config's), its pinhole and depth image."""
    intr, n = camera.intrinsics, len(ep["depth"])
    ext = np.asarray(ep["extrinsics"], np.float64) if "extrinsics" in ep else np.broadcast_to(camera.extrinsics, (n, 4, 4))
    depth = np.asarray(ep["depth"])
    metres = depth[depth > 0].astype(np.float64) * intr.depth_scale
    plane = float(np.median(metres)) if metres.size else 0.5
    rec.log("world/camera/image", rr.Pinhole(image_from_camera=intr.matrix(), width=intr.width,
                                             height=intr.height, camera_xyz=rr.ViewCoordinates.RDF,
                                             image_plane_distance=plane), static=True)
    if np.allclose(ext, ext[0]):
        rec.log("world/camera", rr.Transform3D(translation=ext[0, :3, 3], mat3x3=ext[0, :3, :3]), static=True)
    else:
        rec.send_columns("world/camera", indexes=idx, columns=rr.Transform3D.columns(
            translation=ext[:, :3, 3], mat3x3=ext[:, :3, :3]))
    for t in range(n):  # one image a step: rerun's image columns want encoded buffers, a loop is as fast
        rec.set_time("tick", sequence=t)
        if seconds is not None:
            rec.set_time("time", duration=float(seconds[t]))
        # in metres (float32, meter=1): the viewer's 3-D depth cloud then needs no unit convention
        metres_t = (depth[t].astype(np.float64) * intr.depth_scale).astype(np.float32)
        rec.log("world/camera/image/depth", rr.DepthImage(metres_t, meter=1.0))
        if "rgb" in ep:
            rec.log("world/camera/image/rgb", rr.Image(np.asarray(ep["rgb"][t])))
    rec.reset_time()
    return ["world/camera", "world/camera/image", "world/camera/image/depth"] + (
        ["world/camera/image/rgb"] if "rgb" in ep else [])


def _summary(attrs: dict[str, Any], name: str, n: int, lengths: list[int], seconds: Any) -> str:
    task = attrs.get("task_id") or attrs.get("source") or "recorded data"
    lines = [f"# {name or 'dataset'}", "", f"- task: {task}", f"- steps: {n}",
             f"- points per step: {min(lengths) if lengths else 0}..{max(lengths) if lengths else 0} "
             f"(padding left out)",
             f"- clouds: {attrs.get('point_cloud_channels', 'xyz')}, frame {attrs.get('frame', 'world')}",
             f"- time: {'seconds from the first step' if seconds is not None else 'ticks only (no rate recorded)'}"]
    if "camera_config_hash" in attrs:
        lines.append(f"- camera config {attrs['camera_config_hash']}")
    return "\n".join(lines)


def dataset_blueprint(has_camera: bool, crop: Any = None) -> Any:
    """3-D view (its eye on the crop box) beside the depth image (recorded data) and the two series."""
    import rerun.blueprint as rrb

    from .stream import eye_on

    side = [rrb.TimeSeriesView(origin="plots/agent_pos", name="agent_pos"),
            rrb.TimeSeriesView(origin="plots/action", name="action")]
    if has_camera:
        side.insert(0, rrb.Spatial2DView(origin="world/camera/image", name="depth"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Spatial3DView(origin="world", name="cloud", eye_controls=eye_on(crop)),
                                        rrb.Vertical(*side),
                                        column_shares=[3, 2]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))


def view_dataset(path: str | os.PathLike, episode: int = 0, *, save: str | os.PathLike | None = None,
                 serve: bool = False, spawn: bool = False, web_port: int = 0) -> tuple[Any, dict[str, Any]]:
    """Open a viewer (see :func:`~mamba_policy.viz.stream.open_viewer`) on episode ``episode`` of ``path``."""
    from .stream import open_viewer

    require_rerun()
    ep, attrs, index = load_episode(path, episode)
    camera = _camera(attrs)
    crop = attrs.get("crop_box") or (camera.crop.to_list() if camera is not None and camera.crop else None)
    viewer = open_viewer(f"mamba-policy view {Path(path).name}", save=save, serve=serve, spawn=spawn,
                         web_port=web_port, blueprint=dataset_blueprint(camera is not None and "depth" in ep, crop))
    try:
        drawn = log_episode(viewer.rec, ep, attrs, f"{Path(path).name}, episode {index}")
    except BaseException:
        viewer.close()
        raise
    return viewer, {**drawn, "episode": index}
