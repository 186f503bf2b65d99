"""Each bad input is one named error and leaves nothing behind (no dataset, no temporary directory)."""

import numpy as np
import pytest

from mamba_policy.real import (
    CropBox, EmptyCropError, IntrinsicsMismatchError, MissingTopicError, TruncatedRecordingError,
    UnalignedTimestampsError, WrongEncodingError,
)
from mamba_policy.real.camera import Intrinsics
from mamba_policy.real.frames import import_frames
from mamba_policy.real.lerobot import import_lerobot
from mamba_policy.real.rosbag import import_rosbag

from real_writers import write_bag, write_frames, write_lerobot_v3

TOPICS = {"depth_topic": "/depth", "state_topic": "/joint_states", "action_topic": "/command",
          "log_time_topics": ["/command"]}


def _nothing_written(tmp_path, name="out.zarr"):
    assert not (tmp_path / name).exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(f".{name}")]


def test_truncated_bag(sim_episodes, tmp_path):
    bag = write_bag(tmp_path / "ep", sim_episodes.episodes[0], sim_episodes.camera)
    db = next(bag.glob("*.db3"))
    db.write_bytes(db.read_bytes()[: db.stat().st_size // 3])
    with pytest.raises(TruncatedRecordingError, match="cannot read the bag"):
        import_rosbag([bag], tmp_path / "out.zarr", sim_episodes.camera, **TOPICS)
    _nothing_written(tmp_path)


def test_missing_topic_names_the_topics_there_are(sim_episodes, tmp_path):
    bag = write_bag(tmp_path / "ep", sim_episodes.episodes[0], sim_episodes.camera, skip_topics=("/command",))
    with pytest.raises(MissingTopicError, match=r"no topic /command .*/joint_states"):
        import_rosbag([bag], tmp_path / "out.zarr", sim_episodes.camera, **TOPICS)
    _nothing_written(tmp_path)


def test_wrong_depth_encoding(sim_episodes, tmp_path):
    bag = write_bag(tmp_path / "ep", sim_episodes.episodes[0], sim_episodes.camera, encoding="rgb8")
    with pytest.raises(WrongEncodingError, match="'rgb8'; expected 16UC1 or 32FC1"):
        import_rosbag([bag], tmp_path / "out.zarr", sim_episodes.camera, **TOPICS)
    _nothing_written(tmp_path)


def test_lossy_colour_video_is_not_depth(sim_episodes, tmp_path):
    av = pytest.importorskip("av")
    if "libx264" not in av.codecs_available:
        pytest.skip("no H.264 encoder in this PyAV")
    root = write_lerobot_v3(tmp_path / "lr", sim_episodes.episodes, pix_fmt="yuv420p")
    with pytest.raises(WrongEncodingError, match="pixel format yuv420p"):
        import_lerobot(root, tmp_path / "out.zarr", sim_episodes.camera, depth_key="observation.images.depth")
    _nothing_written(tmp_path)


def test_intrinsics_for_another_frame_size(sim_episodes, tmp_path):
    root = write_frames(tmp_path / "frames", sim_episodes.episodes)
    i = sim_episodes.camera.intrinsics
    small = sim_episodes.camera.replace(intrinsics=Intrinsics(64, 64, i.fx / 2, i.fy / 2, 31.5, 31.5, i.depth_scale))
    with pytest.raises(IntrinsicsMismatchError, match="128x128 but the intrinsics are for 64x64"):
        import_frames(root, tmp_path / "out.zarr", small)
    _nothing_written(tmp_path)
    with pytest.raises(IntrinsicsMismatchError, match="principal point"):
        Intrinsics(128, 128, 100.0, 100.0, 300.0, 64.0)


def test_empty_crop_names_the_frame(sim_episodes, tmp_path):
    root = write_frames(tmp_path / "frames", sim_episodes.episodes)
    away = sim_episodes.camera.replace(crop=CropBox((5.0, 5.0, 5.0), (6.0, 6.0, 6.0)))
    with pytest.raises(EmptyCropError, match="episode 0, frame 0: no point inside the crop box"):
        import_frames(root, tmp_path / "out.zarr", away)
    _nothing_written(tmp_path)


def test_unaligned_streams(sim_episodes, tmp_path):
    ep = dict(sim_episodes.episodes[0])
    bag = write_bag(tmp_path / "ep", ep, sim_episodes.camera)
    with pytest.raises(UnalignedTimestampsError, match="no sample within"):
        import_rosbag([bag], tmp_path / "out.zarr", sim_episodes.camera, rate=40.0, tolerance=0.001, **TOPICS)
    _nothing_written(tmp_path)


def test_an_existing_dataset_is_kept(sim_episodes, tmp_path):
    root = write_frames(tmp_path / "frames", sim_episodes.episodes)
    (tmp_path / "out.zarr").mkdir()
    with pytest.raises(ValueError, match="already exists"):
        import_frames(root, tmp_path / "out.zarr", sim_episodes.camera)
    assert np.array_equal(sorted(p.name for p in (tmp_path / "out.zarr").iterdir()), [])
