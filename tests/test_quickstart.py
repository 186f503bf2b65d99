"""The quickstart's report shows one evaluated episode: a frame strip beside the plots, and its video."""

import json
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest

from mamba_policy.quickstart import episode_media, run_quickstart


def moving_square(n: int, h: int = 48, w: int = 64) -> list[np.ndarray]:
    frames = []
    for k in range(n):
        f = np.zeros((h, w, 3), np.uint8)
        x = int(k * (w - 8) / max(1, n - 1))
        f[20:28, x:x + 8] = 255
        frames.append(f)
    return frames


def test_episode_media_writes_a_strip_and_a_video(tmp_path):
    frames = moving_square(30)
    media = episode_media(frames, {"index": 0, "seed": 1000, "success": True, "steps": 29}, tmp_path)
    assert media["caption"] == "Evaluation episode 0 (seed 1000): success after 29 steps"
    strip = imageio.imread(media["strip"])
    assert strip.ndim == 3 and strip.shape[1] > 4 * strip.shape[0]  # a wide strip of 8 panels
    assert strip[..., :3].std() > 10  # the frames are in it, not a blank canvas
    assert media["video"] == str(tmp_path / "episode.mp4") and media["video_error"] is None
    video = imageio.mimread(media["video"], memtest=False)
    assert len(video) == 30 and video[0].shape == (48, 64, 3)
    # the square moves left to right in the decoded video as in the frames
    cols = [np.argmax(v[..., 0].mean(0)) for v in (video[0], video[-1])]
    assert cols[0] < 10 < 50 < cols[1]


def test_a_short_episode_shows_each_frame_once(tmp_path):
    media = episode_media(moving_square(3), {"index": 4, "seed": 7, "success": False, "steps": 2}, tmp_path)
    assert "failure after 2 steps" in media["caption"]
    strip3 = imageio.imread(media["strip"])
    media8 = episode_media(moving_square(30), {"index": 0, "seed": 0, "success": True, "steps": 29}, tmp_path)
    assert imageio.imread(media8["strip"]).shape[1] > 2 * strip3.shape[1]  # 3 panels, not 8 repeats
    with pytest.raises(ValueError, match="no frames"):
        episode_media([], {"index": 0, "seed": 0, "success": False, "steps": 0}, tmp_path)


@pytest.mark.slow
def test_quickstart_report_shows_an_episode(tmp_path):
    tiny = ["policy.down_dims=[16,32,64]", "policy.diffusion_step_embed_dim=32", "policy.encoder_output_dim=16",
            "policy.state_mlp=[16,16]", "policy.num_points=32", "policy.num_inference_steps=2", "train.demos=2",
            "train.max_steps=4", "train.batch_size=8", "train.warmup_steps=1", "train.eval_every=0",
            "train.threads=1", "train.progress=false"]
    report = run_quickstart(tmp_path, episodes=1, envs=1, overrides=tiny, progress=False)
    # the quickstart's trailing spacing stays, the override's 2 steps win over its 1; the checkpoint keeps both
    assert (report["sampling_steps"], report["timestep_spacing"]) == (2, "trailing")
    saved = json.loads((Path(report["checkpoint"]) / "config.json").read_text())["policy"]
    assert (saved["num_inference_steps"], saved["timestep_spacing"]) == (2, "trailing")
    md = (tmp_path / "report.md").read_text()
    # fp32 unless told (bf16 did not make this recipe faster), and the report says which it trained in
    assert report["precision"] == "fp32" == json.loads((tmp_path / "run" / "run.json").read_text())["train"]["precision"]
    assert f"demos in {report['train_seconds']:.0f} s, in {report['precision']}" in md
    assert "![frames of one evaluated episode](episode.png)" in md
    assert "training_loss.png" in md and "success_rate.png" in md
    first = report["per_episode"][0]
    assert f"Evaluation episode 0 (seed {first['seed']})" in md
    strip = imageio.imread(tmp_path / "episode.png")
    assert strip.shape[1] > 4 * strip.shape[0]
    media = json.loads((tmp_path / "report.json").read_text())["episode_media"]
    assert media["strip"] == str(tmp_path / "episode.png")
    if media["video"]:
        assert "episode.mp4" in md
        # one frame per environment step, plus the reset
        assert len(imageio.mimread(media["video"], memtest=False)) == first["steps"] + 1
    else:
        assert "No video" in md
