# SSM-variant ablation (paper Table III): the XMamba UNet with Hydra (quasiseparable, d_state 64, d_conv 7).
base: mamba_policy
description: "Mamba Policy with Hydra (quasiseparable, d_state 64, d_conv 7)"
block:
  mixer: hydra
