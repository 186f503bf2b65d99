"""bf16 arithmetic: training under autocast (fp32 weights, optimizer, loss and scans), resume only in the
precision a run was trained in, bf16 inference backends with their action error, and doctor's line."""

import dataclasses
import importlib.util
import json

import pytest
import torch

from mamba_policy.config import load_policy_config
from mamba_policy.policies import FAMILIES, make_policy
from mamba_policy.precision import autocast, check_precision, cpu_bf16, recommended_precision

TINY = ["down_dims=[64,64,128]", "diffusion_step_embed_dim=32", "encoder_output_dim=16", "state_mlp=[16,16]",
        "num_points=64"]
# one preset per registered family, and the mixers whose scans differ (Mamba-1, Mamba-2, Hydra)
PRESETS = {"diffusion": "mamba_policy_small", "flow": "mamba_policy_small_flow"}


def _policy(preset: str):
    cfg = load_policy_config(preset, TINY, task="metaworld/reach")
    torch.manual_seed(0)
    policy = make_policy(cfg)
    g = torch.Generator().manual_seed(0)
    policy.normalizer.fit({"point_cloud": torch.rand(500, 3, generator=g) * 2 - 1,
                           "agent_pos": torch.rand(500, cfg.state_dim, generator=g) * 2 - 1,
                           "action": torch.rand(500, cfg.action_dim, generator=g) * 2 - 1})
    return policy


def _batch(cfg, B=8):
    g = torch.Generator().manual_seed(3)
    return {"point_cloud": torch.rand(B, cfg.horizon, cfg.num_points, 3, generator=g) * 2 - 1,
            "agent_pos": torch.rand(B, cfg.horizon, cfg.state_dim, generator=g) * 2 - 1,
            "action": torch.rand(B, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1}


def _loss_and_grads(policy, batch, precision):
    torch.manual_seed(1)  # the same noise and timesteps in both precisions
    with autocast("cpu", precision):
        loss = policy.compute_loss(batch)
    loss.backward()
    grads = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
    policy.zero_grad(set_to_none=True)
    return loss, grads


def test_every_family_presets_known():
    assert set(PRESETS) == set(FAMILIES), "a registered family without a bf16 case here"


@pytest.mark.parametrize("preset", [*PRESETS.values(), "mamba_policy_hydra", "mamba_policy_v2"])
def test_a_bf16_training_step_is_close_to_fp32_and_keeps_fp32_state(preset):
    policy = _policy(preset).train()
    batch = _batch(policy.config)
    loss32, g32 = _loss_and_grads(policy, batch, "fp32")
    loss16, g16 = _loss_and_grads(policy, batch, "bf16")
    assert loss16.dtype == torch.float32 and torch.isfinite(loss16)
    assert loss16.item() != loss32.item()  # bf16 really ran
    assert abs(loss16.item() - loss32.item()) < 0.02 * loss32.item()
    assert g16.keys() == g32.keys()
    assert all(g.dtype == torch.float32 for g in g16.values())
    flat32, flat16 = torch.cat([g.flatten() for g in g32.values()]), torch.cat([g.flatten() for g in g16.values()])
    assert (flat16 - flat32).norm() < 0.05 * flat32.norm()
    assert all(p.dtype == torch.float32 for p in policy.parameters())


def test_the_scans_compute_in_fp32_under_autocast():
    from mamba_policy.nn.mixers import Mamba, ssd_scan

    m = Mamba(32)
    seen = []

    def scan(x, dt, A, B, C, D=None):  # records what the scan is given
        seen.append({x.dtype, dt.dtype, A.dtype, B.dtype, C.dtype, D.dtype})
        return x
    m.scan = scan
    with autocast("cpu", "bf16"):
        y = m(torch.randn(2, 4, 32))
        x = torch.randn(2, 4, 2, 8, dtype=torch.bfloat16)
        dt = torch.rand(2, 4, 2, dtype=torch.bfloat16)
        B = C = torch.randn(2, 4, 1, 16, dtype=torch.bfloat16)
        ssd = ssd_scan(x, dt, -torch.rand(2), B, C)
    assert seen == [{torch.float32}] and y.dtype == torch.bfloat16  # out_proj runs in bf16 again
    assert ssd.dtype == torch.float32


def test_unknown_precisions_are_refused_by_name():
    from mamba_policy.deploy.fast import make_sampler
    from mamba_policy.train.config import TrainConfig, check_train_config

    with pytest.raises(ValueError, match="train.precision 'fp16'"):
        check_train_config(TrainConfig(precision="fp16"))
    with pytest.raises(ValueError, match="unknown precision"):
        check_precision("int4")
    policy = _policy("mamba_policy_small").eval()
    with pytest.raises(ValueError, match="'bf16' needs the torch or openvino backend, not 'onnx'"):
        make_sampler(policy, "onnx", "bf16")
    with pytest.raises(ValueError, match="'int8' needs the openvino backend, not 'torch'"):
        make_sampler(policy, "torch", "int8")


def _backends():
    return ["torch"] + (["openvino"] if importlib.util.find_spec("openvino") and importlib.util.find_spec("onnx") else [])


@pytest.mark.parametrize("backend", _backends())
@pytest.mark.parametrize("family", sorted(PRESETS))
def test_bf16_backends_are_close_to_fp32_and_say_by_how_much(backend, family):
    from mamba_policy.deploy.fast import action_error, make_sampler

    policy = _policy(PRESETS[family]).eval()
    bf16 = make_sampler(policy, backend, "bf16", threads=1)
    err = action_error(policy, bf16, draws=3)
    assert 0 < err["mean"] <= err["max"] < 0.1  # differs from fp32 (bf16 ran), but little
    if backend == "torch":  # a copy in bf16: the trained policy keeps its fp32 weights
        assert all(p.dtype == torch.float32 for p in policy.parameters())
        assert any(p.dtype == torch.bfloat16 for p in bf16.policy.parameters())
        c = policy.config
        x, cond = torch.randn(1, c.horizon, c.action_dim), torch.randn(1, policy.cond_width)
        with torch.inference_mode():
            assert bf16.step(x, cond).dtype == torch.float32  # the sampler's arithmetic stays fp32
    fp32 = make_sampler(policy, backend, "fp32", threads=1)
    assert action_error(policy, fp32, draws=2)["max"] < 1e-4


def _run(data, precision: str, epochs: int = 2):
    from mamba_policy.train import load_run_config

    return load_run_config("metaworld/reach", "mamba_policy_small", "cpu",
                           [*(f"policy.{o}" for o in TINY[:-1]), "policy.num_points=32", "train.epochs=%d" % epochs,
                            "train.batch_size=16", "train.warmup_steps=1", "train.eval_every=0",
                            "train.checkpoint_every=1", "train.progress=false", f"train.precision={precision}"],
                           data=str(data))


@pytest.mark.slow
def test_bf16_runs_resume_exactly_and_refuse_another_precision(tmp_path):
    from safetensors.torch import load_file

    from mamba_policy.layout import RunLayout
    from mamba_policy.train import train
    from mamba_policy.train.state import PrecisionMismatch
    from test_train import synthetic_demos

    data = synthetic_demos(tmp_path / "demos.zarr")
    straight = train(_run(data, "bf16"), tmp_path / "straight")
    assert straight["precision"] == "bf16" and straight["steps"] == 6
    stopped = tmp_path / "stopped"
    train(_run(data, "bf16"), stopped, stop_after_epochs=1)
    state = json.loads(RunLayout(stopped).last_state.read_text())
    assert state["precision"] == "bf16"
    # the same run in fp32 would not continue what was trained: refused by name, nothing touched
    before = RunLayout(stopped).last_state.read_text()
    with pytest.raises(PrecisionMismatch, match="train.precision=bf16, the run asks for fp32"):
        train(_run(data, "fp32"), stopped, resume=True)
    assert RunLayout(stopped).last_state.read_text() == before
    train(_run(data, "bf16"), stopped, resume=True)
    a = load_file(str(RunLayout(tmp_path / "straight").last / "model.safetensors"))
    b = load_file(str(RunLayout(stopped).last / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # and bf16 really changed the training: an fp32 run's weights differ
    fp32 = train(_run(data, "fp32"), tmp_path / "fp32")
    c = load_file(str(RunLayout(tmp_path / "fp32").last / "model.safetensors"))
    assert fp32["precision"] == "fp32" and any(not torch.equal(a[k], c[k]) for k in a)


def test_an_fp32_checkpoint_without_a_record_is_fp32(tmp_path):
    from mamba_policy.layout import RunLayout
    from mamba_policy.train.state import PrecisionMismatch, check_resume_precision

    ckpt = tmp_path / "last"
    RunLayout.state_dir(ckpt).mkdir(parents=True)
    (RunLayout.state_dir(ckpt) / RunLayout.STATE).write_text(json.dumps({"progress": {}}))
    check_resume_precision(ckpt, "fp32")
    with pytest.raises(PrecisionMismatch, match="train.precision=fp32, the run asks for bf16"):
        check_resume_precision(ckpt, "bf16")


def test_doctor_says_whether_the_cpu_has_bf16_and_what_to_train_in():
    from mamba_policy.doctor import _precision

    line = _precision()
    have = cpu_bf16()
    assert f"recommended train.precision={recommended_precision()}" in line
    assert ("avx512_bf16" in line.split(":")[0]) == have["avx512_bf16"]
    assert recommended_precision() == ("bf16" if have["native"] else "fp32")


@pytest.mark.slow
def test_eval_records_the_bf16_action_error(tmp_path):
    from mamba_policy.evaluate import evaluate_checkpoint

    policy = _policy("mamba_policy_small").eval()
    policy.save_pretrained(tmp_path / "ckpt")
    info = evaluate_checkpoint(tmp_path / "ckpt", episodes=1, task="metaworld/reach", progress=False,
                               precision="bf16", steps=2)
    err = info["action_err_vs_fp32"]
    assert info["precision"] == "bf16" and 0 < err["mean"] <= err["max"] < 0.1
    assert json.loads((tmp_path / "ckpt" / "eval" / "eval_info.json").read_text())["action_err_vs_fp32"] == err


def test_serve_and_eval_accept_bf16():
    import argparse

    from mamba_policy.deploy import serve
    from mamba_policy import evaluate

    for mod in (serve, evaluate):
        parser = argparse.ArgumentParser()
        mod.add_cli(parser.add_subparsers())
        args = parser.parse_args([{serve: "serve", evaluate: "eval"}[mod], "ckpt", "--precision", "bf16"])
        assert args.precision == "bf16"


def test_train_config_round_trips_the_precision():
    from mamba_policy.train.config import TrainConfig, run_config_from_dict, RunConfig

    run = RunConfig(train=TrainConfig(precision="bf16"))
    assert run_config_from_dict(json.loads(json.dumps(dataclasses.asdict(run)))).train.precision == "bf16"


def test_fp32_sampling_after_bf16_autocast_on_the_same_policy_is_unchanged():
    """The inference weight cache (nn.fast.common.derived_weight) keeps the weights' own dtype under autocast."""
    from mamba_policy.deploy.backend import sample_inputs

    policy = _policy("mamba_policy_small").eval()
    obs, noise = sample_inputs(policy.config, 1, "cpu")
    with torch.inference_mode():
        before = policy.predict_action_chunk(obs, noise=noise)
        with autocast("cpu", "bf16"):
            during = policy.predict_action_chunk(obs, noise=noise)
        after = policy.predict_action_chunk(obs, noise=noise)
    assert torch.equal(before, after) and not torch.equal(before, during)
