"""`mamba-policy info`: what a preset builds for a task — sizes, parameter counts and FLOPs — without training."""

from __future__ import annotations

import argparse
import json


def policy_info(preset: str, task: str, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    from .config import load_policy_config
    from .model_stats import build_on_meta, count_flops, count_params

    config = load_policy_config(preset, overrides, task=task)
    policy = build_on_meta(config)
    flops = count_flops(policy, batch=1)
    return {
        "policy": config.name,
        "description": config.description,
        "task": config.task,
        "state_dim": config.state_dim,
        "action_dim": config.action_dim,
        "horizon": config.horizon,
        "n_obs_steps": config.n_obs_steps,
        "n_action_steps": config.n_action_steps,
        "down_dims": list(config.down_dims),
        "block": config.block.kind,
        "mixer": config.block.mixer,
        "attention": config.block.use_attention,
        "params": count_params(policy),
        **flops,
    }


def _run(args: argparse.Namespace) -> int:
    info = policy_info(args.policy, args.task, args.overrides)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    p = info["params"]
    print(f"{info['policy']} on {info['task']}: {info['description']}")
    print(f"  horizon {info['horizon']}, obs steps {info['n_obs_steps']}, action steps {info['n_action_steps']}, "
          f"state {info['state_dim']}, action {info['action_dim']}")
    print(f"  parameters: denoiser {p['denoiser'] / 1e6:.3f} M, encoder {p['encoder']:,}, "
          f"total {p['total'] / 1e6:.3f} M")
    print(f"  per denoiser call (batch 1): {info['macs_per_denoiser_call'] / 1e9:.4f} GMACs "
          f"({info['flops_per_denoiser_call'] / 1e9:.4f} GFLOPs)")
    print(f"  per action chunk ({info['horizon']}-step horizon, encoder + denoiser calls): "
          f"{info['macs_per_chunk'] / 1e9:.4f} GMACs")
    return 0


def add_cli(sub) -> None:
    from .config import list_presets

    p = sub.add_parser(
        "info", help="parameters and FLOPs of a policy preset for a task",
        description="Build a policy preset for a task (without allocating weights) and print its sizes, "
        "parameter counts (denoiser, encoder) and FLOPs/MACs per denoiser call at batch 1.",
    )
    p.add_argument("--policy", default="mamba_policy", help=f"preset: {', '.join(list_presets())}")
    p.add_argument("--task", default="metaworld/assembly", help="task id, e.g. metaworld/assembly or adroit/pen")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. down_dims=[64,128,256]")
    p.set_defaults(func=_run)
