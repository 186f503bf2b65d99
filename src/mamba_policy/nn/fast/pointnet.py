"""PointNet max-pooling over a cloud in cache-sized chunks, with a backward through the winning points only."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..encoders import PointNetXYZ, PointNetXYZRGB
from ..mixers import autocast_enabled, autocast_off
from . import fast_path


CACHE_POINTS = 4096


def max_pool_points(mlp: nn.Module, points: Tensor) -> Tensor:
    """max over points of a per-point network, (N, P, C) → (N, features), with a cheap exact backward.

    Under max-pooling only the points that win a feature channel receive that channel's gradient, and
    the network acts on each point alone, so points that win no channel add nothing to any gradient. The
    whole cloud goes through the network in cache-sized chunks without autograd; for a network of
    Linear [→ LayerNorm] [→ ReLU] groups (both PointNets) each chunk keeps only its winning points'
    activations, and a hand-written backward runs over those (a few tens of percent of the points), chunk
    by chunk, with no second forward pass. Values equal the plain ``mlp(points).amax(1)``; gradients equal
    its gradients up to float rounding, except that a tie between points sends the channel's gradient
    through one of them instead of splitting it (identical points give the weights the same gradient
    either way). Other networks run the plain computation.
    """
    N, P, C = points.shape
    # ReLU commutes with the max and passes no gradient where it clips, so a trailing ReLU is applied once
    # to the pooled (N, F) values, and the winners are those of its input
    relu_last = isinstance(mlp, nn.Sequential) and len(mlp) > 1 and isinstance(mlp[-1], nn.ReLU)
    body = mlp[:-1] if relu_last else mlp
    # a few thousand points at a time keep each layer's activations in cache: ~2× faster than one pass;
    # 2-D rows, so no layer copies a 3-D view
    flat = points.reshape(N * P, C)
    rows = max(1, CACHE_POINTS // P) * P
    params = list(body.parameters())
    if not torch.is_grad_enabled() or not (points.requires_grad or any(p.requires_grad for p in params)):
        pooled = torch.cat([_pool(body, c, P) for c in flat.split(rows)])
    else:
        groups = _linear_groups(body)
        if groups is None:
            pooled = body(points).amax(dim=1)
        else:
            spec = [(ln.eps if ln is not None else None, relu) for _, ln, relu in groups]
            tensors = [t for lin, ln, _ in groups for t in (lin.weight, lin.bias, *((ln.weight, ln.bias) if ln is not None else ()))]
            pooled = _WinnersMaxPool.apply(flat, P, rows, spec, *tensors)
    return torch.relu(pooled) if relu_last else pooled


def _pool(body: nn.Module, rows: Tensor, P: int) -> Tensor:
    out = body(rows)
    return out.view(-1, P, out.shape[-1]).amax(dim=1)


def _linear_groups(body: nn.Module) -> list[tuple[nn.Linear, nn.LayerNorm | None, bool]] | None:
    """``body`` as (Linear, LayerNorm or None, ReLU after?) groups, or None if it is anything else (or a
    LayerNorm without the elementwise affine the backward below assumes)."""
    mods = list(body) if isinstance(body, nn.Sequential) else [body]
    groups, i = [], 0
    while i < len(mods):
        lin = mods[i]
        if not isinstance(lin, nn.Linear) or lin.bias is None:
            return None
        ln = mods[i + 1] if i + 1 < len(mods) and isinstance(mods[i + 1], nn.LayerNorm) else None
        if ln is not None and (ln.weight is None or ln.bias is None or len(ln.normalized_shape) != 1):
            return None
        j = i + 1 + (ln is not None)
        relu = j < len(mods) and isinstance(mods[j], nn.ReLU)
        groups.append((lin, ln, relu))
        i = j + relu
    return groups


def _per_layer(spec: list, flat, with_norm: int, without: int) -> list[tuple]:
    """Split a flat sequence into per-layer tuples: ``with_norm`` entries for a layer with a LayerNorm,
    else ``without``."""
    out, k = [], 0
    for eps, _ in spec:
        n = with_norm if eps is not None else without
        out.append(tuple(flat[k:k + n]))
        k += n
    return out


def _forward_chunks(flat: Tensor, P: int, rows: int, spec: list, layers: list):
    """The pooled values of each chunk of ``rows`` points, and per chunk the kept rows, each winner's row
    among them, and the kept rows' activations (per layer: input[, LayerNorm input, mean, rstd]). The
    linear layers compute in ``layers``' weight dtype (bf16 under autocast), the LayerNorms in fp32."""
    pooled, chunks = [], []
    dtype = layers[0][0].dtype
    for start in range(0, flat.shape[0], rows):
        a, acts = flat[start:start + rows], []
        for (eps, relu), w in zip(spec, layers):
            a = a.to(dtype)
            h = F.linear(a, w[0], w[1])
            if eps is None:
                acts.append((a,))
            else:  # the backward needs the LayerNorm's input and statistics
                z = h.float()
                h, mean, rstd = torch.native_layer_norm(z, (z.shape[-1],), w[2], w[3], eps)
                acts.append((a, z, mean, rstd))
            a = torch.relu_(h) if relu else h
        best, winner = a.view(-1, P, a.shape[-1]).max(dim=1)  # (n, F): each channel's value and point
        n = best.shape[0]
        chosen = torch.zeros(n, P, dtype=torch.bool, device=a.device).scatter_(1, winner, True).view(-1)
        idx = chosen.nonzero().squeeze(1)
        row = (chosen.cumsum(0) - 1).view(n, P).gather(1, winner)  # each winner's row among the kept
        chunks.append((idx + start, row, [tuple(t.index_select(0, idx) for t in act) for act in acts]))
        pooled.append(best)
    return pooled, chunks


class _WinnersMaxPool(torch.autograd.Function):
    """max over points of a Linear [→ LayerNorm] [→ ReLU] chain (``spec``: per layer the LayerNorm's eps
    or None, and whether a ReLU follows), in chunks of ``rows`` points. Each chunk keeps the activations
    of its winning points only, and the backward runs chunk by chunk over those, so its tensors stay in
    cache too."""

    @staticmethod
    def forward(ctx, flat: Tensor, P: int, rows: int, spec: list, *params: Tensor) -> Tensor:
        layers = _per_layer(spec, params, 4, 2)  # weight, bias[, LayerNorm weight, bias]
        # under bf16 autocast the linear layers run in bf16 on bf16 copies of their weights (made once
        # here, kept for the backward), the LayerNorms and every gradient of a parameter in fp32
        device = flat.device.type
        dtype = torch.get_autocast_dtype(device) if autocast_enabled(device) else params[0].dtype
        cast = [(w[0].to(dtype), w[1].to(dtype), *w[2:]) for w in layers]
        with autocast_off(device):
            pooled, chunks = _forward_chunks(flat, P, rows, spec, cast)
        ctx.spec, ctx.chunks, ctx.n_rows, ctx.input_dtype = spec, chunks, flat.shape[0], flat.dtype
        ctx.cast = cast
        ctx.save_for_backward(*params)
        return torch.cat(pooled)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        spec, params = ctx.spec, ctx.saved_tensors
        chunks = ctx.__dict__.pop("chunks", None)  # freed here, not when the graph goes (the next step)
        if chunks is None:
            raise RuntimeError("the point encoder's backward ran twice (retain_graph=True); its saved "
                               "activations are freed after the first")
        layers = ctx.__dict__.pop("cast")  # the weights the forward multiplied with
        dtype = layers[0][0].dtype
        grads = [torch.zeros_like(p) for p in params]
        grad_layers = _per_layer(spec, grads, 4, 2)
        grad_input = (grad.new_zeros(ctx.n_rows, params[0].shape[1], dtype=ctx.input_dtype)
                      if ctx.needs_input_grad[0] else None)
        n0 = 0
        for kept, row, acts in chunks:
            n, feats = row.shape
            # the pooled gradient lands on each channel's winning row (one (row, channel) per cloud and channel)
            g = grad.new_zeros(len(kept), feats)
            g.view(-1).index_copy_(0, (row * feats + torch.arange(feats, device=row.device)).view(-1),
                                   grad[n0:n0 + n].reshape(-1))
            n0 += n
            for i in range(len(spec) - 1, -1, -1):
                (eps, _), w, gw, act = spec[i], layers[i], grad_layers[i], acts[i]
                a_in = act[0]
                if eps is not None:
                    z, mean, rstd = act[1:]
                    g, g_gamma, g_beta = torch.ops.aten.native_layer_norm_backward(
                        g.float(), z, [z.shape[-1]], mean, rstd, w[2], w[3], [True, True, True])
                    gw[2].add_(g_gamma), gw[3].add_(g_beta)
                g = g.to(dtype)
                if gw[0].dtype == dtype:
                    gw[0].addmm_(g.t(), a_in)
                else:  # a bf16 product, summed over the chunks in fp32
                    gw[0].add_(g.t() @ a_in)
                gw[1].add_(g.sum(dim=0, dtype=gw[1].dtype))
                if i > 0:
                    g = g @ w[0]
                    if spec[i - 1][1]:  # back through the previous layer's ReLU, whose output is a_in
                        g = torch.ops.aten.threshold_backward(g, a_in, 0)
                elif grad_input is not None:
                    grad_input.index_copy_(0, kept, (g @ w[0]).to(grad_input.dtype))
        return (grad_input, None, None, None, *grads)


class _FastPool:
    def forward(self, points: Tensor) -> Tensor:
        return self.final_projection(max_pool_points(self.mlp, points))


@fast_path(PointNetXYZ, "pointnet_pool")
class FastPointNetXYZ(_FastPool, PointNetXYZ):
    pass


@fast_path(PointNetXYZRGB, "pointnet_pool")
class FastPointNetXYZRGB(_FastPool, PointNetXYZRGB):
    pass
