"""The flow family's settings: the shared policy settings, its sampler, and how training draws times."""

from __future__ import annotations

from dataclasses import dataclass

from ...config import PolicyConfig

FLOW_SAMPLERS = ("euler",)
TIME_SAMPLINGS = ("uniform", "beta")
FLOW_PREDICTIONS = ("sample", "velocity")


@dataclass
class FlowConfig(PolicyConfig):
    """A flow-matching policy. Of the diffusion settings it uses ``num_inference_steps`` (Euler steps; 1 is
    the one-step sampler), ``num_train_timesteps`` (t ∈ [0, 1] enters the UNet's time embedding as
    t·num_train_timesteps, the range the diffusion family's timesteps span) and ``clip_sample`` (the final
    actions are clipped to the normalised range); the noise schedule fields are ignored.

    ``prediction_type`` "sample" (the default, as the diffusion family's) has the UNet predict the clean
    actions x̂ and sampling follows the velocity (x̂ − x_t)/(1 − t); "velocity" has it predict x − ε directly
    (rectified flow's own parameterisation; it learns more slowly at our sizes, docs/few-step.md)."""

    type: str = "flow"
    sampler: str = "euler"
    # "uniform": t ~ U(0, 1); "beta": t = 1 − s with s ~ Beta(1.5, 1), more training on the noisy end
    # (π0's choice: the first steps from noise decide the most)
    time_sampling: str = "uniform"
