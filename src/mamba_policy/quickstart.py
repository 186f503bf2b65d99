"""`mamba-policy quickstart`: the whole pipeline on a laptop CPU — collect, train, evaluate, report.

It collects expert demonstrations of a MetaWorld task that needs perception, trains a CPU-sized Mamba
Policy for a fixed number of steps, evaluates the EMA policy on 50 seeded episodes, runs the constant
mean-demo action on the same episodes (the baseline that shows the task is not solvable blind) and
writes report.md, report.json, plots and a frame strip and video of one evaluated episode into its output
folder.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from .layout import RunLayout

DEFAULT_TASK = "metaworld/drawer-open"
DEFAULT_POLICY = "mamba_policy_small"
DEFAULT_TRAIN_PRESET = "quickstart"
# Denoiser calls per chunk and their spacing: one trailing-spaced DDIM step (t = 99) matched ten steps
# within noise on the tasks of the few-step table (docs/few-step.md) at a sixth of the chunk time. The
# paper's presets keep ten; this is the quickstart's choice only, and --steps/--spacing override it.
DEFAULT_STEPS, DEFAULT_SPACING = 1, "trailing"

# Training arithmetic: fp32. bf16 (train.precision=bf16) trained this small network no faster on a CPU with
# avx512_bf16 (docs/efficiency.md, "bf16"); the paper-size presets are where it pays.
DEFAULT_PRECISION = "fp32"


def _plots(run_dir: Path, history: list[dict], final: dict, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in RunLayout(run_dir).log.read_text().splitlines()]
    loss = [(r["step"], r["loss"]) for r in rows if "loss" in r]
    paths = []
    if loss:
        steps, values = zip(*loss)
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(steps, values, lw=0.8, alpha=0.5, label="loss (logged steps)")
        k = max(1, len(values) // 25)
        smooth = np.convolve(values, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1:], smooth, lw=2, label=f"running mean of {k}")
        ax.set_yscale("log")
        ax.set_xlabel("optimizer step")
        ax.set_ylabel("diffusion loss (MSE, log scale)")
        ax.set_title("Training loss")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        p = out / "training_loss.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(str(p))
    points = [(h["step"], h["success_rate"], h.get("episodes", 0)) for h in history]
    points.append((final["steps"], final["success_rate"], final["episodes"]))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    s, r, n = zip(*points)
    ax.plot(s, np.array(r) * 100, "o-", lw=2)
    lo, hi = final["ci95"]
    ax.errorbar([final["steps"]], [final["success_rate"] * 100],
                yerr=[[100 * (final["success_rate"] - lo)], [100 * (hi - final["success_rate"])]],
                fmt="s", color="C3", capsize=4, label=f"final: {final['episodes']} episodes, 95% CI")
    ax.axhline(final["constant_action_success"] * 100, color="gray", ls="--", label="constant mean action")
    ax.set_ylim(-5, 105)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("success rate (%)")
    checks = sorted(set(n[:-1]))
    ax.set_title(f"Success over training ({'/'.join(map(str, checks))}-episode checks)" if checks
                 else "Success after training")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    p = out / "success_rate.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(str(p))
    return paths


def episode_media(frames: list[np.ndarray], record: dict, out: Path, columns: int = 8, fps: int = 20) -> dict:
    """A strip of evenly spaced frames of one evaluated episode (episode.png) and its video (episode.mp4).

    The numbers say how often the policy succeeded; the strip shows what it did. Frame k is the scene after
    k environment steps. A video that cannot be encoded (no ffmpeg) costs the report its link, not the run.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not frames:
        raise ValueError("no frames were recorded for the episode")
    outcome = "success" if record["success"] else "failure"
    caption = (f"Evaluation episode {record['index']} (seed {record['seed']}): {outcome} "
               f"after {record['steps']} steps")
    picks = np.unique(np.linspace(0, len(frames) - 1, columns).round().astype(int))
    h, w = frames[0].shape[:2]
    fig, axes = plt.subplots(1, len(picks), figsize=(1.8 * len(picks), 1.8 * h / w + 0.5), squeeze=False)
    for ax, k in zip(axes[0], picks):
        ax.imshow(frames[k])
        ax.set_title(f"step {k}", fontsize=8)
        ax.axis("off")
    fig.suptitle(caption, fontsize=9)
    fig.tight_layout()
    strip = out / "episode.png"
    fig.savefig(strip, dpi=80)
    plt.close(fig)
    media = {"caption": caption, "strip": str(strip), "video": None, "video_error": None}
    try:
        import imageio.v2 as imageio

        video = out / "episode.mp4"
        imageio.mimsave(video, frames, fps=fps, macro_block_size=1)
        media["video"] = str(video)
    except Exception as err:  # noqa: BLE001 - any encoder failure only drops the video
        media["video_error"] = f"{type(err).__name__}: {err}"
    return media


def chunk_latency_ms(policy, repeats: int = 20) -> dict[str, float]:
    """Latency of one action chunk at batch 1 (observation dict → unnormalised actions), p50 and p95."""
    import torch

    c = policy.config
    obs = {"point_cloud": torch.randn(1, c.n_obs_steps, c.num_points, 3),
           "agent_pos": torch.randn(1, c.n_obs_steps, c.state_dim)}
    policy.eval()
    times = []
    with torch.inference_mode():
        for i in range(repeats + 2):
            t0 = time.perf_counter()
            policy.predict_action_chunk(obs)
            if i >= 2:
                times.append((time.perf_counter() - t0) * 1e3)
    return {"p50": float(np.percentile(times, 50)), "p95": float(np.percentile(times, 95))}


def run_quickstart(out: str | os.PathLike = "outputs/quickstart", task: str = DEFAULT_TASK,
                   policy: str = DEFAULT_POLICY, train_preset: str = DEFAULT_TRAIN_PRESET, seed: int = 0,
                   episodes: int = 50, envs: int = 2, overrides: list[str] = (), progress: bool = True,
                   steps: int | None = None, spacing: str | None = None) -> dict:
    from .data.replay_buffer import ReplayBuffer
    from .evaluate import ConstantChunkPolicy, LearnedChunkPolicy, rollout, wilson_interval
    from .fileio import atomic_write_text, package_versions
    from .model_stats import count_params
    from .policies import load_policy
    from .train import load_run_config, train

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # the quickstart's sampling, then the user's overrides, then --steps/--spacing
    default = [f"policy.num_inference_steps={DEFAULT_STEPS}", f"policy.timestep_spacing={DEFAULT_SPACING}",
               f"train.precision={DEFAULT_PRECISION}"]
    sampling = [*([f"policy.num_inference_steps={steps}"] if steps is not None else []),
                *([f"policy.timestep_spacing={spacing}"] if spacing is not None else [])]
    run = load_run_config(task, policy, train_preset, [f"train.seed={seed}", *default, *overrides, *sampling],
                          data=str(out / f"demos_{task.replace('/', '_')}_seed{seed}.zarr"))
    run_dir = out / "run"
    if RunLayout(run_dir).run_spec.exists():
        raise ValueError(f"{run_dir} already holds a run; choose another --out or delete it")
    say = print
    say(f"quickstart: {policy} on {task}, seed {seed}, output in {out}")
    summary = train(run, run_dir)
    train_done = time.perf_counter()

    ckpt = Path(summary["checkpoint"])
    ema_policy = load_policy(ckpt)
    say(f"evaluating the EMA policy on {episodes} episodes ({envs} environment processes)")
    result, frames = rollout(LearnedChunkPolicy(ema_policy), task, episodes, envs=envs, seed=seed + 1000,
                             num_points=run.policy.num_points, progress=progress, video_episodes=1)
    media = episode_media(frames[0], result.per_episode[0], out)
    buffer = ReplayBuffer.load(run.data, keys=["action"])
    mean_action = buffer.data["action"].mean(0).astype(np.float32)
    say("running the constant mean-demo action on the same episodes")
    const, _ = rollout(ConstantChunkPolicy(mean_action, run.policy.n_obs_steps, run.policy.n_action_steps), task,
                       episodes, envs=envs, seed=seed + 1000, num_points=run.policy.num_points, progress=progress,
                       env_kwargs={"observe_point_cloud": False})
    latency = chunk_latency_ms(ema_policy)
    params = count_params(ema_policy)
    agg = result.aggregated()
    wall = time.perf_counter() - t0
    report = {
        "task": task, "policy": policy, "train_preset": train_preset, "seed": seed,
        "success_rate": agg["success_rate"], "ci95": agg["ci95"], "episodes": agg["episodes"],
        "constant_action_success": const.success_rate,
        "constant_action_ci95": list(wilson_interval(sum(e["success"] for e in const.per_episode), episodes)),
        "wall_seconds": wall, "train_seconds": summary["train_seconds"],
        "train_job_seconds": train_done - t0, "eval_seconds": result.seconds, "baseline_seconds": const.seconds,
        "steps": summary["steps"], "sampling_steps": run.policy.num_inference_steps,
        "timestep_spacing": run.policy.timestep_spacing, "demos": run.train.demos, "batch_size": run.train.batch_size,
        "precision": run.train.precision,
        "num_points": run.policy.num_points, "down_dims": list(run.policy.down_dims),
        "params": params, "chunk_latency_ms": latency, "eval_history": summary["eval_history"],
        "per_episode": result.per_episode, "checkpoint": str(ckpt), "versions": package_versions(),
    }
    plots = _plots(run_dir, summary["eval_history"],
                   {"steps": summary["steps"], "success_rate": agg["success_rate"], "ci95": agg["ci95"],
                    "episodes": agg["episodes"], "constant_action_success": const.success_rate}, out)
    report["plots"] = plots
    report["episode_media"] = media
    atomic_write_text(out / "report.json", json.dumps(report, indent=2))
    lo, hi = agg["ci95"]
    md = [
        f"# Quickstart: {policy} on {task}",
        "",
        f"- success rate: **{agg['success_rate']:.0%}** over {agg['episodes']} episodes "
        f"(95% Wilson interval {lo:.0%}–{hi:.0%})",
        f"- constant mean-demo action on the same episodes: {const.success_rate:.0%}",
        f"- policy: {params['total'] / 1e6:.2f} M parameters (denoiser {params['denoiser'] / 1e6:.2f} M, "
        f"encoder {params['encoder']:,}), down_dims {list(run.policy.down_dims)}, {run.policy.num_points} points",
        f"- training: {summary['steps']} steps of batch {run.train.batch_size} on {run.train.demos} demos "
        f"in {summary['train_seconds']:.0f} s, {_precision_note(run.train.precision)}",
        f"- inference: {latency['p50']:.0f} ms per action chunk (p50, batch 1; p95 {latency['p95']:.0f} ms)",
        f"- total wall time: {wall:.0f} s (training job {train_done - t0:.0f} s, evaluation {result.seconds:.0f} s, "
        f"baseline {const.seconds:.0f} s)",
        "",
        "![training loss](training_loss.png)",
        "",
        "![success rate](success_rate.png)",
        "",
        f"## {media['caption']}",
        "",
        "![frames of one evaluated episode](episode.png)",
        "",
        *(["Video: [episode.mp4](episode.mp4)", ""] if media["video"] else
          [f"No video: {media['video_error']}", ""]),
    ]
    atomic_write_text(out / "report.md", "\n".join(md))
    say("\n".join(md[:8]))
    written = [Path(p).name for p in [*plots, media["strip"], media["video"]] if p]
    say(f"wrote {out / 'report.md'}, {out / 'report.json'} and {', '.join(written)}")
    return report


def _precision_note(precision: str) -> str:
    """What the report says of the training arithmetic."""
    if precision == "bf16":
        return "in bf16 (train.precision=bf16: autocast, weights and optimizer fp32)"
    return "in fp32"


def _run(args: argparse.Namespace) -> int:
    run_quickstart(args.out, args.task, args.policy, args.train_preset, args.seed, args.episodes, args.envs,
                   args.overrides, steps=args.steps, spacing=args.spacing)
    return 0


def add_cli(sub) -> None:
    p = sub.add_parser(
        "quickstart", help="collect demos, train, evaluate and report, on a laptop CPU",
        description="The main job: collect expert demonstrations of a MetaWorld task that needs perception, "
        "train a CPU-sized Mamba Policy, evaluate it on 50 seeded episodes next to the constant mean-demo "
        "action, and write report.md, report.json, plots and one evaluated episode's frames and video.",
    )
    p.add_argument("--out", default="outputs/quickstart", help="output folder (default outputs/quickstart)")
    p.add_argument("--task", default=DEFAULT_TASK, help=f"task id, MetaWorld or Adroit (default {DEFAULT_TASK})")
    p.add_argument("--policy", default=DEFAULT_POLICY, help=f"policy preset (default {DEFAULT_POLICY})")
    p.add_argument("--train-preset", default=DEFAULT_TRAIN_PRESET, help="training preset (default quickstart)")
    p.add_argument("--seed", type=int, default=0, help="seed of demos, training and evaluation (default 0)")
    p.add_argument("--episodes", type=int, default=50, help="evaluation episodes (default 50)")
    p.add_argument("--envs", type=int, default=2, help="environment processes for evaluation (default 2)")
    p.add_argument("--steps", type=int, metavar="K",
                   help=f"denoising steps per action chunk (default {DEFAULT_STEPS}; the paper's presets use 10)")
    p.add_argument("--spacing", choices=("leading", "trailing"),
                   help=f"DDIM timestep spacing (default {DEFAULT_SPACING})")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="policy.* / train.* overrides")
    p.set_defaults(func=_run)
