"""Where a recording goes (an ``.rrd`` file, rerun's web viewer on 127.0.0.1, the native viewer) and the
drawing helpers every view shares (clouds coloured by height, the crop box, named series)."""

from __future__ import annotations

import functools
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import require_rerun

HOST = "127.0.0.1"  # the served viewer is for this machine only; forward the port to look from elsewhere


@dataclass
class Viewer:
    """A recording stream and where it goes; :meth:`close` finishes the file (rerun writes its footer then)."""

    rec: Any  # rerun.RecordingStream
    save: Path | None = None
    web_url: str | None = None  # the web viewer, already pointed at this recording
    relay_url: str | None = None  # rerun+http://... for `rerun --connect`
    closed: bool = field(default=False, repr=False)

    def wait(self, seconds: float | None) -> None:
        """Keep a served viewer up: ``seconds`` (None: until Ctrl-C); the data lives in this process."""
        if self.web_url is None:
            return
        deadline = None if seconds is None else time.monotonic() + seconds
        try:
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.2 if deadline is None else max(0.0, min(0.2, deadline - time.monotonic())))
        except KeyboardInterrupt:
            pass

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.rec.flush()
        self.rec.disconnect()


def native_viewer_possible() -> bool:
    """Whether a native window can open here (a display on Linux; macOS and Windows always have one)."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def open_viewer(application: str, *, save: str | os.PathLike | None = None, serve: bool = False,
                web_port: int = 0, spawn: bool = False, blueprint: Any = None) -> Viewer:
    """A recording stream writing to ``save`` and/or served (relay + web viewer on 127.0.0.1, free ports
    unless ``web_port``) and/or shown in a spawned native viewer. At least one destination is needed."""
    rr = require_rerun()
    if save is None and not serve and not spawn:
        raise ValueError("nowhere to show the recording: pass --save F.rrd, --serve, or run where a native "
                         "viewer can open")
    target = None
    if save is not None:
        target = Path(save)
        if target.suffix != ".rrd":
            raise ValueError(f"a rerun recording is saved as .rrd, got {target}")
        if target.is_dir():
            raise ValueError(f"{target} is a directory, not a .rrd file")
        target.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(_app_id(application))
    sinks = []
    if target is not None:
        sinks.append(rr.FileSink(str(target)))
    viewer = Viewer(rec, save=target)
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    if serve:
        # a relay in this process buffers everything logged, so a browser that connects late sees it all
        viewer.relay_url = rec.serve_relay(bind_ip=HOST, grpc_port=0, default_blueprint=blueprint)
        from urllib.parse import quote

        port = web_port or free_port()
        rr.serve_web_viewer(bind_ip=HOST, web_port=port, open_browser=False, connect_to=viewer.relay_url)
        viewer.web_url = f"http://{HOST}:{port}/?url={quote(viewer.relay_url, safe='')}"
    if spawn:
        rec.spawn(default_blueprint=blueprint)
    rec.send_recording_name(application)
    return viewer


def _app_id(name: str) -> str:
    """rerun's application ids are entry names (letters, digits, ``-``, ``_``): the first word of ``name``'s
    command, e.g. ``mamba-policy-view``."""
    import re

    words = name.split()
    return re.sub(r"[^A-Za-z0-9_-]+", "-", "-".join(words[:2]) if len(words) > 1 else name).strip("-") or "mamba-policy"


def free_port() -> int:
    """A port on 127.0.0.1 that nothing listens on now (rerun's web viewer does not return the one it picks)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------------------------------- drawing


def colour_by_height(z: np.ndarray, low: float, high: float) -> np.ndarray:
    """viridis colours (N, 3) uint8 for heights ``z`` in [low, high] (the same scale as `mamba-policy show`)."""
    span = high - low if high > low else 1.0
    lut = _viridis()
    idx = np.clip(((np.asarray(z, np.float64) - low) / span * 255).round(), 0, 255).astype(np.int64)
    return lut[idx]


@functools.lru_cache(maxsize=1)
def _viridis() -> np.ndarray:
    from matplotlib import colormaps

    return (colormaps["viridis"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)


def real_points(cloud: np.ndarray) -> np.ndarray:
    """A cloud without its padding (rows whose xyz are all zero: ``too_few="pad"`` fills a short crop)."""
    return cloud[np.any(cloud[:, :3] != 0, axis=1)]


def cloud_colours(points: np.ndarray, z_range: tuple[float, float]) -> np.ndarray:
    """The cloud's own RGB when it has one (0..255, or 0..1 as DP3's files), else viridis by height."""
    if points.shape[1] >= 6:
        rgb = points[:, 3:6].astype(np.float64)
        if len(rgb) and rgb.max() <= 1.0:
            rgb = rgb * 255.0
        return np.clip(rgb.round(), 0, 255).astype(np.uint8)
    return colour_by_height(points[:, 2], *z_range)


def log_box(rec: Any, path: str, box: Sequence[Sequence[float]] | None, label: str = "crop box") -> None:
    """An axis-aligned box [[x0, y0, z0], [x1, y1, z1]] as static wireframe (nothing when None)."""
    if box is None:
        return
    rr = require_rerun()
    lo, hi = np.asarray(box, np.float64)
    rec.log(path, rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=[(220, 40, 40)], labels=[label]), static=True)


def log_series_names(rec: Any, path: str, names: Sequence[str]) -> None:
    """Names for the lines of a multi-value series (static)."""
    rr = require_rerun()
    rec.log(path, rr.SeriesLines(names=list(names)), static=True)


def series_names(what: str, size: int, attrs: dict | None = None) -> list[str]:
    """Line names of ``agent_pos`` / ``action``; MetaWorld's are known (tool centre, pads; dx dy dz grip)."""
    suite = (attrs or {}).get("suite")
    if suite == "metaworld" and what == "agent_pos" and size == 9:
        return [f"{part} {axis}" for part in ("tcp", "right pad", "left pad") for axis in "xyz"]
    if suite == "metaworld" and what == "action" and size == 4:
        return ["dx", "dy", "dz", "gripper"]
    return [f"{what}[{i}]" for i in range(size)]


def eye_on(box: Sequence[Sequence[float]] | None) -> Any:
    """A 3-D view's starting eye: looking at the crop box from its front right, above (as `mamba-policy
    show` draws clouds), so the first picture is of the scene, not of everything the depth camera saw."""
    if box is None:
        return None
    import rerun.blueprint as rrb

    lo, hi = np.asarray(box, np.float64)
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    return rrb.EyeControls3D(position=centre + size * np.array([0.55, -0.75, 0.5]), look_target=centre,
                             eye_up=[0.0, 0.0, 1.0])
