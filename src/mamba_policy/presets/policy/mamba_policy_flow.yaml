# Mamba Policy's network (the paper's XMamba UNet) trained by conditional flow matching instead of diffusion:
# a straight path from noise to the action horizon, sampled with Euler steps (1 step is one denoiser call).
base: mamba_policy
type: flow
description: "Mamba Policy network, flow matching (Euler sampler)"
sampler: euler
num_inference_steps: 10
