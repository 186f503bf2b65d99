"""A git revision against the working tree, side by side: same losses, same actions, and their timings.

Each side runs in its own process with that revision's ``src/`` on the path (the revision is exported with
``git archive``, nothing is installed), on the same seeded weights, batch and noise. The processes alternate
for ``--rounds`` rounds and the table gives each side's median and the ratio, so a refactor can show that it
changed nothing: the loss of one training batch and a chunk of actions agree to float rounding, and a
training step and a chunk (eager, and the PyTorch deployment backend) take the same time within noise.

    python benchmarks/revision_pair.py --old c18c2db            # mamba_policy_small, adroit/pen sizes
    python benchmarks/revision_pair.py --old HEAD~3 --preset dp3 --rounds 5
    python benchmarks/revision_pair.py --old HEAD --smoke       # tiny sizes, one round: checks the script

Only public names that every revision has are used (``mamba_policy.policy.DiffusionPolicy``,
``mamba_policy.config.load_policy_config``, ``mamba_policy.deploy.fast.make_sampler``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = ["down_dims=[16,32,64]", "diffusion_step_embed_dim=32", "encoder_output_dim=16", "state_mlp=[16,16]",
        "num_points=64"]

# what each side runs: one JSON line of results on stdout
CHILD = r"""
import json, sys, time
import torch
import mamba_policy
assert mamba_policy.__file__.startswith(sys.argv[2]), (mamba_policy.__file__, sys.argv[2])  # this side's code
from mamba_policy.config import load_policy_config
from mamba_policy.deploy.fast import make_sampler
from mamba_policy.policy import DiffusionPolicy

preset, task, overrides, batch, repeats, threads = json.loads(sys.argv[1])
torch.set_num_threads(threads)
torch.manual_seed(0)
config = load_policy_config(preset, overrides, task=task)
policy = DiffusionPolicy(config)
g = torch.Generator().manual_seed(1)
P, To, T = config.num_points, config.n_obs_steps, config.horizon
data = {"point_cloud": torch.randn(batch, T, P, 3, generator=g), "agent_pos": torch.randn(batch, T, config.state_dim, generator=g),
        "action": torch.rand(batch, T, config.action_dim, generator=g) * 2 - 1}
policy.normalizer.fit({k: v.reshape(-1, v.shape[-1]) for k, v in data.items()})
noise = torch.randn(batch, T, config.action_dim, generator=g)
t = torch.randint(0, config.num_train_timesteps, (batch,), generator=g)
policy.train()
loss = float(policy.compute_loss(data, noise=noise, timesteps=t))
opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)

def step():
    opt.zero_grad()
    policy.compute_loss(data).backward()
    opt.step()

def median_ms(fn, n):
    fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter(); fn(); times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return times[len(times) // 2]

out = {"loss": loss, "train_step_ms": median_ms(step, repeats)}
policy.eval()
obs = {k: v[:1, :To] for k, v in data.items() if k != "action"}
with torch.inference_mode():
    for k in (10, 1):
        policy.set_sampling(steps=k)
        actions = policy.predict_action_chunk(obs, noise=noise[:1])
        out[f"actions_{k}"] = actions.flatten().tolist()
        out[f"eager_chunk_{k}_ms"] = median_ms(lambda: policy.predict_action_chunk(obs, noise=noise[:1]), 3 * repeats)
        backend = make_sampler(policy)
        out[f"torch_chunk_{k}_ms"] = median_ms(lambda: backend.predict_action_chunk(obs, noise=noise[:1]), 3 * repeats)
print("RESULT " + json.dumps(out))
"""


def export_revision(rev: str, into: Path) -> Path:
    """``rev``'s tree under ``into`` (``git archive``: no checkout, no install)."""
    archive = into / "rev.tar"
    subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", "-o", str(archive), rev, "src"], check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(into, filter="data")
    return into / "src"


def run_side(src: Path, spec: list, timeout: float) -> dict:
    env = {"PYTHONPATH": str(src), "OMP_NUM_THREADS": str(spec[-1]), "PATH": "/usr/bin:/bin"}
    res = subprocess.run([sys.executable, "-c", CHILD, json.dumps(spec), str(src)], capture_output=True, text=True,
                         env=env, timeout=timeout)
    if res.returncode != 0:
        raise RuntimeError(f"the side with {src} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.split("RESULT ", 1)[1])


def compare(rounds: list[tuple[dict, dict]]) -> dict:
    """Medians per side, their ratio (new / old), and the largest differences of loss and actions."""
    old0, new0 = rounds[0]
    keys = [k for k in old0 if k.endswith("_ms")]
    table = {}
    for k in keys:
        a, b = statistics.median(r[0][k] for r in rounds), statistics.median(r[1][k] for r in rounds)
        table[k] = {"old": a, "new": b, "new_over_old": b / a}
    diffs = {"loss": abs(old0["loss"] - new0["loss"])}
    for k in (k for k in old0 if k.startswith("actions_")):
        diffs[k] = max(abs(x - y) for x, y in zip(old0[k], new0[k]))
    return {"timings": table, "differences": diffs}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--old", required=True, help="the git revision to compare the working tree with")
    p.add_argument("--preset", default="mamba_policy_small")
    p.add_argument("--task", default="adroit/pen", help="whose sizes (default adroit/pen, as the bench)")
    p.add_argument("--batch", type=int, default=64, help="training batch (default 64, the quickstart's)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds per side (default 3)")
    p.add_argument("--repeats", type=int, default=5, help="timed training steps per round (chunks: 3×)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", help="write the comparison to this file")
    p.add_argument("--smoke", action="store_true", help="tiny sizes, one round: checks the script runs")
    args = p.parse_args(argv)
    overrides = TINY if args.smoke else []
    if args.smoke:
        args.batch, args.rounds, args.repeats = 4, 1, 1
    spec = [args.preset, args.task, overrides, args.batch, args.repeats, args.threads]
    with tempfile.TemporaryDirectory() as tmp:
        old_src = export_revision(args.old, Path(tmp))
        rounds = [(run_side(old_src, spec, 1800), run_side(ROOT / "src", spec, 1800)) for _ in range(args.rounds)]
    result = {"old": args.old, "preset": args.preset, "task": args.task, "batch": args.batch, "rounds": args.rounds,
              "threads": args.threads, **compare(rounds)}
    print(f"{args.preset} ({args.task} sizes), {args.threads} thread(s), median of {args.rounds} alternating rounds")
    print("| figure | " + args.old + " | working tree | ratio |\n|---|---|---|---|")
    for k, row in result["timings"].items():
        print(f"| {k} | {row['old']:.2f} | {row['new']:.2f} | {row['new_over_old']:.3f} |")
    print("largest differences: " + ", ".join(f"{k} {v:.2e}" for k, v in result["differences"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
