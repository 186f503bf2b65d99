# Simple DP3: one DP3 block per UNet level and one mid block, down_dims [128, 256, 384].
base: dp3
description: "Simple DP3: one block per level, down_dims [128,256,384]"
down_dims: [128, 256, 384]
simple_unet: true
