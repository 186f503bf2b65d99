"""The diffusion family (Mamba Policy, DP3 and their variants): see :mod:`.policy` and :mod:`.sampling`."""

from .policy import DiffusionPolicy

__all__ = ["DiffusionPolicy"]
