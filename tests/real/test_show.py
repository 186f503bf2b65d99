"""`show` on imported data: the cloud drawn over the depth image lands where its pixels are."""

import numpy as np

from mamba_policy.cli import main
from mamba_policy.data.replay_buffer import ReplayBuffer
from mamba_policy.real.frames import import_frames
from mamba_policy.show import frustum, project

from real_writers import write_frames


def test_cloud_projects_back_onto_its_depth_pixels_and_show_draws_it(sim_episodes, tmp_path):
    cam = sim_episodes.camera
    out = import_frames(write_frames(tmp_path / "frames", sim_episodes.episodes), tmp_path / "d.zarr", cam)
    buf = ReplayBuffer.load(out)
    cloud, depth = buf.data["point_cloud"][2], buf.data["depth"][2] * cam.intrinsics.depth_scale
    uv, z = project(cloud, cam, buf.data["extrinsics"][2])
    px = np.rint(uv).astype(int)
    assert np.allclose(uv, px, atol=1e-6)  # every point sits on a pixel centre
    assert np.allclose(z, depth[px[:, 1], px[:, 0]], atol=1e-9)
    fr = frustum(cam, cam.extrinsics, 1.0)
    assert np.allclose(fr[0], cam.extrinsics[:3, 3])
    corners_uv, corners_z = project(fr[1:], cam, cam.extrinsics)
    assert np.allclose(corners_z, 1.0) and np.allclose(corners_uv[2], [127.5, 127.5])
    png = tmp_path / "show.png"
    assert main(["show", str(out), "--step", "2", "--out", str(png)]) == 0
    assert png.stat().st_size > 20_000
