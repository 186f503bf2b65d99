"""`mamba-policy collect`: expert demonstrations as point clouds, written to a zarr replay buffer.

The expert runs seeded episodes. MetaWorld: the scripted expert; an episode is kept when it succeeded on
at least `success_steps` steps (DP3's rule, default 5). By default an episode ends as soon as that count
is reached, so demos end a few steps after the task is done instead of idling to step 200 (DP3 runs the
full 200 steps; `full_episodes=True` does the same). Adroit: the planner experts of `sim.adroit_expert`;
episodes always run their full length (the success rule looks at the last two steps) and are kept when
they succeed by that rule (docs/adroit.md). Attempt ``i`` always uses seed
``episode_seed(seed, i)`` and episodes are kept in attempt order, so ``--workers K`` writes the same file
as ``--workers 1``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .fileio import package_versions

# Expert success is below 100 % on some tasks; give up after this many attempts per wanted demo (+10).
ATTEMPTS_PER_DEMO = 3


class CollectError(RuntimeError):
    """The expert could not produce enough successful episodes."""


def episode_seed(base_seed: int, attempt: int) -> int:
    """Seed of attempt `attempt`: independent streams for different base seeds (no overlap of seed+i)."""
    return int(np.random.SeedSequence([int(base_seed), int(attempt)]).generate_state(1, np.uint32)[0])


@dataclass
class Episode:
    """One expert rollout: observations before each action, and the action taken."""

    seed: int
    point_cloud: np.ndarray  # (L, P, 3|6)
    state: np.ndarray  # (L, 9) MetaWorld, (L, 24) Adroit
    full_state: np.ndarray  # (L, 39) MetaWorld, the suite's observation vector for Adroit
    action: np.ndarray  # (L, action_dim)
    success_steps: int  # steps on which info["success"] was true
    success: bool = False  # the suite's keep rule (see the module docstring)
    seconds: float = 0.0  # wall time of the episode, expert included

    @property
    def length(self) -> int:
        return int(self.action.shape[0])


@dataclass(frozen=True)
class CollectSettings:
    """What an episode is and which are kept; the same in every worker."""

    task: str
    points: int = 512
    success_steps: int = 5
    full_episodes: bool = False
    use_rgb: bool = False
    fps: str = "bucket"
    observe_point_cloud: bool = True  # False: zeros instead of clouds, to measure the expert alone

    @property
    def suite(self) -> str:
        return self.task.split("/", 1)[0]


@dataclass
class CollectSummary:
    """What `collect_demos` wrote."""

    path: Path
    task: str
    episodes: int
    steps: int
    attempts: int
    expert_success_rate: float
    seconds: float
    seeds: list[int] = field(default_factory=list)

    def __str__(self) -> str:
        return (
            f"wrote {self.episodes} demos ({self.steps} steps) of {self.task} to {self.path} in "
            f"{self.seconds:.1f} s; expert kept {self.episodes}/{self.attempts} attempts "
            f"({100 * self.expert_success_rate:.0f} %)"
        )


# -- one episode ---------------------------------------------------------------------------------------------
class EpisodeRunner:
    """Owns an env and an expert; runs seeded attempts."""

    def __init__(self, settings: CollectSettings) -> None:
        self.settings = settings
        if settings.suite == "adroit":
            from .sim.adroit import AdroitEnv
            from .sim.adroit_expert import AdroitExpert

            self.env = AdroitEnv(
                settings.task, settings.points, use_rgb=settings.use_rgb, fps=settings.fps,  # type: ignore[arg-type]
                observe_point_cloud=settings.observe_point_cloud, render_mode=None,
            )
            self.expert = AdroitExpert(self.env)
            return
        from .sim.metaworld import MetaWorldEnv, ScriptedExpert

        self.env = MetaWorldEnv(
            settings.task, settings.points, use_rgb=settings.use_rgb, fps=settings.fps,  # type: ignore[arg-type]
            observe_point_cloud=settings.observe_point_cloud,
        )
        self.expert = ScriptedExpert(settings.task)

    def run(self, seed: int) -> Episode:
        """Roll the expert out from ``reset(seed=seed)`` until the stop rule or the episode's end."""
        if self.settings.suite == "adroit":
            return self._run_adroit(seed)
        t0 = time.perf_counter()
        env, s = self.env, self.settings
        obs, _ = env.reset(seed=seed)
        pcs, states, fulls, actions = [], [], [], []
        successes = 0
        while True:
            full = env.expert_state()
            action = self.expert(full)
            pcs.append(obs["point_cloud"])
            states.append(obs["agent_pos"])
            fulls.append(full.astype(np.float32))
            actions.append(np.clip(action, -1.0, 1.0).astype(np.float32))
            obs, _, terminated, truncated, info = env.step(action)
            successes += int(info["success"])
            if terminated or truncated or (not s.full_episodes and successes >= s.success_steps):
                break
        return Episode(seed, np.stack(pcs), np.stack(states), np.stack(fulls), np.stack(actions), successes,
                       successes >= s.success_steps, time.perf_counter() - t0)

    def _run_adroit(self, seed: int) -> Episode:
        """A full-length Adroit episode; kept when the env's end-of-episode success rule holds."""
        t0 = time.perf_counter()
        env = self.env
        obs, _ = env.reset(seed=seed)
        self.expert.reset(seed)
        pcs, states, fulls, actions = [], [], [], []
        successes = 0
        while True:
            action = self.expert()
            pcs.append(obs["point_cloud"])
            states.append(obs["agent_pos"])
            fulls.append(obs["full_state"])
            actions.append(np.clip(action, -1.0, 1.0).astype(np.float32))
            obs, _, terminated, truncated, info = env.step(action)
            successes += int(info["success"])
            if terminated or truncated:
                break
        return Episode(seed, np.stack(pcs), np.stack(states), np.stack(fulls), np.stack(actions), successes,
                       bool(info["episode_success"]), time.perf_counter() - t0)

    def close(self) -> None:
        self.env.close()


_WORKER: EpisodeRunner | None = None


def _worker_init(settings: CollectSettings) -> None:
    global _WORKER
    _WORKER = EpisodeRunner(settings)


def _worker_run(seed: int) -> Episode:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(seed)


def _attempts(settings: CollectSettings, seeds: Iterator[int], workers: int) -> Iterator[Episode]:
    """Episodes in attempt order; with several workers they run ahead in a process pool."""
    if workers <= 1:
        runner = EpisodeRunner(settings)
        try:
            for seed in seeds:
                yield runner.run(seed)
        finally:
            runner.close()
        return
    import multiprocessing as mp

    # spawn, not fork: the caller (e.g. a training job) may hold torch threads or GL contexts.
    pool = mp.get_context("spawn").Pool(workers, _worker_init, (settings,))
    finished = False
    try:
        yield from pool.imap(_worker_run, seeds, chunksize=1)  # in attempt order, workers run ahead
        finished = True
    finally:
        if finished:
            pool.close()
        else:
            # Enough demos: stop the episodes still running instead of waiting for them (an Adroit
            # episode takes up to a minute).
            pool.terminate()
        pool.join()


def collect_episodes(
    settings: CollectSettings,
    episodes: int,
    seed: int = 0,
    workers: int = 1,
    max_attempts: int | None = None,
    progress: bool = True,
) -> tuple[list[Episode], int]:
    """The first `episodes` successful attempts (in attempt order) and the number of attempts used."""
    if episodes <= 0:
        raise ValueError(f"--episodes must be positive, got {episodes}")
    if workers <= 0:
        raise ValueError(f"--workers must be positive, got {workers}")
    limit = max_attempts if max_attempts is not None else ATTEMPTS_PER_DEMO * episodes + 10
    from tqdm import tqdm

    kept: list[Episode] = []
    attempts = 0
    seeds = (episode_seed(seed, i) for i in range(limit))
    bar = tqdm(total=episodes, desc=settings.task, unit="demo", disable=not progress, file=sys.stderr)
    gen = _attempts(settings, seeds, workers)
    try:
        for ep in gen:
            attempts += 1
            ok = ep.success
            if ok:
                kept.append(ep)
            bar.set_postfix(attempts=attempts, steps=sum(e.length for e in kept), refresh=False)
            bar.update(int(ok))
            if len(kept) == episodes:
                break
    finally:
        gen.close()
        bar.close()
    if len(kept) < episodes:
        rule = f">= {settings.success_steps} success steps" if settings.suite == "metaworld" else "success at the end"
        raise CollectError(
            f"the expert for {settings.task} succeeded ({rule}) in only "
            f"{len(kept)} of {attempts} attempts, fewer than the {episodes} demos wanted; "
            f"raise --max-attempts"
        )
    return kept, attempts


# -- the file ------------------------------------------------------------------------------------------------


def dataset_attrs(settings: CollectSettings, kept: list[Episode], attempts: int, seed: int) -> dict[str, Any]:
    """Everything needed to reproduce or check the file; written as the zarr group's attributes."""
    if settings.suite == "adroit":
        return _adroit_attrs(settings, kept, attempts, seed)
    from .sim import metaworld as mw

    return {
        "format": "mamba-policy demonstrations v1",
        "suite": mw.SUITE,
        "task": mw.task_name(settings.task),
        "task_id": f"{mw.SUITE}/{mw.task_name(settings.task)}",
        "frame": "world",
        "camera": {"name": mw.CAMERA, "pos": list(mw.CAMERA_POS), "image_size": mw.IMAGE_SIZE},
        "crop_box": mw.crop_for(settings.task).to_list(),
        "num_points": settings.points,
        "point_cloud_channels": "xyzrgb" if settings.use_rgb else "xyz",
        "fps": settings.fps,
        "state": "tcp_center, rightEndEffector, leftEndEffector (xyz each)",
        "expert": f"metaworld.policies.ENV_POLICY_MAP['{mw.task_name(settings.task)}-v3']",
        "keep_rule": f"info['success'] on >= {settings.success_steps} steps",
        "episode_end": "full 200 steps" if settings.full_episodes
        else f"after the {settings.success_steps}th success step (or 200 steps)",
        "base_seed": seed,
        "seeds": [e.seed for e in kept],
        "attempts": attempts,
        "expert_success_rate": len(kept) / attempts,
        "episode_lengths": [e.length for e in kept],
        "versions": package_versions(),
    }


def _adroit_attrs(settings: CollectSettings, kept: list[Episode], attempts: int, seed: int) -> dict[str, Any]:
    from .sim import adroit
    from .sim.adroit_expert import CONFIGS, describe

    name = adroit.task_name(settings.task)
    return {
        "format": "mamba-policy demonstrations v1",
        "suite": adroit.SUITE,
        "task": name,
        "task_id": f"{adroit.SUITE}/{name}",
        "frame": "world",
        "camera": {"name": adroit.CAMERA, "image_size": adroit.IMAGE_SIZE},
        "crop_box": adroit.DEFAULT_CROP.to_list(),
        "num_points": settings.points,
        "point_cloud_channels": "xyzrgb" if settings.use_rgb else "xyz",
        "fps": settings.fps,
        "state": "24 hand joint positions (WRJ1 .. THJ0)",
        "full_state": f"gymnasium-robotics {adroit.TASKS[name].env_id} observation vector",
        "action_repeat": adroit.ACTION_REPEAT,
        "expert": describe(name, CONFIGS[name]),
        "expert_config": dataclasses.asdict(CONFIGS[name]),
        "keep_rule": "goal achieved on both of the last two steps (env info['episode_success'])",
        "episode_end": f"full episode ({adroit.TASKS[name].episode_steps} steps) or pen drop",
        "base_seed": seed,
        "seeds": [e.seed for e in kept],
        "attempts": attempts,
        "expert_success_rate": len(kept) / attempts,
        "expert_seconds_per_episode": float(np.mean([e.seconds for e in kept])),
        "episode_lengths": [e.length for e in kept],
        "versions": package_versions(),
    }


def collect_demos(
    task: str,
    episodes: int,
    out: str | Path,
    *,
    points: int = 512,
    seed: int = 0,
    workers: int = 1,
    overwrite: bool = False,
    success_steps: int = 5,
    full_episodes: bool = False,
    use_rgb: bool = False,
    fps: str = "bucket",
    max_attempts: int | None = None,
    progress: bool = True,
) -> CollectSummary:
    """Collect `episodes` successful expert demos of `task` into a zarr file at `out` (atomic write).

    Raises ValueError for bad arguments or an existing `out` (without `overwrite`), CollectError when the
    expert fails too often.
    """
    from .data.replay_buffer import write_zarr

    t0 = time.perf_counter()
    suite = task.split("/", 1)[0] if "/" in task else ""
    if suite == "metaworld":
        from .sim.metaworld import task_name
    elif suite == "adroit":
        from .sim.adroit import task_name  # type: ignore[assignment]
    else:
        raise ValueError(f"collect supports metaworld/<task> and adroit/<door|hammer|pen>, got {task!r}")
    name = task_name(task)
    if points <= 0:
        raise ValueError(f"--points must be positive, got {points}")
    if success_steps <= 0:
        raise ValueError(f"success_steps must be positive, got {success_steps}")
    if fps not in ("bucket", "exact"):
        raise ValueError(f"--fps must be 'bucket' or 'exact', got {fps!r}")
    target = Path(out)
    if target.exists() and not overwrite:
        raise ValueError(f"{target} already exists; pass --overwrite to replace it")
    settings = CollectSettings(f"{suite}/{name}", points, success_steps, full_episodes, use_rgb, fps)
    kept, attempts = collect_episodes(settings, episodes, seed, workers, max_attempts, progress)
    data = {
        "point_cloud": np.concatenate([e.point_cloud for e in kept]),
        "state": np.concatenate([e.state for e in kept]),
        "full_state": np.concatenate([e.full_state for e in kept]),
        "action": np.concatenate([e.action for e in kept]),
    }
    ends = np.cumsum([e.length for e in kept])
    write_zarr(target, data, ends, dataset_attrs(settings, kept, attempts, seed), overwrite=overwrite)
    return CollectSummary(
        path=target, task=settings.task, episodes=len(kept), steps=int(ends[-1]), attempts=attempts,
        expert_success_rate=len(kept) / attempts, seconds=time.perf_counter() - t0, seeds=[e.seed for e in kept],
    )


# -- CLI -----------------------------------------------------------------------------------------------------
def add_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "collect",
        help="collect expert demonstrations as point clouds into a zarr file",
        description="Run the task's expert on seeded random variations (MetaWorld: its scripted policy; "
        "Adroit: planners on simulator state), keep the successful episodes (MetaWorld: success on >= 5 steps, "
        "as DP3; Adroit: success on the last two steps) and write them atomically to a zarr replay buffer "
        "(data/point_cloud, data/state, data/action, data/full_state, meta/episode_ends).",
        epilog="example: mamba-policy collect metaworld/assembly --episodes 10 --out data/assembly.zarr",
    )
    p.add_argument("task", help="task id, e.g. metaworld/assembly or adroit/door (see `mamba-policy info`)")
    p.add_argument("--episodes", type=int, default=10, help="successful demos to keep (default 10)")
    p.add_argument("--out", required=True, help="output directory, e.g. data/assembly.zarr")
    p.add_argument("--points", type=int, default=512, help="points per cloud after FPS (default 512)")
    p.add_argument("--seed", type=int, default=0, help="base seed; attempt i uses a seed derived from it")
    p.add_argument("--workers", type=int, default=1, help="processes running episodes (same result for any K)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.add_argument("--full-episodes", action="store_true",
                   help="run every episode to step 200 as DP3 does, instead of ending it after the "
                   "5th success step")
    p.add_argument("--rgb", action="store_true", help="store xyz+rgb (P, 6) clouds instead of xyz")
    p.add_argument("--fps", choices=("bucket", "exact"), default="bucket",
                   help="farthest point sampling: fpsample's bucket FPS (default, fast) or exact FPS")
    p.add_argument("--max-attempts", type=int, default=None,
                   help=f"give up after this many episodes (default {ATTEMPTS_PER_DEMO} x episodes + 10)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:
    try:
        summary = collect_demos(
            args.task, args.episodes, args.out, points=args.points, seed=args.seed, workers=args.workers,
            overwrite=args.overwrite, full_episodes=args.full_episodes, use_rgb=args.rgb, fps=args.fps,
            max_attempts=args.max_attempts, progress=not args.quiet,
        )
    except CollectError as err:
        print(f"mamba-policy collect: error: {err}", file=sys.stderr)
        return 1
    print(summary)
    return 0


__all__ = ["CollectError", "CollectSummary", "Episode", "add_cli", "collect_demos", "episode_seed"]
