"""Per-dimension linear normalisation to [-1, 1] ("limits" mode of DP3), stored with each checkpoint."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor, nn


class LinearNormalizer(nn.Module):
    """x ↦ x·scale + offset per last-axis dimension, fitted so each dimension's [min, max] maps to [-1, 1].

    A dimension whose range is below ``range_eps`` gets scale 1 and maps its constant value to 0, as the
    reference does, so a gripper that never moves in the demos does not blow up.
    """

    def __init__(self) -> None:
        super().__init__()
        self.keys: list[str] = []

    def fit(self, data: Mapping[str, np.ndarray | Tensor], range_eps: float = 1e-4) -> "LinearNormalizer":
        for key, value in data.items():
            x = torch.as_tensor(np.asarray(value) if not isinstance(value, Tensor) else value).double()
            x = x.reshape(-1, x.shape[-1])
            if x.shape[0] == 0:
                raise ValueError(f"normalizer: no data for key {key!r}")
            if not torch.isfinite(x).all():
                raise ValueError(f"normalizer: key {key!r} contains NaN or inf")
            lo, hi = x.min(0).values, x.max(0).values
            rng = hi - lo
            const = rng < range_eps
            scale = torch.where(const, torch.ones_like(rng), 2.0 / rng.clamp_min(range_eps))
            offset = torch.where(const, -lo, -1.0 - scale * lo)
            self._set(key, scale=scale, offset=offset, min=lo, max=hi, mean=x.mean(0), std=x.std(0, correction=0))
        return self

    def _set(self, key: str, **stats: Tensor) -> None:
        if key not in self.keys:
            self.keys.append(key)
        for stat, value in stats.items():
            name = f"{key}__{stat}"
            value = value.detach().float().clone()
            if name in self._buffers:
                self._buffers[name] = value.to(self._buffers[name].device)
            else:
                self.register_buffer(name, value)

    def _get(self, key: str, stat: str) -> Tensor:
        if key not in self.keys:
            raise KeyError(f"normalizer has no statistics for {key!r} (has: {self.keys})")
        return self._buffers[f"{key}__{stat}"]

    def normalize(self, key: str, x: Tensor) -> Tensor:
        return x * self._get(key, "scale") + self._get(key, "offset")

    def unnormalize(self, key: str, y: Tensor) -> Tensor:
        return (y - self._get(key, "offset")) / self._get(key, "scale")

    def stats(self, key: str) -> dict[str, Tensor]:
        return {s: self._get(key, s) for s in ("min", "max", "mean", "std", "scale", "offset")}

    def check(self, dims: Mapping[str, int], where: str) -> None:
        """Raise ValueError naming ``where`` and the key unless every key of ``dims`` has finite
        statistics of that length and a non-zero scale (a zero or NaN scale makes every action NaN)."""
        for key, dim in dims.items():
            if key not in self.keys:
                raise ValueError(f"{where}: normalizer has no statistics for {key!r} (has: {self.keys})")
            for stat in ("scale", "offset", "min", "max", "mean", "std"):
                name = f"{key}__{stat}"
                if name not in self._buffers:
                    if stat in ("scale", "offset"):
                        raise ValueError(f"{where}: normalizer lacks {name}")
                    continue
                value = self._buffers[name]
                if tuple(value.shape) != (dim,):
                    raise ValueError(f"{where}: normalizer {name} has shape {tuple(value.shape)}, "
                                     f"expected ({dim},)")
                if not torch.isfinite(value).all():
                    raise ValueError(f"{where}: normalizer {name} contains NaN or inf")
            if (self._buffers[f"{key}__scale"] == 0).any():
                raise ValueError(f"{where}: normalizer {key}__scale has a zero entry (actions would be inf/NaN)")

    # flat tensors for safetensors; the key list is recoverable from the names
    def to_tensors(self) -> dict[str, Tensor]:
        return {name: buf.contiguous().cpu() for name, buf in self._buffers.items()}

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, Tensor], where: str = "normalizer file") -> "LinearNormalizer":
        norm = cls()
        grouped: dict[str, dict[str, Tensor]] = {}
        for name, value in tensors.items():
            key, sep, stat = name.rpartition("__")
            if not sep:
                raise ValueError(f"{where} has an unexpected tensor {name!r}")
            grouped.setdefault(key, {})[stat] = value
        for key, stats in grouped.items():
            missing = {"scale", "offset"} - stats.keys()
            if missing:
                raise ValueError(f"{where} lacks {sorted(missing)} for key {key!r}")
            norm._set(key, **stats)
        return norm
