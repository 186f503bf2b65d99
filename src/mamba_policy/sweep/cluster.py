"""Cluster profiles (``presets/clusters/*.yaml``) and what a SLURM partition offers, read before submitting.

A profile holds one cell's resources on one cluster, so experiment presets name none; an experiment's
``slurm:`` fields override the profile's. :func:`check_fits` compares them with the partition's nodes
(``scontrol show partition`` / ``show node``) so a job that sbatch would reject, or that would pend forever,
is refused before a cell directory or job file is written.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from typing import Any, Optional

from ..config import list_presets, load_preset

DEFAULT_PROFILE = "gpu"


class SlurmResourceError(ValueError):
    """The requested resources (or partition) do not exist on this cluster, or SLURM does not answer."""


@dataclass
class ClusterProfile:
    """One cell's SLURM job on a cluster (submitit's AutoExecutor parameters)."""

    name: str = ""
    description: str = ""
    partition: Optional[str] = None  # None: the cluster's default partition
    cpus_per_task: int = 8
    gpus_per_node: int = 1
    mem_gb: Optional[float] = None  # None: the partition's default
    timeout_min: int = 2880
    account: Optional[str] = None
    qos: Optional[str] = None
    additional: dict[str, Any] = field(default_factory=dict)  # other sbatch options, e.g. {constraint: a100}


def list_cluster_profiles() -> list[str]:
    return list_presets("cluster")


def cluster_resources(profile: str | os.PathLike | None, experiment_slurm: Any = None) -> ClusterProfile:
    """The profile (name or YAML path; default ``gpu``) with the experiment's ``slurm:`` fields that are set."""
    base: ClusterProfile = load_preset("cluster", profile or DEFAULT_PROFILE)
    if experiment_slurm is None:
        return base
    changes = {f.name: getattr(experiment_slurm, f.name) for f in dataclasses.fields(experiment_slurm)
               if f.name != "additional" and getattr(experiment_slurm, f.name) is not None}
    extra = {**base.additional, **dict(experiment_slurm.additional)}
    return dataclasses.replace(base, **changes, additional=extra)


@dataclass
class Node:
    name: str
    state: str
    cpus: int
    memory_mb: int
    gpus: int


@dataclass
class Partition:
    name: str
    state: str
    max_time_min: Optional[float]  # None: unlimited
    max_cpus_per_node: Optional[int]
    nodes: list[Node]


def _scontrol(*args: str) -> str:
    if shutil.which("scontrol") is None:
        raise SlurmResourceError("--executor slurm needs a SLURM cluster, and scontrol is not on PATH here "
                                 "(scripts/slurm-local.sh start makes a single-node one)")
    try:
        res = subprocess.run(["scontrol", "-o", *args], capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        raise SlurmResourceError(f"scontrol {' '.join(args)} did not answer in 30 s") from None
    if res.returncode != 0:
        why = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["no output"]
        hint = (" (no slurm.conf found: set SLURM_CONF, e.g. `eval $(scripts/slurm-local.sh env)`)"
                if "configuration source" in res.stderr else "")
        raise SlurmResourceError(f"SLURM does not answer: scontrol {' '.join(args)} failed: {why[0]}{hint}")
    return res.stdout


_KEY = re.compile(r"\s+(?=[A-Za-z][A-Za-z0-9_:/.]*=)")


def parse_records(text: str) -> list[dict[str, str]]:
    """``scontrol -o`` output: one record a line of ``Key=value`` fields (values may hold spaces)."""
    records = []
    for line in text.splitlines():
        if "=" in line:
            records.append(dict(tok.split("=", 1) for tok in _KEY.split(line.strip()) if "=" in tok))
    return records


def gres_gpus(gres: str) -> int:
    """GPUs in a node's ``Gres`` (``gpu:a100:4(S:0-1),gpu:2`` → 6; ``(null)`` → 0)."""
    total = 0
    for entry in re.sub(r"\([^)]*\)", "", gres or "").split(","):
        parts = entry.strip().split(":")
        if parts[0] == "gpu":
            total += int(parts[-1]) if len(parts) > 1 and parts[-1].isdigit() else 1
    return total


def slurm_minutes(value: str) -> Optional[float]:
    """A SLURM time limit (``UNLIMITED``, ``2-00:00:00``, ``1:30:00``, ``30``) in minutes."""
    if value.upper() in ("UNLIMITED", "INFINITE", "NONE", ""):
        return None
    days, _, clock = value.rpartition("-")
    parts = [float(p) for p in clock.split(":")]
    seconds = {1: lambda p: p[0] * 60, 2: lambda p: p[0] * 60 + p[1],
               3: lambda p: p[0] * 3600 + p[1] * 60 + p[2]}[len(parts)](parts)
    return (float(days or 0) * 86400 + seconds) / 60


def _int(value: str | None) -> Optional[int]:
    return int(value) if value and value.isdigit() else None


def query_partition(name: str | None) -> Partition:
    """The named partition (or the default one) and its nodes, as the controller reports them."""
    parts = parse_records(_scontrol("show", "partition"))
    names = [p.get("PartitionName", "?") for p in parts]
    if name is None:
        chosen = [p for p in parts if p.get("Default") == "YES"]
        if not chosen:
            raise SlurmResourceError(f"this cluster has no default partition; set partition in the cluster "
                                     f"profile or --set slurm.partition=NAME (partitions: {', '.join(names)})")
    else:
        chosen = [p for p in parts if p.get("PartitionName") == name]
        if not chosen:
            raise SlurmResourceError(f"SLURM partition {name!r} does not exist on this cluster; partitions: "
                                     f"{', '.join(names) or 'none'}")
    p = chosen[0]
    node_list = p.get("Nodes", "")
    nodes = []
    if node_list and node_list != "(null)":
        for n in parse_records(_scontrol("show", "node", node_list)):
            nodes.append(Node(n.get("NodeName", "?"), n.get("State", "?"), _int(n.get("CPUTot")) or 0,
                              _int(n.get("RealMemory")) or 0, gres_gpus(n.get("Gres", ""))))
    return Partition(p["PartitionName"], p.get("State", "UP"), slurm_minutes(p.get("MaxTime", "UNLIMITED")),
                     _int(p.get("MaxCPUsPerNode")), nodes)


def check_fits(r: ClusterProfile, part: Partition) -> None:
    """Refuse resources that no node of the partition has: sbatch would reject the job (GPUs) or it would
    pend forever (CPUs, memory, time)."""
    where = f"partition {part.name}"
    fix = ("; pick a cluster profile that fits (--cluster-profile NAME or a YAML file; `local` fits a "
           "single-node CPU machine) or change one field with --set slurm.KEY=VALUE")
    if not part.nodes:
        raise SlurmResourceError(f"{where} has no nodes" + fix)
    if part.state == "INACTIVE":
        raise SlurmResourceError(f"{where} is INACTIVE: its jobs never start" + fix)
    gpus = max(n.gpus for n in part.nodes)
    if r.gpus_per_node > gpus:
        have = "has no GPUs (no gpu gres on its nodes)" if gpus == 0 else f"has at most {gpus} GPU(s) a node"
        raise SlurmResourceError(f"gpus_per_node {r.gpus_per_node}: {where} {have}; sbatch would reject the "
                                 f"gres request" + fix)
    cpus = max(n.cpus for n in part.nodes)
    if part.max_cpus_per_node is not None:
        cpus = min(cpus, part.max_cpus_per_node)
    if r.cpus_per_task > cpus:
        raise SlurmResourceError(f"cpus_per_task {r.cpus_per_task} is more than the {cpus} CPU(s) of the largest "
                                 f"node in {where}: the jobs would pend forever (PartitionConfig)" + fix)
    memory = max(n.memory_mb for n in part.nodes)
    if r.mem_gb is not None and r.mem_gb * 1024 > memory:
        raise SlurmResourceError(f"mem_gb {r.mem_gb:g} is more than the {memory / 1024:.1f} GB of the largest "
                                 f"node in {where}" + fix)
    if part.max_time_min is not None and r.timeout_min > part.max_time_min:
        raise SlurmResourceError(f"timeout_min {r.timeout_min} is more than {where}'s time limit of "
                                 f"{part.max_time_min:g} min" + fix)
    fitting = [n for n in part.nodes if n.cpus >= r.cpus_per_task and n.gpus >= r.gpus_per_node
               and (r.mem_gb is None or r.mem_gb * 1024 <= n.memory_mb)]
    if not fitting:
        raise SlurmResourceError(f"no single node of {where} has {r.cpus_per_task} CPU(s), {r.gpus_per_node} "
                                 f"GPU(s) and {r.mem_gb or 'the default'} GB together" + fix)
