"""`mamba-policy sweep`: the paper's tables as tasks × methods × seeds, one independent run per cell.

An experiment file (``presets/experiments/*.yaml`` or any YAML path) names the tasks, the methods (a policy
preset plus overrides), the seeds, the training preset and the size of the final evaluation. Its top level is
the full budget (the paper's); ``budgets`` holds named reductions selected with ``--budget``.

Each cell is a run directory named ``<suite>_<task>__<method>__seed<seed>`` under the sweep folder holding
``cell.json`` (what the cell is), the training run (``run.json``, ``log.jsonl``, ``checkpoints/``,
``summary.json``), ``final_eval/eval_info.json`` (the final EMA checkpoint over many fresh episodes) and, last,
``cell_done.json``, written atomically. A rerun skips cells with ``cell_done.json``, resumes the ones with a
checkpoint and starts the others afresh, so killing a sweep loses at most the epochs since each cell's last
checkpoint. Cells run in subprocesses (``--executor local``, K at a time) or as a SLURM job array through
submitit (``--executor slurm``); both call :func:`run_cell` on the cell directory.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

from omegaconf import DictConfig, OmegaConf

from .fileio import atomic_write_text
from .config import PRESET_DIR

CELL_SPEC = "cell.json"
CELL_DONE = "cell_done.json"
FINAL_EVAL_DIR = "final_eval"
SWEEP_SPEC = "sweep.json"
METRICS = ("SR_1", "SR_3", "SR_5")
DEMO_SEED = 0  # missing demos are collected with this seed, whichever cell (training seed) needs them first
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


# ------------------------------------------------------------------------------------------------ schema


@dataclass
class Method:
    """One row of a table: a policy preset and the overrides that make it this method."""

    name: str = ""  # unique in the experiment; part of the run directory's name
    preset: Optional[str] = None  # policy preset (default: the name)
    overrides: list[str] = field(default_factory=list)  # policy.* / train.*, after the experiment's
    label: Optional[str] = None  # shown in tables (default: the name)


@dataclass
class Budget:
    """A named reduction of the full budget; unset fields keep the experiment's values."""

    description: str = ""
    train_preset: Optional[str] = None
    overrides: list[str] = field(default_factory=list)  # appended after the experiment's overrides
    seeds: Optional[list[int]] = None
    final_eval_episodes: Optional[int] = None
    final_eval_envs: Optional[int] = None


@dataclass
class SlurmConfig:
    """Resources of one cell's SLURM job (submitit's AutoExecutor parameters)."""

    partition: Optional[str] = None
    timeout_min: int = 2880
    cpus_per_task: int = 8
    gpus_per_node: int = 1
    mem_gb: Optional[float] = None
    additional: dict[str, Any] = field(default_factory=dict)  # extra sbatch options, e.g. {account: foo}


@dataclass
class Experiment:
    """Tasks × methods × seeds, each cell trained and then evaluated on ``final_eval_episodes`` episodes."""

    name: str = ""
    description: str = ""
    paper: str = ""  # which table of the paper this reproduces (reference-spec §9.x)
    metric: str = "SR_5"  # the paper's headline metric for this table: SR_1, SR_3 or SR_5
    tasks: list[str] = field(default_factory=list)
    methods: list[Method] = field(default_factory=list)
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    train_preset: str = "paper"
    overrides: list[str] = field(default_factory=list)  # applied to every cell
    final_eval_episodes: int = 100  # 0 skips the final evaluation (no simulator needed then)
    final_eval_envs: int = 1
    final_eval_seed: int = 1000  # a stream of episodes apart from training's evaluations (train.eval_seed)
    data: dict[str, str] = field(default_factory=dict)  # task id -> demonstrations (default: train's path)
    budget: Optional[str] = None  # the selected budget (--budget wins)
    budgets: dict[str, Budget] = field(default_factory=dict)
    slurm: SlurmConfig = field(default_factory=SlurmConfig)


def list_experiments() -> list[str]:
    folder = PRESET_DIR / "experiments"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def _experiment_node(source: str | os.PathLike):
    path = Path(source)
    if str(source).endswith((".yaml", ".yml")) or path.is_file():
        if not path.is_file():
            raise FileNotFoundError(f"no experiment file {path}")
        text = path.read_text()
    else:
        preset = PRESET_DIR / "experiments" / f"{source}.yaml"
        if not preset.is_file():
            raise ValueError(f"unknown experiment {str(source)!r}; presets: {', '.join(list_experiments())} "
                             f"(or pass a YAML file)")
        text = preset.read_text()
    raw = OmegaConf.create(text)
    if not isinstance(raw, DictConfig):
        raise ValueError(f"experiment {source} must be a YAML mapping")
    # A method may be written as a bare preset name.
    if "methods" in raw and OmegaConf.is_list(raw.methods):
        raw.methods = [OmegaConf.create({"name": m}) if isinstance(m, str) else m for m in raw.methods]
    return raw


def load_experiment(source: str | os.PathLike, budget: str | None = None, sets: list[str] | tuple = ()
                    ) -> Experiment:
    """An experiment preset name or YAML path, then the budget, then ``key=value`` overrides (``--set``)."""
    raw = _experiment_node(source)
    try:
        node = OmegaConf.merge(OmegaConf.structured(Experiment), raw)
    except Exception as err:  # omegaconf's own error types: name the problem plainly
        raise ValueError(f"invalid experiment {source}: {err}") from None
    chosen = budget or node.budget
    if chosen is not None:
        if chosen not in node.budgets:
            names = ", ".join(node.budgets) or "none"
            raise ValueError(f"experiment {node.name or source} has no budget {chosen!r}; budgets: {names}")
        b: Budget = OmegaConf.to_object(node.budgets[chosen])
        for key in ("train_preset", "seeds", "final_eval_episodes", "final_eval_envs"):
            value = getattr(b, key)
            if value is not None:
                node[key] = value
        node.overrides = list(node.overrides) + list(b.overrides)
        node.budget = chosen
    bad = [s for s in sets if "=" not in s]
    if bad:
        raise ValueError(f"--set takes key=value (e.g. seeds=[0], final_eval_episodes=20), got {bad}")
    try:
        node = OmegaConf.merge(node, OmegaConf.from_dotlist(list(sets)))
        exp: Experiment = OmegaConf.to_object(node)
    except Exception as err:
        raise ValueError(f"invalid experiment {source}: {err}") from None
    if not exp.name:
        exp.name = Path(str(source)).stem
    validate_experiment(exp)
    return exp


def validate_experiment(exp: Experiment) -> None:
    """Reject what would fail (or silently mislead) only after hours of training."""
    from .tasks import get_task

    if not _NAME.match(exp.name):
        raise ValueError(f"experiment name {exp.name!r} must be letters, digits, '_', '-', '.' or '+'")
    if exp.metric not in METRICS:
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {exp.metric!r}")
    if not exp.tasks:
        raise ValueError(f"experiment {exp.name} lists no tasks")
    if len(set(exp.tasks)) != len(exp.tasks):
        raise ValueError(f"experiment {exp.name} lists a task twice: {exp.tasks}")
    for t in exp.tasks:
        get_task(t)
    if not exp.methods:
        raise ValueError(f"experiment {exp.name} lists no methods")
    names = [m.name for m in exp.methods]
    for m in exp.methods:
        if not m.name or not _NAME.match(m.name):
            raise ValueError(f"method name {m.name!r} must be letters, digits, '_', '-', '.' or '+'")
        m.preset = m.preset or m.name
    if len(set(names)) != len(names):
        raise ValueError(f"method names must be unique, got {names}")
    if not exp.seeds or len(set(exp.seeds)) != len(exp.seeds):
        raise ValueError(f"seeds must be a non-empty list without repeats, got {exp.seeds}")
    every = list(exp.overrides) + [o for m in exp.methods for o in m.overrides]
    if any(o.split("=", 1)[0].strip() == "train.seed" for o in every):
        raise ValueError("train.seed comes from the experiment's seeds; remove the train.seed override")
    if exp.final_eval_episodes < 0 or exp.final_eval_envs < 1:
        raise ValueError(f"final_eval_episodes must be ≥ 0 and final_eval_envs ≥ 1, got "
                         f"{exp.final_eval_episodes} and {exp.final_eval_envs}")
    stray = sorted(set(exp.data) - set(exp.tasks))
    if stray:
        raise ValueError(f"data names tasks that are not in the experiment: {stray}")


# ------------------------------------------------------------------------------------------------ cells


@dataclass
class CellSpec:
    """Everything a cell's process needs; stored as ``cell.json`` and compared on a rerun."""

    experiment: str
    task: str
    method: str
    preset: str
    seed: int
    train_preset: str
    overrides: list[str]
    data: str
    final_eval_episodes: int
    final_eval_seed: int
    final_eval_envs: int = 1
    label: str = ""

    def identity(self) -> dict:
        """The fields that decide the cell's results (not how many processes evaluate it)."""
        d = dataclasses.asdict(self)
        for k in ("final_eval_envs", "label", "experiment"):
            d.pop(k)
        return d


@dataclass
class Cell:
    spec: CellSpec
    run_dir: Path
    method: Method

    @property
    def key(self) -> str:
        return self.run_dir.name


def cell_name(task: str, method: str, seed: int) -> str:
    return f"{task.replace('/', '_')}__{method}__seed{seed}"


def default_out(exp: Experiment) -> Path:
    return Path("sweeps") / (exp.name + (f"-{exp.budget}" if exp.budget else ""))


def _matches(task: str, wanted: str) -> bool:
    suite, name = task.split("/", 1)
    return wanted in (task, suite, name)


def plan_cells(exp: Experiment, out: str | os.PathLike, tasks: list[str] | None = None,
               methods: list[str] | None = None) -> list[Cell]:
    """The cells in the order they run: seed-major, so a complete first seed of the table comes first."""
    from .train import default_data_path, load_run_config

    chosen_tasks = exp.tasks
    if tasks:
        unknown = [w for w in tasks if not any(_matches(t, w) for t in exp.tasks)]
        if unknown:
            raise ValueError(f"--tasks {','.join(unknown)} matches none of the experiment's tasks: "
                             f"{', '.join(exp.tasks)} (give a task id, its name or its suite)")
        chosen_tasks = [t for t in exp.tasks if any(_matches(t, w) for w in tasks)]
    chosen_methods = exp.methods
    if methods:
        unknown = sorted(set(methods) - {m.name for m in exp.methods})
        if unknown:
            raise ValueError(f"--methods {','.join(unknown)}: the experiment's methods are "
                             f"{', '.join(m.name for m in exp.methods)}")
        chosen_methods = [m for m in exp.methods if m.name in methods]
    out = Path(out).absolute()
    cells = []
    for seed in exp.seeds:
        for task in chosen_tasks:
            for m in chosen_methods:
                overrides = ["train.progress=false", *exp.overrides, *m.overrides, f"train.seed={seed}"]
                try:
                    run = load_run_config(task, m.preset, exp.train_preset, overrides)
                except ValueError as err:
                    raise ValueError(f"cell {task} / {m.name} / seed {seed}: {err}") from None
                data = exp.data.get(task)
                data_path = Path(data) if data else default_data_path(task, run.policy.num_points)
                spec = CellSpec(exp.name, task, m.name, m.preset, seed, exp.train_preset, overrides,
                                str(data_path.absolute()), exp.final_eval_episodes, exp.final_eval_seed,
                                exp.final_eval_envs, m.label or m.name)
                cells.append(Cell(spec, out / cell_name(task, m.name, seed), m))
    return cells


def simulator_missing(task: str) -> str | None:
    """Why this install cannot simulate ``task``, or None when it can."""
    suite = task.split("/", 1)[0]
    module = f"mamba_policy.sim.{suite}"
    if importlib.util.find_spec(module) is None:
        return f"{module} is not implemented yet"
    if suite == "metaworld" and importlib.util.find_spec("metaworld") is None:
        return "the metaworld package is not installed"
    if suite == "adroit" and importlib.util.find_spec("gymnasium_robotics") is None:
        return "gymnasium-robotics is not installed (pip install 'mamba-policy[adroit]')"
    return None


def needs_simulator(cell: Cell) -> bool:
    from .train import load_run_config

    if cell.spec.final_eval_episodes > 0 or not Path(cell.spec.data).exists():
        return True
    run = load_run_config(cell.spec.task, cell.spec.preset, cell.spec.train_preset, cell.spec.overrides)
    return run.train.eval_every > 0


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _checkpoint_progress(run_dir: Path) -> dict | None:
    state = _read_json(run_dir / "checkpoints" / "last" / "training_state" / "state.json")
    return state["progress"] if state else None


def cell_status(cell: Cell) -> str:
    """new | done | trained (final evaluation left) | resume@epoch N | restart (killed before its first
    checkpoint) | changed (cell.json differs from the experiment)."""
    d = cell.run_dir
    old = _read_json(d / CELL_SPEC)
    if old is not None and _identity(old) != cell.spec.identity():
        return "changed"
    if (d / CELL_DONE).is_file():
        return "done"
    if (d / "summary.json").is_file():
        return "trained"
    progress = _checkpoint_progress(d)
    if progress is not None:
        return f"resume@epoch {progress['epoch']}"
    started = any((d / name).exists() for name in ("run.json", "log.jsonl", "checkpoints"))
    return "restart" if started else "new"


def _identity(spec_dict: dict) -> dict:
    try:
        return CellSpec(**spec_dict).identity()
    except TypeError:
        return spec_dict


def write_cell_spec(cell: Cell) -> None:
    old = _read_json(cell.run_dir / CELL_SPEC)
    if old is not None and _identity(old) != cell.spec.identity():
        diff = sorted(k for k, v in cell.spec.identity().items() if _identity(old).get(k) != v)
        raise ValueError(f"{cell.run_dir} was started with a different configuration ({', '.join(diff)} "
                         f"changed); delete it or sweep into another --out")
    atomic_write_text(cell.run_dir / CELL_SPEC, json.dumps(dataclasses.asdict(cell.spec), indent=2))


# ------------------------------------------------------------------------------------------------ one cell


class CellBusy(RuntimeError):
    """Another process holds this cell's lock (a sweep running elsewhere on the same folder)."""


def _lock(path: Path):
    """An exclusive advisory lock held until the returned file is closed (or the process dies)."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    f = open(path, "a")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise CellBusy(f"{path.parent} is being run by another process") from None
    return f


def _wait_lock(path: Path):
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    f = open(path, "a")
    fcntl.flock(f, fcntl.LOCK_EX)
    return f


def run_cell(cell_dir: str | os.PathLike, log: Callable[..., None] = print) -> dict:
    """Train (fresh or resumed) and evaluate one cell; returns what ``cell_done.json`` holds."""
    from .train import STATE_DIR, ensure_demos, load_run_config, train

    cell_dir = Path(cell_dir)
    raw = _read_json(cell_dir / CELL_SPEC)
    if raw is None:
        raise FileNotFoundError(f"{cell_dir} has no {CELL_SPEC}; cells are made by `mamba-policy sweep`")
    spec = CellSpec(**raw)
    lock = _lock(cell_dir / ".lock")
    try:
        done = _read_json(cell_dir / CELL_DONE)
        if done is not None:
            log(f"{cell_dir.name}: already done")
            return done
        t0 = time.perf_counter()
        run = load_run_config(spec.task, spec.preset, spec.train_preset, spec.overrides, data=spec.data,
                              out=str(cell_dir))
        if (cell_dir / "summary.json").is_file():
            summary = json.loads((cell_dir / "summary.json").read_text())
            log(f"{cell_dir.name}: training finished earlier ({summary['steps']} steps)")
        else:
            resume = (cell_dir / "checkpoints" / "last" / STATE_DIR / "state.json").is_file()
            if not resume:  # leftovers of a run killed before its first checkpoint
                for name in ("log.jsonl", "run.json"):
                    (cell_dir / name).unlink(missing_ok=True)
                shutil.rmtree(cell_dir / "tb", ignore_errors=True)
                shutil.rmtree(cell_dir / "checkpoints", ignore_errors=True)
            data = Path(spec.data)
            if not data.exists():  # the cells of a task share its demos: collected once, with one seed
                with _wait_lock(data.parent / f".{data.name}.lock"):
                    ensure_demos(dataclasses.replace(run, train=dataclasses.replace(run.train, seed=DEMO_SEED)),
                                 log)
            log(f"{cell_dir.name}: {'resuming' if resume else 'starting'} {spec.method} on {spec.task}, "
                f"seed {spec.seed}")
            summary = train(run, cell_dir, resume=resume)
        final = None
        if spec.final_eval_episodes > 0:
            final = _final_eval(cell_dir, spec, log)
        record = {"cell": dataclasses.asdict(spec),
                  "summary": {k: v for k, v in summary.items() if k != "param_checksum_per_rank"},
                  "final_eval": final, "seconds_this_session": time.perf_counter() - t0,
                  "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        atomic_write_text(cell_dir / CELL_DONE, json.dumps(record, indent=2))
        log(f"{cell_dir.name}: done, {_done_line(record)}")
        return record
    finally:
        lock.close()


def _final_eval(cell_dir: Path, spec: CellSpec, log) -> dict:
    """The honest number: the final EMA weights (checkpoints/last) over many episodes no training run saw."""
    from .evaluate import evaluate_checkpoint

    out = cell_dir / FINAL_EVAL_DIR
    ckpt = cell_dir / "checkpoints" / "last"
    info = _read_json(out / "eval_info.json")
    if not (info and info.get("seed") == spec.final_eval_seed
            and info["aggregated"]["episodes"] == spec.final_eval_episodes):
        log(f"{cell_dir.name}: final evaluation, {spec.final_eval_episodes} episodes")
        info = evaluate_checkpoint(ckpt, spec.final_eval_episodes, spec.final_eval_envs, spec.final_eval_seed,
                                   out=out, task=spec.task, progress=False)
    agg = info["aggregated"]
    return {"success_rate": agg["success_rate"], "successes": int(sum(e["success"] for e in info["per_episode"])),
            "episodes": agg["episodes"], "ci95": agg["ci95"], "seed": spec.final_eval_seed,
            "seconds": agg["seconds"], "path": str(out / "eval_info.json")}


class CellJob:
    """The submitit job: run a cell; on preemption or timeout, requeue it (it resumes from its checkpoint)."""

    def __call__(self, cell_dir: str) -> dict:
        return run_cell(cell_dir, log=lambda *a: print(*a, flush=True))

    def checkpoint(self, cell_dir: str):
        import submitit

        return submitit.helpers.DelayedSubmission(CellJob(), cell_dir)


# ------------------------------------------------------------------------------------------------ executors


@dataclass
class Outcome:
    cell: Cell
    ok: bool
    message: str
    seconds: float = 0.0


def _set_parent_death_signal() -> None:
    """Linux: a cell process gets SIGTERM when its sweep dies, so no orphan keeps writing a cell."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def _cell_env(jobs: int) -> dict[str, str]:
    env = dict(os.environ)
    threads = str(max(1, (os.cpu_count() or 1) // jobs))
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, threads)
    src = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _tail(path: Path, lines: int = 8) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except FileNotFoundError:
        return ""


def run_local(cells: list[Cell], jobs: int = 1, log: Callable[..., None] = print) -> list[Outcome]:
    """Run cells in subprocesses, ``jobs`` at a time; each writes its output to ``<cell>/cell.log``."""
    if jobs < 1:
        raise ValueError(f"--jobs must be ≥ 1, got {jobs}")
    pending = list(cells)
    running: dict[subprocess.Popen, tuple[Cell, float, Any]] = {}
    outcomes: list[Outcome] = []
    env = _cell_env(jobs)
    total = len(cells)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        while pending or running:
            while pending and len(running) < jobs:
                cell = pending.pop(0)
                status = cell_status(cell)
                logf = open(cell.run_dir / "cell.log", "a")
                logf.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {status}\n")
                logf.flush()
                proc = subprocess.Popen([sys.executable, "-m", "mamba_policy.sweep", str(cell.run_dir)],
                                        stdout=logf, stderr=subprocess.STDOUT, env=env,
                                        preexec_fn=_set_parent_death_signal)
                running[proc] = (cell, time.perf_counter(), logf)
                log(f"[{len(outcomes) + len(running)}/{total}] started {cell.key} ({status})")
            time.sleep(0.2)
            for proc in [p for p in running if p.poll() is not None]:
                cell, t0, logf = running.pop(proc)
                logf.close()
                seconds = time.perf_counter() - t0
                done = _read_json(cell.run_dir / CELL_DONE)
                if proc.returncode == 0 and done is not None:
                    outcomes.append(Outcome(cell, True, _done_line(done), seconds))
                    log(f"finished {cell.key} in {seconds:.0f} s: {_done_line(done)}")
                else:
                    tail = _tail(cell.run_dir / "cell.log")
                    msg = "busy (another sweep runs it)" if proc.returncode == 3 else f"failed (exit {proc.returncode})"
                    outcomes.append(Outcome(cell, False, msg, seconds))
                    log(f"{msg}: {cell.key}; last lines of {cell.run_dir / 'cell.log'}:\n{tail}")
    except KeyboardInterrupt:
        log(f"interrupted: stopping {len(running)} running cell(s); rerun the same command to resume")
        for proc in running:
            proc.terminate()
        for proc, (_, _, logf) in running.items():
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            logf.close()
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    return outcomes


def _done_line(done: dict) -> str:
    s = done["summary"]
    line = (f"SR_1 {s['SR_1']:.1%} SR_3 {s['SR_3']:.1%} SR_5 {s['SR_5']:.1%}" if s.get("eval_history")
            else "no evaluation during training")
    f = done.get("final_eval")
    if f:
        line += f", final {f['success_rate']:.1%} over {f['episodes']} episodes"
    return line


def run_submitit(cells: list[Cell], exp: Experiment, folder: Path, jobs: int | None = None,
                 cluster: str = "slurm", wait: bool = True, log: Callable[..., None] = print) -> list[Outcome]:
    """Submit the cells as one job array (SLURM, or submitit's local/debug executors for tests)."""
    try:
        import submitit
    except ImportError:
        raise ValueError("--executor slurm needs submitit: pip install 'mamba-policy[slurm]'") from None
    ex = submitit.AutoExecutor(folder=str(folder), cluster=cluster)
    s = exp.slurm
    params: dict[str, Any] = {"name": f"mp-{exp.name}", "timeout_min": s.timeout_min,
                              "cpus_per_task": s.cpus_per_task, "gpus_per_node": s.gpus_per_node,
                              "mem_gb": s.mem_gb}
    if cluster == "slurm":
        params.update(slurm_partition=s.partition, slurm_array_parallelism=jobs,
                      slurm_additional_parameters=dict(s.additional) or None)
    elif cluster == "local":
        params.pop("cpus_per_task")
    ex.update_parameters(**{k: v for k, v in params.items() if v is not None})
    submitted = ex.map_array(CellJob(), [str(c.run_dir) for c in cells])
    ids = {c.key: j.job_id for c, j in zip(cells, submitted)}
    atomic_write_text(folder / "jobs.json", json.dumps(ids, indent=2))
    log(f"submitted {len(submitted)} cell(s) through submitit ({cluster}); job ids in {folder / 'jobs.json'}")
    if not wait:
        return [Outcome(c, True, f"submitted as {j.job_id}") for c, j in zip(cells, submitted)]
    outcomes = []
    for c, j in zip(cells, submitted):
        t0 = time.perf_counter()
        try:
            done = j.result()
            outcomes.append(Outcome(c, True, _done_line(done), time.perf_counter() - t0))
            log(f"finished {c.key}: {_done_line(done)}")
        except Exception as err:  # submitit re-raises the job's failure here
            outcomes.append(Outcome(c, False, f"failed: {str(err).strip().splitlines()[-1:]}"))
            log(f"failed {c.key} (job {j.job_id}); see {j.paths.stderr}")
    return outcomes


# ------------------------------------------------------------------------------------------------ the sweep


def _shown(path: Path) -> str:
    """A path relative to the working directory when it lies below it (shorter listings)."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _print_table(rows: list[list[str]], header: list[str], log) -> None:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    for r in [header, *rows]:
        log("  ".join(str(v).ljust(w) for v, w in zip(r, widths)).rstrip())


@dataclass
class Plan:
    """An experiment's cells in a folder, with each cell's status and the tasks this install cannot simulate."""

    experiment: Experiment
    out: Path
    cells: list[Cell]
    statuses: dict[str, str]  # cell key -> cell_status(), or "no simulator"
    missing: dict[str, str]  # task -> why it cannot be simulated here
    blocked: list[Cell]  # cells that need a missing simulator


def make_plan(experiment: str, out: str | None = None, budget: str | None = None, tasks: list[str] | None = None,
              methods: list[str] | None = None, sets: list[str] | tuple = ()) -> Plan:
    exp = load_experiment(experiment, budget, sets)
    out_dir = Path(out) if out else default_out(exp)
    cells = plan_cells(exp, out_dir, tasks, methods)
    statuses = {c.key: cell_status(c) for c in cells}
    missing = {t: why for t in dict.fromkeys(c.spec.task for c in cells) if (why := simulator_missing(t))}
    blocked = [c for c in cells if c.spec.task in missing and statuses[c.key] != "done" and needs_simulator(c)]
    for c in blocked:
        statuses[c.key] = "no simulator"
    return Plan(exp, out_dir, cells, statuses, missing, blocked)


def sweep(experiment: str, executor: str = "local", jobs: int = 1, dry_run: bool = False,
          out: str | None = None, budget: str | None = None, tasks: list[str] | None = None,
          methods: list[str] | None = None, sets: list[str] | tuple = (), cluster: str = "slurm",
          wait: bool = True, log: Callable[..., None] = print) -> list[Outcome]:
    """Plan the experiment's cells, print them (dry run) or run the ones not done yet."""
    plan = make_plan(experiment, out, budget, tasks, methods, sets)
    exp, out_dir, cells, statuses, missing, blocked = (plan.experiment, plan.out, plan.cells, plan.statuses,
                                                       plan.missing, plan.blocked)
    n_t, n_m = len({c.spec.task for c in cells}), len({c.spec.method for c in cells})
    log(f"experiment {exp.name}" + (f" (budget {exp.budget})" if exp.budget else " (full budget)")
        + f": {_plural(len(cells), 'cell')} = {_plural(n_t, 'task')} × {_plural(n_m, 'method')} × "
        f"{_plural(len(exp.seeds), 'seed')}; train preset "
        f"{exp.train_preset}; final evaluation {exp.final_eval_episodes} episodes per cell; folder {out_dir}")
    if exp.overrides:
        log(f"overrides of every cell: {' '.join(exp.overrides)}")
    if dry_run:
        rows = [[str(i + 1), c.spec.task, c.spec.method, str(c.spec.seed), statuses[c.key], _shown(c.run_dir),
                 " ".join([c.spec.preset, *c.method.overrides])] for i, c in enumerate(cells)]
        _print_table(rows, ["#", "task", "method", "seed", "status", "run dir", "preset + method overrides"], log)
    for t, why in missing.items():
        log(f"{t} cannot run here: {why}")
    if missing and blocked:
        runnable = [t for t in exp.tasks if t not in missing and any(c.spec.task == t for c in cells)]
        hint = (f"run the others with --tasks {','.join(runnable)}" if runnable
                else "none of the selected tasks can run on this install")
        if dry_run:
            log(hint)
        else:
            raise ValueError(f"{len(blocked)} cell(s) need a simulator this install lacks "
                             f"({', '.join(missing)}); {hint}")
    if dry_run:
        return []
    changed = [c.key for c in cells if statuses[c.key] == "changed"]
    if changed:
        raise ValueError(f"{len(changed)} cell(s) in {out_dir} were started with a different configuration "
                         f"(e.g. {changed[0]}); delete them or sweep into another --out")
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / SWEEP_SPEC, json.dumps(
        {"experiment": OmegaConf.to_container(OmegaConf.structured(exp)), "source": str(experiment),
         "command": " ".join(sys.argv)}, indent=2))
    todo = []
    for c in cells:
        if statuses[c.key] == "done":
            log(f"skipped {c.key}: done")
            continue
        write_cell_spec(c)
        todo.append(c)
    if not todo:
        log("every cell is done; `mamba-policy report " + str(out_dir) + "` makes the tables")
        return []
    log(f"{len(todo)} cell(s) to run ({sum(statuses[c.key].startswith('resume') or statuses[c.key] == 'trained' for c in todo)} resumed)")
    if executor == "local":
        outcomes = run_local(todo, jobs, log)
    elif executor == "slurm":
        outcomes = run_submitit(todo, exp, out_dir / "submitit", jobs if jobs > 1 else None, cluster, wait, log)
    else:
        raise ValueError(f"--executor must be local or slurm, got {executor!r}")
    failed = [o for o in outcomes if not o.ok]
    log(f"{len(outcomes) - len(failed)} of {len(outcomes)} cell(s) finished"
        + (f"; {len(failed)} failed (rerun to retry)" if failed else "")
        + f"; `mamba-policy report {out_dir}` makes the tables")
    return outcomes


def _split(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    return [v.strip() for item in values for v in item.split(",") if v.strip()]


def _run(args: argparse.Namespace) -> int:
    try:
        outcomes = sweep(args.experiment, args.executor, args.jobs, args.dry_run, args.out, args.budget,
                         _split(args.tasks), _split(args.methods), args.set or (), args.slurm_cluster,
                         not args.no_wait, log=lambda *a: print(*a, flush=True))
    except KeyboardInterrupt:
        print("mamba-policy sweep: interrupted; the same command resumes", file=sys.stderr)
        return 130
    return 1 if any(not o.ok for o in outcomes) else 0


def add_cli(sub) -> None:
    p = sub.add_parser(
        "sweep", help="run an experiment: tasks × methods × seeds, each trained and evaluated",
        description="Run every cell of an experiment (a preset name such as main_table, or a YAML file): train, "
        "then evaluate the final EMA checkpoint. Rerunning skips finished cells and resumes the rest from "
        f"their last checkpoint. Experiment presets: {', '.join(list_experiments())}.",
    )
    p.add_argument("experiment", help="experiment preset name or YAML file")
    p.add_argument("--executor", choices=("local", "slurm"), default="local",
                   help="local: subprocesses on this machine; slurm: a job array through submitit")
    p.add_argument("--jobs", type=int, default=1, help="cells at a time (local) / array parallelism (slurm)")
    p.add_argument("--dry-run", action="store_true", help="list the cells and their status, run nothing")
    p.add_argument("--out", help="sweep folder (default sweeps/<experiment>[-<budget>])")
    p.add_argument("--budget", help="a named reduced budget of the experiment (see its budgets:)")
    p.add_argument("--tasks", action="append", metavar="T[,T]",
                   help="only these tasks (task id, task name, or suite such as metaworld)")
    p.add_argument("--methods", action="append", metavar="M[,M]", help="only these methods")
    p.add_argument("--set", action="append", metavar="key=value",
                   help="override an experiment field, e.g. --set seeds=[0] --set final_eval_envs=4")
    p.add_argument("--slurm-cluster", choices=("slurm", "local", "debug"), default="slurm",
                   help="submitit backend for --executor slurm (local/debug run here, for testing)")
    p.add_argument("--no-wait", action="store_true", help="slurm: submit and return without waiting")
    p.set_defaults(func=_run)


def _cell_main(argv: list[str]) -> int:
    """``python -m mamba_policy.sweep CELL_DIR``: what each local subprocess runs."""
    if len(argv) != 1:
        print("usage: python -m mamba_policy.sweep CELL_DIR", file=sys.stderr)
        return 2
    try:
        run_cell(argv[0], log=lambda *a: print(*a, flush=True))
    except CellBusy as err:
        print(err, file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(_cell_main(sys.argv[1:]))
