"""The flow-matching family: the same encoder and UNet, trained on a straight noise-to-action path.

Everything of the family is in this folder: its config (:mod:`.config`), its training loss and sampler
(:mod:`.policy`). The registry line in :mod:`mamba_policy.policies` and the preset ``mamba_policy_flow``
are all that name it outside.
"""

from .config import FlowConfig
from .policy import EulerSampler, FlowPolicy

__all__ = ["FlowConfig", "FlowPolicy", "EulerSampler"]
