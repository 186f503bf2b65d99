# SSM-variant ablation (paper Table III): the XMamba UNet with bidirectional Mamba-1 (separate backward parameters).
base: mamba_policy
description: "Mamba Policy with bidirectional Mamba-1 (separate backward parameters)"
block:
  mixer: bimamba
