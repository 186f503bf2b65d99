"""Arguments and overrides: refused before any work, with the argument named, exit 2 and nothing written."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mamba_policy.fileio import exclusive

from hostile_helpers import POLICY, TASK, TRAIN, dead_pid, write_demos

ROOT = Path(__file__).resolve().parents[2]


def train_args(data, out, *extra):
    return ["train", "--policy", "mamba_policy_small", "--task", TASK, "--train-preset", "cpu", "--data", data,
            "--out", out, *POLICY, *TRAIN, *extra]


@pytest.mark.parametrize("override,named", [
    ("train.batch_size=-5", "train.batch_size"), ("train.batch_size=0", "train.batch_size"),
    ("train.epochs=0", "train.epochs"), ("train.max_steps=0", "train.max_steps"),
    ("train.grad_accum=0", "train.grad_accum"), ("train.log_every=0", "train.log_every"),
    ("train.lr=0", "train.lr"), ("train.val_ratio=1.5", "train.val_ratio"),
    ("train.lr_scheduler=nope", "train.lr_scheduler"), ("policy.down_dims=[]", "policy.down_dims"),
    ("policy.num_points=0", "policy.num_points"), ("policy.state_dim=3", "policy.state_dim"),
    ("policy.action_dim=2", "policy.action_dim"), ("train.nope=1", "nope"),
])
def test_sizes_counts_and_ignored_overrides_are_refused_before_work(cli, demos, tmp_path, override, named):
    cli(train_args(demos, tmp_path / "run", override), named, watch=tmp_path)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("extra", [["--task", TASK], ["--policy", "dp3"], ["train.lr=1"], ["--data", "x.zarr"]])
def test_resume_with_anything_that_would_be_ignored(cli, copy_of, run_dir, tmp_path, extra):
    run = copy_of(run_dir)
    cli(["train", "--resume", run, *extra], "would be ignored", extra[0], watch=tmp_path)


def test_resume_with_the_dataset_moved_is_an_error_not_a_new_collection(cli, tmp_path, run_dir, copy_of):
    run = copy_of(run_dir)
    spec = json.loads((run / "run.json").read_text())
    spec["data"] = str(tmp_path / "moved.zarr")
    (run / "run.json").write_text(json.dumps(spec))
    cli(["train", "--resume", run], "moved.zarr", "are gone", watch=tmp_path)


def test_an_unwritable_out_is_found_before_the_work(cli, demos, checkpoint, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    cli(["collect", "metaworld/reach", "--episodes", "1", "--out", blocker / "d.zarr"], "cannot be written",
        watch=tmp_path)
    cli(train_args(demos, blocker / "run"), "cannot be written", watch=tmp_path)
    cli(["eval", checkpoint, "--episodes", "1", "--out", blocker / "eval"], "cannot be written", watch=tmp_path)


@pytest.mark.parametrize("args,named", [
    (["--episodes", "0"], "--episodes"), (["--video-episodes", "-1"], "--video-episodes"),
    (["--envs", "0"], "--envs"), (["--points", "0"], "--points"),
])
def test_eval_counts(cli, checkpoint, tmp_path, args, named):
    cli(["eval", checkpoint, "--out", tmp_path / "eval", *args], named, watch=tmp_path)


def test_eval_never_silently_replaces_an_earlier_eval_info(cli, checkpoint, tmp_path):
    out = tmp_path / "eval"
    out.mkdir()
    (out / "eval_info.json").write_text('{"earlier": true}')
    cli(["eval", checkpoint, "--episodes", "1", "--out", out], "eval_info.json already exists", "--overwrite",
        watch=tmp_path)


@pytest.mark.parametrize("args,named", [
    (["--points", "0"], "--points"), (["--episodes", "0"], "--episodes"), (["--workers", "0"], "--workers"),
    (["--max-attempts", "0"], "--max-attempts"),
])
def test_collect_counts(cli, tmp_path, args, named):
    cli(["collect", "metaworld/reach", "--out", tmp_path / "d.zarr", *args], named, watch=tmp_path)


def test_collect_overwrite_replaces_only_a_dataset(cli, run_dir, copy_of, tmp_path):
    run = copy_of(run_dir)
    cli(["collect", "metaworld/reach", "--episodes", "1", "--out", run, "--overwrite"],
        "replaces only a demonstration dataset", str(run), watch=tmp_path)
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("mine")
    cli(["collect", "metaworld/reach", "--episodes", "1", "--out", notes, "--overwrite"], "todo.txt",
        watch=tmp_path)


def test_a_second_collect_to_the_same_out_refuses_at_once(cli, tmp_path):
    target = tmp_path / "d.zarr"
    with exclusive(target):
        cli(["collect", "metaworld/reach", "--episodes", "1", "--out", target], "being written by another process",
            str(os.getpid()), watch=tmp_path)
    assert not (tmp_path / ".d.zarr.lock").exists()


def test_a_dead_runs_temporary_directories_are_cleaned(tmp_path):
    from mamba_policy.data.replay_buffer import ReplayBuffer

    pid = dead_pid()
    stale = tmp_path / f".d.zarr.tmp-{pid}-0badc0de"
    (stale / "data").mkdir(parents=True)
    live = tmp_path / f".d.zarr.tmp-{os.getpid()}-feedface"  # this process: never touched
    live.mkdir()
    write_demos(tmp_path / "d.zarr")
    assert not stale.exists() and live.exists()
    assert ReplayBuffer.load(tmp_path / "d.zarr").n_episodes == 2


def test_a_checkpoint_swap_killed_between_its_renames_is_recovered_on_resume(run_dir, copy_of):
    from mamba_policy.train import run_config_from_dict, train

    run = copy_of(run_dir)
    last = run / "checkpoints" / "last"
    step = json.loads((last / "training_state" / "state.json").read_text())["progress"]["step"]
    pid = dead_pid()
    os.replace(last, run / "checkpoints" / f".last.old-{pid}-12345678")  # first rename done, killed
    (run / "checkpoints" / f".last.tmp-{pid}-87654321").mkdir()  # the half-written new one
    spec = run_config_from_dict(json.loads((run / "run.json").read_text()))
    summary = train(spec, run, resume=True, stop_after_epochs=1)
    assert summary["steps"] > step  # continued, not restarted from step 0
    assert sorted(p.name for p in (run / "checkpoints").iterdir() if p.name.startswith(".")) == []


def test_doctor_without_mujoco_gl_does_not_fail_rendering():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["PYTHONPATH"] = str(ROOT / "src")
    res = subprocess.run([sys.executable, "-m", "mamba_policy.cli", "doctor"], capture_output=True, text=True,
                         env=env, timeout=300)
    line = next(ln for ln in res.stdout.splitlines() if "headless rendering" in ln)
    assert line.startswith("[ok]"), res.stdout


@pytest.mark.slow
def test_two_collect_processes_to_one_out(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"), MUJOCO_GL="egl")
    cmd = [sys.executable, "-m", "mamba_policy.cli", "collect", "metaworld/reach", "--episodes", "2", "--points",
           "32", "--quiet", "--out", str(tmp_path / "d.zarr")]
    first = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lock = tmp_path / ".d.zarr.lock"
    deadline = time.monotonic() + 120
    # the lock holds its owner's pid once taken; then the first is paused so that, however loaded the machine,
    # the second starts while the first is still writing
    while not (lock.exists() and lock.read_text().strip() == str(first.pid)):
        assert first.poll() is None and time.monotonic() < deadline, "the first collect never took its lock"
        time.sleep(0.01)
    first.send_signal(signal.SIGSTOP)
    try:
        second = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    finally:
        first.send_signal(signal.SIGCONT)
    first.communicate(timeout=300)
    assert first.returncode == 0
    assert second.returncode == 2 and "being written by another process" in second.stderr
    assert "Traceback" not in second.stderr
