"""Every family's sampler, written as the coefficients an exported policy ships (``Sampler.linear_form``),
moves the sample exactly as its ``update`` and ``noised`` do; the numpy loop of the edge runtime then
reproduces ``Sampler.run``, inpainting included."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mamba_policy.config import load_policy_config
from mamba_policy.edge import sampling as edge_sampling
from mamba_policy.policies.diffusion.sampling import make_sampler, renoise_draws
from mamba_policy.policies.flow.policy import EulerSampler

DIFFUSION = [
    ["sampler=ddim", "timestep_spacing=leading"],
    ["sampler=ddim", "timestep_spacing=trailing"],
    ["sampler=ddim", "timestep_spacing=trailing", "num_inference_steps=1"],
    ["sampler=ddim", "ddim_released_bug=true"],
    ["sampler=ddim", "prediction_type=epsilon"],
    ["sampler=ddim", "prediction_type=epsilon", "clip_sample=false", "timestep_spacing=trailing"],
    ["sampler=ddim", "clip_sample=false"],
    ["sampler=lcm", "num_inference_steps=1"],
    ["sampler=lcm", "num_inference_steps=4"],
    ["sampler=lcm", "num_inference_steps=4", "prediction_type=epsilon"],
]
FLOW = [["num_inference_steps=1"], ["num_inference_steps=3"], ["num_inference_steps=3", "prediction_type=velocity"],
        ["num_inference_steps=2", "clip_sample=false"]]


def samplers():
    for o in DIFFUSION:
        yield "diffusion " + " ".join(o), make_sampler(load_policy_config("mamba_policy", o, task="metaworld/assembly"))
    for o in FLOW:
        yield "flow " + " ".join(o), EulerSampler(load_policy_config("mamba_policy_flow", o, task="metaworld/assembly"))


CASES = list(samplers())


@pytest.mark.parametrize("name,sampler", CASES, ids=[c[0] for c in CASES])
def test_the_linear_form_is_the_update(name, sampler):
    form = sampler.linear_form().to_dict()
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(3, 8, 4, generator=g)
    state = sampler.prepare(noise)
    draws = renoise_draws(noise, len(sampler.timesteps)).numpy() if form["renoise"] else None
    if form["renoise"]:
        assert np.array_equal(draws, state.numpy())
    assert form["timesteps"] == [float(t) for t in sampler.timesteps]
    x = noise
    for i, step in enumerate(form["steps"]):
        out = 1.5 * torch.randn(3, 8, 4, generator=g)  # outside ±1 too, so the clips matter
        want = sampler.update(out, i, x, state)
        got = edge_sampling.apply_step(step, out.numpy(), x.numpy(), draws[i] if step["w"] else None)
        if form["final_clip"] is not None and i == len(form["steps"]) - 1:
            got = np.clip(got, -form["final_clip"], form["final_clip"])
        np.testing.assert_allclose(got, want.numpy(), atol=2e-5, rtol=1e-5, err_msg=f"step {i}")
        x0 = torch.randn(3, 8, 4, generator=g)
        noised = step["known_a"] * x0.numpy() + step["known_b"] * noise.numpy()
        np.testing.assert_allclose(noised, sampler.noised(x0, noise, i).numpy(), atol=1e-6)
        x = want


@pytest.mark.parametrize("name,sampler", CASES, ids=[c[0] for c in CASES])
def test_the_numpy_loop_is_the_loop(name, sampler):
    """A fixed nonlinear 'denoiser' of (x, i) through both loops, with and without inpainting."""
    form = sampler.linear_form().to_dict()
    weights = torch.randn(len(sampler.timesteps), 4, 4, generator=torch.Generator().manual_seed(1))

    def denoise(x, i):
        return torch.tanh(x @ weights[i]) * 1.3

    noise = torch.randn(2, 8, 4, generator=torch.Generator().manual_seed(2))
    known = torch.rand(2, 8, 4) * 2 - 1
    mask = torch.zeros(2, 8, dtype=torch.bool)
    mask[:, :3] = True
    for k, m in ((None, None), (known, mask)):
        want = sampler.run(denoise, noise, k, m).numpy()
        renoise = renoise_draws(noise, len(sampler.timesteps)).numpy() if form["renoise"] else None
        got = edge_sampling.run(form, lambda x, i: denoise(torch.from_numpy(x), i).numpy(), noise.numpy(),
                                None if k is None else k.numpy(), None if m is None else m.numpy(), renoise)
        np.testing.assert_allclose(got, want, atol=5e-5, rtol=1e-5)


def test_numpy_renoising_is_a_function_of_the_noise():
    noise = np.random.default_rng(0).standard_normal((2, 8, 4)).astype(np.float32)
    a, b = edge_sampling.renoise_draws(noise, 4), edge_sampling.renoise_draws(noise.copy(), 4)
    assert a.shape == (3, 2, 8, 4) and np.array_equal(a, b)
    assert not np.array_equal(a[:, 0], a[:, 1])  # each sample its own draws
    assert abs(float(a.std()) - 1) < 0.2


def test_a_sampler_without_a_closed_form_says_so():
    sampler = make_sampler(load_policy_config("mamba_policy", [], task="metaworld/assembly"))
    sampler.table = None  # the diffusers fallback (thresholding)
    with pytest.raises(NotImplementedError, match="ddim sampler has no linear form"):
        sampler.linear_form()
