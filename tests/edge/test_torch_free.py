"""The edge runtime in an environment without torch (``scripts/make-edge-venv.sh``: the edge extra only, the
main environment's versions): importing it imports no torch, its actions equal the eager policy's within the
error the manifest records, and the hello it serves is `mamba-policy serve`'s. Skips, saying why, where that
environment cannot be made (no network and no pip cache)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_export import UNSESSIONED, checkpoint  # noqa: E402

from mamba_policy.deploy.server import InProcessClient, PolicyService  # noqa: E402
from mamba_policy.export import export_policy, held_out_observations  # noqa: E402
from mamba_policy.policies import load_policy  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
EDGE_VENV = ROOT / ".venv-edge"
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

# runs inside the torch-free environment: actions for the saved observations and noise, and the served hello
EDGE_SCRIPT = r"""
import json, sys
import numpy as np
import mamba_policy.edge
from mamba_policy.edge import EdgePolicy
from mamba_policy.edge.cli import make_service
from mamba_policy.deploy.server import InProcessClient
assert "torch" not in sys.modules, "importing the edge runtime imported torch"
folder, data = sys.argv[1], np.load(sys.argv[2])
edge = EdgePolicy(folder)
actions = np.stack([edge.predict_trajectory({"point_cloud": pc, "agent_pos": pos}, noise)
                    for pc, pos, noise in zip(data["point_cloud"], data["agent_pos"], data["noise"])])
np.save(sys.argv[3], actions)
service = make_service(folder, range_margin=None)
client = InProcessClient(service)
hello = client.connect()
client.close(); service.close()
print(json.dumps({"hello": hello, "torch": "torch" in sys.modules,
                  "modules": sorted(m for m in sys.modules if m.startswith("mamba_policy"))}, default=str))
"""


@pytest.fixture(scope="module")
def edge_python() -> Path:
    if os.environ.get("MAMBA_POLICY_NO_EDGE_VENV"):
        pytest.skip("MAMBA_POLICY_NO_EDGE_VENV is set: the torch-free environment is not made")
    made = subprocess.run(["bash", "scripts/make-edge-venv.sh", sys.executable, str(EDGE_VENV)], cwd=ROOT,
                          capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot make the torch-free environment {EDGE_VENV} (pip needs the network or its cache): "
                    f"{made.stderr.strip().splitlines()[-1] if made.stderr.strip() else made.returncode}")
    return EDGE_VENV / "bin" / "python"


@pytest.mark.parametrize("family", ["diffusion", "flow"])
def test_the_runtime_without_torch(edge_python, family, tmp_path):
    ck = checkpoint(tmp_path, family)
    m = export_policy(ck, tmp_path / "edge", steps=2, held_out=3, reps=2)
    policy = load_policy(ck).eval().set_sampling(steps=2)
    obs = held_out_observations(policy, 3, seed=11)
    noise = np.random.default_rng(4).standard_normal((3, 1, policy.config.horizon, policy.config.action_dim),
                                                      dtype=np.float32)
    want = np.stack([policy.predict_trajectory({k: torch.from_numpy(v) for k, v in o.items()},
                                               noise=torch.from_numpy(n)).numpy() for o, n in zip(obs, noise)])
    np.savez(tmp_path / "obs.npz", point_cloud=np.stack([o["point_cloud"] for o in obs]),
             agent_pos=np.stack([o["agent_pos"] for o in obs]), noise=noise)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PYTHONPATH"] = str(ROOT / "src")
    run = subprocess.run([str(edge_python), "-c", EDGE_SCRIPT, str(tmp_path / "edge"), str(tmp_path / "obs.npz"),
                          str(tmp_path / "got.npy")], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["torch"] is False and "mamba_policy.policies" not in out["modules"]
    got = np.load(tmp_path / "got.npy")
    assert np.abs(got - want).max() <= max(2 * m["measured"]["action_err_max"], 1e-5)
    service = PolicyService(policy, backend="onnx", checkpoint=ck, range_margin=None)
    try:
        client = InProcessClient(service)
        hello = json.loads(json.dumps(client.connect(), default=str))
        client.close()
    finally:
        service.close()
    assert {k: v for k, v in hello.items() if k not in UNSESSIONED} == \
           {k: v for k, v in out["hello"].items() if k not in UNSESSIONED}
