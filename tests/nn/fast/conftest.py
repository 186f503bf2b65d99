import contextlib

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from mamba_policy.nn.fast import plain_paths, use_fast_paths


def _run(module, inputs, grad, ctx):
    with ctx, torch.set_grad_enabled(grad):
        xs = [x.detach().requires_grad_(grad and x.is_floating_point()) for x in inputs]
        y = module(*xs)
        if not grad:
            return y, []
        g = torch.Generator().manual_seed(7)
        gy = torch.randn(y.shape, generator=g, dtype=y.dtype)
        wrt = [*(x for x in xs if x.requires_grad), *(p for p in module.parameters() if p.requires_grad)]
        return y.detach(), [torch.zeros_like(w) if d is None else d
                            for w, d in zip(wrt, torch.autograd.grad(y, wrt, gy, allow_unused=True))]


@pytest.fixture
def compare():
    """``compare(module, *inputs, grad=..., skip=())``: the module's output and, with ``grad``, its
    gradients (inputs, then parameters) with every fast path on but ``skip`` against the plain
    computation; returns the fast output."""

    def run(module, *inputs, grad, skip=(), rtol=1e-5, atol=1e-6, grad_rtol=1e-5, grad_atol=1e-5):
        use_fast_paths(module, skip=skip)
        want, want_g = _run(module, inputs, grad, plain_paths(module))
        got, got_g = _run(module, inputs, grad, contextlib.nullcontext())
        torch.testing.assert_close(got, want, rtol=rtol, atol=atol)
        assert len(got_g) == len(want_g)
        for i, (a, b) in enumerate(zip(got_g, want_g)):  # atol relative to the gradient's scale
            torch.testing.assert_close(a, b, rtol=grad_rtol, atol=grad_atol * max(1.0, b.abs().max().item()),
                                       msg=lambda m: f"gradient {i}: {m}")
        return got
    return run


class _Ops(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.calls.append((func.overloadpacket.__name__, args))
        return func(*args, **(kwargs or {}))


@pytest.fixture
def aten_calls():
    """``aten_calls(fn)``: the (aten op name, args) of every op ``fn()`` dispatches."""

    def record(fn):
        with _Ops() as ops:
            fn()
        return ops.calls
    return record
