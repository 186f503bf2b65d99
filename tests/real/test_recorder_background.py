"""The Recorder's background writer: the control thread never waits on the disk, the data on disk is the
data given, a writer's error reaches the control thread, a full queue does what the user chose, memory is
the frames queued, and a kill or an exit without close() leaves a readable dataset."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
import zarr
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mamba_policy.data.replay_buffer import ReplayBuffer
from mamba_policy.real import CameraConfig, CropBox, Intrinsics, pose_matrix
from mamba_policy.real.errors import RealDataError
from mamba_policy.real.recorder import Recorder, RecorderError, RecorderFullError, write_dataset

from test_camera_and_cloud import DOWN, _cam

# a D455-sized depth frame: its cloud and its write cost the writer several milliseconds, a queued add
# costs the control thread a copy
BIG = CameraConfig(Intrinsics(848, 480, 426.0, 426.0, 423.5, 239.5, 0.001), T_base_cam=DOWN, near=0.1, far=3.0,
                   crop=CropBox((-0.15, -0.1, -0.05), (0.15, 0.1, 0.5)), voxel=0.005, num_points=256)


def _big_frames(n: int, seed: int = 0) -> np.ndarray:
    """A table 1 m below the camera with a box on it, a few mm of noise: (n, 480, 848) uint16 mm."""
    rng = np.random.default_rng(seed)
    base = np.full((480, 848), 998, np.uint16)
    base[200:280, 380:470] = 880
    return base + rng.integers(0, 5, (n, 480, 848), dtype=np.uint16)


def _episode(length: int, seed: int, rgb: bool = False, moving: bool = False, shape=(48, 64)) -> dict:
    rng = np.random.default_rng(seed)
    ep = {"depth": rng.integers(900, 1100, (length, *shape)).astype(np.uint16),
          "state": rng.normal(size=(length, 3)).astype(np.float32),
          "action": rng.normal(size=(length, 2)).astype(np.float32),
          "timestamp": 0.05 * np.arange(length) + seed}
    if rgb:
        ep["rgb"] = rng.integers(0, 256, (length, *shape, 3)).astype(np.uint8)
    if moving:  # a wrist camera: a new pose every frame
        ep["extrinsics"] = np.stack([pose_matrix(np.diag([1.0, -1, -1]), [0.01 * t, 0, 1.0 + 0.002 * t])
                                     for t in range(length)])
    return ep


def _add_all(rec: Recorder, ep: dict) -> None:
    for t in range(len(ep["depth"])):
        rec.add(ep["depth"][t], ep["state"][t], ep["action"][t], ep["timestamp"][t],
                rgb=ep["rgb"][t] if "rgb" in ep else None,
                T_base_cam=ep["extrinsics"][t] if "extrinsics" in ep else None)


def _assert_same(path, episodes, cam, tmp_path) -> None:
    whole = ReplayBuffer.load(write_dataset(tmp_path / "whole.zarr", episodes, cam, overwrite=True))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no interrupted tail, nothing padded
        got = ReplayBuffer.load(path)
    assert np.array_equal(got.episode_ends, whole.episode_ends)
    assert sorted(got.data) == sorted(whole.data)
    for k in whole.data:
        assert got.data[k].dtype == whole.data[k].dtype and np.array_equal(got.data[k], whole.data[k]), k
    assert got.attrs["episode_lengths"] == [len(e["depth"]) for e in episodes]


def test_end_episode_returns_at_once_while_the_writer_is_behind_and_the_next_episode_records(tmp_path):
    frames = _big_frames(18)
    eps = [{"depth": frames[:12], "state": np.random.default_rng(1).normal(size=(12, 9)).astype(np.float32),
            "action": np.linspace(-1, 1, 96, dtype=np.float32).reshape(12, 8),
            "timestamp": 1.0 + np.arange(12) / 30}]
    eps.append({"depth": frames[12:], "state": eps[0]["state"][:6] + 1, "action": eps[0]["action"][:6] * 0.5,
                "timestamp": 10.0 + np.arange(6) / 30})
    path = tmp_path / "rec.zarr"
    rec = Recorder(path, BIG, queue_size=64)
    _add_all(rec, eps[0])
    t0 = time.perf_counter()
    assert rec.end_episode() == path
    took = time.perf_counter() - t0
    behind = rec.pending
    assert behind > 0 and took < 0.05, (behind, took)  # the writer still had frames: nothing waited on it
    _add_all(rec, eps[1])  # the control thread goes on while episode 0 is still being written
    assert rec.saved_episodes == 0 and rec.n_episodes == 1 and not path.exists()
    rec.end_episode()
    rec.close()
    assert rec.saved_episodes == 2 and rec.n_episodes == 2 and rec.dropped == 0
    _assert_same(path, eps, BIG, tmp_path)
    assert ReplayBuffer.load(path).attrs["dropped_frames"] == [0, 0]


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(first=st.integers(1, 8), lengths=st.lists(st.integers(1, 17), min_size=1, max_size=4),
       discard=st.lists(st.booleans(), min_size=4, max_size=4), queue=st.integers(1, 4),
       rgb=st.booleans(), moving=st.booleans())
def test_what_is_written_is_what_was_given_at_any_chunk_boundary(tmp_path_factory, first, lengths, discard,
                                                                 queue, rgb, moving):
    """Resumed onto an imported dataset whose chunks are `first` steps long, so appends start and end
    anywhere in a chunk; discarded episodes leave nothing behind."""
    tmp_path = tmp_path_factory.mktemp("rec")
    cam = _cam()
    path = tmp_path / "rec.zarr"
    eps = [_episode(first, 100, rgb, moving)]
    write_dataset(path, eps, cam)
    with Recorder(path, cam, resume=True, queue_size=queue, block_timeout=None) as rec:
        for i, length in enumerate(lengths):
            ep = _episode(length, i, rgb, moving)
            _add_all(rec, ep)
            if discard[i]:
                rec.discard_episode()
            else:
                rec.end_episode()
                eps.append(ep)
    assert rec.n_episodes == len(eps)
    _assert_same(path, eps, cam, tmp_path)


def test_a_frame_the_writer_cannot_store_is_raised_on_the_control_thread_and_only_its_episode_is_lost(tmp_path):
    cam, path = _cam(), tmp_path / "rec.zarr"
    good = [_episode(5, 0), _episode(4, 1), _episode(6, 2)]
    rec = Recorder(path, cam)
    _add_all(rec, good[0])
    rec.end_episode()
    bad = _episode(6, 9)
    bad["depth"][3] = 0  # no valid pixel: an empty crop, found only when the writer makes the cloud
    _add_all(rec, bad)
    with pytest.raises(RecorderError, match=r"episode 1, frame 3: no point inside the crop box.*episode 1 was "
                                            r"not saved \(the 1 before it are intact\)") as info:
        rec.flush()
    assert type(info.value.__cause__).__name__ == "EmptyCropError"
    assert rec.steps_in_episode == 0 and rec.n_episodes == 1  # the broken episode is gone on both sides
    _add_all(rec, good[1])
    rec.end_episode()
    # an error is raised by whatever call comes next, here an add (bounded: the writer needs milliseconds)
    _add_all(rec, bad)
    with pytest.raises(RecorderError, match="episode 2, frame 3: no point"):
        for t in range(2000):
            rec.add(good[2]["depth"][0], good[2]["state"][0], good[2]["action"][0], 100.0 + t)
            time.sleep(0.001)
    _add_all(rec, good[2])
    rec.end_episode()
    rec.close()
    assert rec.n_episodes == 3
    _assert_same(path, good, cam, tmp_path)


def test_a_target_that_appeared_during_the_first_episode_is_not_replaced_and_the_episode_is_kept(tmp_path):
    cam, path = _cam(), tmp_path / "rec.zarr"
    ep = _episode(8, 0)
    rec = Recorder(path, cam)
    _add_all(rec, ep)
    path.mkdir()
    (path / "notes.txt").write_text("mine")  # a folder that is not a dataset
    rec.end_episode()
    with pytest.raises(RecorderError, match=r"episode 0 was not put in place: .*already exists.*; it is kept, "
                                            r"complete, at \S+$") as info:
        rec.close()
    assert (path / "notes.txt").read_text() == "mine"
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("rec.zarr.unsaved-")]
    assert len(kept) == 1 and str(kept[0]) in str(info.value)
    _assert_same(kept[0], [ep], cam, tmp_path)


def test_a_full_queue_blocks_then_raises_by_default_and_drops_and_counts_when_asked(tmp_path):
    frames = _big_frames(3)
    rec = Recorder(tmp_path / "block.zarr", BIG, queue_size=1, block_timeout=0.001)
    assert rec.add(frames[0], np.zeros(9), np.zeros(8), 0.0)
    with pytest.raises(RecorderFullError, match=r"episode 0, frame 1: not recorded: the writer is 1 frames "
                                                r"behind .*on_full='drop'"):
        rec.add(frames[1], np.zeros(9), np.zeros(8), 1 / 30)  # the writer holds frame 0 for milliseconds
    rec.flush()
    assert rec.add(frames[1], np.zeros(9), np.zeros(8), 1 / 30)  # the same frame again, now there is room
    assert rec.steps_in_episode == 2 and rec.dropped == 0
    rec.end_episode()
    rec.close()
    assert ReplayBuffer.load(tmp_path / "block.zarr").n_steps == 2

    frames = _big_frames(40, seed=1)
    rec = Recorder(tmp_path / "drop.zarr", BIG, queue_size=2, on_full="drop")
    kept = [t for t in range(40) if rec.add(frames[t], np.full(9, t), np.zeros(8), t / 30)]
    assert 0 < len(kept) < 40 and rec.dropped == 40 - len(kept) and rec.steps_in_episode == len(kept)
    rec.end_episode()
    rec.close()
    buf = ReplayBuffer.load(tmp_path / "drop.zarr")
    assert buf.attrs["dropped_frames"] == [40 - len(kept)]
    assert np.allclose(buf.data["timestamp"], np.array(kept) / 30) and np.array_equal(buf.data["depth"],
                                                                                         frames[kept])


def test_memory_is_the_frames_queued(tmp_path):
    """No copy beyond the queued one: with the queue full, the peak is within 1.2x its frames."""
    frames = _big_frames(2)
    size = 60
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        rec = Recorder(tmp_path / "rec.zarr", BIG, queue_size=size, block_timeout=None)
        for t in range(size + 20):
            rec.add(frames[t % 2], np.zeros(9), np.zeros(8), t / 30)
        rec.end_episode()
        rec.close()
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    assert rec.peak_pending == size  # the control thread outran the writer: the queue was full
    assert peak <= 1.2 * size * frames[0].nbytes, (peak / 1e6, size * frames[0].nbytes / 1e6)
    assert ReplayBuffer.load(tmp_path / "rec.zarr", keys=["timestamp"]).n_steps == size + 20


_CHILD = textwrap.dedent("""
    import os, signal, sys, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_camera_and_cloud import _cam
    from mamba_policy.real.recorder import Recorder
    how, path = sys.argv[1], sys.argv[2]
    rng = np.random.default_rng(0)
    def frame(t):
        return rng.integers(900, 1100, (48, 64)).astype(np.uint16), [t, 0, 1], [t, 1], 0.1 * t
    rec = Recorder(path, _cam(), block_timeout=None)  # the machine may be busy: wait, never refuse
    if how != "kill-first":
        for t in range(7):
            rec.add(*frame(t))
        rec.end_episode()
        rec.flush()
    for t in range(130):  # crosses a 100-step chunk: whole chunks of it reach the disk
        rec.add(*frame(t))
    if how == "exit":  # ended, never closed: the writer finishes before the program ends
        rec.end_episode()
        rec.add(*frame(0))
        sys.exit(0)
    rec.flush()
    os.kill(os.getpid(), signal.SIGKILL)
""")


@pytest.mark.slow
@pytest.mark.parametrize("how", ["kill", "kill-first", "exit"])
def test_a_kill_mid_episode_leaves_the_dataset_readable_and_an_exit_without_close_keeps_every_ended_episode(
        tmp_path, how):
    path = tmp_path / "rec.zarr"
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(tests=str(Path(__file__).parent)))
    proc = subprocess.run([sys.executable, str(script), how, str(path)], capture_output=True, text=True,
                          timeout=120)
    if how == "kill-first":  # nothing ended: no dataset, and the half-written one is cleared by the next
        assert proc.returncode == -9 and not path.exists()
        assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".rec.zarr.tmp-")]
        with Recorder(path, _cam()) as rec:
            _add_all(rec, _episode(3, 0))
            rec.end_episode()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".rec.zarr.tmp-")]
        assert ReplayBuffer.load(path).n_episodes == 1
        return
    assert proc.returncode == (-9 if how == "kill" else 0), proc.stderr
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the killed episode's chunks are past the stored shape: not seen
        buf = ReplayBuffer.load(path)
    assert buf.attrs["episode_lengths"] == ([7] if how == "kill" else [7, 130])
    assert np.array_equal(buf.data["state"][:7, 0], np.arange(7))
    lengths = zarr.open_group(str(path), mode="r")["data/depth"].shape[0]
    assert lengths == buf.n_steps
    with Recorder(path, _cam(), resume=True) as rec:  # resuming overwrites what the kill left
        ep = _episode(5, 3)
        _add_all(rec, ep)
        rec.end_episode()
    again = ReplayBuffer.load(path)
    assert again.attrs["episode_lengths"] == buf.attrs["episode_lengths"] + [5]
    assert np.array_equal(again.data["depth"][-5:], ep["depth"]) and np.array_equal(
        again.data["depth"][:buf.n_steps], buf.data["depth"])


def test_add_refuses_a_bad_frame_at_once_naming_episode_frame_and_field(tmp_path):
    cam = _cam()
    ep = _episode(2, 0)
    with Recorder(tmp_path / "rec.zarr", cam) as rec:
        d, s, a = ep["depth"][0], ep["state"][0], ep["action"][0]
        cases = [
            (dict(depth=d.astype(np.float32)), "episode 0, frame 0: the recorder stores raw \\(H, W\\) uint16 depth"),
            (dict(depth=d[:, :32]), "episode 0, frame 0: depth is 32x48 but the intrinsics are for 64x48"),
            (dict(state=[1.0, np.nan, 0.0]), "episode 0, frame 0: state must be a finite 1-D vector"),
            (dict(action=np.zeros((2, 1))), "episode 0, frame 0: action must be a finite 1-D vector"),
            (dict(timestamp=float("inf")), "episode 0, frame 0: timestamp is inf"),
            (dict(T_base_cam=np.eye(3)), "episode 0, frame 0: T_base_cam must be a finite 4x4 matrix"),
            (dict(rgb=np.zeros((48, 64, 3), np.float32)), "episode 0, frame 0: rgb must be \\(H, W, 3\\) uint8"),
        ]
        for bad, message in cases:
            args = dict(depth=d, state=s, action=a, timestamp=1.0) | bad
            with pytest.raises(RealDataError, match=message):
                rec.add(**args)
        assert rec.steps_in_episode == 0 and rec.pending == 0
        rec.add(d, s, a, 1.0)
        with pytest.raises(RealDataError, match="episode 0, frame 1: timestamps must increase: 1.0 after 1.0"):
            rec.add(d, s, a, 1.0)
        with pytest.raises(RealDataError, match="episode 0, frame 1: action has 3 values, the recording's have 2"):
            rec.add(d, s, [0, 0, 0], 2.0)
        rec.end_episode()
    assert ReplayBuffer.load(tmp_path / "rec.zarr").n_steps == 1
    with pytest.raises(RuntimeError, match="the recorder is closed"):
        rec.add(d, s, a, 3.0)
    with pytest.raises(ValueError, match="on_full must be 'block' or 'drop'"):
        Recorder(tmp_path / "other.zarr", cam, on_full="wait")


def test_closing_mid_episode_says_what_is_not_saved_and_a_dropped_recorder_finishes_its_episodes(tmp_path):
    cam = _cam()
    eps = [_episode(4, 0), _episode(3, 1)]
    rec = Recorder(tmp_path / "rec.zarr", cam)
    _add_all(rec, eps[0])
    rec.end_episode()
    _add_all(rec, eps[1])
    with pytest.warns(UserWarning, match="closing with 3 steps of episode 1 not ended: they are not saved"):
        rec.close()
    rec.close()  # twice is fine
    _assert_same(tmp_path / "rec.zarr", eps[:1], cam, tmp_path)

    rec = Recorder(tmp_path / "dropped.zarr", cam)
    for ep in eps:
        _add_all(rec, ep)
        rec.end_episode()
    del rec  # collected without close(): the writer finishes what was queued before it goes
    _assert_same(tmp_path / "dropped.zarr", eps, cam, tmp_path)
