"""The deployment samplers compute the eager policy's actions (fp32 within 1e-4; int8 close)."""

import pytest
import torch
from test_policy import make_batch, make_policy  # tests/ is on sys.path (its conftest.py)

from mamba_policy.deploy.fast import make_sampler


@pytest.mark.parametrize("preset", ["mamba_policy", "mamba_policy_released", "dp3", "mamba_policy_hydra"])
def test_fast_sampler_gives_the_eager_actions(preset):
    extra = ["block.mixer_kwargs.headdim=16", "block.mixer_kwargs.d_state=16"] if preset.endswith("hydra") else []
    policy = make_policy(preset, extra).eval()
    obs = {k: v[:3, :2] for k, v in make_batch().items() if k != "action"}
    noise = torch.randn(3, 4, 4)
    eager = policy.predict_action_chunk(obs, noise=noise)
    fast = make_sampler(policy).predict_action_chunk(obs, noise=noise)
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


def test_int8_weights_change_actions_a_little(tmp_path):
    """int8 weights (OpenVINO + NNCF): the actions move off fp32's — so the weights really are quantized —
    but by a small fraction of the action range [-1, 1]."""
    pytest.importorskip("nncf")
    policy = make_policy("mamba_policy").eval()
    sampler = make_sampler(policy, "openvino", precision="int8", threads=1)
    obs = {k: v[:2, :2] for k, v in make_batch().items() if k != "action"}
    noise = torch.randn(2, 4, 4)
    err = (sampler.predict_action_chunk(obs, noise=noise) - policy.predict_action_chunk(obs, noise=noise)).abs().max()
    assert 1e-5 < err < 0.05


@pytest.mark.parametrize("backend, precision, message", [
    ("torch", "int8", "needs the openvino backend"), ("onnx", "int8", "needs the openvino backend"),
    ("openvino", "fp16", "unknown precision"), ("tensorrt", "fp32", "unknown inference backend"),
])
def test_reduced_precision_is_refused_where_it_does_not_exist(backend, precision, message):
    with pytest.raises(ValueError, match=message):
        make_sampler(make_policy(), backend, precision=precision)


# ------------------------------------------------------------------ step counts, spacings, consistency sampling

STEPS = (1, 2, 4, 10)
SPACINGS = ("leading", "trailing")
GRID = [(k, s) for k in STEPS for s in SPACINGS]


def _obs_noise(batch=2, seed=3):
    g = torch.Generator().manual_seed(seed)
    obs = {k: v[:batch, :2] for k, v in make_batch().items() if k != "action"}
    return obs, torch.randn(batch, 4, 4, generator=g)


@pytest.mark.parametrize("steps, spacing", GRID)
def test_ddim_update_is_the_schedulers_step_for_every_step_count_and_spacing(steps, spacing):
    """trailing spacing: prev = t − T // steps, and after the last step (prev < 0) the final ᾱ = 1."""
    policy = make_policy().set_sampling(steps, spacing)
    sched, alphas = policy.noise_scheduler, policy.sampling_table()
    ts = sched.timesteps.tolist()
    assert len(ts) == steps and ts[0] == (99 if spacing == "trailing" else 100 - 100 // steps)
    assert alphas[-1][1] == 1.0 and ts[-1] - 100 // steps < 0
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 4, 4, generator=g)
    for i, t in enumerate(ts):
        out = torch.randn(2, 4, 4, generator=g)
        torch.testing.assert_close(policy.sampling_step(out, i, x, alphas), sched.step(out, t, x).prev_sample,
                                   atol=1e-6, rtol=0)
        x = sched.step(out, t, x).prev_sample


def test_trailing_one_step_runs_at_the_last_training_timestep():
    policy = make_policy()
    assert policy.num_inference_steps == 10 and policy.config.timestep_spacing == "leading"
    assert policy.with_sampling(1).noise_scheduler.timesteps.tolist() == [0]  # leading: pure noise at t = 0
    policy.num_inference_steps = 1
    assert policy.with_sampling(spacing="trailing").noise_scheduler.timesteps.tolist() == [99]
    assert policy.config.num_inference_steps == 1 and policy.config.timestep_spacing == "leading"


@pytest.mark.parametrize("steps, spacing", GRID)
def test_fast_sampler_honours_every_step_count_and_spacing(steps, spacing):
    policy = make_policy().eval()
    sampler = make_sampler(policy)  # made before the change: it follows the policy
    policy.set_sampling(steps, spacing)
    obs, noise = _obs_noise()
    eager = policy.predict_action_chunk(obs, noise=noise)
    torch.testing.assert_close(sampler.predict_action_chunk(obs, noise=noise), eager, atol=1e-4, rtol=0)
    assert len(sampler.policy.sampler.timesteps) == steps


def test_step_count_and_spacing_change_the_actions():
    """So that the equalities above compare samplers that really sample differently."""
    policy = make_policy().eval()
    obs, noise = _obs_noise()
    chunks = [policy.with_sampling(k, s).predict_action_chunk(obs, noise=noise) for k, s in GRID]
    for i in range(len(chunks)):
        for j in range(i):
            if GRID[i][0] != 10 or GRID[j][0] != 10:  # at 10 steps both spacings differ by 9 steps only
                assert (chunks[i] - chunks[j]).abs().max() > 1e-3, (GRID[i], GRID[j])


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_exported_step_samplers_honour_every_step_count_spacing_and_lcm(runtime, tmp_path):
    """One exported graph serves every schedule: the step graph takes the FiLM row, not the timestep."""
    policy = make_policy().eval()
    sampler = _exported_sampler(runtime)(policy, threads=1, cache_dir=tmp_path)
    obs, noise = _obs_noise()
    settings = [(k, s, "ddim") for k, s in GRID] + [(k, "leading", "lcm") for k in (1, 2, 4, 10)]
    for steps, spacing, kind in settings:
        policy.set_sampling(steps, spacing, kind)
        eager = policy.predict_action_chunk(obs, noise=noise)
        torch.testing.assert_close(sampler.predict_action_chunk(obs, noise=noise), eager, atol=1e-4, rtol=0,
                                   msg=lambda m: f"{steps} {spacing} {kind}: {m}")
    assert [p.name for p in tmp_path.iterdir()] == ["step_b2.onnx"]


@pytest.mark.parametrize("steps", STEPS)
def test_int8_sampler_honours_the_step_count(steps):
    pytest.importorskip("nncf")
    policy = make_policy().eval()
    sampler = make_sampler(policy, "openvino", precision="int8", threads=1)
    obs, noise = _obs_noise()
    far = policy.with_sampling(1 if steps != 1 else 10).predict_action_chunk(obs, noise=noise)
    policy.set_sampling(steps, "trailing")
    eager = policy.predict_action_chunk(obs, noise=noise)
    err = (sampler.predict_action_chunk(obs, noise=noise) - eager).abs().max()
    assert 1e-6 < err < 0.05 and err < (far - eager).abs().max() / 4


def _lcm_policy():
    return make_policy(overrides=["sampler=lcm", "num_inference_steps=1"]).eval()


@pytest.mark.parametrize("steps, timesteps", [(1, [99]), (2, [99, 49]), (4, [99, 79, 49, 29]),
                                              (10, list(range(99, 0, -10)))])
def test_lcm_sampling_is_diffusers_lcm_scheduler(steps, timesteps):
    """Timesteps on the 10-step grid and, step by step, LCMScheduler.step's update given the same draws."""
    from diffusers import LCMScheduler

    policy = _lcm_policy().set_sampling(steps)
    ref = LCMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", prediction_type="sample",
                       clip_sample=True, original_inference_steps=10)
    ref.set_timesteps(steps)
    assert policy.noise_scheduler.timesteps.tolist() == ref.timesteps.tolist() == timesteps
    g = torch.Generator().manual_seed(2)
    x = torch.randn(1, 4, 4, generator=g)
    table = policy.sampling_table()
    renoise = torch.stack([torch.randn(1, 4, 4, generator=torch.Generator().manual_seed(100 + i))
                           for i in range(steps)])
    for i, t in enumerate(timesteps):
        out = torch.randn(1, 4, 4, generator=g) * 1.5  # some of it beyond the clip range
        expected = ref.step(out, t, x, generator=torch.Generator().manual_seed(100 + i)).prev_sample
        torch.testing.assert_close(policy.sampling_step(out, i, x, table, renoise), expected, atol=1e-6, rtol=0)
        x = expected


def test_lcm_chunks_are_a_function_of_the_noise_whatever_the_batch():
    policy = _lcm_policy().set_sampling(4)
    obs, noise = _obs_noise(batch=3)
    whole = policy.predict_action_chunk(obs, noise=noise)
    alone = policy.predict_action_chunk({k: v[1:2] for k, v in obs.items()}, noise=noise[1:2])
    torch.testing.assert_close(alone, whole[1:2], atol=1e-6, rtol=0)
    torch.testing.assert_close(make_sampler(policy).predict_action_chunk(obs, noise=noise), whole, atol=1e-4, rtol=0)
    assert (policy.predict_action_chunk(obs, noise=noise + 0.01) - whole).abs().max() > 1e-3


def test_checkpoints_without_the_sampling_fields_load_as_before(tmp_path):
    """config.json files written before the spacing and sampler settings existed: leading-spaced DDIM."""
    import json

    from mamba_policy.policy import DiffusionPolicy

    policy = make_policy().eval()
    policy.save_pretrained(tmp_path / "ckpt")
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    for key in ("timestep_spacing", "sampler", "lcm_grid_steps"):
        del meta["policy"][key]
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(meta))
    loaded = DiffusionPolicy.from_pretrained(tmp_path / "ckpt").eval()
    assert (loaded.config.timestep_spacing, loaded.config.sampler) == ("leading", "ddim")
    assert loaded.noise_scheduler.timesteps.tolist() == list(range(90, -1, -10))
    obs, noise = _obs_noise()
    torch.testing.assert_close(loaded.predict_action_chunk(obs, noise=noise),
                               policy.predict_action_chunk(obs, noise=noise), atol=0, rtol=0)


@pytest.mark.parametrize("change, message", [
    ({"spacing": "linspace"}, "timestep_spacing must be one of"), ({"steps": 0}, r"integer in \[1, 100\]"),
    ({"steps": 101}, r"integer in \[1, 100\]"), ({"sampler": "dpm"}, "sampler must be one of"),
    ({"sampler": "lcm", "steps": 11}, r"integer in \[1, 10\] for the lcm sampler"),
])
def test_bad_sampling_settings_are_refused_and_change_nothing(change, message):
    policy = make_policy()
    with pytest.raises(ValueError, match=message):
        policy.set_sampling(**change)
    assert policy.num_inference_steps == 10 and len(policy.noise_scheduler.timesteps) == 10
