"""Where the diffusion samplers' math used to live; see :mod:`mamba_policy.policies.diffusion.sampling`."""

from .policies.diffusion.sampling import (SAMPLERS, SIGMA_DATA, TIMESTEP_SCALING, TIMESTEP_SPACINGS,  # noqa: F401
                                          consistency_scalings, lcm_step, lcm_table, make_scheduler, renoise_draws)
