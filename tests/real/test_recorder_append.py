"""The recorder appends each episode in place, with episode_ends as the commit: what a crash leaves."""

import numpy as np
import pytest
import zarr

from mamba_policy.data.replay_buffer import ReplayBuffer
from mamba_policy.real.errors import RealDataError
from mamba_policy.real.recorder import Recorder, write_dataset

from test_camera_and_cloud import _cam


def _episodes(n: int, seed: int = 0, lengths=(7, 130, 5, 64)):
    """Episodes long enough that some cross the 100-step chunk boundary."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        length = lengths[i % len(lengths)]
        out.append({"depth": rng.integers(900, 1100, (length, 48, 64)).astype(np.uint16),
                    "state": rng.normal(size=(length, 2)).astype(np.float32),
                    "action": rng.normal(size=(length, 1)).astype(np.float32),
                    "timestamp": 0.1 * np.arange(length) + 100 * i})
    return out


def _record(rec: Recorder, episodes) -> None:
    """Record `episodes` and close: the writer has committed everything when this returns."""
    with rec:
        for ep in episodes:
            for t in range(len(ep["depth"])):
                rec.add(ep["depth"][t], ep["state"][t], ep["action"][t], ep["timestamp"][t])
            rec.end_episode()


def test_appending_episodes_gives_the_dataset_written_at_once(tmp_path):
    cam, eps = _cam(), _episodes(4)
    rec = Recorder(tmp_path / "rec.zarr", cam, {"task_id": "real/test"})
    _record(rec, eps)
    assert rec.n_episodes == 4 and rec.steps_in_episode == 0 and not hasattr(rec, "episodes")
    whole = ReplayBuffer.load(write_dataset(tmp_path / "whole.zarr", eps, cam, {"task_id": "real/test"}))
    got = ReplayBuffer.load(tmp_path / "rec.zarr")
    assert np.array_equal(got.episode_ends, whole.episode_ends)
    assert sorted(got.data) == sorted(whole.data)
    for k in whole.data:
        assert np.array_equal(got.data[k], whole.data[k]), k
    assert got.attrs["episode_lengths"] == [7, 130, 5, 64] and got.attrs["task_id"] == "real/test"


def test_a_crash_mid_append_loses_only_that_episode_and_recording_resumes(tmp_path):
    cam, eps = _cam(), _episodes(4)
    path = tmp_path / "rec.zarr"
    _record(Recorder(path, cam), eps[:2])
    before = ReplayBuffer.load(path)
    # what a kill between the data writes and the commit leaves: longer arrays, garbage or missing chunks
    root = zarr.open_group(str(path), mode="r+")
    n = int(before.episode_ends[-1])
    for name, arr in root["data"].arrays():
        arr.resize((n + 250, *arr.shape[1:]))  # chunks past the old end are never written
        if name == "state":
            arr[n:n + 10] = np.full((10, 2), 7.0, np.float32)
    with pytest.warns(UserWarning, match="ignoring 250 steps"):
        after = ReplayBuffer.load(path)
    assert after.n_episodes == 2
    for k in before.data:
        assert np.array_equal(after.data[k], before.data[k]), k

    with pytest.raises(ValueError, match="resume=True"):
        Recorder(path, cam)
    with pytest.raises(RealDataError, match="same camera"), pytest.warns(UserWarning, match="interrupted"):
        Recorder(path, cam.replace(num_points=16), resume=True)
    with pytest.warns(UserWarning, match="interrupted"):  # the tail is still there until the next append
        rec = Recorder(path, cam, resume=True)
    assert rec.n_episodes == 2
    _record(rec, eps[2:])
    whole = ReplayBuffer.load(write_dataset(tmp_path / "whole.zarr", eps, cam))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning: the tail was overwritten
        final = ReplayBuffer.load(path)
    assert final.n_episodes == 4
    for k in whole.data:
        assert np.array_equal(final.data[k], whole.data[k]), k


def test_an_episode_unlike_the_recording_is_refused_before_anything_is_written(tmp_path):
    cam, (ep,) = _cam(), _episodes(1)
    path = tmp_path / "rec.zarr"
    _record(Recorder(path, cam), [ep])
    with Recorder(path, cam, resume=True) as rec:  # refused at the first frame, on the control thread
        with pytest.raises(RealDataError, match="episode 1, frame 0: .*every episode needs rgb"):
            rec.add(ep["depth"][0], ep["state"][0], ep["action"][0], ep["timestamp"][0],
                    rgb=np.zeros((48, 64, 3), np.uint8))
        with pytest.raises(RealDataError, match="episode 1, frame 0: state has 3 values, the recording's have 2"):
            rec.add(ep["depth"][0], [1, 2, 3], ep["action"][0], ep["timestamp"][0])
        assert rec.steps_in_episode == 0 and rec.end_episode() is None
    root = zarr.open_group(str(path), mode="r")
    assert all(arr.shape[0] == len(ep["depth"]) for _, arr in root["data"].arrays())  # nothing grew
    assert ReplayBuffer.load(path).n_episodes == 1
