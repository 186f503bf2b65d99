# The forward of the reference code as released: the attention sub-block is never executed (docs/reference.md
# §1.3), layer scale is a constant 1, and DDIM uses diffusers 0.11.1's update for x0 prediction (§2.3).
# The unused attention weights are not allocated here, so this preset has 31.3 M denoiser parameters
# where the released model counts 47.9 M.
base: mamba_policy
description: "Mamba Policy as released (attention never runs, gamma = 1, diffusers 0.11.1 DDIM update)"
block:
  use_attention: false
  layer_scale: null
ddim_released_bug: true
