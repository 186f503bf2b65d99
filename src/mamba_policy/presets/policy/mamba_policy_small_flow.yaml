# The CPU-sized Mamba Policy (down_dims [64, 128, 256]) trained by flow matching: the quickstart's network
# in the flow family, for comparing the two families at equal recipe.
base: mamba_policy_small
type: flow
description: "CPU-sized Mamba Policy, flow matching (Euler sampler)"
sampler: euler
num_inference_steps: 10
