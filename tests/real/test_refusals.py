"""What the importers refuse, each by a message naming the file, topic, episode, frame or column; and
--skip-bad-frames, which leaves such frames out and counts them."""

import csv
from dataclasses import replace

import numpy as np
import pytest

from mamba_policy.data.replay_buffer import ReplayBuffer
from mamba_policy.real import (
    CropBox, IntrinsicsMismatchError, MissingTopicError, RealDataError, TooFewPointsError, UnalignedTimestampsError,
    WrongEncodingError,
)
from mamba_policy.real.frames import import_frames
from mamba_policy.real.importing import ImportSummary
from mamba_policy.real.lerobot import import_lerobot
from mamba_policy.real.rosbag import import_rosbag

from real_writers import write_capture_bag, write_frames, write_lerobot_v3

TOPICS = {"depth_topic": "/camera/depth/image_rect_raw/compressedDepth", "state_topic": "/joint_states",
          "action_topic": "/command"}
KEY = "observation.images.depth"


def _edit_csv(path, edit):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    rows = edit(rows)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_frames_out_of_order_or_all_equal(sim_episodes, tmp_path):
    root = write_frames(tmp_path / "f", sim_episodes.episodes)

    def swap(rows):
        rows[1]["timestamp"], rows[2]["timestamp"] = rows[2]["timestamp"], rows[1]["timestamp"]
        return rows
    _edit_csv(root / "steps.csv", swap)
    with pytest.raises(UnalignedTimestampsError, match=r"steps.csv, episode 0: timestamps out of order: frame 2 at "
                                                       r"0.2 is not after frame 1 at 0.3"):
        import_frames(root, tmp_path / "out.zarr", sim_episodes.camera)
    _edit_csv(root / "steps.csv", lambda rows: [dict(r, timestamp="1.0") for r in rows])
    with pytest.raises(UnalignedTimestampsError, match="episode 0: every timestamp is 1.0"):
        import_frames(root, tmp_path / "out.zarr", sim_episodes.camera)
    assert not (tmp_path / "out.zarr").exists()


def test_column_gaps_are_refused_and_numeric_order_is_kept(sim_episodes, tmp_path):
    eps = [dict(ep, state=np.tile(np.arange(11, dtype=np.float32), (len(ep["depth"]), 1))) for ep in sim_episodes.episodes]
    root = write_frames(tmp_path / "f", eps)
    # q_1 ... q_11 (indices from 1): "q_10" sorts before "q_2" as a string; read in numeric order
    _edit_csv(root / "steps.csv", lambda rows: [{(f"q_{int(k[6:]) + 1}" if k.startswith("state.") else k): v
                                                 for k, v in r.items()} for r in rows])
    out = import_frames(root, tmp_path / "q.zarr", sim_episodes.camera, state_prefix="q_")
    assert np.array_equal(ReplayBuffer.load(out).data["state"][0], np.arange(11))
    _edit_csv(root / "steps.csv", lambda rows: [{k: v for k, v in r.items() if k != "q_3"} for r in rows])
    with pytest.raises(MissingTopicError, match=r"steps.csv: the q_\* columns have no q_3 \(they are q_1, q_2, q_4"):
        import_frames(root, tmp_path / "out.zarr", sim_episodes.camera, state_prefix="q_")
    _edit_csv(root / "steps.csv", lambda rows: [dict(r, q_x="0") for r in rows])
    with pytest.raises(MissingTopicError, match="column 'q_x' does not end in an index"):
        import_frames(root, tmp_path / "out.zarr", sim_episodes.camera, state_prefix="q_")
    _edit_csv(root / "steps.csv", lambda rows: [dict({k: v for k, v in r.items() if k != "q_x"}, q_3="a") for r in rows])
    with pytest.raises(RealDataError, match=r"steps.csv, row 0, column q_3: 'a' is not a number"):
        import_frames(root, tmp_path / "out.zarr", sim_episodes.camera, state_prefix="q_")
    assert not (tmp_path / "out.zarr").exists()


def _lerobot_rows(root, edit):
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = root / "data" / "chunk-000" / "file-000.parquet"
    rows = pq.read_table(path).to_pylist()
    pq.write_table(pa.Table.from_pylist(edit(rows)), path)


@pytest.mark.parametrize("case, message", [
    ("reversed", r"episode 1: timestamps out of order: frame 1 at 0.2 is not after frame 0 at 0.3"),
    ("equal", r"episode 0: every timestamp is 0.0"),
    ("frame_index", r"episode 0: frame_index of row 1 is 2, not 1"),
    ("irregular", r"episode 0, frame 3: the video frame at 0.300 s in file-000.mkv is 70 ms from the row's "
                  r"timestamp \(0.370 s\)"),
    ("ragged", r"episode 1, frame 2: column 'action' holds 3 values; the feature's shape is \[4\]"),
])
def test_lerobot_episodes_out_of_order_are_refused(sim_episodes, tmp_path, case, message):
    root = write_lerobot_v3(tmp_path / "lr", [dict(ep, depth=np.minimum(ep["depth"], 4095)) for ep in sim_episodes.episodes])

    def edit(rows):
        ep0 = [r for r in rows if r["episode_index"] == 0]
        ep1 = [r for r in rows if r["episode_index"] == 1]
        if case == "reversed":  # the episode's rows written back to front
            ep1 = ep1[::-1]
        elif case == "equal":
            ep0 = [dict(r, timestamp=0.0) for r in ep0]
        elif case == "frame_index":
            ep0[1]["frame_index"], ep0[2]["frame_index"] = 2, 1
        elif case == "irregular":  # increasing, but a row's time is not its video frame's
            ep0[3]["timestamp"] = 0.37
        else:
            ep1[2]["action"] = ep1[2]["action"][:3]
        return ep0 + ep1
    _lerobot_rows(root, edit)
    with pytest.raises(RealDataError, match=message) as err:
        import_lerobot(root, tmp_path / "out.zarr", sim_episodes.camera, depth_key=KEY)
    assert "file-000.parquet" in str(err.value)
    assert not (tmp_path / "out.zarr").exists()


def _bag(tmp_path, sim, name="b", **kw):
    ep = sim.episodes[0]
    t = 1.0 + ep["timestamp"]
    kw.setdefault("state", (t, ep["state"]))
    kw.setdefault("command", (t, ep["action"]))
    return write_capture_bag(tmp_path / name, sim.camera, (t, ep["depth"]), **kw)


def test_a_state_topic_that_is_an_image_topic(sim_episodes, tmp_path):
    ep = sim_episodes.episodes[0]
    bag = _bag(tmp_path, sim_episodes, rgb=np.zeros((*ep["depth"].shape, 3), np.uint8))
    with pytest.raises(WrongEncodingError, match=r"the state topic /camera/color/image_raw/compressed is an image "
                                                 r"topic \(sensor_msgs/msg/CompressedImage\)"):
        import_rosbag([bag], tmp_path / "out.zarr", sim_episodes.camera,
                      **{**TOPICS, "state_topic": "/camera/color/image_raw/compressed"})
    with pytest.raises(WrongEncodingError, match="must not be the depth or colour topic"):
        import_rosbag([bag], tmp_path / "out.zarr", sim_episodes.camera, **{**TOPICS, "action_topic": TOPICS["depth_topic"]})
    with pytest.raises(WrongEncodingError, match=r"depth topic /joint_states is a sensor_msgs/msg/JointState"):
        import_rosbag([bag], tmp_path / "out.zarr", sim_episodes.camera, **{**TOPICS, "depth_topic": "/joint_states",
                                                                             "state_topic": "/command"})


def test_bad_tolerance_and_rate(sim_episodes, tmp_path):
    bag = _bag(tmp_path, sim_episodes)
    for tol in (float("nan"), -0.001, float("inf")):
        with pytest.raises(ValueError, match=r"tolerance \(--tolerance\) must be a finite number of seconds >= 0"):
            import_rosbag([bag], tmp_path / "out.zarr", sim_episodes.camera, tolerance=tol, **TOPICS)
    with pytest.raises(ValueError, match=r"control rate \(--rate\) must be a positive number"):
        import_rosbag([bag], tmp_path / "out.zarr", sim_episodes.camera, rate=float("nan"), **TOPICS)


def test_too_few_points_names_bag_episode_and_frame(sim_episodes, tmp_path):
    bag = _bag(tmp_path, sim_episodes, name="ep7")
    strict = sim_episodes.camera.replace(too_few="error", num_points=5000)
    with pytest.raises(TooFewPointsError, match=r"ep7, episode 0, frame 0: only \d+ points survived"):
        import_rosbag([bag], tmp_path / "out.zarr", strict, **TOPICS)
    assert not (tmp_path / "out.zarr").exists()


def test_skip_bad_frames_in_a_frame_folder(sim_episodes, tmp_path):
    eps = [dict(ep) for ep in sim_episodes.episodes]
    eps[1]["depth"] = eps[1]["depth"].copy()
    eps[1]["depth"][1] = 0  # a frame the sensor lost: no point in the crop
    root = write_frames(tmp_path / "f", eps)
    (root / "depth" / "000_00003.png").write_bytes(b"not a png")
    with pytest.raises(RealDataError, match=r"steps.csv, episode 0, frame 3: cannot read"):
        import_frames(root, tmp_path / "out.zarr", sim_episodes.camera)
    summary = ImportSummary()
    out = import_frames(root, tmp_path / "s.zarr", sim_episodes.camera, skip_bad_frames=True, summary=summary)
    buf = ReplayBuffer.load(out)
    assert buf.episode_lengths.tolist() == [4, 3]
    assert np.array_equal(buf.episode(0)["state"], eps[0]["state"][[0, 1, 2, 4]])
    assert np.array_equal(buf.episode(1)["action"], eps[1]["action"][[0, 2, 3]])
    assert [s.split(": ")[0].split(", ", 1)[1] for s in summary.skipped] == ["episode 0, frame 3", "episode 1, frame 1"]
    assert "no point inside the crop box" in summary.skipped[1]
    assert summary.to_attrs()["skipped_frames"] == 2 == buf.attrs["import_summary"]["skipped_frames"]


def test_camera_info_that_disagrees_with_the_camera_file(sim_episodes, tmp_path):
    cam = sim_episodes.camera
    agree = _bag(tmp_path, sim_episodes, name="same")
    out = import_rosbag([agree], tmp_path / "a.zarr", cam, camera_info_topic="/camera/depth/camera_info", **TOPICS)
    assert ReplayBuffer.load(out).attrs["camera_config_hash"] == cam.hash()
    other = replace(cam.intrinsics, fx=cam.intrinsics.fx + 3.0, cy=cam.intrinsics.cy - 1.0)
    bag = _bag(tmp_path, sim_episodes, name="other", intrinsics=other)
    with pytest.raises(IntrinsicsMismatchError, match=r"/camera/depth/camera_info disagrees with the camera file's "
                                                      r"intrinsics \(CameraInfo vs file: fx .* vs file .*, cy .*\).*"
                                                      r"--intrinsics-from camera_info"):
        import_rosbag([bag], tmp_path / "x.zarr", cam, camera_info_topic="/camera/depth/camera_info", **TOPICS)
    assert not (tmp_path / "x.zarr").exists()
    summary = ImportSummary()
    out = import_rosbag([bag], tmp_path / "b.zarr", cam, camera_info_topic="/camera/depth/camera_info",
                        intrinsics_from="camera_info", summary=summary, **TOPICS)
    buf = ReplayBuffer.load(out)
    assert buf.attrs["camera_config_hash"] == cam.replace(intrinsics=other).hash() != cam.hash()
    assert buf.attrs["camera_config"]["intrinsics"]["fx"] == other.fx
    assert summary.intrinsics == "CameraInfo on /camera/depth/camera_info"
    with pytest.raises(ValueError, match="--intrinsics-from camera_info needs --camera-info-topic"):
        import_rosbag([bag], tmp_path / "x.zarr", cam, intrinsics_from="camera_info", **TOPICS)


def test_a_vector_topic_that_changes_size(sim_episodes, tmp_path):
    ep = sim_episodes.episodes[0]
    t = 1.0 + ep["timestamp"]
    ragged = [np.zeros(4)] * 2 + [np.zeros(3)] + [np.zeros(4)] * (len(t) - 3)
    bag = _bag(tmp_path, sim_episodes, command=(t, ragged))
    with pytest.raises(WrongEncodingError, match=r"b, episode 0: /command holds 4 values at step 0 but 3 at step 2"):
        import_rosbag([bag], tmp_path / "out.zarr", sim_episodes.camera, **TOPICS)


def test_crop_away_from_everything_with_skipping_is_still_an_error(sim_episodes, tmp_path):
    bag = _bag(tmp_path, sim_episodes)
    away = sim_episodes.camera.replace(crop=CropBox((5.0, 5.0, 5.0), (6.0, 6.0, 6.0)))
    with pytest.raises(RealDataError, match=r"b, episode 0: every one of its 5 frames is bad \(the first: .*frame 0: "
                                            r"no point inside the crop box"):
        import_rosbag([bag], tmp_path / "out.zarr", away, skip_bad_frames=True, **TOPICS)
