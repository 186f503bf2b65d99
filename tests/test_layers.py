"""The package's layers (pyproject.toml, [tool.importlinter]) hold, and the camera geometry loads without
torch or a simulator, as it must on a robot computer that only turns depth frames into clouds."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "mamba_policy"


def _lint_imports() -> Path:
    exe = Path(sys.executable).with_name("lint-imports")
    if not exe.exists():
        pytest.fail(f"lint-imports is not beside {sys.executable}: install the dev extra (pip install -e '.[dev]')")
    return exe


def test_import_contracts_are_kept():
    result = subprocess.run([str(_lint_imports()), "--no-cache", "--no-logo"], cwd=ROOT, capture_output=True,
                            text=True, timeout=300)
    report = result.stdout + result.stderr
    assert result.returncode == 0, f"lint-imports found imports that break the package's layers:\n{report}"
    assert "0 broken" in report and "kept" in report


def test_every_top_level_module_has_a_layer():
    """A new module is placed in the layers contract, so the contract speaks for the whole package."""
    from importlinter.api import read_configuration

    config = read_configuration(str(ROOT / "pyproject.toml"))
    (layers,) = [c for c in config["contracts_options"] if c.get("id") == "layers"]
    named = set()
    for layer in layers["layers"]:
        for part in layer.replace("|", ":").split(":"):
            named.add(part.strip().strip("()").removeprefix("mamba_policy."))
    present = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    present |= {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}
    assert present - named == set(), f"modules of mamba_policy missing from the layers contract: {present - named}"


PROBE = """
import json, sys
import numpy as np
from mamba_policy.geometry import CameraConfig, CropBox, DepthNoise, Intrinsics, depth_to_cloud, pose_matrix
depth = DepthNoise.clean().apply(np.full((24, 32), 0.8), np.random.default_rng(0))
camera = CameraConfig(Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5), crop=CropBox((-1, -1, 0.1), (1, 1, 1)),
                      num_points=16)
cloud = depth_to_cloud(depth, camera)
heavy = sorted(m for m in sys.modules if m.split(".")[0] in {"torch", "mujoco", "gymnasium", "metaworld"}
               or m.startswith(("mamba_policy.sim", "mamba_policy.real")))
print(json.dumps({"shape": list(cloud.points.shape), "heavy": heavy}))
"""


def test_geometry_makes_clouds_without_torch_or_mujoco():
    result = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["shape"] == [16, 3]
    assert out["heavy"] == [], f"importing mamba_policy.geometry loaded {out['heavy']}"


def test_old_names_are_the_shared_definitions():
    """real.*, sim.pointcloud and collect re-export the one definition, so isinstance and except agree."""
    from mamba_policy import collect, geometry
    from mamba_policy.real import camera, cloud, errors, sources
    from mamba_policy.data import episode
    from mamba_policy.sim import pointcloud

    assert camera.CameraConfig is geometry.CameraConfig and camera.Intrinsics is geometry.Intrinsics
    assert cloud.depth_to_cloud is geometry.depth_to_cloud and cloud.CropBox is pointcloud.CropBox
    assert sources.DepthNoise is geometry.DepthNoise
    assert errors.RealDataError is geometry.RealDataError and issubclass(errors.MissingTopicError, geometry.RealDataError)
    assert collect.Episode is episode.Episode


def test_no_function_in_the_package_is_over_100_lines():
    """Long functions hide what a step does; the package keeps every function readable on one screen or two."""
    import ast

    long = []
    for path in sorted((ROOT / "src" / "mamba_policy").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= 100:
                long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)")
    assert not long, long
