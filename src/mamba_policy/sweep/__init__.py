"""`mamba-policy sweep`: the paper's tables as tasks × methods × seeds, one independent run per cell.

:mod:`.experiment` is what an experiment file holds and how it loads; :mod:`.cells` plans the cells,
reads their status and runs one; :mod:`.local` and :mod:`.slurm` are the executors (subprocesses K at a time,
or a SLURM job array through submitit, sized by :mod:`.cluster`'s profiles and checked against the partition);
:mod:`.run` is the whole sweep and :mod:`.cli` the command.
"""

from ..layout import RunLayout, SweepLayout
from .cells import (DEMO_SEED, Cell, CellBusy, CellSpec, Outcome, Plan, cell_name, cell_status, default_out,
                    done_line, make_plan, needs_simulator, plan_cells, restore_cells, run_cell, simulator_missing,
                    write_cell_spec)
from .cli import _cell_main, add_cli
from .cluster import ClusterProfile, SlurmResourceError, cluster_resources, list_cluster_profiles
from .experiment import (METRICS, Budget, Experiment, Method, SlurmConfig, View, list_experiments,
                         load_experiment, validate_experiment)
from .local import LocalExecutor, run_local
from .run import EXECUTORS, SweepOptions, make_executor, sweep
from .slurm import CellJob, SlurmExecutor, SlurmSubmitError

CELL_SPEC = RunLayout.CELL_SPEC
CELL_DONE = RunLayout.CELL_DONE
FINAL_EVAL_DIR = RunLayout.FINAL_EVAL
SWEEP_SPEC = SweepLayout.SPEC

__all__ = ["CELL_DONE", "CELL_SPEC", "DEMO_SEED", "EXECUTORS", "FINAL_EVAL_DIR", "METRICS", "SWEEP_SPEC", "Budget",
           "Cell", "CellBusy", "CellJob", "CellSpec", "ClusterProfile", "Experiment", "LocalExecutor", "Method", "Outcome", "Plan",
           "SlurmConfig", "SlurmExecutor", "SlurmResourceError", "SlurmSubmitError", "SweepOptions", "View", "add_cli",
           "cell_name", "cell_status", "cluster_resources", "default_out",
           "done_line", "list_cluster_profiles", "list_experiments", "load_experiment", "make_executor", "make_plan", "needs_simulator",
           "plan_cells", "restore_cells", "run_cell", "run_local", "simulator_missing", "sweep", "validate_experiment",
           "write_cell_spec"]
