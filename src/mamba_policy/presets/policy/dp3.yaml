# DP3: ConditionalUnet1D with Conv-FiLM-Conv blocks, down_dims [512, 1024, 2048]. Horizon 4/2/3 as the paper's
# comparison (the copy in the Mamba Policy repo uses 32/16/16; see docs/reference.md §2.2).
description: "DP3: conditional 1-D UNet [512,1024,2048] of Conv-FiLM-Conv blocks"
horizon: 4
n_obs_steps: 2
n_action_steps: 3
down_dims: [512, 1024, 2048]
block:
  kind: dp3
  mixer: null
  use_attention: false
