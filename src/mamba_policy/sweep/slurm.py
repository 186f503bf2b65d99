"""The SLURM executor: the cells as one job array through submitit (its local/debug backends for tests).

The steps are separate so each can grow on its own: :meth:`SlurmExecutor.check` refuses what cannot run
(today a missing submitit; the place for checks against the partition's resources), :meth:`submit` sends
the array and records the job ids, :meth:`wait` collects each cell's outcome.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

from ..fileio import atomic_write_text
from ..layout import SweepLayout
from .cells import Cell, Outcome, done_line, run_cell
from .experiment import Experiment


class CellJob:
    """The submitit job: run a cell; on preemption or timeout, requeue it (it resumes from its checkpoint)."""

    def __call__(self, cell_dir: str) -> dict:
        return run_cell(cell_dir, log=lambda *a: print(*a, flush=True))

    def checkpoint(self, cell_dir: str):
        import submitit

        return submitit.helpers.DelayedSubmission(CellJob(), cell_dir)


class SlurmExecutor:
    """Submit cells as a job array with the experiment's ``slurm:`` resources; ``jobs`` caps how many run at once."""

    name = "slurm"

    def __init__(self, exp: Experiment, folder: Path, jobs: int | None = None, cluster: str = "slurm",
                 wait: bool = True, log: Callable[..., None] = print) -> None:
        self.exp, self.folder, self.jobs, self.cluster, self.wait_for_jobs, self.log = (exp, Path(folder), jobs,
                                                                                        cluster, wait, log)

    def check(self, cells: list[Cell]) -> None:
        """Refuse before anything is submitted."""
        try:
            import submitit  # noqa: F401
        except ImportError:
            raise ValueError("--executor slurm needs submitit: pip install 'mamba-policy[slurm]'") from None

    def parameters(self) -> dict[str, Any]:
        """submitit's AutoExecutor parameters for one cell's job."""
        s = self.exp.slurm
        params: dict[str, Any] = {"name": f"mp-{self.exp.name}", "timeout_min": s.timeout_min,
                                  "cpus_per_task": s.cpus_per_task, "gpus_per_node": s.gpus_per_node,
                                  "mem_gb": s.mem_gb}
        if self.cluster == "slurm":
            params.update(slurm_partition=s.partition, slurm_array_parallelism=self.jobs,
                          slurm_additional_parameters=dict(s.additional) or None)
        elif self.cluster == "local":
            params.pop("cpus_per_task")
        return {k: v for k, v in params.items() if v is not None}

    def submit(self, cells: list[Cell]) -> list:
        """The submitit jobs, one per cell; their ids go to ``jobs.json`` in the executor's folder."""
        import submitit

        ex = submitit.AutoExecutor(folder=str(self.folder), cluster=self.cluster)
        ex.update_parameters(**self.parameters())
        submitted = ex.map_array(CellJob(), [str(c.run_dir) for c in cells])
        ids = {c.key: j.job_id for c, j in zip(cells, submitted)}
        jobs_json = self.folder / SweepLayout.JOBS
        atomic_write_text(jobs_json, json.dumps(ids, indent=2))
        self.log(f"submitted {len(submitted)} cell(s) through submitit ({self.cluster}); job ids in {jobs_json}")
        return submitted

    def wait(self, cells: list[Cell], submitted: list) -> list[Outcome]:
        outcomes = []
        for c, j in zip(cells, submitted):
            t0 = time.perf_counter()
            try:
                done = j.result()
                outcomes.append(Outcome(c, True, done_line(done), time.perf_counter() - t0))
                self.log(f"finished {c.key}: {done_line(done)}")
            except Exception as err:  # submitit re-raises the job's failure here
                outcomes.append(Outcome(c, False, f"failed: {str(err).strip().splitlines()[-1:]}"))
                self.log(f"failed {c.key} (job {j.job_id}); see {j.paths.stderr}")
        return outcomes

    def run(self, cells: list[Cell]) -> list[Outcome]:
        """Submit (after :meth:`check`), then wait unless told not to."""
        submitted = self.submit(cells)
        if not self.wait_for_jobs:
            return [Outcome(c, True, f"submitted as {j.job_id}") for c, j in zip(cells, submitted)]
        return self.wait(cells, submitted)
