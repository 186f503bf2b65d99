# Mamba Policy as the paper describes it: every UNet block is Conv1dBlock -> FiLM -> [Mamba-1 + MLP]
# -> [8-head attention + MLP], pre-LayerNorm, drop-path 0.2, trainable layer scale (paper: gamma is learned).
description: "Mamba Policy (paper): XMamba UNet [128,256,512] with Mamba-1 and attention"
horizon: 4
n_obs_steps: 2
n_action_steps: 3
down_dims: [128, 256, 512]
block:
  kind: xmamba
  mixer: mamba1
  use_attention: true
  use_mlp: true
  drop_path: 0.2
  layer_scale: 1.0
