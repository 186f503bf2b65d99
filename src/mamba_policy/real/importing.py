"""What every importer shares: each frame's cloud made (or refused) with the frame named, bad frames
skipped and counted when the user asks, the checks of the import settings, and the summary an import
prints and stores (``import_summary`` in the dataset's attributes)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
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


def locked_import(importer: Callable[..., Path]) -> Callable[..., Path]:
    """An importer ``f(src, out, ..., overwrite=False)`` whose `out` is checked before any reading (writable,
    and replaceable only when it is a dataset and `overwrite` is given), held against a second import or
    collect into it for the whole import, and written through when it is a symbolic link."""
    import functools

    @functools.wraps(importer)
    def run(src: Any, out: Any, *args: Any, overwrite: bool = False, **kwargs: Any) -> Path:
        from ..collect import dataset_target
        from ..data.replay_buffer import check_replaceable
        from ..fileio import check_writable, exclusive

        target = dataset_target(out)
        check_writable(target)
        check_replaceable(target, overwrite)
        with exclusive(target):
            check_replaceable(target, overwrite)  # something may have appeared there before the lock
            return importer(src, target, *args, overwrite=overwrite, **kwargs)
    return run


def read_json(path: Path) -> Any:
    """A metadata file's value; text that is not UTF-8 or not JSON is one error naming the file and line,
    never a parser's message that names no file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise RealDataError(f"{path}: not UTF-8 text (byte {err.start})") from None
    return parse_json(text, str(path))


def parse_json(text: str, where: str, one_line: bool = False) -> Any:
    """`one_line`: `where` already names the line (a JSON-lines file)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        at = f"column {err.colno}" if one_line else f"line {err.lineno}, column {err.colno}"
        raise RealDataError(f"{where}: not valid JSON at {at}: {err.msg}") from None
    except RecursionError:
        raise RealDataError(f"{where}: JSON nested too deeply to be metadata") from None


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def need(obj: Any, key: str, where: str, kinds: type | tuple[type, ...], what: str, default: Any = ...) -> Any:
    """``obj[key]`` when `obj` is a mapping holding a `kinds` value there; else one error naming `where`, the
    key and what was expected (a dict where a list belongs, a missing key, a string for a number)."""
    if not isinstance(obj, dict):
        raise RealDataError(f"{where}: expected an object with {key!r}, got {type(obj).__name__} {_shown(obj)}")
    if key not in obj or obj[key] is None:
        if default is not ...:
            return default
        have = ", ".join(map(str, obj)) or "nothing"
        raise RealDataError(f"{where}: no {key!r} (it has: {have})")
    value = obj[key]
    kinds = kinds if isinstance(kinds, tuple) else (kinds,)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        raise RealDataError(f"{where}: {key!r} must be {what}, got {type(value).__name__} {_shown(value)}")
    return value


def need_int(obj: Any, key: str, where: str, minimum: int = 0, default: Any = ...) -> int:
    """An integer field (numpy integers and integral floats from parquet included) of at least `minimum`."""
    value = need(obj, key, where, (int, float, np.integer, np.floating), f"an integer >= {minimum}", default)
    if isinstance(value, (float, np.floating)) and not float(value).is_integer():
        raise RealDataError(f"{where}: {key!r} must be an integer >= {minimum}, got {value!r}")
    if int(value) < minimum:
        raise RealDataError(f"{where}: {key!r} must be an integer >= {minimum}, got {int(value)}")
    return int(value)


def need_number(obj: Any, key: str, where: str, positive: bool = False, default: Any = ...) -> float:
    value = need(obj, key, where, (int, float, np.integer, np.floating), "a number", default)
    v = float(value)
    if not math.isfinite(v) or (positive and v <= 0):
        raise RealDataError(f"{where}: {key!r} must be a {'positive ' if positive else ''}finite number, got {value!r}")
    return v


def check_finite(values: np.ndarray, where: str, what: str) -> np.ndarray:
    """Refuse NaN or inf in a state or action at the frame that holds it, before the dataset's own check
    would name only the output file."""
    v = np.asarray(values)
    bad = ~np.isfinite(v.reshape(len(v), -1)).all(axis=1) if len(v) else np.zeros(0, bool)
    if bad.any():
        t = int(np.flatnonzero(bad)[0])
        raise RealDataError(f"{where}, frame {t}: {what} holds NaN or inf ({v[t].tolist()})")
    return v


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


__all__ = ["ImportSummary", "check_finite", "check_increasing", "check_rate", "check_tolerance", "dataset_attrs",
           "episode_frames", "locked_import", "need", "need_int", "need_number", "parse_json", "read_json"]
