"""mamba-policy: Mamba Policy, DP3 and Simple DP3 — 3D diffusion policies in pure PyTorch."""

__version__ = "0.1.0"
