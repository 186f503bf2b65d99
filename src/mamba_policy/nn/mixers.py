"""Sequence mixers over the horizon axis: Mamba-1, Mamba-2, bidirectional Mamba and Hydra.

The denoiser's sequences are 1 to 32 steps long. Mamba-1's selective scan is the textbook loop over time
steps; Mamba-2 and Hydra have one scalar decay per head, so their whole scan is an L×L masked "attention"
with no state dimension in any large tensor (the SSD quadratic form), and nothing is padded to a 256 chunk.
Parameter names and shapes follow ``mamba_ssm`` (``Mamba``, ``Mamba2``) and the Vision-Mamba bidirectional
variant, so their state dicts load.

Fast paths (``nn.fast``, switched on by ``use_fast_paths``; same values and gradients):

* ``depthwise_shifts`` (fast/mixers.py): every mixer's depthwise conv as k shifted multiply-adds over
  (b, L, c) tokens, in training and inference.
* ``scan_one_step`` / ``scan_two_step`` (fast/scan.py): Mamba-1's scan from a zero state at L = 1 and
  L = 2 in closed form (L = 2 with a hand-written backward), the UNet's deepest levels.
* ``scan_backward`` (fast/scan.py): Mamba-1's scan under autograd at other lengths, same loop with a
  hand-written backward.
* ``cuda_scan`` (fast/mixers.py): on CUDA, mamba_ssm's fused selective scan when it imports.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# ----------------------------------------------------------------------------------------------
# scans


def autocast_enabled(device_type: str) -> bool:
    """Whether autocast is on for ``device_type``; False for a device autocast does not know (the meta
    device, on which FLOPs are counted without weights), where torch would raise instead."""
    try:
        return torch.is_autocast_enabled(device_type)
    except RuntimeError:
        return False


def autocast_off(device_type: str):
    """A context with autocast off on ``device_type`` (nothing to switch off on a device autocast does not know)."""
    try:
        return torch.autocast(device_type, enabled=False)
    except RuntimeError:
        return contextlib.nullcontext()


def selective_scan(
    x: Tensor, dt: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor | None = None,
    state: Tensor | None = None, return_state: bool = False,
):
    """Mamba-1 selective scan: h_t = exp(dt_t·A)·h_{t−1} + dt_t·x_t ⊗ B_t, y_t = h_t·C_t (+ D·x_t).

    x, dt: (b, L, c); A: (c, n); B, C: (b, L, n); D: (c,); state: (b, c, n) carried in from earlier steps.
    Returns y (b, L, c) and, if asked, the final state. dt must already be positive (softplus applied).
    Each step takes its own slice (``unbind``) and reduces its state against C at once, so no (b, L, c, n)
    tensor is built and each step's backward touches only its own slice.
    """
    dtx = dt * x
    h = state
    ys = []
    for dt_t, u_t, b_t, c_t in zip(dt.unbind(1), dtx.unbind(1), B.unbind(1), C.unbind(1)):
        inc = u_t.unsqueeze(-1) * b_t.unsqueeze(1)  # (b, c, n)
        h = inc if h is None else torch.exp(dt_t.unsqueeze(-1) * A) * h + inc
        ys.append(torch.bmm(h, c_t.unsqueeze(-1)).squeeze(-1))  # (b, c)
    y = torch.stack(ys, dim=1)
    if D is not None:
        y = y + x * D
    return (y, h) if return_state else y


def naive_selective_scan(x, dt, A, B, C, D=None):
    """The common textbook scan (transformers' and mamba_ssm's reference loops): discretise the whole
    sequence into (b, L, c, n) tensors, then step with ``[:, t]`` indexing. Kept as the benchmark's
    reference point; its backward writes a full-size gradient for every step."""
    b, L, c = x.shape
    dA = torch.exp(dt.unsqueeze(-1) * A)
    dBx = (dt * x).unsqueeze(-1) * B.unsqueeze(2)
    h = x.new_zeros(b, c, A.shape[1])
    ys = []
    for t in range(L):
        h = dA[:, t] * h + dBx[:, t]
        ys.append(torch.matmul(h, C[:, t].unsqueeze(-1)).squeeze(-1))
    y = torch.stack(ys, 1)
    return y + x * D if D is not None else y


def ssd_scan(x: Tensor, dt: Tensor, A: Tensor, B: Tensor, C: Tensor) -> Tensor:
    """Scan with one scalar decay per head (Mamba-2 / Hydra), in its quadratic form.

    x: (b, L, h, p); dt: (b, L, h) positive; A: (h,) negative; B, C: (b, L, g, n) with h divisible by g.
    y_t = Σ_{s≤t} exp(Σ_{s<r≤t} dt_r·A) (C_t·B_s) dt_s x_s.
    """
    if autocast_enabled(x.device.type):  # fp32 inside, as the Mamba-1 scan (Mamba._ssm)
        with autocast_off(x.device.type):
            return ssd_scan(x.float(), dt.float(), A.float(), B.float(), C.float())
    b, L, h, p = x.shape
    g = B.shape[2]
    cum = torch.cumsum(dt * A, dim=1)  # (b, L, h)
    seg = cum.unsqueeze(2) - cum.unsqueeze(1)  # (b, t, s, h): Σ_{s<r≤t} dt_r A
    causal = torch.ones(L, L, dtype=torch.bool, device=x.device).tril()
    decay = torch.exp(seg.masked_fill(~causal[None, :, :, None], float("-inf")))
    cb = torch.einsum("btgn,bsgn->btsg", C, B)  # (b, t, s, g)
    if g != h:
        cb = cb.repeat_interleave(h // g, dim=-1)
    weights = decay * cb * dt.unsqueeze(1)  # (b, t, s, h)
    return torch.einsum("btsh,bshp->bthp", weights, x)


# ----------------------------------------------------------------------------------------------
# Mamba-1


def depthwise_conv(x: Tensor, conv: nn.Conv1d) -> Tensor:
    """A depthwise Conv1d over (b, L, c) tokens, cut to L steps: causal with padding k − 1, centred with
    padding k // 2 (Hydra)."""
    return conv(x.transpose(1, 2))[..., : x.shape[1]].transpose(1, 2)


def conv_step(conv: nn.Conv1d, state: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """One token of a causal depthwise conv: state (b, c, k−1) holds the previous inputs, x (b, c).
    Returns the conv output (b, c) and the next state."""
    window = torch.cat([state, x.unsqueeze(-1)], dim=-1)  # (b, c, k)
    y = (window * conv.weight.squeeze(1)).sum(-1)
    if conv.bias is not None:
        y = y + conv.bias
    return y, window[..., 1:]


def _init_dt_bias(dt_proj_bias: Tensor, dt_min: float, dt_max: float, dt_init_floor: float) -> None:
    """dt log-uniform in [dt_min, dt_max], stored as softplus⁻¹ so softplus(bias) = dt (mamba_ssm's init)."""
    with torch.no_grad():
        dt = torch.exp(
            torch.rand_like(dt_proj_bias) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min)
        ).clamp(min=dt_init_floor)
        dt_proj_bias.copy_(dt + torch.log(-torch.expm1(-dt)))


@dataclass
class MambaState:
    """Recurrent state for one-token stepping: the last d_conv−1 conv inputs and the SSM state."""

    conv: Tensor
    ssm: Tensor


class Mamba(nn.Module):
    """Mamba-1 mixer with ``mamba_ssm.modules.mamba_simple.Mamba``'s parameters (d_state 16, d_conv 4, expand 2)."""

    scan = staticmethod(selective_scan)  # swappable, e.g. for the naive scan in benchmarks/mixers.py
    _depthwise = staticmethod(depthwise_conv)

    def __init__(
        self, d_model: int, d_state: int = 16, d_conv: int = 4, expand: int = 2,
        dt_rank: int | str = "auto", dt_min: float = 1e-3, dt_max: float = 0.1,
        dt_init_floor: float = 1e-4, conv_bias: bool = True, bias: bool = False,
    ) -> None:
        super().__init__()
        self.d_model, self.d_state, self.d_conv = d_model, d_state, d_conv
        self.d_inner = int(expand * d_model)
        self.dt_rank = math.ceil(d_model / 16) if dt_rank == "auto" else int(dt_rank)
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner, bias=bias)
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=bias)
        self._make_branch("", conv_bias, dt_min, dt_max, dt_init_floor)

    def _make_branch(self, suffix: str, conv_bias: bool, dt_min, dt_max, dt_init_floor) -> None:
        di, n, r = self.d_inner, self.d_state, self.dt_rank
        conv = nn.Conv1d(di, di, self.d_conv, groups=di, padding=self.d_conv - 1, bias=conv_bias)
        x_proj = nn.Linear(di, r + 2 * n, bias=False)
        dt_proj = nn.Linear(r, di, bias=True)
        nn.init.uniform_(dt_proj.weight, -(r**-0.5), r**-0.5)
        _init_dt_bias(dt_proj.bias, dt_min, dt_max, dt_init_floor)
        A_log = nn.Parameter(torch.log(torch.arange(1, n + 1, dtype=torch.float32)).repeat(di, 1))
        D = nn.Parameter(torch.ones(di))
        # Names: conv1d, x_proj, dt_proj, A_log, D (+ "_b" for the backward branch, as Vision Mamba).
        setattr(self, f"conv1d{suffix}", conv)
        setattr(self, f"x_proj{suffix}", x_proj)
        setattr(self, f"dt_proj{suffix}", dt_proj)
        A_name = "A_log" if not suffix else f"A{suffix}_log"
        setattr(self, A_name, A_log)
        setattr(self, f"D{suffix}", D)

    def _branch(self, suffix: str):
        A_name = "A_log" if not suffix else f"A{suffix}_log"
        return (getattr(self, f"conv1d{suffix}"), getattr(self, f"x_proj{suffix}"),
                getattr(self, f"dt_proj{suffix}"), getattr(self, A_name), getattr(self, f"D{suffix}"))

    def _ssm(self, x: Tensor, z: Tensor, suffix: str = "") -> Tensor:
        """x, z: (b, L, d_inner) → gated scan output (b, L, d_inner)."""
        conv, x_proj, dt_proj, A_log, D = self._branch(suffix)
        x = F.silu(self._depthwise(x, conv))
        dt, B, C = torch.split(x_proj(x), [self.dt_rank, self.d_state, self.d_state], dim=-1)  # dt: (b, L, dt_rank)
        # fp32 under bf16 autocast: dt_proj, the softplus of the step size and the recurrence, whose decays
        # exp(dt·A) compound over the steps (bf16's 8-bit mantissa would lose the state's small increments)
        if autocast_enabled(x.device.type):
            with autocast_off(x.device.type):
                y = self._scan(x.float(), dt.float(), dt_proj, -torch.exp(A_log.float()), B.float(), C.float(), D)
        else:
            y = self._scan(x, dt, dt_proj, -torch.exp(A_log.float()), B, C, D)
        return y * F.silu(z)

    def _scan(self, x: Tensor, dt: Tensor, dt_proj: nn.Linear, A: Tensor, B: Tensor, C: Tensor, D: Tensor) -> Tensor:
        """Takes dt before dt_proj and softplus: mamba_ssm's fused kernel (a fast path) applies both itself."""
        return self.scan(x, F.softplus(dt_proj(dt)), A, B, C, D)

    def forward(self, u: Tensor) -> Tensor:
        """u: (b, L, d_model) → (b, L, d_model), causal over L."""
        x, z = self.in_proj(u).chunk(2, dim=-1)
        return self.out_proj(self._ssm(x, z))

    # -- recurrent stepping (deployment, and the proof that the scan is causal) --

    def init_state(self, batch: int, device=None, dtype=None) -> MambaState:
        device = device or self.in_proj.weight.device
        dtype = dtype or self.in_proj.weight.dtype
        return MambaState(
            conv=torch.zeros(batch, self.d_inner, self.d_conv - 1, device=device, dtype=dtype),
            ssm=torch.zeros(batch, self.d_inner, self.d_state, device=device, dtype=dtype),
        )

    def step(self, u: Tensor, state: MambaState) -> tuple[Tensor, MambaState]:
        """One token: u (b, d_model) → y (b, d_model) and the next state."""
        x, z = self.in_proj(u).chunk(2, dim=-1)
        xc, conv_state = conv_step(self.conv1d, state.conv, x)
        xc = F.silu(xc)
        dt, B, C = torch.split(self.x_proj(xc), [self.dt_rank, self.d_state, self.d_state], dim=-1)
        dt = F.softplus(self.dt_proj(dt))
        A = -torch.exp(self.A_log.float())
        h = torch.exp(dt.unsqueeze(-1) * A) * state.ssm + (dt * xc).unsqueeze(-1) * B.unsqueeze(1)
        y = (h * C.unsqueeze(1)).sum(-1) + xc * self.D
        y = self.out_proj(y * F.silu(z))
        return y, MambaState(conv=conv_state, ssm=h)


class BiMamba(Mamba):
    """Bidirectional Mamba: a second scan over the reversed sequence with its own conv, x_proj, dt_proj, A and D
    (Vision Mamba's ``bimamba`` v2 layout); in_proj and out_proj are shared and the two directions are summed."""

    def __init__(self, d_model: int, **kwargs) -> None:
        super().__init__(d_model, **kwargs)
        self._make_branch("_b", kwargs.get("conv_bias", True), kwargs.get("dt_min", 1e-3),
                          kwargs.get("dt_max", 0.1), kwargs.get("dt_init_floor", 1e-4))

    def forward(self, u: Tensor) -> Tensor:
        x, z = self.in_proj(u).chunk(2, dim=-1)
        y_fwd = self._ssm(x, z)
        y_bwd = self._ssm(x.flip(1), z.flip(1), suffix="_b").flip(1)
        return self.out_proj(y_fwd + y_bwd)

    def step(self, u, state):  # pragma: no cover - a bidirectional mixer has no causal recurrence
        raise NotImplementedError("a bidirectional mixer sees the future and cannot run token by token")


# ----------------------------------------------------------------------------------------------
# Mamba-2


class GatedRMSNorm(nn.Module):
    """RMSNorm with a SiLU gate (mamba_ssm ``RMSNormGated``, one group)."""

    def __init__(self, d: int, eps: float = 1e-5, norm_before_gate: bool = False) -> None:
        super().__init__()
        self.eps, self.norm_before_gate = eps, norm_before_gate
        self.weight = nn.Parameter(torch.ones(d))

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        if not self.norm_before_gate:
            x = x * F.silu(z)
        x = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight
        return x * F.silu(z) if self.norm_before_gate else x


@dataclass
class Mamba2State:
    conv: Tensor  # (b, conv_dim, d_conv - 1)
    ssm: Tensor  # (b, h, p, n)


class Mamba2(nn.Module):
    """Mamba-2 mixer with ``mamba_ssm.modules.mamba2.Mamba2``'s parameters (headdim 32 as Mamba Policy, d_state 128)."""

    _depthwise = staticmethod(depthwise_conv)

    def __init__(
        self, d_model: int, d_state: int = 128, d_conv: int = 4, expand: int = 2, headdim: int = 32,
        ngroups: int = 1, A_init_range: tuple[float, float] = (1.0, 16.0), dt_min: float = 1e-3,
        dt_max: float = 0.1, dt_init_floor: float = 1e-4, conv_bias: bool = True, bias: bool = False,
    ) -> None:
        super().__init__()
        self.d_model, self.d_state, self.d_conv, self.headdim, self.ngroups = d_model, d_state, d_conv, headdim, ngroups
        self.d_inner = int(expand * d_model)
        if self.d_inner % headdim:
            raise ValueError(f"Mamba2: d_inner {self.d_inner} is not divisible by headdim {headdim}")
        self.nheads = self.d_inner // headdim
        conv_dim = self.d_inner + 2 * ngroups * d_state
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner + 2 * ngroups * d_state + self.nheads, bias=bias)
        self.conv1d = nn.Conv1d(conv_dim, conv_dim, d_conv, groups=conv_dim, padding=d_conv - 1, bias=conv_bias)
        self.dt_bias = nn.Parameter(torch.empty(self.nheads))
        _init_dt_bias(self.dt_bias, dt_min, dt_max, dt_init_floor)
        self.A_log = nn.Parameter(torch.log(torch.empty(self.nheads).uniform_(*A_init_range)))
        self.D = nn.Parameter(torch.ones(self.nheads))
        self.norm = GatedRMSNorm(self.d_inner, eps=1e-5, norm_before_gate=False)
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=bias)

    def _split(self, zxbcdt: Tensor):
        gn = self.ngroups * self.d_state
        return torch.split(zxbcdt, [self.d_inner, self.d_inner + 2 * gn, self.nheads], dim=-1)

    def _finish(self, xBC: Tensor, dt: Tensor):
        gn = self.ngroups * self.d_state
        x, B, C = torch.split(xBC, [self.d_inner, gn, gn], dim=-1)
        lead = x.shape[:-1]
        x = x.reshape(*lead, self.nheads, self.headdim)
        B = B.reshape(*lead, self.ngroups, self.d_state)
        C = C.reshape(*lead, self.ngroups, self.d_state)
        return x, B, C, F.softplus(dt + self.dt_bias), -torch.exp(self.A_log.float())

    def forward(self, u: Tensor) -> Tensor:
        b, L, _ = u.shape
        z, xBC, dt = self._split(self.in_proj(u))
        xBC = F.silu(self._depthwise(xBC, self.conv1d))
        x, B, C, dt, A = self._finish(xBC, dt)
        y = ssd_scan(x, dt, A, B, C) + x * self.D[:, None]
        return self.out_proj(self.norm(y.reshape(b, L, self.d_inner), z))

    def init_state(self, batch: int, device=None, dtype=None) -> Mamba2State:
        device = device or self.in_proj.weight.device
        dtype = dtype or self.in_proj.weight.dtype
        return Mamba2State(
            conv=torch.zeros(batch, self.conv1d.in_channels, self.d_conv - 1, device=device, dtype=dtype),
            ssm=torch.zeros(batch, self.nheads, self.headdim, self.d_state, device=device, dtype=dtype),
        )

    def step(self, u: Tensor, state: Mamba2State) -> tuple[Tensor, Mamba2State]:
        z, xBC, dt = self._split(self.in_proj(u))
        xBC, conv_state = conv_step(self.conv1d, state.conv, xBC)
        x, B, C, dt, A = self._finish(F.silu(xBC), dt)  # x (b,h,p); B,C (b,g,n); dt (b,h)
        rep = self.nheads // self.ngroups
        B = B.repeat_interleave(rep, dim=1)
        C = C.repeat_interleave(rep, dim=1)
        h = torch.exp(dt * A)[..., None, None] * state.ssm + (dt[..., None] * x).unsqueeze(-1) * B.unsqueeze(2)
        y = (h * C.unsqueeze(2)).sum(-1) + x * self.D[:, None]
        y = self.out_proj(self.norm(y.reshape(u.shape[0], self.d_inner), z))
        return y, Mamba2State(conv=conv_state, ssm=h)


# ----------------------------------------------------------------------------------------------
# Hydra


class Hydra(nn.Module):
    """Hydra: a bidirectional quasiseparable mixer (docs/reference.md §2.5; goombalab/hydra's parameters).

    Two SSD scans (forward, and over the reversed sequence) are each shifted by one step so they cover
    s < t and s > t, and a learned diagonal covers s = t.
    """

    _depthwise = staticmethod(depthwise_conv)

    def __init__(
        self, d_model: int, d_state: int = 64, d_conv: int = 7, expand: int = 2, headdim: int = 64,
        ngroups: int = 1, dt_min: float = 1e-3, dt_max: float = 0.1, dt_init_floor: float = 1e-4,
        conv_bias: bool = True, bias: bool = False,
    ) -> None:
        super().__init__()
        self.d_model, self.d_state, self.headdim, self.ngroups = d_model, d_state, headdim, ngroups
        self.d_inner = int(expand * d_model)
        if self.d_inner % headdim:
            raise ValueError(f"Hydra: d_inner {self.d_inner} is not divisible by headdim {headdim}")
        self.nheads = self.d_inner // headdim
        conv_dim = self.d_inner + 4 * ngroups * d_state
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner + 4 * ngroups * d_state + 2 * self.nheads, bias=bias)
        self.conv1d = nn.Conv1d(conv_dim, conv_dim, d_conv, groups=conv_dim, padding=d_conv // 2, bias=conv_bias)
        self.dt_bias = nn.Parameter(torch.empty(self.nheads))
        _init_dt_bias(self.dt_bias, dt_min, dt_max, dt_init_floor)
        self.A_log = nn.Parameter(torch.zeros(self.nheads))
        self.D = nn.Parameter(torch.ones(self.nheads))
        self.fc_D = nn.Linear(self.d_inner, self.nheads, bias=False)
        self.norm = GatedRMSNorm(self.d_inner, eps=1e-5, norm_before_gate=True)
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=bias)

    def forward(self, u: Tensor) -> Tensor:
        b, L, _ = u.shape
        gn, H, P = self.ngroups * self.d_state, self.nheads, self.headdim
        z, xBC, dt = torch.split(self.in_proj(u), [self.d_inner, self.d_inner + 4 * gn, 2 * H], dim=-1)
        dt = torch.cat([dt[..., :H], dt[..., H:].flip(1)], dim=0)  # (2b, L, H)
        dt = F.softplus(dt + self.dt_bias)
        xBC = F.silu(self._depthwise(xBC, self.conv1d))
        x, BC = torch.split(xBC, [self.d_inner, 4 * gn], dim=-1)
        x_og = x
        x = torch.cat([x, x.flip(1)], dim=0).reshape(2 * b, L, H, P)
        BC = torch.cat([BC[..., : 2 * gn], BC[..., 2 * gn:].flip(1)], dim=0)
        B, C = BC.reshape(2 * b, L, 2, self.ngroups, self.d_state).unbind(2)
        y = ssd_scan(x, dt, -torch.exp(self.A_log.float()), B, C)  # (2b, L, H, P)
        y = F.pad(y[:, :-1], (0, 0, 0, 0, 1, 0))  # shift by one step: position t sees only s < t
        y_fw, y_bw = y[:b], y[b:].flip(1)
        diag = x_og.reshape(b, L, H, P) * (self.fc_D(x_og) + self.D).unsqueeze(-1)
        y = (y_fw + y_bw + diag).reshape(b, L, self.d_inner)
        return self.out_proj(self.norm(y, z))


MIXERS: dict[str, type[nn.Module]] = {"mamba1": Mamba, "mamba2": Mamba2, "bimamba": BiMamba, "hydra": Hydra}


def build_mixer(kind: str, d_model: int, **kwargs) -> nn.Module:
    """Mixer by name: one of ``mamba1``, ``mamba2``, ``bimamba``, ``hydra``."""
    try:
        cls = MIXERS[kind]
    except KeyError:
        raise ValueError(f"unknown mixer {kind!r}; choose one of {sorted(MIXERS)}") from None
    return cls(d_model, **kwargs)
