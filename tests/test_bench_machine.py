"""machine.py is a leaf: training and the bench both read the machine's facts from it."""

import ast
import subprocess
import sys
from pathlib import Path

import torch

import mamba_policy.machine as machine

ROOT = Path(__file__).resolve().parents[1]


def test_machine_imports_nothing_of_the_package():
    tree = ast.parse(Path(machine.__file__).read_text())
    imported = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    relative = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level]
    assert not relative and not [m for m in imported if m.startswith("mamba_policy")], imported
    code = "import sys, mamba_policy.machine; print(sorted(m for m in sys.modules if m.startswith('mamba_policy')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True,
                         env={"PYTHONPATH": str(ROOT / "src"), "PATH": "/usr/bin:/bin"})
    assert out.stdout.strip() == "['mamba_policy', 'mamba_policy.machine']"


def test_machine_facts_describe_this_process_and_the_bench_names_the_same_function():
    from mamba_policy import bench_measure

    torch.set_num_threads(1)
    facts = machine.machine_facts("cpu")
    assert facts["threads"] == 1 and facts["torch"] == torch.__version__
    assert facts["cpu_capability"] == torch.backends.cpu.get_cpu_capability() and facts["fp32_matmul_gflops"] > 0
    assert facts["device"] == machine.cpu_name() != ""
    assert bench_measure.machine_facts is machine.machine_facts
