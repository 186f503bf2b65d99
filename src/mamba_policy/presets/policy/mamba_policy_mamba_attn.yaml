# Component ablation (paper Table IV): Mamba + attention, without the MLPs.
base: mamba_policy
description: "Component ablation: Mamba + attention, no MLP"
block:
  use_mlp: false
