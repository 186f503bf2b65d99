"""The SLURM executor: the cells as one job array through submitit (its local/debug backends for tests).

:meth:`SlurmExecutor.check` refuses, before anything is written, resources the partition cannot give
(:mod:`.cluster`); :meth:`submit` sends the array and records the job ids; :meth:`wait` follows the jobs
with ``squeue`` (submitit's own watcher needs accounting, which small clusters often lack), prints their
states and pending reasons as they change, and gives up on a job whose pending reason cannot resolve itself.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Optional

from ..fileio import atomic_write_text
from ..layout import SweepLayout
from .cells import Cell, Outcome, done_line, run_cell
from .cluster import check_fits, cluster_resources, query_partition
from .experiment import Experiment

# a job in one of these states has ended (without a result file it did not finish its cell)
ENDED = {"COMPLETED", "CANCELLED", "FAILED", "TIMEOUT", "NODE_FAIL", "OUT_OF_MEMORY", "BOOT_FAIL", "DEADLINE",
         "REVOKED", "SPECIAL_EXIT"}
# pending reasons that no amount of waiting changes: the job asks for what the partition or account never gives
HOPELESS = {"PartitionConfig", "BadConstraints", "PartitionNodeLimit", "PartitionTimeLimit", "PartitionInactive",
            "InvalidAccount", "InvalidQOS", "AccountNotAllowed", "QOSNotAllowed", "DependencyNeverSatisfied"}


class SlurmSubmitError(RuntimeError):
    """sbatch refused the job array."""


def hopeless(reason: str) -> bool:
    """Whether a pending job with this reason can never start (``ReqNodeNotAvail`` only when no node is named)."""
    if reason.startswith("ReqNodeNotAvail"):
        return reason.split("UnavailableNodes:", 1)[-1].strip() == "" and "UnavailableNodes:" in reason
    return reason in HOPELESS


def squeue_states(job_ids: list[str]) -> Optional[dict[str, tuple[str, str]]]:
    """job id (``123_4``) -> (state, reason) for the arrays of these jobs, including recently ended ones;
    None when squeue does not answer."""
    arrays = sorted({j.split("_")[0] for j in job_ids})
    try:
        res = subprocess.run(["squeue", "-h", "-r", "--states=all", "-j", ",".join(arrays), "-o", "%i|%T|%r"],
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if res.returncode != 0:
        return None
    states = {}
    for line in res.stdout.splitlines():
        parts = line.strip().split("|", 2)
        if len(parts) == 3:
            states[parts[0]] = (parts[1], parts[2])
    return states


class CellJob:
    """The submitit job: run a cell; on preemption or timeout, requeue it (it resumes from its checkpoint)."""

    def __call__(self, cell_dir: str) -> dict:
        return run_cell(cell_dir, log=lambda *a: print(*a, flush=True))

    def checkpoint(self, cell_dir: str):
        import submitit

        return submitit.helpers.DelayedSubmission(CellJob(), cell_dir)


class SlurmExecutor:
    """Submit cells as a job array with the cluster profile's resources (changed by the experiment's ``slurm:``);
    ``jobs`` caps how many run at once."""

    name = "slurm"

    def __init__(self, exp: Experiment, folder: Path, jobs: int | None = None, cluster: str = "slurm",
                 wait: bool = True, log: Callable[..., None] = print, profile: str | None = None,
                 poll_s: float = 2.0, report_every_s: float = 60.0) -> None:
        self.exp, self.folder, self.jobs, self.cluster, self.wait_for_jobs, self.log = (exp, Path(folder), jobs,
                                                                                        cluster, wait, log)
        self.resources = cluster_resources(profile, exp.slurm)
        self.poll_s, self.report_every_s = poll_s, report_every_s

    def check(self, cells: list[Cell]) -> None:
        """Refuse before anything is written: no submitit, or (a real SLURM) resources the partition lacks."""
        try:
            import submitit  # noqa: F401
        except ImportError:
            raise ValueError("--executor slurm needs submitit: pip install 'mamba-policy[slurm]'") from None
        if self.cluster == "slurm":
            r = self.resources
            part = query_partition(r.partition)
            check_fits(r, part)
            self.log(f"SLURM partition {part.name} ({len(part.nodes)} node(s)) fits profile {r.name or 'file'}: "
                     f"{r.cpus_per_task} CPU(s), {r.gpus_per_node} GPU(s), "
                     f"{f'{r.mem_gb:g} GB' if r.mem_gb else 'default memory'}, {r.timeout_min} min a cell")

    def parameters(self) -> dict[str, Any]:
        """submitit's AutoExecutor parameters for one cell's job."""
        r = self.resources
        params: dict[str, Any] = {"name": f"mp-{self.exp.name}", "timeout_min": r.timeout_min,
                                  "cpus_per_task": r.cpus_per_task, "gpus_per_node": r.gpus_per_node or None,
                                  "mem_gb": r.mem_gb}
        if self.cluster == "slurm":
            params.update(slurm_partition=r.partition, slurm_account=r.account, slurm_qos=r.qos,
                          slurm_array_parallelism=self.jobs, slurm_additional_parameters=dict(r.additional) or None)
        elif self.cluster == "local":
            params.pop("cpus_per_task")
        return {k: v for k, v in params.items() if v is not None}

    def submit(self, cells: list[Cell]) -> list:
        """The submitit jobs, one per cell; their ids go to ``jobs.json`` in the executor's folder."""
        import submitit

        ex = submitit.AutoExecutor(folder=str(self.folder), cluster=self.cluster)
        ex.update_parameters(**self.parameters())
        try:
            submitted = ex.map_array(CellJob(), [str(c.run_dir) for c in cells])
        except Exception as err:  # submitit raises sbatch's refusal as a generic error
            raise SlurmSubmitError(f"sbatch refused the job array: {str(err).strip()[-600:]}") from None
        ids = {c.key: j.job_id for c, j in zip(cells, submitted)}
        jobs_json = self.folder / SweepLayout.JOBS
        atomic_write_text(jobs_json, json.dumps(ids, indent=2))
        self.log(f"submitted {len(submitted)} cell(s) through submitit ({self.cluster}); job ids in {jobs_json}")
        return submitted

    def _collect(self, c: Cell, j, t0: float) -> Outcome:
        try:
            done = j.result()
        except Exception as err:  # submitit re-raises the job's failure here
            self.log(f"failed {c.key} (job {j.job_id}); see {j.paths.stderr}")
            return Outcome(c, False, f"failed: {str(err).strip().splitlines()[-1:]}", time.perf_counter() - t0,
                           job_id=str(j.job_id))
        self.log(f"finished {c.key}: {done_line(done)}")
        return Outcome(c, True, done_line(done), time.perf_counter() - t0, job_id=str(j.job_id))

    def wait(self, cells: list[Cell], submitted: list) -> list[Outcome]:
        """Each cell's outcome once its job has ended (in the order they end)."""
        t0 = time.perf_counter()
        if self.cluster != "slurm":
            return [self._collect(c, j, t0) for c, j in zip(cells, submitted)]
        waiting = {str(j.job_id): (c, j) for c, j in zip(cells, submitted)}
        outcomes: list[Outcome] = []
        last_line, last_time, unseen, seen = "", 0.0, Counter(), {}
        try:
            while waiting:
                for jid in [k for k, (_, j) in waiting.items() if j.paths.result_pickle.exists()]:
                    c, j = waiting.pop(jid)
                    outcomes.append(self._collect(c, j, t0))
                if not waiting:
                    break
                states = squeue_states(list(waiting))
                if states is None:
                    states = {}
                    if time.perf_counter() - last_time > self.report_every_s:
                        self.log("squeue does not answer; still waiting")
                        last_time = time.perf_counter()
                    time.sleep(self.poll_s)
                    continue
                for jid, (c, j) in list(waiting.items()):
                    state, reason = states.get(jid, ("", ""))
                    if state and state not in ENDED:
                        seen[jid] = state
                    ended = state in ENDED or not state
                    unseen[jid] = unseen[jid] + 1 if ended else 0
                    if ended and unseen[jid] >= 3 and not j.paths.result_pickle.exists():
                        waiting.pop(jid)
                        # a pending array task that is cancelled leaves no record behind: say what is known
                        what = state or f"gone from the queue (last seen {seen.get(jid, 'PENDING')}; cancelled?)"
                        self.log(f"{what.split(' (')[0].lower()}: {c.key} (job {jid}) ended without finishing its "
                                 f"cell; job state {what}; see {j.paths.stderr}")
                        outcomes.append(Outcome(c, False, f"job {jid} {what}", time.perf_counter() - t0,
                                                job_id=jid))
                    elif state == "PENDING" and hopeless(reason):
                        waiting.pop(jid)
                        subprocess.run(["scancel", jid], capture_output=True, timeout=30)
                        self.log(f"giving up on {c.key}: job {jid} pends with reason {reason}, which waiting "
                                 f"cannot resolve (it asks for what partition or account never gives); cancelled it")
                        outcomes.append(Outcome(c, False, f"cannot start: {reason} (job {jid})",
                                                time.perf_counter() - t0, job_id=jid))
                line = self._summary(states, waiting)
                now = time.perf_counter()
                if waiting and (line != last_line or now - last_time > self.report_every_s):
                    self.log(f"waiting {now - t0:.0f} s for {len(waiting)} job(s): {line}")
                    last_line, last_time = line, now
                if waiting:
                    time.sleep(self.poll_s)
        except KeyboardInterrupt:
            self.log(f"stopped waiting; {len(waiting)} job(s) stay queued (scancel {' '.join(waiting)} to stop them)")
            raise
        return outcomes

    @staticmethod
    def _summary(states: dict[str, tuple[str, str]], waiting: dict) -> str:
        counts = Counter()
        for jid in waiting:
            state, reason = states.get(jid, ("gone", ""))
            counts[f"{state} ({reason})" if state == "PENDING" and reason not in ("", "None") else state] += 1
        return ", ".join(f"{n} {what}" for what, n in sorted(counts.items()))

    def run(self, cells: list[Cell]) -> list[Outcome]:
        """Submit (after :meth:`check`), then wait unless told not to."""
        submitted = self.submit(cells)
        if not self.wait_for_jobs:
            return [Outcome(c, True, f"submitted as job {j.job_id}", job_id=str(j.job_id), submitted=True)
                    for c, j in zip(cells, submitted)]
        return self.wait(cells, submitted)
