# Component ablation (paper Table IV): Mamba + MLP, no attention.
base: mamba_policy
description: "Component ablation: Mamba + MLP"
block:
  use_attention: false
