"""The zarr replay buffer: our v3 files, DP3's v2 files, and the errors for broken files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr

from mamba_policy.data import ReplayBuffer, write_zarr


def _arrays(lengths=(5, 3, 4), points=16, channels=6, seed=0):
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    data = {
        "point_cloud": rng.normal(size=(n, points, channels)).astype(np.float32),
        "state": rng.normal(size=(n, 9)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(n, 4)).astype(np.float32),
    }
    return data, np.cumsum(lengths)


def write_dp3_v2(path: Path, data: dict, ends: np.ndarray) -> None:
    """A file the way DP3's generators write it: zarr format 2, numcodecs Blosc zstd, 100-step chunks."""
    import numcodecs

    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    blosc = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=1)
    group = root.create_group("data")
    for name, arr in data.items():
        group.create_array(name, data=arr, chunks=(100,) + arr.shape[1:], compressors=blosc)
    root.create_group("meta").create_array("episode_ends", data=ends.astype(np.int64), compressors=blosc)


def test_v3_roundtrip_keeps_arrays_and_attributes(tmp_path):
    data, ends = _arrays()
    out = write_zarr(tmp_path / "demo.zarr", data, ends, {"task": "metaworld/x", "crop": ((0, 1), (2, 3))})
    assert (out / "zarr.json").exists()  # format 3
    buf = ReplayBuffer.load(out)
    assert set(buf.data) == set(data)
    for k in data:
        assert buf.data[k].dtype == data[k].dtype and np.array_equal(buf.data[k], data[k])
    assert buf.episode_ends.tolist() == ends.tolist() and buf.episode_lengths.tolist() == [5, 3, 4]
    assert buf.attrs["task"] == "metaworld/x" and buf.attrs["crop"] == [[0, 1], [2, 3]]
    assert np.array_equal(buf.episode(1)["action"], data["action"][5:8])
    assert buf.episode_slice(-1) == slice(8, 12)


def test_dp3_v2_file_loads_to_the_same_arrays_as_our_v3_file(tmp_path):
    data, ends = _arrays(lengths=(120, 90), points=32)  # more than one 100-step chunk
    write_dp3_v2(tmp_path / "dp3.zarr", data, ends)
    assert (tmp_path / "dp3.zarr" / "data" / "point_cloud" / ".zarray").exists()  # really format 2
    write_zarr(tmp_path / "ours.zarr", data, ends)
    v2 = ReplayBuffer.load(tmp_path / "dp3.zarr", keys=["point_cloud", "state", "action"])
    v3 = ReplayBuffer.load(tmp_path / "ours.zarr")
    for k in data:
        assert np.array_equal(v2.data[k], v3.data[k])
        assert np.array_equal(v2.data[k], data[k])
    assert np.array_equal(v2.episode_ends, v3.episode_ends)


def test_existing_target_needs_overwrite_and_overwrite_replaces_it(tmp_path):
    data, ends = _arrays()
    target = tmp_path / "d.zarr"
    write_zarr(target, data, ends)
    with pytest.raises(ValueError, match="already exists"):
        write_zarr(target, data, ends)
    data2, ends2 = _arrays(lengths=(2, 2), seed=1)
    write_zarr(target, data2, ends2, overwrite=True)
    assert ReplayBuffer.load(target).n_steps == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.zarr"]  # no temporary leftovers


def test_a_failed_write_leaves_nothing_at_the_target_and_keeps_an_old_file(tmp_path, monkeypatch):
    data, ends = _arrays()
    target = tmp_path / "d.zarr"
    calls = {"n": 0}
    real = zarr.Group.create_array

    def fail_on_third(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # as if the user pressed Ctrl-C half-way through the arrays
        return real(self, *args, **kwargs)

    monkeypatch.setattr(zarr.Group, "create_array", fail_on_third)
    with pytest.raises(KeyboardInterrupt):
        write_zarr(target, data, ends)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(zarr.Group, "create_array", real)
    write_zarr(target, data, ends)
    monkeypatch.setattr(zarr.Group, "create_array", fail_on_third)
    calls["n"] = 0
    with pytest.raises(KeyboardInterrupt):
        write_zarr(target, *_arrays(seed=5), overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.zarr"]
    assert np.array_equal(ReplayBuffer.load(target).data["state"], data["state"])


def _write_raw(path: Path, data: dict, ends) -> Path:
    """Write without validation, to build broken files."""
    root = zarr.open_group(str(path), mode="w")
    group = root.create_group("data")
    for name, arr in data.items():
        group.create_array(name, data=arr)
    if ends is not None:
        root.create_group("meta").create_array("episode_ends", data=np.asarray(ends))
    return path


@pytest.mark.parametrize(
    "breakage, pattern",
    [
        ("not_increasing", r"meta/episode_ends must be strictly increasing.*entry 2 is 5 after 8"),
        ("short_ends", r"array data/\w+ has 12 steps but meta/episode_ends ends at 10"),
        ("lengths_differ", r"array data/action has 11 steps but meta/episode_ends ends at 12"),
        ("nan", r"array data/state has NaN or inf at step 6 \(episode 1\)"),
        ("missing_ends", r"has no array meta/episode_ends"),
        ("float_ends", r"meta/episode_ends must hold integers"),
    ],
)
def test_inconsistent_files_name_the_file_and_the_array(tmp_path, breakage, pattern):
    data, ends = _arrays()
    ends = list(ends)
    if breakage == "not_increasing":
        ends = [5, 8, 5, 12]
    elif breakage == "short_ends":
        ends = [5, 10]
    elif breakage == "lengths_differ":
        data["action"] = data["action"][:11]
    elif breakage == "nan":
        data["state"][6, 2] = np.nan
    elif breakage == "missing_ends":
        ends = None
    elif breakage == "float_ends":
        ends = np.asarray(ends, dtype=np.float64)
    path = _write_raw(tmp_path / f"{breakage}.zarr", data, ends)
    with pytest.raises(ValueError, match=pattern) as err:
        ReplayBuffer.load(path)
    assert str(path) in str(err.value)


def test_missing_files_arrays_and_corrupt_chunks(tmp_path):
    with pytest.raises(FileNotFoundError, match="no dataset"):
        ReplayBuffer.load(tmp_path / "nothing.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match="not a zarr group"):
        ReplayBuffer.load(tmp_path / "plain")
    data, ends = _arrays()
    path = write_zarr(tmp_path / "d.zarr", data, ends)
    with pytest.raises(ValueError, match=r"has no array data/img \(it has: action, point_cloud, state\)"):
        ReplayBuffer.load(path, keys=["img"])
    chunk = next(p for p in (path / "data" / "state").rglob("*") if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(b"garbage, not blosc")
    with pytest.raises(ValueError, match=r"d.zarr: array data/state chunk c/\d/0 \(steps .*\) is truncated or corrupt"):
        ReplayBuffer.load(path)


@pytest.mark.parametrize("fmt", [2, 3])
def test_missing_and_truncated_chunks_name_the_array_and_the_chunk(tmp_path, fmt):
    data, ends = _arrays(lengths=(120, 90), points=4)
    path = tmp_path / "d.zarr"
    write_dp3_v2(path, data, ends) if fmt == 2 else write_zarr(path, data, ends)
    chunk = path / "data" / "action" / ("1.0" if fmt == 2 else "c/1/0")
    good = chunk.read_bytes()
    chunk.unlink()
    with pytest.raises(ValueError, match=rf"array data/action chunk {chunk.relative_to(path / 'data/action')} "
                       r"\(steps 100-\d+\) is missing"):
        ReplayBuffer.load(path)
    chunk.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match=r"array data/action chunk .* is truncated or corrupt"):
        ReplayBuffer.load(path)
    chunk.write_bytes(good)
    assert np.array_equal(ReplayBuffer.load(path).data["action"], data["action"])


def test_overwriting_through_a_symlink_keeps_the_link_and_leaves_nothing_behind(tmp_path):
    import os

    from mamba_policy.data.replay_buffer import ReplayBuffer, write_zarr

    data = {"state": np.ones((5, 3), np.float32), "action": np.zeros((5, 2), np.float32)}
    write_zarr(tmp_path / "real.zarr", data, [5], {"version": 1})
    os.symlink(tmp_path / "real.zarr", tmp_path / "link.zarr")
    write_zarr(tmp_path / "link.zarr", {k: v + 2 for k, v in data.items()}, [5], {"version": 2}, overwrite=True)
    assert (tmp_path / "link.zarr").is_symlink() and sorted(os.listdir(tmp_path)) == ["link.zarr", "real.zarr"]
    buf = ReplayBuffer.load(tmp_path / "real.zarr")
    assert buf.attrs["version"] == 2 and float(np.asarray(buf.data["state"])[0, 0]) == 3.0
