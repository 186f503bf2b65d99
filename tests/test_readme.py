"""The README's Python examples run as written, on a tiny checkpoint and a tiny training run made here.

Each example is taken from README.md's ```python blocks; only the paths (and, for training, the override
list) are swapped for the test's, and each swapped literal must appear in the README exactly once, so an
edit to the example that the test no longer matches fails here instead of going stale.
"""

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TASK = "metaworld/drawer-open"
TINY = ["down_dims=[16,32,64]", "diffusion_step_embed_dim=32", "encoder_output_dim=16", "state_mlp=[16,16]",
        "num_points=32"]


def readme_block(marker: str) -> str:
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    found = [b for b in blocks if marker in b]
    assert len(found) == 1, f"expected one README python block containing {marker!r}, found {len(found)}"
    return found[0]


def swap(code: str, old: str, new: str) -> str:
    assert code.count(old) == 1, f"the README example no longer contains {old!r} exactly once"
    return code.replace(old, new)


def tiny_checkpoint(path: Path) -> Path:
    """A small untrained policy for the task's shapes, its normaliser fitted on random data."""
    from mamba_policy.config import load_policy_config
    from mamba_policy.policies import make_policy

    config = load_policy_config("mamba_policy_small", TINY, task=TASK)
    policy = make_policy(config)
    rng = np.random.default_rng(0)
    n = 64
    policy.normalizer.fit({
        "action": rng.uniform(-1, 1, (n, config.action_dim)).astype(np.float32),
        "agent_pos": rng.normal(size=(n, config.state_dim)).astype(np.float32),
        "point_cloud": rng.normal(size=(n, config.num_points, 3)).astype(np.float32),
    })
    return policy.save_pretrained(path)


def test_readme_inference_example_runs_an_episode(tmp_path):
    # In a fresh interpreter, as a user would run it; 12 steps instead of the episode's 200 keep it quick
    # (4 chunks of 3 actions). The appended lines report what the example left behind.
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    code = swap(readme_block("load_policy("), '"outputs/quickstart/run/checkpoints/last"', repr(str(ckpt)))
    code = swap(code, "range(200)", "range(12)")
    code += textwrap.dedent("""
        import json
        print("RESULT", json.dumps({"action": action.tolist(), "space": list(env.action_space.shape),
                                    "points": list(obs["point_cloud"].shape), "step": step}))
    """)
    script = tmp_path / "example.py"
    script.write_text(code)
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"), OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    result = json.loads(next(line for line in lines if line.startswith("RESULT "))[len("RESULT "):])
    action = np.array(result["action"])
    assert list(action.shape) == result["space"] == [4]
    assert np.isfinite(action).all() and np.abs(action).max() <= 1 + 1e-5  # inside the demos' range
    assert result["points"] == [32, 3]
    # the untrained policy does not open the drawer, so the loop ran all its steps
    assert result["step"] + 1 == 12
    assert "success: False after 12 steps" in lines


def test_readme_training_example_writes_a_checkpoint(tmp_path, monkeypatch):
    from mamba_policy.policy import DiffusionPolicy

    monkeypatch.setenv("MAMBA_POLICY_DATA", str(tmp_path / "data"))
    overrides = [f"policy.{o}" for o in TINY] + [
        "train.seed=0", "train.demos=2", "train.max_steps=4", "train.batch_size=8", "train.warmup_steps=1",
        "train.eval_every=0", "train.progress=false", "train.threads=1"]
    code = readme_block("load_run_config")
    code = swap(code, '["train.seed=0"]', repr(overrides))
    code = swap(code, '"outputs/drawer-open"', repr(str(tmp_path / "run")))
    scope: dict = {}
    exec(compile(code, "README.md (training example)", "exec"), scope)

    assert scope["summary"]["steps"] == 4
    last = tmp_path / "run" / "checkpoints" / "last"
    assert Path(scope["summary"]["checkpoint"]) == last
    policy = DiffusionPolicy.from_pretrained(last)
    assert policy.config.down_dims == [16, 32, 64] and policy.config.task == TASK
    assert list((tmp_path / "data").glob("*.zarr")), "the example collected no demos"
