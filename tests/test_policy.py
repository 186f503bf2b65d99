import json

import numpy as np
import pytest
import torch

from mamba_policy.config import load_policy_config
from mamba_policy.normalizer import LinearNormalizer
from mamba_policy.policy import DiffusionPolicy

TINY = ["down_dims=[16,32,64]", "diffusion_step_embed_dim=32", "encoder_output_dim=16", "state_mlp=[16,16]"]


def make_batch(B=8, T=4, P=32, Ds=9, Da=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "point_cloud": torch.randn(B, T, P, 3, generator=g),
        "agent_pos": torch.randn(B, T, Ds, generator=g),
        "action": torch.rand(B, T, Da, generator=g) * 2 - 0.5,
    }


def make_policy(preset="mamba_policy_small", overrides=(), batch=None):
    cfg = load_policy_config(preset, [*TINY, *overrides], task="metaworld/assembly")
    policy = DiffusionPolicy(cfg)
    batch = batch or make_batch()
    policy.normalizer.fit({k: v.reshape(-1, v.shape[-1]) for k, v in batch.items()})
    return policy


@pytest.mark.parametrize("preset,extra", [
    ("mamba_policy", []), ("mamba_policy_released", []), ("mamba_policy_v2", ["block.mixer_kwargs.headdim=16"]),
    ("mamba_policy_bi", []), ("mamba_policy_hydra", ["block.mixer_kwargs.headdim=16", "block.mixer_kwargs.d_state=16"]),
    ("mamba_policy_film_only", []), ("dp3", []), ("simple_dp3", []),
])
def test_every_preset_family_overfits_one_batch(preset, extra):
    torch.manual_seed(0)
    batch = make_batch()
    policy = make_policy(preset, extra, batch)
    g = torch.Generator().manual_seed(5)
    noise = torch.randn(8, 4, 4, generator=g)
    t = torch.randint(0, 100, (8,), generator=g)

    def eval_loss():
        policy.eval()
        with torch.no_grad():
            return policy.compute_loss(batch, noise=noise, timesteps=t).item()

    before = eval_loss()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    policy.train()
    for _ in range(100):
        policy.train()
        loss = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = eval_loss()
    assert after < before / 10, (before, after)


def test_save_load_round_trip_gives_identical_actions(tmp_path):
    policy = make_policy("mamba_policy").eval()
    obs = {k: v[:2, :2] for k, v in make_batch().items() if k != "action"}
    noise = torch.randn(2, 4, 4)
    a = policy.predict_action_chunk(obs, noise=noise)
    path = policy.save_pretrained(tmp_path / "ckpt")
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors", "normalizer.safetensors"]
    loaded = DiffusionPolicy.from_pretrained(path).eval()
    assert torch.equal(loaded.predict_action_chunk(obs, noise=noise), a)
    assert json.loads((path / "config.json").read_text())["policy"]["down_dims"] == [16, 32, 64]
    # saving again over an existing checkpoint replaces it whole
    policy.save_pretrained(path)
    assert not list(tmp_path.glob(".ckpt*"))


def test_loading_rejects_broken_checkpoints(tmp_path):
    path = make_policy().save_pretrained(tmp_path / "ckpt")
    (path / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="cannot read safetensors"):
        DiffusionPolicy.from_pretrained(path)
    (path / "normalizer.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="normalizer.safetensors is missing"):
        DiffusionPolicy.from_pretrained(path)


def test_action_chunk_starts_at_the_current_step():
    policy = make_policy().eval()
    obs = {k: v[:1, :2] for k, v in make_batch().items() if k != "action"}
    noise = torch.randn(1, 4, 4)
    traj = policy.predict_trajectory(obs, noise=noise)
    chunk = policy.predict_action_chunk(obs, noise=noise)
    assert chunk.shape == (1, 3, 4)
    torch.testing.assert_close(chunk, traj[:, 1:4])


def test_select_action_queues_a_chunk_and_reset_clears_it():
    policy = make_policy().eval()
    pc, pos = torch.randn(64, 3), torch.randn(9)
    calls = []
    original = policy.predict_action_chunk
    policy.predict_action_chunk = lambda obs, **kw: calls.append(obs) or original(obs, **kw)
    actions = [policy.select_action({"point_cloud": pc, "agent_pos": pos}) for _ in range(4)]
    assert [a.shape for a in actions] == [(4,)] * 4
    assert len(calls) == 2  # three actions per chunk, so a second prediction at step 4
    # the first call's history repeats the first observation
    torch.testing.assert_close(calls[0]["agent_pos"][0, 0], calls[0]["agent_pos"][0, 1])
    policy.reset()
    policy.select_action({"point_cloud": pc, "agent_pos": pos})
    assert len(calls) == 3


@pytest.mark.parametrize("mutate,message", [
    (lambda b: b.pop("agent_pos"), "missing key"),
    (lambda b: b.__setitem__("agent_pos", b["agent_pos"][..., :5]), r"agent_pos must have shape \(8, 4, 9\)"),
    (lambda b: b.__setitem__("point_cloud", b["point_cloud"][:, :, :, :2]), "point_cloud must have shape"),
    (lambda b: b.__setitem__("action", b["action"][:, :3]), r"action must have shape \(8, 4, 4\)"),
    (lambda b: b["point_cloud"].__setitem__((0, 0, 0, 0), float("nan")), "point_cloud contains NaN"),
    (lambda b: b["action"].__setitem__((0, 0, 0), float("inf")), "action contains NaN or inf"),
    (lambda b: b.__setitem__("agent_pos", b["agent_pos"].long()), "floating-point"),
    (lambda b: b.pop("action"), "missing key 'action'"),
])
def test_bad_training_input_is_a_clear_error(mutate, message):
    policy = make_policy()
    batch = make_batch()
    mutate(batch)
    with pytest.raises(ValueError, match=message):
        policy.compute_loss(batch)


def test_prediction_needs_exactly_the_observation_steps():
    policy = make_policy().eval()
    obs = {k: v[:, :3] for k, v in make_batch().items() if k != "action"}
    with pytest.raises(ValueError, match=r"\(B, 2, P, 3\+\)"):
        policy.predict_action_chunk(obs)


def test_normalizer_limits_and_constant_dimensions():
    x = np.stack([np.linspace(-3, 5, 50), np.full(50, 0.7)], -1)
    norm = LinearNormalizer().fit({"action": x})
    y = norm.normalize("action", torch.as_tensor(x, dtype=torch.float32))
    assert y[:, 0].min().item() == pytest.approx(-1) and y[:, 0].max().item() == pytest.approx(1)
    assert torch.allclose(y[:, 1], torch.zeros(50), atol=1e-6)  # constant dimension maps to 0
    torch.testing.assert_close(norm.unnormalize("action", y), torch.as_tensor(x, dtype=torch.float32))
    with pytest.raises(ValueError, match="NaN"):
        LinearNormalizer().fit({"action": np.array([[np.nan]])})


def test_released_ddim_update_differs_from_the_correct_one():
    policy = make_policy().eval()
    released = make_policy(overrides=["ddim_released_bug=true"]).eval()
    released.load_state_dict(policy.state_dict())
    obs = {k: v[:2, :2] for k, v in make_batch().items() if k != "action"}
    noise = torch.randn(2, 4, 4)
    a, b = policy.predict_trajectory(obs, noise=noise), released.predict_trajectory(obs, noise=noise)
    assert (a - b).abs().max() > 1e-4


def test_correct_ddim_with_x0_prediction_recovers_a_perfect_denoiser():
    """If the network returned the true x0, correct DDIM lands on x0 exactly; the 0.11.1 update does too
    only at the last step (ᾱ_prev = 1), but its intermediate states differ — so check the correct one."""
    policy = make_policy().eval()
    target = torch.rand(1, 4, 4) * 1.6 - 0.8
    x = torch.randn(1, 4, 4)
    for t in policy.noise_scheduler.timesteps.tolist():
        x = policy._ddim_step(target, t, x)
    torch.testing.assert_close(x, target)


def test_epsilon_prediction_trains_on_noise():
    policy = make_policy(overrides=["prediction_type=epsilon"])
    loss = policy.compute_loss(make_batch())
    assert torch.isfinite(loss) and loss.item() > 0.1  # untrained ε-prediction is far from zero


@pytest.mark.parametrize("preset", ["mamba_policy", "mamba_policy_released", "dp3", "mamba_policy_hydra"])
def test_fast_sampler_gives_the_eager_actions(preset):
    extra = ["block.mixer_kwargs.headdim=16", "block.mixer_kwargs.d_state=16"] if preset.endswith("hydra") else []
    policy = make_policy(preset, extra).eval()
    obs = {k: v[:3, :2] for k, v in make_batch().items() if k != "action"}
    noise = torch.randn(3, 4, 4)
    eager = policy.predict_action_chunk(obs, noise=noise)
    fast = policy.fast_inference().predict_action_chunk(obs, noise=noise)
    torch.testing.assert_close(fast, eager, atol=1e-4, rtol=0)


def _exported_sampler(runtime: str):
    if runtime == "onnxruntime":
        pytest.importorskip("onnxruntime")
        from mamba_policy.deploy.onnx_sampler import OnnxSampler

        return OnnxSampler
    pytest.importorskip("openvino")
    from mamba_policy.deploy.openvino_sampler import OpenVinoSampler

    return OpenVinoSampler


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("preset", ["mamba_policy", "dp3"])
def test_exported_step_samplers_give_the_eager_actions(preset, runtime, tmp_path):
    policy = make_policy(preset).eval()
    sampler = _exported_sampler(runtime)(policy, threads=1, cache_dir=tmp_path)
    for batch in (1, 3):  # one exported graph per batch size
        obs = {k: v[:batch, :2] for k, v in make_batch().items() if k != "action"}
        noise = torch.randn(batch, 4, 4)
        eager = policy.predict_action_chunk(obs, noise=noise)
        torch.testing.assert_close(sampler.predict_action_chunk(obs, noise=noise), eager, atol=1e-4, rtol=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step_b1.onnx", "step_b3.onnx"]
    with pytest.raises(ValueError, match="noise must have shape"):
        sampler.predict_action_chunk(obs, noise=torch.randn(batch, 5, 4))


@pytest.mark.parametrize("overrides", [
    [], ["clip_sample=false"], ["prediction_type=epsilon"], ["prediction_type=epsilon", "clip_sample=false"],
    ["ddim_released_bug=true"],
])
def test_fast_ddim_update_is_the_schedulers_step(overrides):
    from mamba_policy.policy import FastSampler

    policy = make_policy(overrides=overrides)
    sampler = FastSampler(policy)
    assert sampler.alphas is not None
    g = torch.Generator().manual_seed(0)
    for i, t in enumerate(sampler.timesteps):
        x, out = torch.randn(2, 4, 4, generator=g), torch.randn(2, 4, 4, generator=g) * 1.5  # some beyond the clip
        torch.testing.assert_close(sampler.ddim_update(out, i, x), policy._ddim_step(out, t, x), atol=1e-5, rtol=1e-5)


def test_int8_weights_change_actions_a_little(tmp_path):
    """int8 weights (OpenVINO + NNCF): the actions move off fp32's — so the weights really are quantized —
    but by a small fraction of the action range [-1, 1]."""
    pytest.importorskip("nncf")
    policy = make_policy("mamba_policy").eval()
    sampler = policy.compile_for_inference("openvino", threads=1, precision="int8")
    obs = {k: v[:2, :2] for k, v in make_batch().items() if k != "action"}
    noise = torch.randn(2, 4, 4)
    err = (sampler.predict_action_chunk(obs, noise=noise) - policy.predict_action_chunk(obs, noise=noise)).abs().max()
    assert 1e-5 < err < 0.05


@pytest.mark.parametrize("backend, precision, message", [
    ("torch", "int8", "needs the openvino backend"), ("onnx", "int8", "needs the openvino backend"),
    ("openvino", "fp16", "unknown precision"),
])
def test_reduced_precision_is_refused_where_it_does_not_exist(backend, precision, message):
    with pytest.raises(ValueError, match=message):
        make_policy().compile_for_inference(backend, precision=precision)
