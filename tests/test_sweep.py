"""Sweeps: the presets' cells, clear refusals, the executors, kill + rerun, submitit."""

import json
import os
import signal
import subprocess
import sys
import time
from itertools import product
from pathlib import Path

import numpy as np
import pytest

from mamba_policy.evaluate import wilson_interval
from mamba_policy.layout import RunLayout
from mamba_policy.report import make_report
from mamba_policy.sweep import (CELL_DONE, LocalExecutor, SlurmExecutor, SweepOptions, cell_status,
                                cluster_resources, list_experiments, load_experiment, make_executor, make_plan,
                                plan_cells, restore_cells, simulator_missing, sweep, write_cell_spec)
from test_report import _csv
from test_train import TINY, synthetic_demos

ROOT = Path(__file__).resolve().parents[1]
ADROIT_MISSING = simulator_missing("adroit/door") is not None


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT / "src"), OMP_NUM_THREADS="1")


def tiny_experiment(tmp_path: Path, *, seeds=(0, 1), epochs: int = 10, final_episodes: int = 0,
                    extra: str = "") -> Path:
    """A sweep that trains in seconds: tiny DP3 on synthetic demos of metaworld/reach's shapes."""
    data = tmp_path / "demos.zarr"
    if not data.exists():
        synthetic_demos(data)
    overrides = [*TINY, f"train.epochs={epochs}", "train.batch_size=8", "train.warmup_steps=3",
                 "train.eval_every=0", "train.checkpoint_every=1", "train.threads=1"]
    path = tmp_path / "tiny.yaml"
    path.write_text(
        "name: tiny\nmetric: SR_5\ntasks: [metaworld/reach]\n"
        "methods:\n  - {name: dp3_tiny, preset: dp3_small, label: DP3 tiny}\n"
        f"seeds: {list(seeds)}\ntrain_preset: cpu\noverrides: {json.dumps(overrides)}\n"
        f"final_eval_episodes: {final_episodes}\nfinal_eval_envs: 1\n"
        f"data: {{metaworld/reach: {data}}}\n{extra}")
    return path


# ------------------------------------------------------------------------------------------------ presets


def test_main_table_dry_run_lists_tasks_x_methods_x_three_seeds(tmp_path, capsys):
    plan = make_plan("main_table", out=str(tmp_path / "mt"))
    tasks = ["adroit/hammer", "adroit/door", "adroit/pen", "metaworld/assembly", "metaworld/disassemble",
             "metaworld/stick-push"]
    cells = [(c.spec.task, c.spec.method, c.spec.seed) for c in plan.cells]
    assert sorted(cells) == sorted(product(tasks, ["dp3", "mamba_policy"], [0, 1, 2]))
    assert all(c.run_dir.name == f"{c.spec.task.replace('/', '_')}__{c.spec.method}__seed{c.spec.seed}"
               for c in plan.cells)
    if ADROIT_MISSING:
        assert {plan.statuses[c.key] for c in plan.cells if c.spec.task.startswith("adroit/")} == {"no simulator"}
        assert {plan.statuses[c.key] for c in plan.cells if c.spec.task.startswith("metaworld/")} == {"new"}
    lines: list[str] = []
    assert sweep("main_table", SweepOptions(dry_run=True, out=str(tmp_path / "mt")), log=lines.append) == []
    assert not (tmp_path / "mt").exists(), "a dry run writes nothing"
    text = "\n".join(lines)
    assert "36 cells = 6 tasks × 2 methods × 3 seeds" in text
    for c in plan.cells:  # one line per cell: task, method, seed, status, run dir
        assert any(line.split()[1:4] == [c.spec.task, c.spec.method, str(c.spec.seed)]
                   and plan.statuses[c.key] in line and c.run_dir.name in line for line in lines[2:])
    if ADROIT_MISSING:
        assert "run the others with --tasks metaworld/assembly,metaworld/disassemble,metaworld/stick-push" in text
    # the same through the command line, with a task filter by suite
    from mamba_policy.cli import main

    assert main(["sweep", "main_table", "--dry-run", "--out", str(tmp_path / "mt"), "--tasks", "metaworld"]) == 0
    out = capsys.readouterr().out
    assert "18 cells = 3 tasks × 2 methods × 3 seeds" in out
    assert "adroit" not in out


def test_a_seed_filter_runs_part_of_a_study_and_keeps_its_record(tmp_path, capsys):
    from mamba_policy.cli import main

    out = tmp_path / "mt"
    assert main(["sweep", "main_table", "--dry-run", "--out", str(out), "--tasks", "metaworld",
                 "--seeds", "2", "--seeds", "0"]) == 0
    text = capsys.readouterr().out
    assert "12 cells = 3 tasks × 2 methods × 2 seeds" in text
    plan = make_plan("main_table", out=str(out), tasks=["metaworld"], seeds=[2])
    assert {c.spec.seed for c in plan.cells} == {2} and plan.experiment.seeds == [0, 1, 2]
    with pytest.raises(ValueError, match=r"--seeds 7: the experiment's seeds are 0, 1, 2"):
        make_plan("main_table", out=str(out), seeds=[7])
    with pytest.raises(SystemExit, match="--seeds takes integers"):
        main(["sweep", "main_table", "--dry-run", "--out", str(out), "--seeds", "first"])
    # a real (tiny) sweep of one seed writes the whole seed list into its record, so the report plans for both
    tiny, run_out = tiny_experiment(tmp_path, epochs=1), tmp_path / "tiny"
    sweep(str(tiny), SweepOptions(out=str(run_out), seeds=[1]), log=lambda *a: None)
    record = json.loads((run_out / "sweep.json").read_text())
    assert record["experiment"]["seeds"] == [0, 1]
    assert sorted(p.name for p in run_out.iterdir() if p.is_dir()) == ["metaworld_reach__dp3_tiny__seed1"]


@pytest.mark.skipif(not ADROIT_MISSING, reason="Adroit is implemented")
def test_a_task_without_simulator_is_refused_with_the_filter_to_use(tmp_path):
    with pytest.raises(ValueError, match=r"need a simulator.*--tasks metaworld/assembly"):
        sweep("main_table", SweepOptions(out=str(tmp_path / "mt")), log=lambda *a: None)
    assert not (tmp_path / "mt").exists()


def test_every_preset_and_budget_plans_valid_cells(tmp_path):
    names = list_experiments()
    assert {"main_table", "efficiency", "ssm_variants", "components", "horizon"} <= set(names)
    for name in names:
        full = load_experiment(name)
        assert full.train_preset == "paper" and full.seeds == [0, 1, 2] and full.final_eval_episodes >= 100
        assert full.budgets, f"{name} offers no reduced budget"
        for budget in [None, *full.budgets]:
            exp = load_experiment(name, budget)
            cells = plan_cells(exp, tmp_path / name)  # resolves every cell's policy and training config
            assert len(cells) == len(exp.tasks) * len(exp.methods) * len(exp.seeds)
    horizon = load_experiment("horizon")
    assert horizon.metric == "SR_1"
    from mamba_policy.train import load_run_config

    for m in horizon.methods:
        pc = load_run_config("adroit/pen", m.preset, "paper", m.overrides).policy
        assert (pc.horizon, pc.n_obs_steps, pc.n_action_steps) == (int(m.name.split("_T")[1]), 2, 3)
    cpu = load_experiment("main_table", "cpu")
    assert cpu.budget == "cpu" and cpu.train_preset == "cpu" and "policy.down_dims=[64,128,256]" in cpu.overrides
    assert load_experiment("main_table", "cpu", ["seeds=[0]", "final_eval_envs=3"]).seeds == [0]
    # equal compute as step counts: a budget's method_overrides come after each method's own step count
    steps = {c.method.name: load_run_config(c.spec.task, c.spec.preset, "paper", c.spec.overrides).train.max_steps
             for c in plan_cells(load_experiment("equal_compute"), tmp_path / "ec") if c.spec.seed == 0}
    assert steps == {"dp3": 280, "mamba_policy": 1010, "mamba_policy_released": 1285,
                     "mamba_policy_280steps": 280, "mamba_policy_released_280steps": 280}
    smoke = plan_cells(load_experiment("equal_compute", "smoke"), tmp_path / "ec-smoke")
    assert {load_run_config(c.spec.task, c.spec.preset, "paper", c.spec.overrides).train.max_steps
            for c in smoke} == {6}


def test_bad_experiments_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown experiment 'nope'.*main_table"):
        load_experiment("nope")
    with pytest.raises(ValueError, match="no budget 'huge'; budgets: cpu, smoke"):
        load_experiment("main_table", "huge")
    with pytest.raises(ValueError, match="invalid experiment"):
        load_experiment("main_table", None, ["no_such_field=1"])
    with pytest.raises(ValueError, match="--set takes key=value"):
        load_experiment("main_table", None, ["seeds"])
    base = tiny_experiment(tmp_path).read_text()
    cases = {
        "train.seed comes from the experiment's seeds": base.replace('"train.threads=1"', '"train.seed=3"'),
        "metric must be one of": base.replace("metric: SR_5", "metric: SR_2"),
        "unknown task 'metaworld/nope'": base.replace("tasks: [metaworld/reach]", "tasks: [metaworld/nope]"),
        "data names tasks that are not in the experiment": base.replace("data: {metaworld/reach",
                                                                        "data: {metaworld/push"),
        "method names must be unique": base.replace("methods:\n", "methods:\n  - {name: dp3_tiny}\n"),
    }
    for message, text in cases.items():
        path = tmp_path / "bad.yaml"
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            load_experiment(path)
    exp = load_experiment(tiny_experiment(tmp_path))
    with pytest.raises(ValueError, match="--tasks push matches none"):
        plan_cells(exp, tmp_path / "o", tasks=["push"])
    with pytest.raises(ValueError, match="unknown policy preset"):
        plan_cells(load_experiment(tiny_experiment(tmp_path), sets=["methods=[{name: nope}]"]), tmp_path / "o")


def test_a_cell_started_with_another_configuration_is_refused(tmp_path):
    exp_path = tiny_experiment(tmp_path)
    for cell in plan_cells(load_experiment(exp_path), tmp_path / "out"):
        write_cell_spec(cell)
        assert cell_status(cell) == "new"
    changed = plan_cells(load_experiment(exp_path, sets=["final_eval_episodes=5"]), tmp_path / "out")
    assert cell_status(changed[0]) == "changed"
    with pytest.raises(ValueError, match="different configuration"):
        sweep(str(exp_path), SweepOptions(out=str(tmp_path / "out"), sets=["final_eval_episodes=5"]), log=lambda *a: None)
    # the number of evaluation processes does not change results: not a different cell
    assert cell_status(plan_cells(load_experiment(exp_path, sets=["final_eval_envs=2"]), tmp_path / "out")[0]) == "new"


def test_finished_cells_restored_from_an_archive_are_not_run_again(tmp_path, monkeypatch):
    import dataclasses

    exp_path = tiny_experiment(tmp_path)
    archive = tmp_path / "archive"
    for cell in plan_cells(load_experiment(exp_path), archive):  # as another machine's sweep left them
        write_cell_spec(cell)
        (cell.run_dir / "summary.json").write_text(json.dumps({"steps": 7 + cell.spec.seed}))
        (cell.run_dir / CELL_DONE).write_text(json.dumps({"cell": dataclasses.asdict(cell.spec), "summary": {}}))
    other = plan_cells(load_experiment(exp_path, sets=["final_eval_episodes=5"]), tmp_path / "other")
    messages = []
    assert restore_cells(other, archive, messages.append) == []  # not the same cells: nothing is taken
    assert "different configuration (final_eval_episodes)" in messages[0]
    assert all(cell_status(c) == "new" for c in other)

    out = tmp_path / "out"
    cells = plan_cells(load_experiment(exp_path), out)
    write_cell_spec(cells[1])
    (cells[1].run_dir / "log.jsonl").write_text("{}\n")  # seed 1 started here: its own run is kept
    messages.clear()
    assert restore_cells(cells, archive, messages.append) == [cells[0].key]
    assert cell_status(cells[0]) == "done" and cell_status(cells[1]) == "restart"
    assert json.loads((cells[0].run_dir / "summary.json").read_text()) == {"steps": 7}
    assert any("has a run of its own" in m for m in messages)
    # the sweep's own --restore: with every cell restored, nothing runs
    log = []
    monkeypatch.setattr(sys, "argv", ["mamba-policy", "sweep", "tiny", "--restore", "A"])
    assert sweep(str(exp_path), SweepOptions(out=str(tmp_path / "fresh"), restore=str(archive)), log=log.append) == []
    assert "restored 2 finished cell(s)" in " ".join(log) and "every cell is done" in log[-1]
    # the sweep record keeps every distinct command that worked on the folder, in order, each once
    for argv in (["mamba-policy", "sweep", "tiny", "--seeds", "1"], ["mamba-policy", "sweep", "tiny", "--restore", "A"]):
        monkeypatch.setattr(sys, "argv", argv)
        sweep(str(exp_path), SweepOptions(out=str(tmp_path / "fresh")), log=log.append)
    record = json.loads((tmp_path / "fresh" / "sweep.json").read_text())
    assert record["commands"] == ["mamba-policy sweep tiny --restore A", "mamba-policy sweep tiny --seeds 1"]
    assert record["command"] == "mamba-policy sweep tiny --restore A"  # the last one
    with pytest.raises(FileNotFoundError, match="no folder"):
        restore_cells(cells, tmp_path / "nowhere")


def test_cells_restore_into_a_checkout_at_another_path_but_not_onto_other_demos(tmp_path):
    import dataclasses

    import zarr

    from mamba_policy.sweep.cells import demos_digest

    def archive_of(root: Path) -> Path:  # a finished study, as another checkout left it
        for cell in plan_cells(load_experiment(tiny_experiment(root)), root / "archive"):
            write_cell_spec(cell)
            (cell.run_dir / CELL_DONE).write_text(json.dumps({"cell": dataclasses.asdict(cell.spec), "summary": {}}))
        return root / "archive"

    archive = archive_of(tmp_path / "first")
    moved = plan_cells(load_experiment(tiny_experiment(tmp_path / "moved")), tmp_path / "moved" / "out")
    assert moved[0].spec.data != json.loads((archive / moved[0].key / CELL_DONE).read_text())["cell"]["data"]
    assert moved[0].spec.demos and moved[0].spec.demos == demos_digest(tmp_path / "first" / "demos.zarr")
    assert restore_cells(moved, archive, lambda *a: None) == [c.key for c in moved]

    other = tmp_path / "other"  # the same file name, but demonstrations collected another way
    zarr.open_group(str(tiny_experiment(other).parent / "demos.zarr"), mode="a").attrs["seeds"] = [7, 8]
    messages = []
    cells = plan_cells(load_experiment(other / "tiny.yaml"), other / "out")
    assert restore_cells(cells, archive, messages.append) == []
    assert "different configuration (demos)" in messages[0]
    # a record from before its demos existed (no digest) is compared by the demonstrations' file name alone
    legacy = tmp_path / "legacy"
    for cell in plan_cells(load_experiment(tiny_experiment(other)), legacy):
        spec = dict(dataclasses.asdict(cell.spec), data=f"/elsewhere/{Path(cell.spec.data).name}")
        spec.pop("demos")
        cell.run_dir.mkdir(parents=True)
        (cell.run_dir / CELL_DONE).write_text(json.dumps({"cell": spec, "summary": {}}))
    assert len(restore_cells(cells, legacy, lambda *a: None)) == 2
    assert demos_digest(tmp_path / "nowhere.zarr") == ""


# ------------------------------------------------------------------------------------------------ running


def _state_epoch(run_dir: Path) -> int:
    try:
        return json.loads((run_dir / "checkpoints/last/training_state/state.json").read_text())["progress"]["epoch"]
    except (FileNotFoundError, json.JSONDecodeError):
        return -1


@pytest.mark.slow
def test_killed_sweep_skips_finished_cells_resumes_the_rest_and_reports(tmp_path):
    exp = tiny_experiment(tmp_path, final_episodes=1)
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "mamba_policy.cli", "sweep", str(exp), "--out", str(out), "--jobs", "1"]
    first, second = out / "metaworld_reach__dp3_tiny__seed0", out / "metaworld_reach__dp3_tiny__seed1"
    with open(tmp_path / "first.log", "w") as log:
        proc = subprocess.Popen(cmd, env=_env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.time() + 240
        while time.time() < deadline and not ((first / CELL_DONE).exists() and _state_epoch(second) >= 2):
            assert proc.poll() is None, (tmp_path / "first.log").read_text()[-3000:]
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its cells, like a crash or scancel
        proc.wait()
    killed_at = _state_epoch(second)
    assert (first / CELL_DONE).exists() and 2 <= killed_at < 10, "kill the second cell mid-training"
    assert not (second / CELL_DONE).exists()
    done_before = (first / CELL_DONE).read_bytes()

    assert make_plan(str(exp), out=str(out)).statuses == {first.name: "done",
                                                           second.name: f"resume@epoch {killed_at}"}

    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert f"skipped {first.name}: done" in res.stdout and "1 cell(s) to run (1 resumed)" in res.stdout
    assert (first / CELL_DONE).read_bytes() == done_before
    assert f"resumed {second} at epoch {killed_at}" in (second / "cell.log").read_text()
    cells = [json.loads((d / CELL_DONE).read_text()) for d in (first, second)]
    assert cells[0]["summary"]["steps"] == cells[1]["summary"]["steps"] > 0
    assert cells[0]["summary"]["epochs"] == cells[1]["summary"]["epochs"] == 10
    assert all(c["final_eval"]["episodes"] == 1 for c in cells)
    assert "every cell is done" in subprocess.run(cmd, env=_env(), capture_output=True, text=True,
                                                  timeout=120).stdout

    report = make_report(out)
    rates = [c["final_eval"]["success_rate"] for c in cells]
    k = sum(c["final_eval"]["successes"] for c in cells)
    table = _csv(Path(report["table_csv"]))[0]
    assert float(table["final_mean"]) == pytest.approx(np.mean(rates), abs=1e-6)
    assert float(table["final_std"]) == pytest.approx(np.std(rates), abs=1e-6)
    assert int(table["final_pooled_episodes"]) == 2 and int(table["final_pooled_successes"]) == k
    lo, hi = wilson_interval(k, 2)
    assert (float(table["final_pooled_ci95_lo"]), float(table["final_pooled_ci95_hi"])) == pytest.approx((lo, hi),
                                                                                                          abs=1e-6)
    assert table["SR_5_mean"] == "", "no evaluation ran during training: SR_K is not a number"
    md = Path(report["markdown"]).read_text()
    assert f"{k}/2 [{100 * lo:.1f}, {100 * hi:.1f}]" in md and "Cells finished: 2 of 2" in md
    for p in report["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_slurm_executor_runs_cells_through_submitit(tmp_path):
    pytest.importorskip("submitit")
    exp = tiny_experiment(tmp_path, seeds=(0,), epochs=2)
    out = tmp_path / "sweep"
    logs: list[str] = []
    options = SweepOptions(executor="slurm", cluster="local", out=str(out), sets=["slurm.gpus_per_node=0"])
    outcomes = sweep(str(exp), options, log=logs.append)
    assert [o.ok for o in outcomes] == [True], "\n".join(logs)
    done = json.loads((out / "metaworld_reach__dp3_tiny__seed0" / CELL_DONE).read_text())
    assert done["summary"]["epochs"] == 2 and done["final_eval"] is None
    assert json.loads((out / "submitit" / "jobs.json").read_text())
    assert sweep(str(exp), SweepOptions(executor="slurm", cluster="local", out=str(out)), log=logs.append) == []
    assert "every cell is done" in logs[-1]


def test_executors_refuse_before_running_and_map_the_experiment_resources(tmp_path):
    exp = load_experiment(tiny_experiment(tmp_path), sets=["slurm.partition=gpu", "slurm.mem_gb=32",
                                                           "slurm.additional={account: lab}"])
    with pytest.raises(ValueError, match="--executor must be local or slurm, got 'ray'"):
        make_executor(SweepOptions(executor="ray"), exp, tmp_path)
    local = make_executor(SweepOptions(jobs=0), exp, tmp_path)
    assert isinstance(local, LocalExecutor)
    with pytest.raises(ValueError, match="--jobs must be ≥ 1, got 0"):
        local.check([])
    slurm = make_executor(SweepOptions(executor="slurm", jobs=4), exp, tmp_path / "sweep")
    assert isinstance(slurm, SlurmExecutor) and slurm.folder == tmp_path / "sweep" / "submitit"
    assert slurm.parameters() == {"name": "mp-tiny", "timeout_min": 2880, "cpus_per_task": 8, "gpus_per_node": 1,
                                  "mem_gb": 32.0, "slurm_partition": "gpu", "slurm_array_parallelism": 4,
                                  "slurm_additional_parameters": {"account": "lab"}}
    # submitit's local backend takes no cpus_per_task; one job at a time leaves the parallelism to SLURM
    one = make_executor(SweepOptions(executor="slurm", cluster="local"), exp, tmp_path)
    assert "cpus_per_task" not in one.parameters() and one.jobs is None


def test_the_cluster_profile_gives_the_resources_and_the_experiment_changes_them(tmp_path):
    pytest.importorskip("submitit")
    exp = make_plan(str(tiny_experiment(tmp_path)), out=str(tmp_path / "s"),
                    sets=["slurm.qos=high", "slurm.additional={constraint: a100}"]).experiment
    r = cluster_resources("gpu", exp.slurm)
    assert (r.cpus_per_task, r.gpus_per_node, r.timeout_min, r.qos, r.additional) == (8, 1, 2880, "high",
                                                                                       {"constraint": "a100"})
    assert cluster_resources("local").gpus_per_node == 0
    params = SlurmExecutor(exp, tmp_path, profile="gpu").parameters()
    assert params["slurm_qos"] == "high" and params["gpus_per_node"] == 1 and "slurm_partition" not in params


def test_the_cell_entry_point_refuses_what_is_not_a_cell(tmp_path):
    usage = subprocess.run([sys.executable, "-m", "mamba_policy.sweep"], env=_env(), capture_output=True, text=True)
    assert usage.returncode == 2 and "usage: python -m mamba_policy.sweep CELL_DIR" in usage.stderr
    res = subprocess.run([sys.executable, "-m", "mamba_policy.sweep", str(tmp_path)], env=_env(),
                         capture_output=True, text=True)
    assert res.returncode != 0 and f"has no {RunLayout.CELL_SPEC}" in res.stderr


@pytest.mark.slow
def test_a_cell_collects_missing_demos_then_trains(tmp_path):
    """The first cell of a task collects its demos under the sweep's lock, which must not be collect's own."""
    from mamba_policy.sweep.cells import run_cell, write_cell_spec

    exp = tiny_experiment(tmp_path, seeds=(0,), epochs=1)
    missing = tmp_path / "collected" / "reach.zarr"
    text = exp.read_text().replace(str(tmp_path / "demos.zarr"), str(missing))
    exp.write_text(text.replace('"train.threads=1"', '"train.threads=1", "train.demos=1"'))
    (cell,) = make_plan(str(exp), out=str(tmp_path / "sweep")).cells
    write_cell_spec(cell)
    done = run_cell(cell.run_dir, log=lambda *a: None)
    assert missing.is_dir() and done["summary"]["steps"] > 0
    import zarr

    assert zarr.open_group(str(missing), mode="r").attrs["task_id"] == "metaworld/reach"


def test_a_budget_may_swap_the_tasks_and_keep_some_methods(tmp_path):
    exp = load_experiment("horizon", "cpu")
    assert exp.tasks == ["metaworld/stick-push"]
    assert [m.name for m in exp.methods] == ["mamba_policy_T4", "mamba_policy_T8", "mamba_policy_T16",
                                             "dp3_T4", "dp3_T8", "dp3_T16"]
    assert load_experiment("horizon").tasks == ["adroit/pen"] and len(load_experiment("horizon").methods) == 8
    path = tmp_path / "bad.yaml"
    path.write_text("base: horizon\nbudgets:\n  cpu:\n    methods: [mamba_policy_T4, dp3_T64]\n")
    with pytest.raises(ValueError, match="dp3_T64"):
        load_experiment(str(path), "cpu")
