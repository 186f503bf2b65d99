"""Broken checkpoints: from_pretrained (and so eval, serve) names the file and the first bad entry."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from mamba_policy.policy import DiffusionPolicy


def _edit_config(ckpt, **policy):
    meta = json.loads((ckpt / "config.json").read_text())
    meta["policy"].update(policy)
    (ckpt / "config.json").write_text(json.dumps(meta))


def _edit_tensors(path, fn):
    tensors = load_file(str(path))
    fn(tensors)
    save_file(tensors, str(path))


CASES = {
    "shape": (lambda c: _edit_config(c, encoder_output_dim=24), "model.safetensors: tensor", "has shape"),
    "format": (lambda c: (c / "config.json").write_text(json.dumps(
        {**json.loads((c / "config.json").read_text()), "format_version": 99})), "config.json", "format_version 99"),
    "no-format": (lambda c: (c / "config.json").write_text(json.dumps(
        {"policy": json.loads((c / "config.json").read_text())["policy"]})), "config.json", "format_version None"),
    "steps": (lambda c: _edit_config(c, num_inference_steps=0), "config.json", "num_inference_steps"),
    "beta": (lambda c: _edit_config(c, beta_schedule="cubic"), "config.json", "beta_schedule"),
    "too-many-steps": (lambda c: _edit_config(c, num_inference_steps=500), "config.json", "cannot exceed"),
    "norm-key": (lambda c: _edit_tensors(c / "normalizer.safetensors", lambda t: [t.pop(k) for k in list(t)
                 if k.startswith("action__")]), "normalizer.safetensors", "no statistics for 'action'"),
    "norm-length": (lambda c: _edit_tensors(c / "normalizer.safetensors", lambda t: t.update(
        agent_pos__scale=t["agent_pos__scale"][:5])), "normalizer.safetensors", "agent_pos__scale has shape (5,)"),
    "norm-nan": (lambda c: _edit_tensors(c / "normalizer.safetensors", lambda t: t["action__offset"].__setitem__(
        1, float("nan"))), "normalizer.safetensors", "action__offset contains NaN"),
    "norm-zero": (lambda c: _edit_tensors(c / "normalizer.safetensors", lambda t: t["action__scale"].__setitem__(
        0, 0.0)), "normalizer.safetensors", "action__scale has a zero entry"),
    "weight-nan": (lambda c: _edit_tensors(c / "model.safetensors", lambda t: next(
        v for k, v in sorted(t.items()) if v.is_floating_point()).view(-1).__setitem__(0, float("nan"))),
        "model.safetensors: tensor", "NaN"),
    "weight-missing": (lambda c: _edit_tensors(c / "model.safetensors", lambda t: t.pop(sorted(t)[0])),
                       "model.safetensors", "missing"),
    "not-json": (lambda c: (c / "config.json").write_text("{"), "config.json", "not a valid policy config"),
    "truncated": (lambda c: (c / "model.safetensors").write_bytes((c / "model.safetensors").read_bytes()[:999]),
                  "cannot read safetensors", ""),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_broken_checkpoint_is_one_line_naming_file_and_entry(cli, copy_of, checkpoint, tmp_path, case):
    breakit, where, what = CASES[case]
    ckpt = copy_of(checkpoint)
    breakit(ckpt)
    with pytest.raises(ValueError) as err:
        DiffusionPolicy.from_pretrained(ckpt)
    message = str(err.value)
    assert "\n" not in message and where in message and what in message, message
    assert len(message) < 400
    cli(["eval", ckpt, "--episodes", "1", "--out", tmp_path / "eval"], where, what, watch=tmp_path)


def test_the_intact_checkpoint_loads(checkpoint):
    policy = DiffusionPolicy.from_pretrained(checkpoint)
    assert torch.isfinite(torch.stack([p.sum() for p in policy.parameters()])).all()


def test_a_truncated_training_state_is_named_on_resume(cli, copy_of, run_dir, tmp_path):
    run = copy_of(run_dir)
    state = run / "checkpoints" / "last" / "training_state"
    (state / "optimizer.safetensors").write_bytes((state / "optimizer.safetensors").read_bytes()[:100])
    cli(["train", "--resume", run], "training_state is damaged", watch=tmp_path)
    run = copy_of(run_dir, "run2")
    (run / "checkpoints" / "last" / "training_state" / "state.json").write_text('{"progress": ')
    cli(["train", "--resume", run], "training_state is damaged", watch=tmp_path)
