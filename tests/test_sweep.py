"""Sweeps and reports: the presets' cells, clear refusals, kill + rerun, submitit, and the report's numbers."""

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
from mamba_policy.report import make_report
from mamba_policy.sweep import (CELL_DONE, CellSpec, cell_status, list_experiments, load_experiment, make_plan,
                                plan_cells, simulator_missing, sweep, write_cell_spec)
from mamba_policy.train import sr_k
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
    assert sweep("main_table", dry_run=True, out=str(tmp_path / "mt"), log=lines.append) == []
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


@pytest.mark.skipif(not ADROIT_MISSING, reason="Adroit is implemented")
def test_a_task_without_simulator_is_refused_with_the_filter_to_use(tmp_path):
    with pytest.raises(ValueError, match=r"need a simulator.*--tasks metaworld/assembly"):
        sweep("main_table", out=str(tmp_path / "mt"), log=lambda *a: None)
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
        sweep(str(exp_path), out=str(tmp_path / "out"), sets=["final_eval_episodes=5"], log=lambda *a: None)
    # the number of evaluation processes does not change results: not a different cell
    assert cell_status(plan_cells(load_experiment(exp_path, sets=["final_eval_envs=2"]), tmp_path / "out")[0]) == "new"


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
    outcomes = sweep(str(exp), executor="slurm", cluster="local", out=str(out), sets=["slurm.gpus_per_node=0"],
                     log=logs.append)
    assert [o.ok for o in outcomes] == [True], "\n".join(logs)
    done = json.loads((out / "metaworld_reach__dp3_tiny__seed0" / CELL_DONE).read_text())
    assert done["summary"]["epochs"] == 2 and done["final_eval"] is None
    assert json.loads((out / "submitit" / "jobs.json").read_text())
    assert sweep(str(exp), executor="slurm", cluster="local", out=str(out), log=logs.append) == []
    assert "every cell is done" in logs[-1]


# ------------------------------------------------------------------------------------------------ report


def _csv(path: Path) -> list[dict]:
    import csv

    with open(path) as f:
        return list(csv.DictReader(f))


def _fake_cell(root: Path, task: str, method: str, seed: int, rates: list[float], final: tuple[int, int] | None):
    """A finished cell as `run_cell` leaves it, with evaluation history and final successes chosen by hand."""
    d = root / f"{task.replace('/', '_')}__{method}__seed{seed}"
    d.mkdir(parents=True)
    spec = CellSpec("hand", task, method, method, seed, "paper", [], "demos.zarr", 100, 1000, label=method.upper())
    (d / "cell.json").write_text(json.dumps(spec.__dict__))
    history = [{"epoch": 200 * (i + 1), "step": 1000 * (i + 1), "success_rate": r} for i, r in enumerate(rates)]
    summary = {"steps": 1000 * len(rates), "epochs": 200 * len(rates), "eval_history": history,
               "train_seconds": 10.0, **{f"SR_{k}": sr_k(history, k) for k in (1, 3, 5)}}
    fe = None
    if final:
        fe = {"success_rate": final[0] / final[1], "successes": final[0], "episodes": final[1],
              "ci95": list(wilson_interval(*final)), "seed": 1000}
    (d / CELL_DONE).write_text(json.dumps({"cell": spec.__dict__, "summary": summary, "final_eval": fe}))


def test_report_of_a_hand_made_sweep_has_the_numbers_computed_by_hand(tmp_path):
    root = tmp_path / "sweep"
    root.mkdir()
    exp = {"name": "hand", "metric": "SR_5", "tasks": ["metaworld/assembly", "adroit/pen"],
           "methods": [{"name": "dp3"}, {"name": "mp"}], "train_preset": "paper", "budgets": {}}
    (root / "sweep.json").write_text(json.dumps({"experiment": exp}))
    # best rates per seed: SR_1 45 / 60 / 55 -> the paper's example 53.3 ± 6.2 (population std)
    hist = {0: [0.10, 0.45, 0.30, 0.20, 0.40, 0.35], 1: [0.60, 0.50, 0.50, 0.40, 0.30], 2: [0.55, 0.55, 0.50]}
    finals = {0: (30, 100), 1: (40, 100), 2: (50, 100)}
    for seed in (0, 1, 2):
        _fake_cell(root, "metaworld/assembly", "mp", seed, hist[seed], finals[seed])
        _fake_cell(root, "metaworld/assembly", "dp3", seed, [0.2, 0.2], (20, 100))
        _fake_cell(root, "adroit/pen", "mp", seed, [1.0], (100, 100))
    (root / "adroit_pen__dp3__seed0").mkdir()
    (root / "adroit_pen__dp3__seed0" / "cell.json").write_text("{}")  # started, not finished

    report = make_report(root)
    rows = {(r["task"], r["method"]): r for r in _csv(Path(report["table_csv"]))}
    mp = rows[("metaworld/assembly", "mp")]
    sr5 = [np.mean(sorted(h, reverse=True)[:5]) for h in hist.values()]
    sr3 = [np.mean(sorted(h, reverse=True)[:3]) for h in hist.values()]
    assert float(mp["SR_1_mean"]) == pytest.approx(np.mean([0.45, 0.60, 0.55]), abs=1e-6)
    assert float(mp["SR_1_std"]) == pytest.approx(np.std([0.45, 0.60, 0.55]), abs=1e-6)  # ddof 0
    assert float(mp["SR_3_mean"]) == pytest.approx(np.mean(sr3), abs=1e-6)
    assert float(mp["SR_5_mean"]) == pytest.approx(np.mean(sr5), abs=1e-6)
    assert float(mp["SR_5_std"]) == pytest.approx(np.std(sr5), abs=1e-6)
    assert float(mp["final_mean"]) == pytest.approx(0.4, abs=1e-6)
    assert float(mp["final_std"]) == pytest.approx(np.std([0.3, 0.4, 0.5]), abs=1e-6)
    assert (int(mp["final_pooled_successes"]), int(mp["final_pooled_episodes"])) == (120, 300)
    lo, hi = wilson_interval(120, 300)
    assert float(mp["final_pooled_ci95_lo"]) == pytest.approx(lo, abs=1e-6)
    assert float(mp["gap_SR_5"]) == pytest.approx(np.mean(sr5) - 0.4, abs=1e-6)
    assert mp["seeds"] == "0 1 2" and mp["n_seeds"] == "3"
    assert rows[("adroit/pen", "mp")]["SR_5_mean"] == "1.0"
    assert ("adroit/pen", "dp3") not in rows

    md = Path(report["markdown"]).read_text()
    assert "| SR_5 | SR_3 | SR_1 |" in md
    assert f"{100 * np.mean(sr5):.1f} ± {100 * np.std(sr5):.1f} | {100 * np.mean(sr3):.1f} ± {100 * np.std(sr3):.1f} " \
           f"| 53.3 ± 6.2 |" in md
    lo0, hi0 = wilson_interval(30, 100)
    assert f"s0: 30.0 [{100 * lo0:.1f}, {100 * hi0:.1f}]" in md
    assert f"120/300 [{100 * lo:.1f}, {100 * hi:.1f}]" in md and "40.0 ± 8.2" in md
    # the methods × tasks table in the shape of the paper's Table I, with the average over tasks
    avg = (np.mean(sr5) + 1.0) / 2
    assert f"| MP | {100 * np.mean(sr5):.1f} ± {100 * np.std(sr5):.1f} | 100.0 ± 0.0 | {100 * avg:.1f} |" in md
    assert "| DP3 | 20.0 ± 0.0 | – | – |" in md
    assert "Cells finished: 9 of 10" in md and "`adroit_pen__dp3__seed0`" in md
    cells = _csv(Path(report["cells_csv"]))
    assert len(cells) == 9 and {c["final_episodes"] for c in cells} == {"100"}
    for p in report["plots"]:
        assert Path(p).stat().st_size > 10_000 and Path(p).read_bytes()[:4] == b"\x89PNG"
