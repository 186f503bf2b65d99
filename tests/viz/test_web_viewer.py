"""The served web viewer in headless Chromium shows the cloud: a magenta RGB cloud served by `view --serve`
from another process (as a user runs it) must cover many pixels of the screenshot."""

import re
import subprocess
import sys
import time

import numpy as np
import pytest

from mamba_policy.data.replay_buffer import write_zarr
from mamba_policy.viz.screenshot import colour_pixels, find_browser, screenshot

MAGENTA = (255, 0, 255)
pytestmark = [pytest.mark.slow, pytest.mark.timeout(240),
              pytest.mark.skipif(find_browser() is None, reason="no Chromium (apt-get install chromium)")]


def test_the_served_viewer_draws_the_cloud(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.uniform([-0.2, 0.4, 0.05], [0.2, 0.8, 0.4], size=(4, 3000, 3)).astype(np.float32)
    cloud = np.concatenate([xyz, np.broadcast_to(np.float32(MAGENTA), (4, 3000, 3))], axis=2)
    write_zarr(tmp_path / "m.zarr", {"point_cloud": cloud, "state": np.zeros((4, 9), np.float32),
                                     "action": np.zeros((4, 4), np.float32)}, [4],
               {"suite": "metaworld", "point_cloud_channels": "xyzrgb"})
    proc = subprocess.Popen([sys.executable, "-m", "mamba_policy.cli", "view", str(tmp_path / "m.zarr"), "--serve",
                             "--for", "150"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url, seen = None, []
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            seen.append(line)
            m = re.search(r"at (http://127\.0\.0\.1:\d+/\S+)", line)
            url = m.group(1) if m else None
            assert proc.poll() is None or url, "".join(seen)
        assert url, "".join(seen)
        pixels = screenshot(url, tmp_path / "shot.png", seconds=150,
                            ready=lambda px: colour_pixels(px, MAGENTA) > 2000)
        assert colour_pixels(pixels, MAGENTA) > 2000, "the cloud is not in the picture"
        assert colour_pixels(pixels, MAGENTA) < 0.5 * pixels.shape[0] * pixels.shape[1]  # a cloud, not a page
    finally:
        proc.terminate()
        proc.wait(timeout=20)
