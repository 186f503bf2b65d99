# Component ablation (paper Table IV), baseline row: Conv1dBlock -> FiLM only, no mixer, no attention, no MLP.
base: mamba_policy
description: "Component ablation: FiLM fusion only"
block:
  mixer: null
  use_attention: false
