"""What the MetaWorld crop box keeps, per task: a check of `mamba_policy.sim.metaworld.TASK_CROPS`.

For a few seeded resets of each task, every depth pixel of corner2 is labelled with the body it shows
(MuJoCo segmentation rendering). Scene bodies (floor, table, walls, pedestal, controller box) should be
dropped; everything else (arm, objects, fixtures, goal markers) should be kept. Prints one line per task.

    python benchmarks/metaworld_crop.py [--resets 3] [task ...]
    python benchmarks/metaworld_crop.py --smoke    # drawer-open, one reset: checks the script runs
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

SCENE_BODIES = {"world", "tablelink", "RetainingWall", "controller_box", "pedestal", "pedestal_feet", "torso"}


def body_labels(env, seg: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """Body name of every pixel ('' for background), flattened row-major like the cloud."""
    import mujoco

    model = env.model
    gid, objtype = seg[..., 0].reshape(-1), seg[..., 1].reshape(-1)
    names = np.array([""] * len(gid), dtype=object)
    for i in np.flatnonzero(gid >= 0):
        if objtype[i] == mujoco.mjtObj.mjOBJ_GEOM:
            b = model.geom_bodyid[gid[i]]
        elif objtype[i] == mujoco.mjtObj.mjOBJ_SITE:
            b = model.site_bodyid[gid[i]]
        else:
            continue
        names[i] = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"
    return names


def measure(task: str, resets: int) -> dict[str, float]:
    import mujoco

    from mamba_policy.sim.metaworld import MetaWorldEnv
    from mamba_policy.sim.pointcloud import depth_to_world

    env = MetaWorldEnv(f"metaworld/{task}", seed=0)
    seg_r = mujoco.Renderer(env.model, 128, 128)
    seg_r.enable_segmentation_rendering()
    kept_obj = total_obj = kept_scene = 0
    min_cropped = 10**9
    try:
        for s in range(resets):
            env.reset(seed=s)
            cam = env.camera
            depth = cam.render_depth(env.data)
            seg_r.update_scene(env.data, camera=cam.cam_id)
            labels = body_labels(env, seg_r.render())
            pts = depth_to_world(depth, float(env.model.cam_fovy[cam.cam_id]),
                                 env.data.cam_xpos[cam.cam_id], env.data.cam_xmat[cam.cam_id])
            inside = env.crop.contains(pts) & (labels != "")
            is_scene = np.isin(labels, list(SCENE_BODIES)) | (labels == "")
            kept_obj += int((inside & ~is_scene).sum())
            total_obj += int((~is_scene).sum())
            kept_scene += int((inside & is_scene).sum())
            min_cropped = min(min_cropped, int(inside.sum()))
    finally:
        seg_r.close()
        env.close()
    return {"object_kept": kept_obj / max(total_obj, 1), "scene_kept_px": kept_scene / resets,
            "object_px": total_obj / resets, "min_cropped": min_cropped}


def main() -> None:
    from mamba_policy.tasks import METAWORLD_TASKS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tasks", nargs="*", default=list(METAWORLD_TASKS))
    parser.add_argument("--resets", type=int, default=3)
    parser.add_argument("--smoke", action="store_true", help="one task (drawer-open), one reset")
    args = parser.parse_args()
    if args.smoke:
        args.tasks, args.resets = ["drawer-open"], 1
    print(f"{'task':28s} {'arm+object px kept':>19s} {'of px':>6s} {'scene px kept':>14s} {'min in box':>11s}")
    for task in args.tasks:
        r = measure(task, args.resets)
        print(f"{task:28s} {100 * r['object_kept']:18.1f}% {r['object_px']:6.0f} {r['scene_kept_px']:14.0f} "
              f"{r['min_cropped']:11d}", flush=True)


if __name__ == "__main__":
    main()
