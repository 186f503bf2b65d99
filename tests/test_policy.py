import json
import subprocess
import sys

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
    with pytest.raises(ValueError, match=r"\(B, 2, P, 3 or 6\)"):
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
    alphas = policy.ddim_alphas()
    for i in range(len(alphas)):
        x = policy.ddim_update(target, i, x, alphas)
    torch.testing.assert_close(x, target)


def test_epsilon_prediction_trains_on_noise():
    policy = make_policy(overrides=["prediction_type=epsilon"])
    loss = policy.compute_loss(make_batch())
    assert torch.isfinite(loss) and loss.item() > 0.1  # untrained ε-prediction is far from zero


@pytest.mark.parametrize("overrides", [
    [], ["clip_sample=false"], ["prediction_type=epsilon"], ["prediction_type=epsilon", "clip_sample=false"],
    ["ddim_released_bug=true", "prediction_type=epsilon"],
])
def test_ddim_update_is_the_schedulers_step(overrides):
    policy = make_policy(overrides=overrides)
    sched, alphas = policy.noise_scheduler, policy.ddim_alphas()
    assert alphas is not None
    g = torch.Generator().manual_seed(0)
    for i, t in enumerate(sched.timesteps.tolist()):
        x, out = torch.randn(2, 4, 4, generator=g), torch.randn(2, 4, 4, generator=g) * 1.5  # some beyond the clip
        torch.testing.assert_close(policy.ddim_update(out, i, x, alphas), sched.step(out, t, x).prev_sample,
                                   atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("clip", [True, False])
def test_released_ddim_update_is_the_0_11_1_formula(clip):
    """diffusers 0.11.1 with x0 prediction: x_prev = √ᾱ_prev·clip(x̂0) + √(1−ᾱ_prev)·x̂0."""
    policy = make_policy(overrides=["ddim_released_bug=true", f"clip_sample={str(clip).lower()}"])
    sched, alphas = policy.noise_scheduler, policy.ddim_alphas()
    stride = sched.config.num_train_timesteps // sched.num_inference_steps
    g = torch.Generator().manual_seed(0)
    for i, t in enumerate(sched.timesteps.tolist()):
        x, out = torch.randn(2, 4, 4, generator=g), torch.randn(2, 4, 4, generator=g) * 1.5
        a_prev = sched.alphas_cumprod[t - stride] if t >= stride else sched.final_alpha_cumprod
        x0 = out.clamp(-1, 1) if clip else out
        torch.testing.assert_close(policy.ddim_update(out, i, x, alphas), a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * out,
                                   atol=1e-5, rtol=1e-5)


def test_ddim_falls_back_to_the_scheduler_where_the_closed_form_does_not_apply():
    from diffusers import DDIMScheduler

    policy = make_policy().eval()
    sched = DDIMScheduler.from_config(policy.noise_scheduler.config, thresholding=True)
    sched.set_timesteps(policy.config.num_inference_steps)
    policy.noise_scheduler = sched
    assert policy.ddim_alphas() is None
    x, out = torch.randn(2, 4, 4), torch.randn(2, 4, 4) * 1.5
    t = sched.timesteps.tolist()[3]
    torch.testing.assert_close(policy.ddim_update(out, 3, x, None), sched.step(out, t, x).prev_sample)
    obs = {k: v[:2, :2] for k, v in make_batch().items() if k != "action"}
    assert torch.isfinite(policy.predict_trajectory(obs)).all()


def test_plain_and_fast_modules_give_the_same_actions(tmp_path):
    from mamba_policy.nn.fast import enabled_paths

    policy = make_policy("mamba_policy").eval()
    path = policy.save_pretrained(tmp_path / "ckpt")
    plain = DiffusionPolicy.from_pretrained(path, fast=False).eval()
    assert enabled_paths(policy) and not enabled_paths(plain)
    obs = {k: v[:2, :2] for k, v in make_batch().items() if k != "action"}
    noise = torch.randn(2, 4, 4)
    torch.testing.assert_close(plain.predict_action_chunk(obs, noise=noise),
                               policy.predict_action_chunk(obs, noise=noise), atol=1e-5, rtol=0)


def test_importing_the_policy_does_not_load_deploy():
    code = ("import sys, mamba_policy.policy; "
            "print(sorted(m for m in sys.modules if m.startswith('mamba_policy.deploy')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
