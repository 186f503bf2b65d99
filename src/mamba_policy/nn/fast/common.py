"""What the fast paths share: whether autograd is recording, and the inference weight cache."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..mixers import autocast_off


def needs_grad(*tensors: Tensor) -> bool:
    """True when autograd records ops on any of ``tensors``; False means a derived copy may stand in for them."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def derived_weight(module: nn.Module, name: str, sources: tuple[Tensor, ...], build) -> Tensor:
    """A weight computed from parameters for inference (a contiguous slice of taps, a product of two
    projections), kept in ``module._inference_cache`` until a source tensor changes: in-place optimizer
    steps bump ``_version``, ``.to()`` moves ``data_ptr``. The bench counts these as weights read."""
    key = tuple((t.data_ptr(), t._version, t.dtype) for t in sources)
    cache = module.__dict__.setdefault("_inference_cache", {})
    hit = cache.get(name)
    if hit is None or hit[0] != key:
        # in the sources' dtype even under autocast (the key names their dtype, not autocast's): a
        # later call in another precision must not find a weight cast for this one
        with torch.no_grad(), autocast_off(sources[0].device.type):
            hit = cache[name] = (key, build().detach().contiguous())  # detached: may alias the parameter
    return hit[1]
