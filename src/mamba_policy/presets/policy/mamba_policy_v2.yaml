# SSM-variant ablation (paper Table III): the XMamba UNet with Mamba-2 (headdim 32, d_state 128).
base: mamba_policy
description: "Mamba Policy with Mamba-2 (headdim 32, d_state 128)"
block:
  mixer: mamba2
  mixer_kwargs:
    headdim: 32
    d_state: 128
