"""What a real depth sensor does to a perfect depth image: noise, holes and quantisation to uint16.

Simulators render through it to train on what a real camera gives; the camera sources of `mamba_policy.real`
use it to play a simulated camera as a sensor.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping

import numpy as np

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


__all__ = ["DepthNoise"]
