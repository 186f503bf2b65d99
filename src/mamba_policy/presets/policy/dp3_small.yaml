# A CPU-sized DP3 for side-by-side runs with mamba_policy_small.
base: dp3
description: "CPU-sized DP3 (down_dims [64,128,256])"
down_dims: [64, 128, 256]
