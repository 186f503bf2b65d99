"""Shared data for the hostile-input suite: a tiny dataset, a tiny checkpoint and a resumable tiny run,
each made once per session; every test breaks a copy of them."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from hostile_helpers import POLICY, TASK, TRAIN, demo_arrays, tree, write_demos


@pytest.fixture(scope="session")
def hostile_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("hostile")


@pytest.fixture(scope="session")
def demos(hostile_root) -> Path:
    return write_demos(hostile_root / "demos.zarr")


@pytest.fixture(scope="session")
def checkpoint(hostile_root) -> Path:
    import torch

    from mamba_policy.config import load_policy_config
    from mamba_policy.policy import DiffusionPolicy

    cfg = load_policy_config("mamba_policy_small", [o.split(".", 1)[1] for o in POLICY], task=TASK)
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg)
    data, _ = demo_arrays()
    policy.normalizer.fit({"point_cloud": data["point_cloud"], "agent_pos": data["state"], "action": data["action"]})
    return policy.save_pretrained(hostile_root / "ckpt")


@pytest.fixture(scope="session")
def run_dir(hostile_root, demos) -> Path:
    """A run stopped after its first of three epochs: resumable."""
    from mamba_policy.train import load_run_config, train

    run = load_run_config(TASK, "mamba_policy_small", "cpu", [*POLICY, *TRAIN], str(demos))
    out = hostile_root / "run"
    train(run, out, stop_after_epochs=1)
    return out


@pytest.fixture
def copy_of(tmp_path):
    def make(src: Path, name: str | None = None) -> Path:
        dst = tmp_path / (name or Path(src).name)
        shutil.copytree(src, dst)
        return dst
    return make


@pytest.fixture
def cli(capsys):
    """Run the CLI in-process; assert the contract for a refused input and return the message."""
    from mamba_policy.cli import main

    def refuse(args: list[str], *expected: str, watch: Path | None = None) -> str:
        before = tree(watch) if watch is not None else None
        capsys.readouterr()
        rc = main([str(a) for a in args])
        out, err = capsys.readouterr()
        assert rc == 2, f"exit {rc}; stderr: {err}"
        assert "Traceback" not in err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"mamba-policy {args[0]}: error: "), err
        for fragment in expected:
            assert fragment in lines[0], f"{fragment!r} not in {lines[0]!r}"
        if watch is not None:
            assert tree(watch) == before, "a refused input wrote or changed files"
        return lines[0]
    return refuse
