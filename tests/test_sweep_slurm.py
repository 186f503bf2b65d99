"""Sweeps on a real SLURM (the single-node cluster of scripts/slurm-local.sh, which `make test` starts): a sweep
runs and reports, a cancelled job is named and a rerun finishes only that cell, and resources the cluster lacks
are refused before anything is written."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mamba_policy.report import make_report
from mamba_policy.sweep import (CELL_DONE, SlurmExecutor, SlurmResourceError, SweepOptions, make_plan, sweep,
                                write_cell_spec)
from test_report import _csv
from test_sweep import _env, tiny_experiment

pytest.importorskip("submitit")


def _slurm_missing() -> str | None:
    """Why no SLURM answers here, or None."""
    if shutil.which("sinfo") is None:
        return "no SLURM here (sinfo not on PATH); scripts/slurm-local.sh start makes one (needs root and apt)"
    try:
        res = subprocess.run(["sinfo", "-h", "-o", "%P"], capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        return "sinfo did not answer in 20 s"
    if res.returncode != 0 or not res.stdout.strip():
        return f"SLURM does not answer: {(res.stderr or 'no partitions').strip().splitlines()[-1]}"
    return None


MISSING = _slurm_missing()
if MISSING and os.environ.get("MAMBA_POLICY_REQUIRE_SLURM"):  # `make test` started a cluster: it must answer
    raise RuntimeError(f"MAMBA_POLICY_REQUIRE_SLURM is set but {MISSING}")
pytestmark = [pytest.mark.skipif(MISSING is not None, reason=str(MISSING)), pytest.mark.timeout(420)]

SEED0, SEED1 = "metaworld_reach__dp3_tiny__seed0", "metaworld_reach__dp3_tiny__seed1"


def _sweep_cmd(exp: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "mamba_policy.cli", "sweep", str(exp), "--out", str(out), "--executor", "slurm",
            *extra]


def _cancel_arrays(out: Path) -> None:
    jobs = out / "submitit" / "jobs.json"
    if jobs.exists():
        ids = sorted({j.split("_")[0] for j in json.loads(jobs.read_text()).values()})
        subprocess.run(["scancel", *ids], capture_output=True, timeout=30)


@pytest.mark.slow
def test_a_tiny_sweep_runs_on_slurm_and_the_report_rebuilds_the_table(tmp_path):
    exp, out = tiny_experiment(tmp_path, epochs=2), tmp_path / "sweep"
    try:
        res = subprocess.run(_sweep_cmd(exp, out, "--cluster-profile", "local"), env=_env(), capture_output=True,
                             text=True, timeout=360)
    finally:
        _cancel_arrays(out)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "SLURM partition debug" in res.stdout or "SLURM partition" in res.stdout
    assert "waiting" in res.stdout and ("RUNNING" in res.stdout or "PENDING" in res.stdout), res.stdout
    assert "2 of 2 cell(s) finished" in res.stdout
    ids = json.loads((out / "submitit" / "jobs.json").read_text())
    assert sorted(ids) == [SEED0, SEED1] and len(set(ids.values())) == 2
    done = {k: json.loads((out / k / CELL_DONE).read_text()) for k in ids}
    assert all(d["summary"]["epochs"] == 2 for d in done.values())

    report = make_report(out)
    rows = _csv(Path(report["table_csv"]))
    assert len(rows) == 1 and rows[0]["n_seeds"] == "2" and rows[0]["seeds"] == "0 1"
    assert "Cells finished: 2 of 2" in Path(report["markdown"]).read_text()


@pytest.mark.slow
def test_a_cancelled_job_is_named_and_a_rerun_finishes_only_that_cell(tmp_path):
    exp, out = tiny_experiment(tmp_path, epochs=2), tmp_path / "sweep"
    cmd = _sweep_cmd(exp, out, "--cluster-profile", "local")
    try:
        with open(tmp_path / "first.log", "w") as log:
            proc = subprocess.Popen(cmd, env=_env(), stdout=log, stderr=subprocess.STDOUT)
            jobs, deadline = out / "submitit" / "jobs.json", time.time() + 120
            while not jobs.exists() and time.time() < deadline:
                assert proc.poll() is None, (tmp_path / "first.log").read_text()[-3000:]
                time.sleep(0.1)
            victim = json.loads(jobs.read_text())[SEED1]
            subprocess.run(["scancel", victim], check=True, timeout=30)
            assert proc.wait(timeout=300) == 1
        first = (tmp_path / "first.log").read_text()
        # cancelled while running: CANCELLED; while pending in the array: no record stays, the sweep says that
        said = [f"cancelled: {SEED1} (job {victim}) ended without finishing its cell; job state CANCELLED",
                f"gone from the queue: {SEED1} (job {victim}) ended without finishing its cell; job state gone from "
                f"the queue (last seen PENDING; cancelled?)"]
        assert any(s in first for s in said), first[-3000:]
        assert f"1 of 2 cell(s) finished; 1 did not ({SEED1}: job {victim} " in first
        assert (out / SEED0 / CELL_DONE).exists() and not (out / SEED1 / CELL_DONE).exists()
        done_before = (out / SEED0 / CELL_DONE).read_bytes()

        res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
    finally:
        _cancel_arrays(out)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert f"skipped {SEED0}: done" in res.stdout and "1 cell(s) to run" in res.stdout
    assert "1 of 1 cell(s) finished" in res.stdout
    assert (out / SEED0 / CELL_DONE).read_bytes() == done_before and (out / SEED1 / CELL_DONE).exists()
    assert list(json.loads((out / "submitit" / "jobs.json").read_text())) == [SEED1]


# ------------------------------------------------------------------------------------------------ the misleading cases


def test_gpus_the_cluster_lacks_are_refused_before_anything_is_written(tmp_path):
    exp, out = tiny_experiment(tmp_path), tmp_path / "sweep"
    # the default profile (a GPU cluster) on this GPU-less one: sbatch would reject the gres after the cell files
    res = subprocess.run(_sweep_cmd(exp, out, "--set", "slurm.cpus_per_task=1"), env=_env(), capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "gpus_per_node 1: partition debug has no GPUs" in res.stderr and "--cluster-profile" in res.stderr
    assert not out.exists()


def test_too_many_cpus_or_a_missing_partition_are_named_errors_before_anything_is_written(tmp_path):
    exp, out = tiny_experiment(tmp_path), tmp_path / "sweep"
    cpus = os.cpu_count()
    with pytest.raises(SlurmResourceError, match=f"cpus_per_task {cpus * 4} is more than the {cpus} CPU"):
        sweep(str(exp), SweepOptions(executor="slurm", cluster_profile="local", out=str(out),
                                     sets=[f"slurm.cpus_per_task={cpus * 4}"]), log=lambda *a: None)
    with pytest.raises(SlurmResourceError, match="partition 'nowhere' does not exist on this cluster; partitions: "):
        sweep(str(exp), SweepOptions(executor="slurm", cluster_profile="local", out=str(out),
                                     sets=["slurm.partition=nowhere"]), log=lambda *a: None)
    with pytest.raises(ValueError, match="unknown cluster profile 'moon'"):
        sweep(str(exp), SweepOptions(executor="slurm", cluster_profile="moon", out=str(out)), log=lambda *a: None)
    assert not out.exists()


def test_no_wait_says_the_jobs_were_submitted_never_finished(tmp_path):
    exp, out = tiny_experiment(tmp_path, epochs=2), tmp_path / "sweep"
    try:
        res = subprocess.run(_sweep_cmd(exp, out, "--cluster-profile", "local", "--no-wait"), env=_env(),
                             capture_output=True, text=True, timeout=120)
        ids = json.loads((out / "submitit" / "jobs.json").read_text())
    finally:
        _cancel_arrays(out)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"submitted 2 jobs (ids {ids[SEED0]}, {ids[SEED1]}); not waiting for them" in res.stdout
    assert "finished" not in res.stdout


def test_a_waiting_sweep_gives_up_on_a_pending_reason_that_cannot_resolve(tmp_path):
    # what a cluster without the partition check would do: 4x the node's CPUs pends forever (PartitionConfig)
    out = tmp_path / "sweep"
    plan = make_plan(str(tiny_experiment(tmp_path, seeds=(0,))), out=str(out),
                     sets=[f"slurm.cpus_per_task={4 * os.cpu_count()}"])
    for c in plan.cells:
        write_cell_spec(c)
    logs: list[str] = []
    ex = SlurmExecutor(plan.experiment, out / "submitit", log=logs.append, profile="local", poll_s=0.5)
    assert ex.resources.cpus_per_task == 4 * os.cpu_count() and ex.resources.gpus_per_node == 0
    with pytest.raises(SlurmResourceError):
        ex.check(plan.cells)
    try:
        t0 = time.time()
        outcomes = ex.wait(plan.cells, ex.submit(plan.cells))
    finally:
        _cancel_arrays(out)
    assert time.time() - t0 < 60
    assert [o.ok for o in outcomes] == [False] and "cannot start: PartitionConfig" in outcomes[0].message
    assert any("giving up on" in line and "PartitionConfig" in line for line in logs), logs

