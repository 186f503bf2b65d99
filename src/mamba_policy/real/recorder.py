"""Real demonstrations into our zarr: the :class:`Recorder` (live, step by step), :func:`write_dataset`
(what every importer calls) and :func:`rebuild_clouds` (another crop, voxel or point count later).

Beside the clouds a dataset keeps what they were made from: ``data/depth`` (raw uint16), ``data/extrinsics``
(``T_base_cam`` per step), ``data/timestamp``, optional ``data/rgb``, and the attributes ``camera_config`` and
``camera_config_hash``. Every write goes through `write_zarr`: a temporary directory renamed into place,
so a failed import or an interrupted recording never leaves a partial dataset.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..data.replay_buffer import RECORDED_FORMAT as FORMAT
from .camera import CameraConfig
from .cloud import depth_to_cloud
from .errors import EmptyCropError, RealDataError, WrongEncodingError


def episode_clouds(camera: CameraConfig, depth: np.ndarray, extrinsics: np.ndarray | None = None,
                   rgb: np.ndarray | None = None, where: str = "episode") -> np.ndarray:
    """Clouds (L, P, 3|6) of one episode's depth frames; an empty crop names the frame."""
    out = []
    for t in range(len(depth)):
        cloud = depth_to_cloud(depth[t], camera, T_base_cam=None if extrinsics is None else extrinsics[t],
                               rgb=None if rgb is None else rgb[t], warn=False)
        if cloud.num_cropped == 0:
            raise EmptyCropError(
                f"{where}, frame {t}: no point inside the crop box {camera.crop.to_list() if camera.crop else None} "
                f"({cloud.num_valid} valid depth pixels): check the crop and T_base_cam")
        out.append(cloud.points)
    return np.stack(out)


def episode_columns(ep: Mapping[str, np.ndarray], camera: CameraConfig, i: int, use_rgb: bool
                    ) -> dict[str, np.ndarray]:
    """One episode's arrays as the dataset stores them, checked; its clouds made unless it brings them."""
    depth = np.asarray(ep["depth"])
    if depth.dtype != np.uint16 or depth.ndim != 3:
        raise WrongEncodingError(f"episode {i}: depth must be (L, H, W) uint16, got {depth.dtype} {depth.shape}")
    camera.intrinsics.check_frame(depth.shape[1:], f"episode {i}'s depth frames")
    n = len(depth)
    state, action = np.asarray(ep["state"], np.float32), np.asarray(ep["action"], np.float32)
    if len(state) != n or len(action) != n:
        raise RealDataError(f"episode {i}: {n} depth frames but {len(state)} states and {len(action)} actions")
    ext = np.asarray(ep["extrinsics"], np.float64) if "extrinsics" in ep else np.broadcast_to(camera.extrinsics, (n, 4, 4))
    rgb = np.asarray(ep["rgb"], np.uint8) if use_rgb else None
    clouds = ep.get("point_cloud")  # the Recorder computes each episode's clouds once
    cols = {"point_cloud": clouds if clouds is not None else episode_clouds(camera, depth, ext, rgb, f"episode {i}"),
            "state": state, "action": action,
            "timestamp": np.asarray(ep.get("timestamp", np.arange(n, dtype=np.float64)), np.float64),
            "depth": depth, "extrinsics": np.array(ext)}
    if use_rgb:
        cols["rgb"] = rgb
    return cols


def check_same_camera(path: str | os.PathLike, attrs: Mapping[str, Any], camera: CameraConfig) -> None:
    """A dataset's clouds come from one camera: episodes added to it must be recorded with the same config."""
    stored = attrs.get("camera_config_hash")
    if stored != camera.hash():
        raise RealDataError(f"{path} was recorded with camera {stored}, not {camera.hash()}: add episodes with "
                            f"the same camera config, or record into another dataset")


def append_episode(path: str | os.PathLike, episode: Mapping[str, np.ndarray], camera: CameraConfig) -> int:
    """Add one episode to a recorded dataset in place; returns its index.

    The data arrays grow first and ``meta/episode_ends`` last: that write is the commit. Steps a crash
    leaves past the last episode end are ignored by readers (``ReplayBuffer.load``) and overwritten by the
    next append. zarr writes every chunk file whole (a temporary file renamed), so the committed steps
    sharing a chunk with the new ones are never half-written.
    """
    import zarr

    root = zarr.open_group(str(path), mode="r+")
    check_same_camera(path, root.attrs, camera)
    data, ends_arr = root["data"], root["meta/episode_ends"]
    ends = np.asarray(ends_arr[...])
    n = int(ends[-1])
    names = sorted(name for name, _ in data.arrays())
    if ("rgb" in names) != ("rgb" in episode):
        raise RealDataError(f"{path} {'stores' if 'rgb' in names else 'has no'} rgb and the new episode "
                            f"{'has none' if 'rgb' in names else 'has it'}: every episode needs rgb, or none")
    cols = episode_columns(episode, camera, len(ends), use_rgb="rgb" in names)
    if sorted(cols) != names:
        raise RealDataError(f"{path} stores {', '.join(names)}; the new episode has {', '.join(sorted(cols))}")
    for name in names:  # every check before the first write
        if cols[name].shape[1:] != data[name].shape[1:]:
            raise RealDataError(f"{path}: data/{name} holds steps of shape {data[name].shape[1:]}, the new "
                                f"episode's are {cols[name].shape[1:]}")
    length = len(cols["depth"])
    for name in names:
        arr, new = data[name], np.ascontiguousarray(cols[name]).astype(data[name].dtype, copy=False)
        arr.resize((n + length, *arr.shape[1:]))
        arr[n:] = new
    ends_arr.resize((len(ends) + 1,))
    ends_arr[len(ends)] = n + length  # the commit
    root.attrs["episode_lengths"] = [int(x) for x in np.diff(np.concatenate([[0], ends, [n + length]]))]
    return len(ends)


def write_dataset(out: str | os.PathLike, episodes: Sequence[Mapping[str, np.ndarray]], camera: CameraConfig,
                  attrs: Mapping[str, Any] | None = None, *, overwrite: bool = False,
                  keep_depth: bool = True) -> Path:
    """Episodes of ``depth`` (L, H, W) uint16, ``state`` (L, S), ``action`` (L, A) and optionally
    ``timestamp`` (L,), ``rgb`` (L, H, W, 3), ``extrinsics`` (L, 4, 4) -> a dataset at `out`, atomically."""
    from ..data.replay_buffer import write_zarr

    if not episodes:
        raise RealDataError("no episodes to write")
    target = Path(out)
    if target.exists() and not overwrite:
        raise ValueError(f"{target} already exists; pass --overwrite to replace it")
    use_rgb = all("rgb" in e for e in episodes)
    columns: dict[str, list[np.ndarray]] = {}
    for i, ep in enumerate(episodes):
        for k, v in episode_columns(ep, camera, i, use_rgb).items():
            columns.setdefault(k, []).append(v)
    data = {k: np.concatenate(v) for k, v in columns.items()}
    if not keep_depth:
        data.pop("depth")
    ends = np.cumsum([len(e["depth"]) for e in episodes])
    meta = {
        "format": FORMAT, "frame": "base", "num_points": camera.num_points,
        "point_cloud_channels": "xyzrgb" if use_rgb else "xyz", "fps": camera.fps,
        "crop_box": camera.crop.to_list() if camera.crop is not None else None,
        **camera.attrs(), "episode_lengths": [int(len(e["depth"])) for e in episodes], **dict(attrs or {}),
    }
    return write_zarr(target, data, ends, meta, overwrite=overwrite)


class Recorder:
    """Records demonstrations step by step: ``add(depth, state, action, timestamp[, rgb])`` per control
    step, ``end_episode()`` after each demo (``discard_episode()`` drops a failed one).

    The first ``end_episode()`` writes the dataset atomically; each later one appends its episode in place
    (:func:`append_episode`), so a crash loses at most the episode in progress, and neither memory nor the
    time of a write grows with the number of episodes: only the episode in progress is held (about 0.8 MB
    per 848x480 frame). ``resume=True`` adds episodes to an existing recording made with the same camera.
    """

    def __init__(self, out: str | os.PathLike, camera: CameraConfig, attrs: Mapping[str, Any] | None = None,
                 *, overwrite: bool = False, resume: bool = False) -> None:
        self.out = Path(out)
        if overwrite and resume:
            raise ValueError("overwrite=True replaces a recording and resume=True adds to it: choose one")
        self.camera = camera
        self.attrs = dict(attrs or {})
        self.n_episodes = 0
        self._written = False
        if self.out.exists():
            if resume:
                from ..data.replay_buffer import ReplayBuffer

                buf = ReplayBuffer.load(self.out, keys=["state"])
                check_same_camera(self.out, buf.attrs, camera)
                self.n_episodes, self._written = buf.n_episodes, True
            elif not overwrite:
                raise ValueError(f"{self.out} already exists; pass overwrite=True to replace it or resume=True "
                                 f"to add episodes to it")
        self._steps: list[dict[str, Any]] = []

    def add(self, depth: np.ndarray, state: np.ndarray, action: np.ndarray, timestamp: float,
            rgb: np.ndarray | None = None, T_base_cam: np.ndarray | None = None) -> None:
        depth = np.asarray(depth)
        if depth.dtype != np.uint16:
            raise WrongEncodingError(f"the recorder stores raw uint16 depth, got {depth.dtype}")
        self.camera.intrinsics.check_frame(depth.shape)
        if self._steps and timestamp <= self._steps[-1]["timestamp"]:
            raise RealDataError(f"timestamps must increase: {timestamp} after {self._steps[-1]['timestamp']}")
        step = {"depth": depth.copy(), "state": np.asarray(state, np.float32).copy(),
                "action": np.asarray(action, np.float32).copy(), "timestamp": float(timestamp),
                "extrinsics": self.camera.extrinsics if T_base_cam is None else np.asarray(T_base_cam, np.float64)}
        if rgb is not None:
            step["rgb"] = np.asarray(rgb, np.uint8).copy()
        self._steps.append(step)

    @property
    def steps_in_episode(self) -> int:
        return len(self._steps)

    def discard_episode(self) -> None:
        self._steps = []

    def end_episode(self) -> Path | None:
        """Close the episode and add it to the dataset on disk; an empty episode is ignored."""
        if not self._steps:
            return None
        keys = self._steps[0].keys()
        episode = {k: np.stack([np.asarray(s[k]) for s in self._steps]) for k in keys}
        episode["point_cloud"] = episode_clouds(self.camera, episode["depth"], episode["extrinsics"],
                                                episode.get("rgb"), f"episode {self.n_episodes}")
        if self._written:
            append_episode(self.out, episode, self.camera)
        else:
            write_dataset(self.out, [episode], self.camera, self.attrs, overwrite=True)
            self._written = True
        self.n_episodes += 1
        self._steps = []
        return self.out


def rebuild_clouds(path: str | os.PathLike, out: str | os.PathLike | None = None, *, crop=None,
                   num_points: int | None = None, voxel: float | None | str = "keep", near: float | None = None,
                   far: float | None = None, overwrite: bool = False) -> Path:
    """Recompute ``data/point_cloud`` of a recorded or imported dataset from its raw depth with another
    crop / point count / voxel / near-far; writes `out` (or replaces `path` with `overwrite`)."""
    from ..data.replay_buffer import ReplayBuffer

    buf = ReplayBuffer.load(path)
    camera = CameraConfig.from_attrs(buf.attrs)
    if "depth" not in buf.data:
        raise RealDataError(f"{path} keeps no raw depth (data/depth): its clouds cannot be rebuilt")
    changes: dict[str, Any] = {}
    if crop is not None:
        changes["crop"] = crop
    if num_points is not None:
        changes["num_points"] = int(num_points)
    if voxel != "keep":
        changes["voxel"] = voxel
    if near is not None:
        changes["near"] = float(near)
    if far is not None:
        changes["far"] = float(far)
    camera = camera.replace(**changes)
    target = Path(out) if out is not None else Path(path)
    if target == Path(path) and not overwrite:
        raise ValueError(f"rebuilding in place replaces {path}; pass --overwrite (or --out another path)")
    episodes = []
    for i in range(buf.n_episodes):
        ep = buf.episode(i)
        episodes.append({k: ep[k] for k in ("depth", "state", "action", "timestamp", "extrinsics", "rgb") if k in ep})
    keep = {k: v for k, v in buf.attrs.items() if k not in ("camera_config", "camera_config_hash", "num_points",
                                                            "crop_box", "fps", "point_cloud_channels")}
    return write_dataset(target, episodes, camera, keep, overwrite=overwrite)


__all__ = ["FORMAT", "Recorder", "append_episode", "episode_clouds", "episode_columns", "rebuild_clouds",
           "write_dataset"]
