"""What every importer shares: each frame's cloud made (or refused) with the frame named, bad frames
skipped and counted when the user asks, the checks of the import settings, and the summary an import
prints and stores (``import_summary`` in the dataset's attributes)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .camera import CameraConfig
from .cloud import depth_to_cloud
from .errors import EmptyCropError, RealDataError, UnalignedTimestampsError


@dataclass
class ImportSummary:
    """What an import measured and what it left out; filled by the importers, printed by the CLI."""

    episodes: int = 0
    frames: int = 0
    skipped: list[str] = field(default_factory=list)  # one line per skipped frame: where and why
    time: str = ""  # what the streams were aligned on
    intrinsics: str = ""  # where the intrinsics came from
    _skew: dict[str, list[np.ndarray]] = field(default_factory=dict, repr=False)

    def add_skew(self, topic: str, log_minus_capture: np.ndarray) -> None:
        self._skew.setdefault(topic, []).append(np.asarray(log_minus_capture, dtype=np.float64))

    @property
    def skew(self) -> dict[str, dict[str, float]]:
        """Per topic, log time minus capture stamp (s): median, max, and how many messages."""
        out = {}
        for topic, parts in self._skew.items():
            d = np.concatenate(parts)
            out[topic] = {"median": float(np.median(d)), "max": float(np.max(d)), "messages": int(len(d))}
        return out

    def to_attrs(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "frames": self.frames, "skipped_frames": len(self.skipped),
                "skipped": self.skipped[:100], "time": self.time, "intrinsics": self.intrinsics,
                "log_minus_capture_s": self.skew}

    def lines(self) -> list[str]:
        out = [f"{self.episodes} episodes, {self.frames} frames"
               + (f"; skipped {len(self.skipped)} bad frames" if self.skipped else "")]
        if self.time:
            out.append(f"aligned on {self.time}")
        if self.intrinsics:
            out.append(f"intrinsics from {self.intrinsics}")
        for topic, s in self.skew.items():
            out.append(f"  {topic}: logged {s['median'] * 1e3:.1f} ms after capture (median), "
                       f"{s['max'] * 1e3:.1f} ms at most, over {s['messages']} messages")
        out += [f"  skipped: {line}" for line in self.skipped[:20]]
        if len(self.skipped) > 20:
            out.append(f"  ... and {len(self.skipped) - 20} more skipped frames")
        return out


def check_tolerance(tolerance: float, name: str = "tolerance (--tolerance)") -> float:
    try:
        tol = float(tolerance)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number of seconds, got {tolerance!r}") from None
    if not (math.isfinite(tol) and tol >= 0):
        raise ValueError(f"{name} must be a finite number of seconds >= 0, got {tolerance!r}")
    return tol


def check_rate(rate: float | None) -> float | None:
    if rate is None:
        return None
    r = float(rate)
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"the control rate (--rate) must be a positive number of Hz, got {rate!r}")
    return r


def check_increasing(times: np.ndarray, where: str, what: str = "timestamp") -> None:
    """Refuse times that go backwards or repeat: the rows would be matched to the wrong frames."""
    t = np.asarray(times, dtype=np.float64)
    if not np.all(np.isfinite(t)):
        k = int(np.flatnonzero(~np.isfinite(t))[0])
        raise UnalignedTimestampsError(f"{where}: {what} of frame {k} is {t[k]}")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if len(bad):
        k = int(bad[0]) + 1
        if len(t) > 1 and np.all(t == t[0]):
            raise UnalignedTimestampsError(f"{where}: every {what} is {t[0]}: the frames cannot be told apart in time")
        raise UnalignedTimestampsError(f"{where}: {what}s out of order: frame {k} at {t[k]} is not after frame "
                                       f"{k - 1} at {t[k - 1]}")


def episode_frames(where: str, n: int, load: Callable[[int, str], np.ndarray], camera: CameraConfig, *,
                   extrinsics: np.ndarray | None = None, rgb: Callable[[int, str], np.ndarray] | None = None,
                   skip_bad_frames: bool = False, summary: ImportSummary | None = None) -> dict[str, np.ndarray]:
    """Depth, cloud (and rgb) of frames 0..n-1 of one episode, and ``keep``: the frames that were good.

    ``load(t, where)`` gives frame t's uint16 depth or raises a RealDataError that names `where`. A frame
    that cannot be read, does not fit the intrinsics, or leaves too few points in the crop is an error
    naming the episode and frame, or, with `skip_bad_frames`, is left out and listed in the summary.
    """
    keep, depth, clouds, colours, first_bad = [], [], [], [], None
    for t in range(n):
        here = f"{where}, frame {t}"
        try:
            d = load(t, here)
            camera.intrinsics.check_frame(d.shape, f"{here}: the depth frame")
            c = rgb(t, here) if rgb is not None else None
            cloud = depth_to_cloud(d, camera, T_base_cam=None if extrinsics is None else extrinsics[t], rgb=c,
                                   warn=False)
            if cloud.num_cropped == 0:
                raise EmptyCropError(
                    f"{here}: no point inside the crop box {camera.crop.to_list() if camera.crop else None} "
                    f"({cloud.num_valid} valid depth pixels): check the crop and T_base_cam")
        except RealDataError as err:
            text = str(err) if str(err).startswith(here) else f"{here}: {err}"
            if not skip_bad_frames:
                raise type(err)(text) from None
            first_bad = first_bad or text
            if summary is not None:
                summary.skipped.append(text)
            continue
        keep.append(t)
        depth.append(d)
        clouds.append(cloud.points)
        if c is not None:
            colours.append(c)
    if not keep:
        raise RealDataError(f"{where}: every one of its {n} frames is bad (the first: {first_bad})" if n else
                            f"{where}: no frames")
    out = {"keep": np.asarray(keep), "depth": np.stack(depth), "point_cloud": np.stack(clouds)}
    if extrinsics is not None:
        out["extrinsics"] = np.asarray(extrinsics, dtype=np.float64)[out["keep"]]
    if colours:
        out["rgb"] = np.stack(colours)
    return out


def dataset_attrs(camera: CameraConfig, summary: ImportSummary, meta: dict) -> dict:
    """The attributes an import adds: its source, its summary, and the cloud frame when it is the camera's."""
    out = dict(meta)
    out["import_summary"] = summary.to_attrs()
    if camera.frame == "camera":
        out["frame"] = "camera"
    return out


__all__ = ["ImportSummary", "check_increasing", "check_rate", "check_tolerance", "dataset_attrs", "episode_frames"]
