"""compressedDepth (PNG and RVL, 16UC1 and 32FC1) and colour CompressedImage, written by the tests' own
encoders from the plugin's description, read back exactly (or within the 32FC1 quantisation)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mamba_policy.data.replay_buffer import ReplayBuffer
from mamba_policy.real import TruncatedRecordingError, WrongEncodingError, depth_to_cloud
from mamba_policy.real.codecs import decode_compressed_depth, rvl_decode
from mamba_policy.real.importing import ImportSummary
from mamba_policy.real.rosbag import import_rosbag

from real_writers import compressed_depth, rvl_encode, write_capture_bag

TOPICS = {"depth_topic": "/camera/depth/image_rect_raw/compressedDepth", "state_topic": "/joint_states",
          "action_topic": "/command"}


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 20), st.integers(1, 20), st.floats(0, 1), st.integers(0, 2**32 - 1),
       st.sampled_from([1, 16, 4096, 65535]))
def test_rvl_round_trip(h, w, holes, seed, top):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, top + 1, (h, w)).astype(np.uint16)
    img[rng.random((h, w)) < holes] = 0
    assert np.array_equal(rvl_decode(rvl_encode(img), h * w).reshape(h, w), img)


def test_rvl_of_a_smooth_sensor_frame_is_compact_and_exact():
    yy, xx = np.mgrid[:48, :64]
    img = (800 + 3 * xx + yy).astype(np.uint16)
    img[10:14, 20:30] = 0
    data = rvl_encode(img)
    assert len(data) < img.nbytes / 3  # small deltas take one or two nibbles
    assert np.array_equal(rvl_decode(data, img.size).reshape(img.shape), img)
    with pytest.raises(TruncatedRecordingError, match=r"frame 3: (the RVL data ends|an RVL run passes the end)"):
        rvl_decode(data[: len(data) // 2], img.size, "frame 3")


@pytest.mark.parametrize("fmt", ["16UC1; compressedDepth png", "16UC1; compressedDepth rvl", "16UC1; compressedDepth",
                                 "32FC1; compressedDepth png", "32FC1; compressedDepth rvl"])
def test_compressed_depth_decodes(fmt):
    rng = np.random.default_rng(0)
    depth = rng.integers(250, 2500, (48, 64)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.05] = 0
    got = decode_compressed_depth(compressed_depth(depth, fmt), fmt, 0.001, "x")
    if fmt.startswith("16UC1"):
        assert np.array_equal(got, depth)
    else:  # inverse depth in 16 bits: A = 100 * 101, at most 2.5 m -> steps of z^2 / A < 0.7 mm
        assert np.array_equal(got == 0, depth == 0)
        assert np.abs(got.astype(int) - depth).max() <= 1


@pytest.mark.parametrize("fmt", ["16UC1; compressedDepth rvl", "32FC1; compressedDepth png"])
def test_a_compressed_depth_bag_imports_as_the_raw_one(sim_episodes, tmp_path, fmt):
    ep, cam = sim_episodes.episodes[0], sim_episodes.camera
    frames = (1.0 + ep["timestamp"], ep["depth"])
    state, command = (1.0 + ep["timestamp"], ep["state"]), (1.0 + ep["timestamp"], ep["action"])
    raw = write_capture_bag(tmp_path / "raw", cam, frames, depth_format="16UC1", state=state, command=command)
    comp = write_capture_bag(tmp_path / "comp", cam, frames, depth_format=fmt, state=state, command=command)
    a = ReplayBuffer.load(import_rosbag([raw], tmp_path / "a.zarr", cam, **TOPICS))
    b = ReplayBuffer.load(import_rosbag([comp], tmp_path / "b.zarr", cam, **TOPICS))
    assert np.array_equal(a.data["state"], ep["state"]) and np.array_equal(b.data["action"], ep["action"])
    assert np.array_equal(a.data["depth"], ep["depth"])
    if fmt.startswith("16UC1"):
        assert np.array_equal(b.data["depth"], ep["depth"])
        assert np.array_equal(b.data["point_cloud"], a.data["point_cloud"])
    else:  # 0.1 mm units through the 32FC1 inverse-depth code: within its step at the table's ~1 m
        step = (ep["depth"].astype(float) * 1e-4) ** 2 / (100 * 101) / 1e-4
        assert np.all(np.abs(b.data["depth"].astype(float) - ep["depth"]) <= np.ceil(step) + 1)


def test_colour_jpeg_makes_coloured_clouds(sim_episodes, tmp_path):
    ep, cam = sim_episodes.episodes[0], sim_episodes.camera
    h, w = ep["depth"].shape[1:]
    yy, xx = np.mgrid[:h, :w]
    rgb = np.stack([np.stack([2 * xx, 2 * yy, np.full_like(xx, 40 * t)], -1) for t in range(len(ep["depth"]))])
    rgb = rgb.astype(np.uint8)
    t = 1.0 + ep["timestamp"]
    bag = write_capture_bag(tmp_path / "c", cam, (t, ep["depth"]), rgb=rgb, state=(t, ep["state"]),
                            command=(t, ep["action"]))
    out = import_rosbag([bag], tmp_path / "c.zarr", cam, rgb_topic="/camera/color/image_raw/compressed", **TOPICS)
    buf = ReplayBuffer.load(out)
    assert buf.attrs["point_cloud_channels"] == "xyzrgb" and buf.data["point_cloud"].shape[2] == 6
    assert np.abs(buf.data["rgb"].astype(int) - rgb).mean() < 3  # JPEG at quality 95
    want = depth_to_cloud(ep["depth"][2], cam, rgb=buf.data["rgb"][2], warn=False).points
    assert np.array_equal(buf.data["point_cloud"][2], want)
    # each point's colour is its pixel's: red and green grow with the column and the row
    cloud = depth_to_cloud(ep["depth"][2], cam.replace(num_points=10**5), rgb=rgb[2], warn=False)
    cols, rows = cloud.pixels % w, cloud.pixels // w
    assert np.array_equal(cloud.points[: cloud.num_cropped, 3], 2 * cols) and np.array_equal(
        cloud.points[: cloud.num_cropped, 4], 2 * rows)


@pytest.mark.parametrize("fmt, message", [
    ("16UC1; compressedDepth zstd", r"compressedDepth format '16UC1; compressedDepth zstd'; known: png, rvl"),
    ("8UC3; compressedDepth png", r"compressedDepth of '8UC3'"),
])
def test_unknown_depth_formats_are_named(sim_episodes, tmp_path, fmt, message):
    ep, cam = sim_episodes.episodes[0], sim_episodes.camera
    t = 1.0 + ep["timestamp"]
    bag = write_capture_bag(tmp_path / "u", cam, (t, ep["depth"]), depth_format="16UC1; compressedDepth png",
                            state=(t, ep["state"]), command=(t, ep["action"]))
    # rewrite the format string only: the payload is valid, the format is not one we know
    from rosbags.rosbag2 import Reader, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(bag) as r, Writer(tmp_path / "v", version=9) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=ts) for c in r.connections}
        for c, stamp, raw in r.messages():
            if c.msgtype == "sensor_msgs/msg/CompressedImage":
                m = ts.deserialize_cdr(raw, c.msgtype)
                m.format = fmt
                raw = ts.serialize_cdr(m, c.msgtype)
            w.write(conns[c.id], stamp, raw)
    with pytest.raises(WrongEncodingError, match=message) as err:
        import_rosbag([tmp_path / "v"], tmp_path / "x.zarr", cam, **TOPICS)
    assert "episode 0, frame 0" in str(err.value) and TOPICS["depth_topic"] in str(err.value)
    assert not (tmp_path / "x.zarr").exists()


def test_a_cut_frame_is_named_or_skipped_and_counted(sim_episodes, tmp_path):
    ep, cam = sim_episodes.episodes[0], sim_episodes.camera
    t = 1.0 + ep["timestamp"]
    bag = write_capture_bag(tmp_path / "cut", cam, (t, ep["depth"]), depth_format="16UC1; compressedDepth rvl",
                            state=(t, ep["state"]), command=(t, ep["action"]), bad_frames=(2,))
    with pytest.raises(TruncatedRecordingError, match=r"cut, episode 0, frame 2 .*RVL"):
        import_rosbag([bag], tmp_path / "x.zarr", cam, **TOPICS)
    summary = ImportSummary()
    out = import_rosbag([bag], tmp_path / "s.zarr", cam, skip_bad_frames=True, summary=summary, **TOPICS)
    buf = ReplayBuffer.load(out)
    keep = [0, 1, 3, 4]
    assert np.array_equal(buf.data["depth"], ep["depth"][keep]) and np.array_equal(buf.data["state"], ep["state"][keep])
    assert len(summary.skipped) == 1 and "frame 2" in summary.skipped[0]
    assert summary.lines()[0] == "1 episodes, 4 frames; skipped 1 bad frames"
    assert buf.attrs["import_summary"]["skipped_frames"] == 1
