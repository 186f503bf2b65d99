"""`mamba-policy show`: pictures of what the policy sees.

``show PATH`` draws a few frames of one episode of a demo file (3-D scatter coloured by height, with the
file's crop box); ``show --task ID`` renders a fresh reset of a task and shows the camera image, the
whole unprojected cloud with the crop box, and the sampled cloud — the picture in docs/metaworld.md.
Real data (recorded or imported) gets the cloud over its depth image, the crop box and the camera frustum.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from .user_files import check_int

if TYPE_CHECKING:
    from matplotlib.axes import Axes

# Viewpoint for MetaWorld clouds: roughly from corner2, front right of the table, looking down.
VIEW = {"elev": 32.0, "azim": -35.0}
# documented ranges of show's numeric options (--help shows them)
MAX_FRAMES, MAX_POINTS, MAX_SEED = 64, 100_000, 2**32 - 1


def _figure(width: float, height: float):  # noqa: ANN202 - matplotlib.figure.Figure
    """A Figure with the Agg canvas, without pyplot's global state (safe in workers and tests)."""
    from matplotlib.figure import Figure
    import mpl_toolkits.mplot3d  # noqa: F401 - registers the 3d projection

    return Figure(figsize=(width, height), dpi=110)


def draw_box(ax: "Axes", box: Sequence[Sequence[float]], colour: str = "tab:red") -> None:
    """The 12 edges of an axis-aligned box [[x0, y0, z0], [x1, y1, z1]]."""
    lo, hi = np.asarray(box[0], float), np.asarray(box[1], float)
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for c0 in (lo[others[0]], hi[others[0]]):
            for c1 in (lo[others[1]], hi[others[1]]):
                p, q = np.empty(3), np.empty(3)
                p[axis], q[axis] = lo[axis], hi[axis]
                p[others[0]] = q[others[0]] = c0
                p[others[1]] = q[others[1]] = c1
                ax.plot(*zip(p, q), color=colour, linewidth=0.8)


def draw_cloud(
    ax: "Axes",
    points: np.ndarray,
    limits: np.ndarray,
    box: Sequence[Sequence[float]] | None = None,
    size: float = 3.0,
    dropped: np.ndarray | None = None,
) -> None:
    """Scatter (N, >=3) points coloured by height inside `limits` (2, 3); optional grey dropped points."""
    if dropped is not None and len(dropped):
        ax.scatter(*dropped[:, :3].T, s=0.5, c="0.75", alpha=0.5, depthshade=False, linewidths=0)
    if len(points):
        ax.scatter(*points[:, :3].T, s=size, c=points[:, 2], cmap="viridis", vmin=limits[0, 2],
                   vmax=limits[1, 2], depthshade=False, linewidths=0)
    if box is not None:
        draw_box(ax, box)
    ax.set_xlim(limits[0, 0], limits[1, 0])
    ax.set_ylim(limits[0, 1], limits[1, 1])
    ax.set_zlim(limits[0, 2], limits[1, 2])
    ax.set_box_aspect(tuple(limits[1] - limits[0]))
    ax.view_init(**VIEW)
    ax.set_xlabel("x (m)", fontsize=7, labelpad=-8)
    ax.set_ylabel("y (m)", fontsize=7, labelpad=-8)
    ax.set_zlabel("z (m)", fontsize=7, labelpad=-8)
    ax.tick_params(labelsize=6, pad=-3)


def _inside(points: np.ndarray, limits: np.ndarray) -> np.ndarray:
    return np.all((points[:, :3] >= limits[0]) & (points[:, :3] <= limits[1]), axis=1)


def show_episode(path: str | Path, out: str | Path, episode: int = 0, frames: int = 4) -> Path:
    """Draw `frames` evenly spaced steps of one episode of a demo file into a PNG."""
    from .data.replay_buffer import ReplayBuffer

    if frames <= 0:
        raise ValueError(f"--frames must be positive, got {frames}")
    buf = ReplayBuffer.load(path, keys=["point_cloud"])
    span = buf.episode_slice(episode)
    clouds = buf.data["point_cloud"][span]
    length = len(clouds)
    steps = np.unique(np.linspace(0, length - 1, min(frames, length)).round().astype(int))
    box = buf.attrs.get("crop_box")
    real = [c[np.any(c[:, :3] != 0, axis=1)] for c in clouds[steps]]  # drop zero padding
    allpts = np.concatenate(real)[:, :3] if sum(len(r) for r in real) else np.zeros((1, 3))
    limits = np.stack([allpts.min(0) - 0.05, allpts.max(0) + 0.05])  # fit the data: big, legible clouds
    if box is not None:  # draw the part of the crop box inside the plotted region
        b = np.asarray(box, float)
        box = np.stack([np.maximum(b[0], limits[0]), np.minimum(b[1], limits[1])]).tolist()
    fig = _figure(3.3 * len(steps), 3.6)
    name = buf.attrs.get("task_id", Path(path).name)
    fig.suptitle(f"{name}: episode {episode % buf.n_episodes} of {buf.n_episodes}, {length} steps", fontsize=9)
    for k, (t, pts) in enumerate(zip(steps, real)):
        ax = fig.add_subplot(1, len(steps), k + 1, projection="3d")
        draw_cloud(ax, pts, limits, box)
        pad = clouds.shape[1] - len(pts)
        ax.set_title(f"step {t}" + (f" ({pad} padding points)" if pad else ""), fontsize=8)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.02, top=0.9, wspace=0.0)
    return _save(fig, out)


def project(points: np.ndarray, camera, T_base_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points (N, 3) -> pixel coordinates (N, 2) and depth along the optical axis (N,)."""
    T = np.linalg.inv(np.asarray(T_base_cam, float))
    cam = points[:, :3] @ T[:3, :3].T + T[:3, 3]
    i = camera.intrinsics
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([i.fx * cam[:, 0] / z + i.cx, i.fy * cam[:, 1] / z + i.cy], axis=1)
    return uv, z


def frustum(camera, T_base_cam: np.ndarray, depth: float) -> np.ndarray:
    """The camera centre and the image corners at `depth` metres, base frame (5, 3)."""
    i = camera.intrinsics
    corners = np.array([[-0.5, -0.5], [i.width - 0.5, -0.5], [i.width - 0.5, i.height - 0.5], [-0.5, i.height - 0.5]])
    cam = np.column_stack([(corners[:, 0] - i.cx) / i.fx, (corners[:, 1] - i.cy) / i.fy, np.ones(4)]) * depth
    T = np.asarray(T_base_cam, float)
    return np.vstack([T[:3, 3], cam @ T[:3, :3].T + T[:3, 3]])


def show_real(path: str | Path, out: str | Path, episode: int = 0, step: int = 0) -> Path:
    """A recorded or imported frame: the cloud and the crop box over the depth image, and in 3-D the cloud,
    the crop box and the camera frustum, so a wrong calibration shows at once."""
    from .data.replay_buffer import ReplayBuffer
    from .real.camera import CameraConfig

    buf = ReplayBuffer.load(path)
    camera = CameraConfig.from_attrs(buf.attrs)
    if "depth" not in buf.data:
        raise ValueError(f"{path} keeps no raw depth (data/depth) to draw the cloud over")
    span = buf.episode_slice(episode)
    length = span.stop - span.start
    if not 0 <= step < length:
        raise ValueError(f"--step {step} is outside episode {episode} of {path}, which has steps 0..{length - 1}")
    t = span.start + step
    depth = buf.data["depth"][t] * camera.intrinsics.depth_scale
    T = buf.data["extrinsics"][t] if "extrinsics" in buf.data else camera.extrinsics
    cloud = buf.data["point_cloud"][t]
    cloud = cloud[np.any(cloud[:, :3] != 0, axis=1)]
    fig = _figure(10.0, 4.4)
    fig.suptitle(f"{Path(path).name}: episode {episode % buf.n_episodes}, step {t - span.start}; camera "
                 f"{camera.name} (config {camera.hash()})", fontsize=9)
    ax = fig.add_subplot(1, 2, 1)
    shown = np.where(depth > 0, depth, np.nan)
    ax.imshow(shown, cmap="gray", vmin=np.nanpercentile(shown, 1), vmax=np.nanpercentile(shown, 99))
    uv, z = project(cloud, camera, T)
    ax.scatter(uv[:, 0], uv[:, 1], s=2, c=cloud[:, 2], cmap="viridis", linewidths=0)
    if camera.crop is not None:
        box = camera.crop.corners()
        buv, bz = project(box, camera, T)
        for a_, b_ in _box_edges():
            if bz[a_] > 0 and bz[b_] > 0:
                ax.plot(*zip(buv[a_], buv[b_]), color="tab:red", linewidth=0.8)
    ax.set_xlim(-0.5, camera.intrinsics.width - 0.5)
    ax.set_ylim(camera.intrinsics.height - 0.5, -0.5)
    ax.set_title(f"depth with the {len(cloud)} cloud points (colour = height) and the crop box (red)", fontsize=8)
    ax.axis("off")
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    far = float(np.nanmedian(shown)) if np.isfinite(np.nanmedian(shown)) else 1.0
    fr = frustum(camera, T, far)
    crop = camera.crop.to_list() if camera.crop is not None else None
    allpts = np.vstack([cloud[:, :3], fr] + ([np.asarray(crop)] if crop else []))
    limits = np.stack([allpts.min(0) - 0.05, allpts.max(0) + 0.05])
    draw_cloud(ax, cloud, limits, crop)
    for k in range(1, 5):
        ax.plot(*zip(fr[0], fr[k]), color="tab:blue", linewidth=0.7)
        ax.plot(*zip(fr[k], fr[1 + k % 4]), color="tab:blue", linewidth=0.7)
    ax.set_title("base frame: cloud, crop box (red), camera frustum to the median depth (blue)", fontsize=8)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.02, top=0.88, wspace=0.05)
    return _save(fig, out)


def _box_edges() -> list[tuple[int, int]]:
    """Corner index pairs of CropBox.corners() that differ in exactly one axis."""
    idx = [(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    return [(a, b) for a in range(8) for b in range(a + 1, 8) if sum(x != y for x, y in zip(idx[a], idx[b])) == 1]


def show_task(task: str, out: str | Path, seed: int = 0, points: int = 512, steps: int = 30) -> Path:
    """Camera image, whole cloud with the crop box, sampled cloud, for one task after `steps` expert steps."""
    from .sim.metaworld import MetaWorldEnv, ScriptedExpert
    from .sim.render import FrameRenderer

    env = MetaWorldEnv(task, points, seed=seed)
    try:
        expert = ScriptedExpert(task)
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):  # move the arm towards the object so both are in view
            obs, *_ = env.step(expert(env.expert_state()))
        cam = env.camera
        depth = cam.render_depth(env.data)
        full, _ = cam.world_points(env.data, depth)
        with FrameRenderer(env.model, "corner2", 256, 256, flip=True) as frames:
            rgb = frames.render(env.data)
        box = env.crop.to_list()
        kept = env.crop.contains(full)
    finally:
        env.close()
    limits = np.array([[-0.8, -0.1, -0.25], [0.8, 1.1, 0.8]])  # the floor (z = -0.91) is left out
    view = full[_inside(full, limits)]
    fig = _figure(12.0, 4.2)
    fig.suptitle(f"{task}: corner2 camera, 128x128 depth -> world frame -> crop box -> {points} points by FPS",
                 fontsize=9)
    ax = fig.add_subplot(1, 3, 1)
    ax.imshow(rgb)
    ax.set_title("camera image (turned upright)", fontsize=8)
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 2, projection="3d")
    draw_cloud(ax, full[kept], limits, box, size=0.6, dropped=view[~env.crop.contains(view)])
    ax.set_title(f"all {len(full)} depth points: grey dropped, coloured kept ({int(kept.sum())})", fontsize=8)
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    draw_cloud(ax, obs["point_cloud"], np.asarray(box, float), box)
    ax.set_title(f"policy input: {points} points (colour = height)", fontsize=8)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.02, top=0.88, wspace=0.02)
    return _save(fig, out)


def _save(fig, out: str | Path) -> Path:  # noqa: ANN001
    target = Path(out)
    if target.suffix.lower() != ".png":
        raise ValueError(f"--out must end in .png, got {target}")
    target.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(target)
    return target


def add_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "show",
        help="draw an episode's point clouds (or a task's crop) into a PNG",
        description="Draw what the policy sees.\n"
        "  with PATH:   a few frames of one episode of a demo file as 3-D scatter plots coloured by\n"
        "               height, with the stored crop box (red);\n"
        "  real data (recorded or imported: raw depth and a camera config): the cloud and the crop box\n"
        "               over the depth image, and the cloud, crop box and camera frustum in 3-D;\n"
        "  with --task: the task after a few expert steps: camera image, the whole depth cloud with the\n"
        "               crop box, and the sampled cloud the policy gets.",
        epilog="examples: mamba-policy show data/assembly.zarr --episode 0 --out ep0.png\n"
        "          mamba-policy show --task metaworld/assembly --out crop.png",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("path", nargs="?", help="demo file (zarr directory) written by `mamba-policy collect`")
    p.add_argument("--episode", type=int, default=0, help="episode index, negative from the end (default 0)")
    p.add_argument("--frames", type=int, help=f"demonstrations: frames to draw, evenly spaced, 1..{MAX_FRAMES} (default 4)")
    p.add_argument("--step", type=int, help="real data: the step of the episode to draw, 0..its length−1 (default 0)")
    p.add_argument("--task", help="instead of a file: render this task, e.g. metaworld/assembly")
    p.add_argument("--seed", type=int, help=f"with --task: variation seed, 0..{MAX_SEED} (default 0)")
    p.add_argument("--points", type=int, help=f"with --task: points after FPS, 1..{MAX_POINTS} (default 512)")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:

    if (args.path is None) == (args.task is None):
        raise ValueError("give either a demo file PATH or --task TASK")
    mode = "task" if args.task is not None else "real" if _is_real(args.path) else "demos"
    # an option the chosen view would ignore is refused: a user who asks for step 500 must not get step 0
    used = {"task": ("--seed", "--points"), "real": ("--step",), "demos": ("--frames",)}[mode]
    what = {"task": "--task", "real": "recorded data", "demos": "a demonstration file"}[mode]
    for name in ("--frames", "--step", "--seed", "--points"):
        if getattr(args, name[2:]) is not None and name not in used:
            raise ValueError(f"{name} does not apply to {what} (it takes {', '.join(used)})")
    frames, step = 4 if args.frames is None else args.frames, 0 if args.step is None else args.step
    seed, points = 0 if args.seed is None else args.seed, 512 if args.points is None else args.points
    check_int("--frames", frames, 1, MAX_FRAMES)
    check_int("--step", step, 0, 2**62)
    check_int("--seed", seed, 0, MAX_SEED)
    check_int("--points", points, 1, MAX_POINTS)
    if mode == "task":
        out = show_task(args.task, args.out, seed=seed, points=points)
    elif mode == "real":
        out = show_real(args.path, args.out, episode=args.episode, step=step)
    else:
        out = show_episode(args.path, args.out, episode=args.episode, frames=frames)
    print(f"wrote {out}")
    return 0


def _is_real(path: str) -> bool:
    """A dataset recorded or imported as real data (it stores its camera config and raw depth)."""
    import json

    meta = Path(path) / "zarr.json"
    try:
        attrs = json.loads(meta.read_text()).get("attributes", {})
    except (OSError, ValueError):
        return False
    return "camera_config" in attrs and (Path(path) / "data" / "depth").exists()
