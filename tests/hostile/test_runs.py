"""Run directories of train and distill: one job at a time, writes the disk refuses, settings that would run
nothing or train to NaN. Each refusal is one line naming the problem, exit 2, and nothing written or lost."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mamba_policy.fileio import exclusive

from hostile_helpers import POLICY, TASK, TRAIN, dead_pid, tree, write_demos

ROOT = Path(__file__).resolve().parents[2]
SMALL_DISTILL = ["batch_size=16", "warmup_steps=0", "progress=false", "threads=1", "eval_every=0"]


def train_args(data, out, *extra):
    return ["train", "--policy", "mamba_policy_small", "--task", TASK, "--train-preset", "cpu", "--data", data,
            "--out", out, *POLICY, *TRAIN, *extra]


def cli_env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT / "src"), MUJOCO_GL="egl", OMP_NUM_THREADS="1")


def limited(size: int):
    """A child's file-size limit (RLIMIT_FSIZE): a write past it fails with EFBIG, as on a full disk."""
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))
    return apply


def run_cli(args, limit: int | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mamba_policy.cli", *map(str, args)], env=cli_env(),
                          capture_output=True, text=True, timeout=timeout,
                          preexec_fn=limited(limit) if limit else None)


def one_line_error(res: subprocess.CompletedProcess, command: str, *expected: str) -> str:
    assert res.returncode == 2, f"exit {res.returncode}; stderr: {res.stderr[-2000:]}"
    assert "Traceback" not in res.stderr, res.stderr[-2000:]
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.startswith(f"mamba-policy {command}: error: ")]
    assert len(lines) == 1, res.stderr[-2000:]
    for fragment in expected:
        assert fragment in lines[0], f"{fragment!r} not in {lines[0]!r}"
    return lines[0]


def steps_in_log(run: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()]


# ------------------------------------------------------------------------------------------------ locks


def test_a_second_train_into_a_busy_out_is_refused_naming_the_holder(cli, demos, tmp_path):
    out = tmp_path / "run"
    with exclusive(out):
        cli(train_args(demos, out), "being written by another process", f"pid {os.getpid()}", watch=tmp_path)
    assert not out.exists() and not (tmp_path / ".run.lock").exists()


def test_resume_holds_the_lock_too(cli, run_dir, copy_of, tmp_path):
    run = copy_of(run_dir)
    with exclusive(run):
        cli(["train", "--resume", run], "being written by another process", f"pid {os.getpid()}", watch=tmp_path)


def test_distill_into_a_busy_out_is_refused(cli, checkpoint, demos, tmp_path):
    out = tmp_path / "student"
    with exclusive(out):
        cli(["distill", checkpoint, "--data", demos, "--out", out, "max_steps=1", *SMALL_DISTILL],
            "being written by another process", f"pid {os.getpid()}", watch=tmp_path)
    assert not out.exists()


def test_a_refused_lock_leaves_no_directory_made_for_it(cli, demos, tmp_path):
    out = tmp_path / "a" / "b" / "run"
    with exclusive(tmp_path / "a" / "b" / "run"):
        pass
    assert not (tmp_path / "a").exists()  # exclusive's own parents are taken away when it is done
    (tmp_path / "other.zarr").mkdir()
    cli(train_args(tmp_path / "other.zarr", out), watch=tmp_path)  # refused inside train: no a/b left
    assert not (tmp_path / "a").exists()


def test_a_stale_lock_of_a_dead_process_is_taken_over(run_dir, copy_of, capsys):
    from mamba_policy.cli import main

    run = copy_of(run_dir)
    lock = run.parent / f".{run.name}.lock"
    lock.write_text(str(dead_pid()))
    before = json.loads((run / "checkpoints/last/training_state/state.json").read_text())["progress"]["step"]
    assert main(["train", "--resume", str(run)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] > before and Path(summary["checkpoint"]).is_dir()
    assert not lock.exists()
    steps = steps_in_log(run)
    assert steps == sorted(set(steps))  # one line per step, none logged twice


@pytest.mark.slow
def test_two_train_processes_into_one_out(demos, tmp_path, capsys):
    """The real race: a second train while the first is writing is refused with the first's pid, and the
    run folder is the first's alone."""
    from mamba_policy.cli import main

    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-m", "mamba_policy.cli",
                              *map(str, train_args(demos, out, "train.epochs=1"))],
                             env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lock = tmp_path / ".run.lock"
    deadline = time.monotonic() + 120
    while not (lock.exists() and lock.read_text().strip() == str(first.pid)):
        assert first.poll() is None and time.monotonic() < deadline, "the first train never took its lock"
        time.sleep(0.02)
    first.send_signal(signal.SIGSTOP)  # however loaded the machine, the second starts while the first runs
    try:
        capsys.readouterr()
        rc = main([str(a) for a in train_args(demos, out, "policy.num_inference_steps=3")])
        err = capsys.readouterr().err
    finally:
        first.send_signal(signal.SIGCONT)
    _, first_err = first.communicate(timeout=300)
    assert first.returncode == 0, first_err[-2000:]
    assert rc == 2 and "being written by another process" in err and f"pid {first.pid}" in err, err
    assert json.loads((out / "run.json").read_text())["policy"]["num_inference_steps"] == 2  # the first's


# ------------------------------------------------------------------------------------------ refused writes


@pytest.mark.slow
def test_a_file_size_limit_during_training_keeps_the_last_checkpoint_and_resumes(run_dir, copy_of, tmp_path):
    run = copy_of(run_dir)
    last = run / "checkpoints" / "last"
    kept = tree(last)
    step = json.loads((last / "training_state" / "state.json").read_text())["progress"]["step"]
    # the weights file of the next checkpoint is ~3.6 MB: a 1 MB limit refuses it, as a full disk would
    res = run_cli(["train", "--resume", run], limit=1_000_000)
    one_line_error(res, "train", "File too large", "checkpoints/last", f"(step {step}) is kept", "--resume")
    assert tree(last) == kept, "the previous checkpoint changed"
    hidden = [p.name for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]
    assert hidden == [] and not [p for p in run.iterdir() if p.name.endswith(".tmp")]
    steps_in_log(run)  # every line whole
    res = run_cli(["train", "--resume", run])
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["epochs"] == 3 and summary["steps"] > step
    steps = steps_in_log(run)
    assert steps == sorted(set(steps))


@pytest.mark.slow
def test_a_file_size_limit_before_the_first_checkpoint_leaves_no_half_written_run(demos, tmp_path):
    watch = tmp_path / "w"
    watch.mkdir()
    before = tree(watch)
    res = run_cli(train_args(demos, watch / "runs" / "run"), limit=1000)  # run.json is larger
    one_line_error(res, "train", "run.json", "File too large", "nothing of the run is left")
    assert tree(watch) == before


def test_a_refused_log_line_is_taken_back_whole(tmp_path):
    from mamba_policy.fileio import WriteFailed
    from mamba_policy.layout import RunLayout
    from mamba_policy.train.rundir import RunLog as _Logger

    layout = RunLayout(tmp_path)
    logger = _Logger(layout, True)
    logger.log(1, loss=0.5)
    size = layout.log.stat().st_size
    code = ("import resource, sys\n"
            f"sys.path.insert(0, {str(ROOT / 'src')!r})\n"
            "from mamba_policy.layout import RunLayout\n"
            "from mamba_policy.train.rundir import RunLog as _Logger\n"
            f"logger = _Logger(RunLayout({str(tmp_path)!r}), True)\n"
            f"resource.setrlimit(resource.RLIMIT_FSIZE, ({size + 20}, {size + 20}))\n"
            "try:\n    logger.log(2, loss=0.25, note='x' * 200)\nexcept OSError as err:\n    print(type(err).__name__, err)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=cli_env())
    assert WriteFailed.__name__ in res.stdout and "log.jsonl" in res.stdout, res.stdout + res.stderr
    assert layout.log.stat().st_size == size and steps_in_log(tmp_path) == [1]
    logger.close()


# --------------------------------------------------------------------------------------- settings, teacher


@pytest.mark.parametrize("setting,named", [
    ("max_steps=0", "max_steps"), ("batch_size=0", "batch_size"), ("epochs=0", "epochs"),
    ("lr=inf", "lr"), ("lr=nan", "lr"), ("lr=-1", "lr"), ("grad_clip=0", "grad_clip"),
    ("ema_decay=2", "ema_decay"), ("val_ratio=1", "val_ratio"), ("log_every=0", "log_every"),
    ("lr_scheduler=nope", "lr_scheduler"), ("nope=1", "nope"),
])
def test_distill_settings_that_would_run_nothing_are_refused_before_work(cli, checkpoint, demos, tmp_path,
                                                                          setting, named):
    cli(["distill", checkpoint, "--data", demos, "--out", tmp_path / "student", setting], named, watch=tmp_path)
    assert not (tmp_path / "student").exists()


@pytest.mark.parametrize("override", ["train.lr=inf", "train.lr=nan", "train.eps=inf", "train.weight_decay=nan"])
def test_non_finite_training_rates_are_refused_before_any_step(cli, demos, tmp_path, override):
    cli(train_args(demos, tmp_path / "run", override), override.split("=")[0], watch=tmp_path)


def test_distill_refuses_a_teacher_of_another_task(cli, checkpoint, tmp_path):
    other = write_demos(tmp_path / "push.zarr", task="metaworld/push")
    cli(["distill", checkpoint, "--data", other, "--out", tmp_path / "student", "max_steps=1"],
        TASK, "metaworld/push", str(other), watch=tmp_path)


def test_distill_without_demonstrations_names_the_path(cli, checkpoint, tmp_path):
    cli(["distill", checkpoint, "--data", tmp_path / "gone.zarr", "--out", tmp_path / "student"], "gone.zarr",
        watch=tmp_path)


def test_distill_summary_names_a_checkpoint_that_exists(checkpoint, demos, tmp_path, capsys):
    from mamba_policy.cli import main

    out = tmp_path / "student"
    assert main(["distill", str(checkpoint), "--data", str(demos), "--out", str(out), "max_steps=2",
                 "checkpoint_every=0", *SMALL_DISTILL]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 2 and (Path(summary["checkpoint"]) / "model.safetensors").is_file()
    assert not (tmp_path / ".student.lock").exists()


@pytest.mark.parametrize("damage", ["{not json", '{"teacher": "x"}', "[]"])
def test_distill_resume_of_a_damaged_run_json(cli, tmp_path, damage):
    run = tmp_path / "student"
    run.mkdir()
    (run / "run.json").write_text(damage)
    cli(["distill", "--resume", run], "run.json", "damaged", watch=tmp_path)


def test_distill_resume_of_a_run_without_a_checkpoint_starts_it_over(checkpoint, demos, tmp_path, capsys):
    import dataclasses

    from mamba_policy.cli import main
    from mamba_policy.train.distill import make_run

    out = tmp_path / "student"
    out.mkdir()
    run = make_run(checkpoint, 1, ["max_steps=1", *SMALL_DISTILL], str(demos))
    (out / "run.json").write_text(json.dumps(dataclasses.asdict(run)))
    (out / "log.jsonl").write_text('{"step": 7, "loss": 1.0}\n{"step": 8, "lo')  # a killed run's half line
    assert main(["distill", "--resume", str(out)]) == 0
    assert steps_in_log(out) == [1]
    other = dataclasses.replace(run, data=str(tmp_path / "elsewhere.zarr"))
    (out / "run.json").write_text(json.dumps(dataclasses.asdict(other)))
    with pytest.raises(ValueError, match="already holds a run"):
        from mamba_policy.train.distill import distill
        distill(run, out)
