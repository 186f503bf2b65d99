"""Consistency distillation: the loss falls, the student is an ordinary checkpoint, resume is exact."""

import json

import pytest
import torch
from safetensors.torch import load_file
from test_policy import TINY  # tests/ is on sys.path (its conftest.py)
from test_train import synthetic_demos

from mamba_policy.config import load_policy_config
from mamba_policy.data.dataset import WindowSpec, make_datasets
from mamba_policy.deploy.fast import make_sampler
from mamba_policy.layout import RunLayout
from mamba_policy.nn.fast import enabled_paths
from mamba_policy.policy import DiffusionPolicy
from mamba_policy.train.distill import consistency_loss, distill, make_run, run_from_dict

SETTINGS = ["batch_size=8", "epochs=4", "warmup_steps=2", "checkpoint_every=1", "progress=false", "threads=1",
            "lr=1e-3"]


def make_teacher(tmp_path, overrides=()):
    """A small policy on synthetic demos, saved as a checkpoint (its training does not matter here)."""
    data = synthetic_demos(tmp_path / "demos.zarr")
    cfg = load_policy_config("mamba_policy_small", [*TINY, "num_points=32", *overrides], task="metaworld/reach")
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg)
    train_set, _ = make_datasets(data, WindowSpec(cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps))
    policy.normalizer.fit(train_set.normalizer_data())
    return policy.save_pretrained(tmp_path / "teacher"), data, train_set


@pytest.fixture
def teacher(tmp_path):
    return make_teacher(tmp_path)


def test_the_distillation_loss_decreases_on_a_tiny_task(tmp_path):
    """Measured in eval mode over fixed draws; drop-path off so that the student's training mode is too."""
    torch.set_num_threads(1)
    ckpt, _, train_set = make_teacher(tmp_path, ["block.drop_path=0.0"])
    t = DiffusionPolicy.from_pretrained(ckpt).eval().requires_grad_(False)
    student = DiffusionPolicy.from_pretrained(ckpt)
    student.encoder.requires_grad_(False)
    target = DiffusionPolicy.from_pretrained(ckpt).eval().requires_grad_(False)
    batch = train_set.get_batch(torch.arange(16).numpy())

    def loss_at(seed):
        torch.manual_seed(seed)
        with torch.no_grad():
            return consistency_loss(student.eval(), target, t, batch).item()

    before = sum(loss_at(s) for s in range(8))
    opt = torch.optim.AdamW([p for p in student.parameters() if p.requires_grad], lr=3e-4)
    torch.manual_seed(100)
    for _ in range(60):
        student.train()
        loss = consistency_loss(student, target, t, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = sum(loss_at(s) for s in range(8))
    assert after < 0.8 * before, (before, after)


def test_a_distilled_checkpoint_samples_as_lcm_and_round_trips(teacher, tmp_path):
    ckpt, data, _ = teacher
    run = make_run(ckpt, steps=2, overrides=[*SETTINGS, "max_steps=3"], data=str(data))
    summary = distill(run, tmp_path / "run")
    layout = RunLayout(tmp_path / "run")
    assert summary["steps"] == 3 and layout.log.is_file() and layout.summary.is_file() and layout.best.is_dir()
    losses = [json.loads(line)["loss"] for line in layout.log.read_text().splitlines()]
    assert losses and all(v > 0 for v in losses)
    student = DiffusionPolicy.from_pretrained(layout.last).eval()
    c = student.config
    assert (c.sampler, c.num_inference_steps, c.lcm_grid_steps) == ("lcm", 2, 10)
    # run.json records what the distillation ran: the student's sampler and fast paths
    spec = json.loads(layout.run_spec.read_text())
    assert (spec["policy_type"], spec["sampler"], spec["sampling_steps"]) == ("diffusion", "lcm", 2)
    assert spec["fast_paths"] == sorted(enabled_paths(student)) and spec["fast_paths"]
    assert run_from_dict(spec) == run
    assert student.noise_scheduler.timesteps.tolist() == [99, 49]
    # the checkpoint is the target: a constant-0.95 EMA of the online student, from the teacher
    t_state = load_file(str(ckpt / "model.safetensors"))
    online = load_file(str(layout.state_dir(layout.last) / "online_model.safetensors"))
    saved = load_file(str(layout.last / "model.safetensors"))
    frozen = [k for k in saved if k.startswith("encoder.")]
    assert frozen and all(torch.equal(saved[k], t_state[k]) and torch.equal(online[k], t_state[k]) for k in frozen)
    moved = [k for k in saved if k.startswith("model.") and not torch.equal(online[k], t_state[k])]
    assert moved and all(not torch.equal(saved[k], online[k]) for k in moved)
    student.save_pretrained(tmp_path / "again")
    again = DiffusionPolicy.from_pretrained(tmp_path / "again").eval()
    g = torch.Generator().manual_seed(0)
    obs = {"point_cloud": torch.randn(2, 2, 32, 3, generator=g), "agent_pos": torch.randn(2, 2, 9, generator=g)}
    noise = torch.randn(2, 4, 4, generator=g)
    a = student.predict_action_chunk(obs, noise=noise)
    torch.testing.assert_close(again.predict_action_chunk(obs, noise=noise), a, atol=0, rtol=0)
    torch.testing.assert_close(make_sampler(again).predict_action_chunk(obs, noise=noise), a, atol=1e-4, rtol=0)


def test_resume_after_a_stop_gives_identical_weights(teacher, tmp_path):
    ckpt, data, _ = teacher
    run = make_run(ckpt, steps=1, overrides=SETTINGS, data=str(data))
    straight = distill(run, tmp_path / "straight")
    distill(run, tmp_path / "stopped", stop_after_epochs=2)
    resumed_run = run_from_dict(json.loads(RunLayout(tmp_path / "stopped").run_spec.read_text()))
    resumed = distill(resumed_run, tmp_path / "stopped", resume=True)
    assert resumed["steps"] == straight["steps"] and resumed["epochs"] == straight["epochs"] == 4
    for name in ("model.safetensors", "training_state/online_model.safetensors"):
        a = load_file(str(tmp_path / "straight" / "checkpoints" / "last" / name))
        b = load_file(str(tmp_path / "stopped" / "checkpoints" / "last" / name))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name


def test_distill_refuses_what_it_cannot_do(teacher, tmp_path):
    ckpt, data, _ = teacher
    with pytest.raises(ValueError, match=r"integer in \[1, 10\] for the lcm sampler"):
        make_run(ckpt, steps=11, data=str(data))
    with pytest.raises(ValueError, match="invalid distillation setting"):
        make_run(ckpt, steps=1, overrides=["no_such_setting=1"], data=str(data))
    run = make_run(ckpt, steps=1, overrides=[*SETTINGS, "max_steps=1"], data=str(data))
    distill(run, tmp_path / "first")
    with pytest.raises(ValueError, match="the teacher must sample with DDIM"):
        make_run(tmp_path / "first" / "checkpoints" / "last", steps=1, data=str(data))


def test_the_command_takes_settings_after_the_options_and_resumes(teacher, tmp_path):
    from mamba_policy.cli import main

    ckpt, data, _ = teacher
    out = tmp_path / "cli"
    settings = ["batch_size=8", "epochs=2", "warmup_steps=1", "progress=false", "threads=1"]
    assert main(["distill", str(ckpt), "--steps", "2", "--data", str(data), "--out", str(out), *settings,
                 "max_steps=2"]) == 0
    spec = json.loads(RunLayout(out).run_spec.read_text())
    assert spec["distill"]["max_steps"] == 2 and spec["student"]["num_inference_steps"] == 2
    assert json.loads(RunLayout(out).summary.read_text())["steps"] == 2
    assert main(["distill", str(ckpt), "--data", str(data), "--out", str(out)]) == 2  # the folder holds a run
    assert main(["distill", "--resume", str(out)]) == 0  # done already: nothing more to do
    assert json.loads(RunLayout(out).summary.read_text())["steps"] == 2
