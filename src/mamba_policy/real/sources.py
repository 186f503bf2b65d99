"""Camera sources: where depth frames come from. A source has ``config`` (a :class:`CameraConfig` with the
device's own intrinsics), ``read() -> Frame`` and ``close()``.

* :class:`SimulatedCamera`: a MuJoCo camera of a sim env seen through :class:`DepthNoise` (a realistic
  sensor model), for tests and noisy-sim training;
* :class:`RealSenseSource`: an Intel RealSense (extra ``realsense``: ``pyrealsense2``), depth aligned to the
  colour stream or not, intrinsics and depth unit read from the device.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Protocol

import numpy as np

from .camera import CameraConfig, Intrinsics
from .errors import RealDataError


@dataclass(frozen=True)
class DepthNoise:
    """A structured-light / stereo depth sensor in a few numbers.

    Per-pixel Gaussian noise with standard deviation ``sigma_1m * z**2`` (stereo error grows with depth
    squared; a D455 is about 1-2 mm at 1 m); pixels at a depth edge (a neighbour more than ``edge_jump``
    metres nearer or farther) are holes with probability ``edge_hole_prob`` (the flying pixels and
    shadows stereo matching leaves there); ``dropout`` of the other pixels are holes at random; then
    quantisation to ``unit`` metres in uint16 (0 = no depth), as the sensor's depth unit.
    """

    sigma_1m: float = 0.002
    edge_jump: float = 0.02
    edge_hole_prob: float = 0.5
    dropout: float = 0.005
    unit: float = 0.001

    def __post_init__(self) -> None:
        if min(self.sigma_1m, self.edge_jump, self.edge_hole_prob, self.dropout) < 0 or self.unit <= 0:
            raise RealDataError(f"depth noise settings must be non-negative and the unit positive: {self}")
        if self.edge_hole_prob > 1 or self.dropout > 1:
            raise RealDataError(f"probabilities must be at most 1: {self}")

    @classmethod
    def from_value(cls, value: "DepthNoise | Mapping[str, Any] | None") -> "DepthNoise | None":
        """None, a DepthNoise, or its dict (as stored in a dataset's attributes)."""
        if value is None or isinstance(value, DepthNoise):
            return value
        return cls(**dict(value))

    @classmethod
    def clean(cls, unit: float = 0.001) -> "DepthNoise":
        """Only the quantisation: what a perfect sensor with this depth unit gives."""
        return cls(sigma_1m=0.0, edge_jump=0.0, edge_hole_prob=0.0, dropout=0.0, unit=unit)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    def apply(self, depth: np.ndarray, rng: np.random.Generator, far: float = np.inf) -> np.ndarray:
        """Float metres (H, W) -> uint16 sensor units; depths at or beyond `far` become holes (0)."""
        z = np.asarray(depth, dtype=np.float64)
        hole = ~(z < far)
        if self.sigma_1m > 0:
            z = z + rng.standard_normal(z.shape) * (self.sigma_1m * z * z)
        if self.edge_hole_prob > 0 and self.edge_jump > 0:
            d = np.asarray(depth, dtype=np.float64)
            edge = np.zeros(d.shape, dtype=bool)
            jump_v = np.abs(np.diff(d, axis=0)) > self.edge_jump
            jump_h = np.abs(np.diff(d, axis=1)) > self.edge_jump
            edge[1:] |= jump_v
            edge[:-1] |= jump_v
            edge[:, 1:] |= jump_h
            edge[:, :-1] |= jump_h
            hole |= edge & (rng.random(d.shape) < self.edge_hole_prob)
        if self.dropout > 0:
            hole |= rng.random(z.shape) < self.dropout
        units = np.rint(z / self.unit)
        units = np.where(hole | (units <= 0), 0, np.minimum(units, 65535))
        return units.astype(np.uint16)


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
