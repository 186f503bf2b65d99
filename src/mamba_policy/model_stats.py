"""Parameter and FLOP counts of a policy, shared by `info` and `bench`.

FLOPs come from ``torch.utils.flop_counter`` (matmuls, convolutions, einsums and attention; 2 FLOPs per
multiply-accumulate); elementwise work such as the scan's recurrence is not counted, as with the paper's
hook-based counter. MACs are FLOPs / 2 — what the paper calls "GFLOPs". The paper's counts are those of the plain
convs and attention (:func:`nn.fast.plain_paths`), so they include the conv taps that only meet padding at
the UNet's 1–2-step levels; the SSM's depthwise conv and scan run as in inference there, since the paper's
counter does not see mamba_ssm's fused kernels. ``*_computed`` figures are what inference actually
multiplies with every fast path on (convs skip those taps, exactly; at one token attention's value and
output projections are one folded matrix), and are what the bench's floors use.
"""

from __future__ import annotations

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves
from torch.utils.flop_counter import FlopCounterMode

from .config import PolicyConfig
from .nn.fast import fast_paths, plain_paths
from .policies import make_policy
from .policies.base import Policy


# fast paths left on for the paper's counts: they change which ops the FLOP counter sees inside the mixers
# (a depthwise conv as shifted products, a scan step without its matmul), not the convs and projections counted
SSM_KERNELS = ("depthwise_shifts", "scan_one_step", "scan_two_step", "scan_backward", "cuda_scan")


def count_params(policy: Policy) -> dict[str, int]:
    denoiser = sum(p.numel() for p in policy.model.parameters())
    encoder = sum(p.numel() for p in policy.encoder.parameters())
    return {"denoiser": denoiser, "encoder": encoder, "total": denoiser + encoder}


def _flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def count_flops(policy: Policy, batch: int = 1, num_points: int | None = None) -> dict[str, int]:
    """FLOPs of one denoiser call and of the encoder for one observation history, at batch ``batch``."""
    c: PolicyConfig = policy.config
    dev = policy.device
    P = num_points or c.num_points
    x = torch.zeros(batch, c.horizon, c.action_dim, device=dev)
    t = torch.zeros(batch, dtype=torch.long, device=dev)
    cond = torch.zeros(batch, policy.encoder.output_dim * c.n_obs_steps, device=dev)
    pc = torch.zeros(batch * c.n_obs_steps, P, 6 if c.use_pc_color else 3, device=dev)
    pos = torch.zeros(batch * c.n_obs_steps, c.state_dim, device=dev)
    with torch.no_grad():
        with plain_paths(policy.model, keep=SSM_KERNELS):
            denoiser = _flops(lambda: policy.model(x, t, cond))
        with fast_paths(policy.model):
            policy.model(x, t, cond)  # builds the inference copies of weights, so that is not counted below
            computed = _flops(lambda: policy.model(x, t, cond))
        encoder = _flops(lambda: policy.encoder(pc, pos))
    steps = c.num_inference_steps
    return {
        "flops_per_denoiser_call": denoiser,
        "macs_per_denoiser_call": denoiser // 2,
        "flops_computed_per_denoiser_call": computed,
        "flops_encoder": encoder,
        "flops_per_chunk": steps * denoiser + encoder,
        "flops_computed_per_chunk": steps * computed + encoder,
        "macs_per_chunk": (steps * denoiser + encoder) // 2,
    }


def build_on_meta(config: PolicyConfig) -> Policy:
    """Build a policy without allocating weights (fast even for DP3's 255 M parameters)."""
    with torch.device("meta"):
        return make_policy(config)


class _WeightReads(TorchDispatchMode):
    """Adds up the bytes of parameter tensors that non-view ops take as inputs."""

    def __init__(self, tensors) -> None:
        super().__init__()
        self.storages = {t.untyped_storage().data_ptr() for t in tensors}
        self.bytes = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if not func.is_view:
            for a in tree_leaves((args, kwargs)):
                if isinstance(a, torch.Tensor) and a.untyped_storage().data_ptr() in self.storages:
                    self.bytes += a.numel() * a.element_size()
        return func(*args, **kwargs)


def weight_bytes_read(module: torch.nn.Module, fn) -> int:
    """Bytes of ``module``'s weights that ``fn()`` reads: each op's weight inputs at their size as used
    (a conv's centre tap counts its slice), once per op call. Weights are the parameters and the inference
    copies derived from them (:func:`nn.fast.common.derived_weight`: contiguous conv taps, attention's folded
    value-output projection at one token)."""
    with torch.no_grad():
        fn()  # fills the inference copies, so their reads are counted below
        counter = _WeightReads([*module.parameters(), *_derived_weights(module)])
        with counter:
            fn()
    return counter.bytes


def _derived_weights(module: torch.nn.Module) -> list[torch.Tensor]:
    return [t for m in module.modules() for _, t in getattr(m, "_inference_cache", {}).values()]


def chunk_weight_bytes(policy: Policy) -> dict[str, int]:
    """Weight bytes one batch-1 action chunk reads (the encoder, the conditioning of every step once, then
    each denoiser step), and those of reading every denoiser weight at every step (the naive figure)."""
    c = policy.config
    times = policy.sampler.timesteps
    dev = policy.device
    feats = torch.zeros(1, policy.encoder.output_dim * c.n_obs_steps, device=dev)
    pc = torch.zeros(c.n_obs_steps, c.num_points, 6 if c.use_pc_color else 3, device=dev)
    pos = torch.zeros(c.n_obs_steps, c.state_dim, device=dev)
    films = policy.model.film_table(times, feats)
    x = torch.zeros(1, c.horizon, c.action_dim, device=dev)
    steps = len(times)
    encoder = weight_bytes_read(policy, lambda: policy.encoder(pc, pos))
    film = weight_bytes_read(policy, lambda: policy.model.film_table(times, feats))
    step = weight_bytes_read(policy, lambda: policy.step(x, films[0]))
    all_weights = sum(p.numel() * p.element_size() for p in policy.model.parameters())
    return {"encoder": encoder, "film_table": film, "per_step": step, "steps": steps,
            "per_chunk": encoder + film + steps * step, "per_chunk_all_weights": encoder + steps * all_weights}
