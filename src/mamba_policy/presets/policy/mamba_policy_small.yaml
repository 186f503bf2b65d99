# A CPU-sized Mamba Policy: the paper's block, at down_dims [64, 128, 256].
base: mamba_policy
description: "CPU-sized Mamba Policy (down_dims [64,128,256])"
down_dims: [64, 128, 256]
