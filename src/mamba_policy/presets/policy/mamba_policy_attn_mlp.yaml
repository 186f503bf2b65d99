# Component ablation (paper Table IV): attention + MLP, no Mamba.
base: mamba_policy
description: "Component ablation: attention + MLP"
block:
  mixer: null
