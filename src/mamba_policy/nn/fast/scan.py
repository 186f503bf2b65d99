"""Mamba-1's selective scan at the UNet's lengths: closed forms for one and two steps from a zero state,
and hand-written backwards for training. Each equals :func:`nn.mixers.selective_scan` up to float
rounding and is checked against autograd by gradcheck (tests/nn/test_fast_scan.py).
"""

from __future__ import annotations

from collections.abc import Collection

import torch
from torch import Tensor

from .. import mixers
from .common import needs_grad


def selective_scan(
    x: Tensor, dt: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor | None = None,
    state: Tensor | None = None, return_state: bool = False, skip: Collection[str] = (),
):
    """:func:`nn.mixers.selective_scan`, with the fast paths not named in ``skip`` (``scan_one_step``,
    ``scan_two_step``, ``scan_backward``) where they apply: from a zero state, final state not asked."""
    L = x.shape[1]
    if state is not None or return_state:
        return mixers.selective_scan(x, dt, A, B, C, D, state, return_state)
    dtx = dt * x
    if L == 1 and "scan_one_step" not in skip:
        # one step from a zero state: h = dt·x⊗B, so y = dt·x·(B·C) without building h
        y = dtx * (B * C).sum(-1, keepdim=True)
    elif L == 2 and "scan_two_step" not in skip:
        # two steps from a zero state in closed form: one (b, c, n) decay tensor instead of four states
        y = _TwoStepScan.apply(dtx, dt, A, B, C) if needs_grad(dtx, dt, A, B, C) else _two_steps(dtx, dt, A, B, C)[0]
    elif "scan_backward" not in skip and needs_grad(dtx, dt, A, B, C):
        y = _ZeroStateScan.apply(dtx, dt, A, B, C)  # training: the same loop with a hand-written backward
    else:
        return mixers.selective_scan(x, dt, A, B, C, D)
    return y + x * D if D is not None else y


def _two_steps(u: Tensor, dt: Tensor, A: Tensor, B: Tensor, C: Tensor):
    """The scan over two steps from a zero state, written out: with E = exp(dt₁·A) (b, c, n),
    y₀ = u₀·(B₀·C₀) and y₁ = u₁·(B₁·C₁) + u₀·(E @ (C₁⊙B₀)). Returns y and what the backward needs."""
    u0, u1 = u.unbind(1)
    B0, B1 = B.unbind(1)
    C0, C1 = C.unbind(1)
    s0, s1 = (B0 * C0).sum(-1, keepdim=True), (B1 * C1).sum(-1, keepdim=True)
    v = C1 * B0
    E = torch.mul(dt[:, 1].unsqueeze(-1), A).exp_()
    q = torch.bmm(E, v.unsqueeze(-1)).squeeze(-1)
    y = torch.stack([u0 * s0, torch.addcmul(u1 * s1, u0, q)], dim=1)
    return y, (E, q, s0, s1, v)


class _TwoStepScan(torch.autograd.Function):
    """:func:`_two_steps` with its backward: under half the general loop's passes over (b, c, n) tensors,
    at the UNet's length-2 level, where those tensors are largest (the widest channels with L > 1).
    Checked against autograd by gradcheck."""

    @staticmethod
    def forward(ctx, u: Tensor, dt: Tensor, A: Tensor, B: Tensor, C: Tensor) -> Tensor:
        y, saved = _two_steps(u, dt, A, B, C)
        ctx.save_for_backward(u, dt[:, 1], A, B, C, *saved)
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gy: Tensor):
        u, dt1, A, B, C, E, q, s0, s1, v = ctx.saved_tensors
        u0, u1 = u.unbind(1)
        B0, B1 = B.unbind(1)
        C0, C1 = C.unbind(1)
        g0, g1 = gy.unbind(1)
        gu = torch.stack([torch.addcmul(g0 * s0, g1, q), g1 * s1], dim=1)
        gs0, gs1 = (g0 * u0).sum(-1, keepdim=True), (g1 * u1).sum(-1, keepdim=True)
        gq = g1 * u0
        gv = torch.bmm(gq.unsqueeze(1), E).squeeze(1)  # adjoint of C₁⊙B₀
        gB = torch.stack([torch.addcmul(gs0 * C0, gv, C1), gs1 * C1], dim=1)
        gC = torch.stack([gs0 * B0, torch.addcmul(gs1 * B1, gv, B0)], dim=1)
        g_arg = (E * v.unsqueeze(1)).mul_(gq.unsqueeze(-1))  # adjoint of dt₁·A
        gdt = torch.stack([torch.zeros_like(dt1), _sum_n_times(g_arg, A)], dim=1)
        return gu, gdt, _sum_b_times(g_arg, dt1), gB, gC


def _sum_n_times(g: Tensor, A: Tensor) -> Tensor:
    """Σₙ g[b, c, n]·A[c, n] → (b, c), as a batched matmul over c: no (b, c, n) temporary."""
    return torch.bmm(g.transpose(0, 1), A.unsqueeze(-1)).squeeze(-1).t()


def _sum_b_times(g: Tensor, w: Tensor) -> Tensor:
    """Σ_b g[b, c, n]·w[b, c] → (c, n), likewise."""
    return torch.bmm(g.permute(1, 2, 0), w.t().unsqueeze(-1)).squeeze(-1)


class _ZeroStateScan(torch.autograd.Function):
    """The selective scan from a zero state, with its backward written out.

    Autograd would record ~6 ops per step and, in the backward, reduce every broadcast product over its
    broadcast dimensions; here the forward keeps each step's state h_t and decay exp(dt_t·A), and the
    backward walks the steps once in reverse with the adjoint of h. Checked against autograd by gradcheck.
    Inputs: u = dt·x and dt (b, L, c), A (c, n), B and C (b, L, n); output y (b, L, c) without the D term.
    """

    @staticmethod
    def forward(ctx, u: Tensor, dt: Tensor, A: Tensor, B: Tensor, C: Tensor) -> Tensor:
        hs, decays, ys = [], [], []
        h = None
        for t, (u_t, dt_t, b_t, c_t) in enumerate(zip(u.unbind(1), dt.unbind(1), B.unbind(1), C.unbind(1))):
            inc = u_t.unsqueeze(-1) * b_t.unsqueeze(1)  # (b, c, n)
            if h is None:
                h = inc
            else:
                decay = torch.exp(dt_t.unsqueeze(-1) * A)
                decays.append(decay)
                h = torch.addcmul(inc, decay, h)
            hs.append(h)
            ys.append(torch.bmm(h, c_t.unsqueeze(-1)).squeeze(-1))
        ctx.save_for_backward(u, dt, A, B, C, *hs, *decays)
        return torch.stack(ys, dim=1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gy: Tensor):
        u, dt, A, B, C, *saved = ctx.saved_tensors
        L = u.shape[1]
        hs, decays = saved[:L], saved[L:]
        gu, gB, gC = torch.empty_like(u), torch.empty_like(B), torch.empty_like(C)
        gdt, gA = torch.zeros_like(dt), torch.zeros_like(A)
        gh = None  # adjoint of h_t
        for t in reversed(range(L)):
            g_t = gy[:, t]
            gC[:, t] = torch.bmm(g_t.unsqueeze(1), hs[t]).squeeze(1)
            contrib = g_t.unsqueeze(-1) * C[:, t].unsqueeze(1)
            gh = contrib if gh is None else gh.add_(contrib)
            gu[:, t] = torch.bmm(gh, B[:, t].unsqueeze(-1)).squeeze(-1)
            gB[:, t] = torch.bmm(u[:, t].unsqueeze(1), gh).squeeze(1)
            if t > 0:
                gh = gh.mul_(decays[t - 1])  # gh is this loop's own tensor (contrib, then sums into it)
                g_arg = gh * hs[t - 1]  # adjoint of dt_t·A
                gdt[:, t] = _sum_n_times(g_arg, A)
                gA.add_(_sum_b_times(g_arg, dt[:, t]))
        return gu, gdt, gA, gB, gC
