"""Where the diffusion policy used to live; its names stay importable from here.

New code builds and loads policies through :mod:`mamba_policy.policies` (``make_policy``, ``load_policy``);
the diffusion family is :mod:`mamba_policy.policies.diffusion`, the shared base :mod:`mamba_policy.policies.base`.
"""

from .policies import check_policy_config
from .policies.base import OBS_KEYS, OVERFLOW_REACH, Policy
from .policies.base import as_float_tensor as _as_float_tensor  # noqa: F401 - old private name
from .policies.checkpoint import (CHECKPOINT_FORMAT, MAX_SAFETENSORS_HEADER, check_safetensors, check_state)
from .policies.diffusion import DiffusionPolicy
from .policies.diffusion.policy import BETA_SCHEDULES

__all__ = ["DiffusionPolicy", "Policy", "check_policy_config", "check_state", "check_safetensors", "OBS_KEYS",
           "OVERFLOW_REACH", "CHECKPOINT_FORMAT", "MAX_SAFETENSORS_HEADER", "BETA_SCHEDULES"]
