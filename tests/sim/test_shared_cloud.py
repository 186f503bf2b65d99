"""The sim cameras make their clouds with the shared real-camera function and get the very same clouds as
the direct MuJoCo unprojection (fovy rays, -z forward) they used before."""

import numpy as np
import pytest

from mamba_policy.real.cloud import depth_to_cloud
from mamba_policy.sim.metaworld import MetaWorldEnv, ScriptedExpert
from mamba_policy.sim.pointcloud import depth_to_world, farthest_point_sample


def _legacy_cloud(cam, data, depth, rgb=None):
    """The sim's former pipeline, spelled out: world points, background dropped, crop, colours, FPS."""
    spec = cam.spec
    pts = depth_to_world(depth, cam._fovy, data.cam_xpos[cam.cam_id], data.cam_xmat[cam.cam_id])
    pix = np.flatnonzero(depth.reshape(-1) < 0.999 * cam.far)
    pts = pts[pix]
    keep = spec.crop.contains(pts)
    pts, pix = pts[keep], pix[keep]
    if rgb is not None:
        pts = np.concatenate([pts.astype(np.float32), rgb.reshape(-1, 3)[pix].astype(np.float32)], axis=1)
    return farthest_point_sample(pts, spec.num_points, spec.fps), len(pix)


@pytest.mark.parametrize("use_rgb,fps", [(False, "bucket"), (True, "exact")])
def test_metaworld_clouds_are_bitwise_those_of_the_direct_unprojection(use_rgb, fps):
    env = MetaWorldEnv("metaworld/drawer-open", 128, seed=0, use_rgb=use_rgb, fps=fps)
    try:
        expert = ScriptedExpert("metaworld/drawer-open")
        obs, _ = env.reset(seed=3)
        for step in range(12):
            if step % 4 == 0:
                cam, data = env.camera, env.data
                depth = cam.render_depth(data)
                rgb = cam.render_rgb(data) if use_rgb else None
                legacy, n = _legacy_cloud(cam, data, depth, rgb)
                assert np.array_equal(obs["point_cloud"], legacy)
                shared = depth_to_cloud(depth, cam.config, T_base_cam=cam.pose(data), rgb=rgb)
                assert shared.num_cropped == n == env.last_num_cropped
            obs, *_ = env.step(expert(env.expert_state()))
    finally:
        env.close()
