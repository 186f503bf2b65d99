"""Camera sources: where depth frames come from. A source has ``config`` (a :class:`CameraConfig` with the
device's own intrinsics), ``read() -> Frame`` and ``close()``.

* :class:`SimulatedCamera`: a MuJoCo camera of a sim env seen through
  :class:`~mamba_policy.geometry.noise.DepthNoise` (a realistic sensor model), for tests and noisy-sim training;
* :class:`RealSenseSource`: an Intel RealSense (extra ``realsense``: ``pyrealsense2``), depth aligned to the
  colour stream or not, intrinsics and depth unit read from the device.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from ..geometry.camera import CameraConfig, Intrinsics
from ..geometry.noise import DepthNoise
from .errors import RealDataError


@dataclass
class Frame:
    """One frame of a camera source."""

    depth: np.ndarray  # (H, W) uint16 in ``intrinsics.depth_scale`` units
    timestamp: float  # seconds, the source's clock
    rgb: np.ndarray | None = None  # (H, W, 3) uint8, aligned with the depth when ``aligned_to == "color"``


class CameraSource(Protocol):
    config: CameraConfig

    def read(self) -> Frame: ...

    def close(self) -> None: ...


class SimulatedCamera:
    """The depth camera of a sim env (e.g. :class:`~mamba_policy.sim.metaworld.MetaWorldEnv`) as a sensor.

    `config` has the camera's intrinsics and current pose and the env's crop, so
    ``depth_to_cloud(frame.depth, source.config)`` gives the cloud the env itself observes with the same
    noise model. Timestamps are the simulated time.
    """

    def __init__(self, env: Any, noise: DepthNoise | None = None, seed: int | None = None, rgb: bool = False):
        self.env = env
        self.camera = env.camera
        self.noise = noise if noise is not None else (self.camera.spec.noise or DepthNoise.clean())
        self.rng = np.random.default_rng(seed)
        self.rgb = rgb
        base = self.camera.camera_config(env.data)
        self.config = base.replace(intrinsics=Intrinsics(**{**asdict(base.intrinsics), "depth_scale": self.noise.unit}))

    def read(self) -> Frame:
        data = self.env.data
        depth = self.noise.apply(self.camera.render_depth(data), self.rng, far=0.999 * self.camera.far)
        rgb = self.camera.render_rgb(data) if self.rgb else None
        return Frame(depth, float(data.time), rgb)

    def close(self) -> None:  # the env owns the renderer
        pass


class RealSenseSource:
    """An Intel RealSense depth camera through ``pyrealsense2`` (``pip install 'mamba-policy[realsense]'``).

    Depth is aligned to the colour stream with ``align_to="color"`` (the intrinsics are then the colour
    stream's), else left in the depth stream. Intrinsics and the depth unit come from the device; the
    extrinsics, crop and sampling come from `template` (a CameraConfig whose intrinsics are replaced).
    """

    def __init__(self, template: CameraConfig, width: int = 848, height: int = 480, fps: int = 30,
                 align_to: str = "depth", rgb: bool = False, serial: str | None = None) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError as err:
            raise RealDataError("RealSenseSource needs pyrealsense2: pip install 'mamba-policy[realsense]'") from err
        if align_to not in ("depth", "color"):
            raise RealDataError(f"align_to must be 'depth' or 'color', got {align_to!r}")
        self._rs = rs
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        if rgb or align_to == "color":
            cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self.pipeline = rs.pipeline()
        profile = self.pipeline.start(cfg)
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        stream = rs.stream.color if align_to == "color" else rs.stream.depth
        intr = profile.get_stream(stream).as_video_stream_profile().get_intrinsics()
        self.align = rs.align(rs.stream.color) if align_to == "color" else None
        self.rgb = rgb
        self.config = template.replace(
            intrinsics=Intrinsics(intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy, scale),
            aligned_to=align_to)

    def read(self) -> Frame:
        frames = self.pipeline.wait_for_frames()
        if self.align is not None:
            frames = self.align.process(frames)
        depth = np.asanyarray(frames.get_depth_frame().get_data()).copy()
        rgb = np.asanyarray(frames.get_color_frame().get_data()).copy() if self.rgb else None
        return Frame(depth, frames.get_timestamp() / 1e3 if frames.get_timestamp() else time.time(), rgb)

    def close(self) -> None:
        self.pipeline.stop()


__all__ = ["CameraSource", "DepthNoise", "Frame", "RealSenseSource", "SimulatedCamera"]
