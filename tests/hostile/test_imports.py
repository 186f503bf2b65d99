"""Importers under hostile input: every schema, type, JSON and field error in a LeRobot dataset, a frame folder,
a bag or a DP3 zarr is one line naming the source file and the row, column, key or topic (never the --out),
exit 2, and nothing written; options a format would ignore are refused; a symlinked --out stays a link."""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path

import numpy as np
import pytest

from mamba_policy.fileio import exclusive

from hostile_helpers import tree, write_demos

H, W = 12, 16
KEY = "observation.images.depth"
EP = "meta/episodes/chunk-000/file-000.parquet"
DATA = "data/chunk-000/file-000.parquet"
BAG = ["--depth-topic", "/depth", "--state-topic", "/joint_states", "--action-topic", "/command"]


def _depth(t: int) -> np.ndarray:
    return np.full((H, W), 1000 + t, np.uint16)  # a wall 1 m away


def _png(d: np.ndarray) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(d).save(out, format="PNG")
    return out.getvalue()


@pytest.fixture
def camera(tmp_path) -> Path:
    import yaml

    path = tmp_path / "camera.yaml"
    path.write_text(yaml.safe_dump({"intrinsics": {"width": W, "height": H, "fx": 20.0, "fy": 20.0, "cx": 7.5,
                                                   "cy": 5.5, "depth_scale": 0.001}, "num_points": 8}))
    return path


def write_frames(root: Path, fmt: str = "csv", lists: bool = False, lengths=(3, 2)) -> Path:
    """A frame folder; `lists`: JSON rows hold ``state``/``action`` lists instead of prefixed columns."""
    (root / "depth").mkdir(parents=True)
    rows = []
    for e, n in enumerate(lengths):
        for t in range(n):
            (root / f"depth/{e}_{t}.png").write_bytes(_png(_depth(t)))
            row = {"episode": e, "timestamp": 0.1 * t, "depth": f"depth/{e}_{t}.png"}
            state, action = [float(t), 1.0, 2.0], [0.5, -float(t)]
            if lists:
                row.update(state=state, action=action)
            else:
                row.update({f"state.{i}": v for i, v in enumerate(state)})
                row.update({f"action.{i}": v for i, v in enumerate(action)})
            rows.append(row)
    if fmt == "json":
        (root / "steps.json").write_text(json.dumps(rows))
    else:
        with open(root / "steps.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return root


def write_lerobot(root: Path, version: str = "v3.0", lengths=(3, 2)) -> Path:
    """A LeRobot dataset with its depth as a 16-bit PNG image column (v3: one data file; v2.1: one a episode)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    info = {"codebase_version": version, "fps": 10, "total_episodes": len(lengths), "chunks_size": 1000,
            "features": {"observation.state": {"dtype": "float32", "shape": [3]},
                         "action": {"dtype": "float32", "shape": [2]}, KEY: {"dtype": "image", "shape": [H, W, 1]}}}
    rows, eps, start = [], [], 0
    for i, n in enumerate(lengths):
        for t in range(n):
            rows.append({"index": start + t, "episode_index": i, "frame_index": t, "timestamp": t / 10,
                         "observation.state": [float(t), 1.0, 2.0], "action": [0.5, -float(t)],
                         KEY: {"bytes": _png(_depth(t)), "path": None}})
        eps.append({"episode_index": i, "length": n, "dataset_from_index": start, "data/chunk_index": 0,
                    "data/file_index": 0})
        start += n
    if version.startswith("v3"):
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        pq.write_table(pa.Table.from_pylist(rows), root / DATA)
        (root / EP).parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(eps), root / EP)
    else:
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        for i in range(len(lengths)):
            pq.write_table(pa.Table.from_pylist([r for r in rows if r["episode_index"] == i]),
                           root / f"data/chunk-000/episode_{i:06d}.parquet")
        (root / "meta" / "episodes.jsonl").write_text(
            "".join(json.dumps({"episode_index": e["episode_index"], "length": e["length"]}) + "\n" for e in eps))
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


def write_bag(path: Path, steps: int = 4, state=None, action=None) -> Path:
    """One episode: a 16UC1 /depth Image, /joint_states and /command JointStates, all stamped alike."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    with Writer(path, version=9) as w:
        conns = {topic: w.add_connection(topic, kind, typestore=ts) for topic, kind in (
            ("/depth", "sensor_msgs/msg/Image"), ("/joint_states", "sensor_msgs/msg/JointState"),
            ("/command", "sensor_msgs/msg/JointState"))}
        for t in range(steps):
            ns = 10**9 + t * 10**8
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                           frame_id="camera")
            img = T["sensor_msgs/msg/Image"](header=hdr, height=H, width=W, encoding="16UC1", is_bigendian=0,
                                             step=2 * W, data=np.frombuffer(_depth(t).astype("<u2").tobytes(), np.uint8))
            w.write(conns["/depth"], ns, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
            for topic, values in (("/joint_states", state(t) if state else [t, 1.0, 2.0]),
                                  ("/command", action(t) if action else [0.5, -t])):
                js = T["sensor_msgs/msg/JointState"](header=hdr, name=[f"j{i}" for i in range(len(values))],
                                                     position=np.asarray(values, np.float64), velocity=np.zeros(0),
                                                     effort=np.zeros(0))
                w.write(conns[topic], ns, ts.serialize_cdr(js, "sensor_msgs/msg/JointState"))
    return path


def _json(path: Path, edit) -> None:
    """`edit` changes the value in place (what it returns is ignored)."""
    value = json.loads(path.read_text())
    edit(value)
    path.write_text(json.dumps(value))


def _parquet(path: Path, edit) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = pq.read_table(path).to_pylist()
    for r in rows:
        edit(r)
    pq.write_table(pa.Table.from_pylist(rows), path)


def _csv_line(path: Path, index: int, edit) -> None:
    lines = path.read_text().splitlines()
    lines[index] = edit(lines[index])
    path.write_text("\n".join(lines) + "\n")


def _each_row(edit):
    return lambda rows: [edit(r) for r in rows] and None


def test_good_inputs_import(tmp_path, camera, capsys):
    """The builders' inputs are good: each refusal below comes from the one thing broken."""
    from mamba_policy.cli import main

    for name, args in (
        ("frames", ["frames", write_frames(tmp_path / "f")]),
        ("frames-json", ["frames", write_frames(tmp_path / "fj", "json", lists=True)]),
        ("lerobot3", ["lerobot", write_lerobot(tmp_path / "l3"), "--depth-key", KEY]),
        ("lerobot21", ["lerobot", write_lerobot(tmp_path / "l21", "v2.1"), "--depth-key", KEY]),
        ("bag", ["rosbag", write_bag(tmp_path / "b"), *BAG]),
    ):
        assert main(["import", *map(str, args), "--out", str(tmp_path / f"{name}.zarr"), "--camera", str(camera)]) == 0
    out = capsys.readouterr().out
    assert out.count("2 episodes, 5 frames") == 4 and "1 episodes, 4 frames" in out


FRAME_CASES = {
    "broken JSON": ("json", lambda r: (r / "steps.json").write_text('[{"episode": 0,'),
                    ["steps.json: not valid JSON at line 1"]),
    "binary CSV": ("csv", lambda r: (r / "steps.csv").write_bytes(b"\xff\xfeepisode\n"), ["steps.csv: not UTF-8"]),
    "a dict where the list of rows belongs": ("json", lambda r: (r / "steps.json").write_text('{"rows": []}'),
                                              ["steps.json: must hold a list of rows", "got dict"]),
    "a row that is not an object": ("json", lambda r: _json(r / "steps.json", lambda rows: rows.append(5)),
                                    ["steps.json, row 5: must be an object"]),
    "deeply nested JSON": ("json", lambda r: (r / "steps.json").write_text("[" * 100000 + "]" * 100000),
                           ["steps.json: JSON nested too deeply"]),
    "extra cells in the first row": ("csv", lambda r: _csv_line(r / "steps.csv", 1, lambda s: s + ",9,9"),
                                     ["steps.csv, row 0: 10 cells, the header names 8"]),
    "extra cells in a later row": ("csv", lambda r: _csv_line(r / "steps.csv", 3, lambda s: s + ",9"),
                                   ["steps.csv, row 2: 9 cells"]),
    "a short row": ("csv", lambda r: _csv_line(r / "steps.csv", 2, lambda s: s.rsplit(",", 2)[0]),
                    ["steps.csv, row 1, column action.0: no value"]),
    "a state object": ("json", lambda r: _json(r / "steps.json", _each_row(lambda row: row.update(state={"q": 1}))),
                       ["steps.json, row 0: 'state' is an object"]),
    "a state list beside state columns": (
        "json", lambda r: _json(r / "steps.json", _each_row(lambda row: row.update(state=[1, 2, 3]))),
        ["steps.json, row 0: 'state' is a list and there are state.* columns too"]),
    "a missing depth": ("json", lambda r: _json(r / "steps.json", lambda rows: rows[3].pop("depth")),
                        ["steps.json, row 3: no 'depth'"]),
    "a number for the depth path": ("json", lambda r: _json(r / "steps.json", lambda rows: rows[1].update(depth=5)),
                                    ["steps.json, row 1: 'depth' must be a path, got int 5"]),
    "an object for the episode": ("json", lambda r: _json(r / "steps.json",
                                                          lambda rows: rows[1].update(episode={"x": 1})),
                                  ["steps.json, row 1: 'episode' must be a name or a number, got dict"]),
    "a missing episode": ("json", lambda r: _json(r / "steps.json", lambda rows: rows[4].pop("episode")),
                          ["steps.json, row 4: no 'episode'"]),
    "NaN in a state column": ("json", lambda r: _json(r / "steps.json",
                                                      lambda rows: rows[2].update({"state.1": float("nan")})),
                              ["steps.json, row 2, column state.1: nan is not a finite number"]),
    "a list for a timestamp": ("json", lambda r: _json(r / "steps.json", lambda rows: rows[1].update(timestamp=[1])),
                               ["steps.json, episode 0, frame 1, column 'timestamp'", "not a number"]),
}

LIST_CASES = {  # JSON rows with state/action lists
    "strings in a state list": (lambda rows: rows[1].update(state=["a", 1, 2]),
                                ["steps.json, row 1, 'state'[0]: 'a' is not a number"]),
    "a nested state list": (lambda rows: [r.update(state=[[1, 2], [3, 4]]) for r in rows],
                            ["steps.json, row 0, 'state': must be a list of numbers"]),
    "a number for a later row's state": (lambda rows: rows[2].update(state=5),
                                         ["steps.json, row 2, 'state': must be a list of numbers, got int 5"]),
    "a later row without a state": (lambda rows: rows[2].pop("state"), ["steps.json, row 2: no 'state'"]),
    "inf in an action": (lambda rows: rows[3].update(action=[1, float("inf")]),
                         ["steps.json, row 3, 'action'[1]: inf is not a finite number"]),
}


@pytest.mark.parametrize("case", list(FRAME_CASES))
def test_frame_folder_schema_errors(cli, tmp_path, camera, case):
    fmt, edit, named = FRAME_CASES[case]
    root = write_frames(tmp_path / "src", fmt)
    edit(root)
    line = cli(["import", "frames", root, "--out", tmp_path / "out.zarr", "--camera", camera], str(root), *named,
               watch=tmp_path)
    assert "out.zarr" not in line


@pytest.mark.parametrize("case", list(LIST_CASES))
def test_frame_folder_list_errors(cli, tmp_path, camera, case):
    edit, named = LIST_CASES[case]
    root = write_frames(tmp_path / "src", "json", lists=True)
    _json(root / "steps.json", edit)
    cli(["import", "frames", root, "--out", tmp_path / "out.zarr", "--camera", camera], *named, watch=tmp_path)


def _info(edit):
    return lambda r: _json(r / "meta" / "info.json", edit)


LEROBOT_CASES = {
    "broken info.json": ("v3.0", lambda r: (r / "meta/info.json").write_text("{"),
                         ["meta/info.json: not valid JSON at line 1, column 2"]),
    "binary info.json": ("v3.0", lambda r: (r / "meta/info.json").write_bytes(b"\xff\xfe"),
                         ["meta/info.json: not UTF-8 text"]),
    "a list for info.json": ("v3.0", lambda r: (r / "meta/info.json").write_text("[1]"),
                             ["meta/info.json: must hold an object", "got list"]),
    "a list where features belong": ("v3.0", _info(lambda d: d.update(features=["action"])),
                                     ["meta/info.json: 'features' must be an object", "got list"]),
    "a number for a feature": ("v3.0", _info(lambda d: d["features"].update(action=5)),
                               ["meta/info.json: features.action must be an object", "got int 5"]),
    "a dict for a shape": ("v3.0", _info(lambda d: d["features"]["action"].update(shape={"a": 1})),
                           ["meta/info.json: features.action.shape must be a list of positive integers"]),
    "a string for a shape": ("v3.0", _info(lambda d: d["features"]["observation.state"].update(shape="3")),
                             ["features.observation.state.shape must be a list of positive integers, got '3'"]),
    "no fps": ("v3.0", _info(lambda d: d.pop("fps")), ["meta/info.json: no 'fps' (it has: codebase_version"]),
    "a string for fps": ("v3.0", _info(lambda d: d.update(fps="fast")),
                         ["meta/info.json: 'fps' must be a number, got str 'fast'"]),
    "fps 0": ("v3.0", _info(lambda d: d.update(fps=0)), ["meta/info.json: 'fps' must be a positive finite number"]),
    "a number for codebase_version": ("v3.0", _info(lambda d: d.update(codebase_version=3)),
                                      ["meta/info.json: 'codebase_version' must be a string"]),
    "no data_path": ("v3.0", _info(lambda d: d.pop("data_path")), ["meta/info.json: no 'data_path'"]),
    "a data_path with another field": ("v3.0", _info(lambda d: d.update(data_path="data/{nope}.parquet")),
                                       ["meta/info.json: data_path 'data/{nope}.parquet' cannot be filled",
                                        "fills chunk_index, file_index"]),
    "a data_path out of the dataset": ("v3.0", _info(lambda d: d.update(data_path="../{chunk_index}.parquet")),
                                       ["meta/info.json: data_path '../{chunk_index}.parquet' leads out of the"]),
    "an episode without a length": ("v3.0", lambda r: _parquet(r / EP, lambda row: row.pop("length")),
                                    [f"{EP}, row 0: no 'length'"]),
    "an episode without its data file": ("v3.0", lambda r: _parquet(r / EP, lambda row: row.pop("data/chunk_index")),
                                         [f"{EP}, row 0: no 'data/chunk_index'"]),
    "a string for a length": ("v3.0", lambda r: _parquet(r / EP, lambda row: row.update(length=str(row["length"]))),
                              [f"{EP}, row 0: 'length' must be an integer >= 1, got str '3'"]),
    "a length of -1": ("v3.0", lambda r: _parquet(r / EP, lambda row: row.update(length=-1)),
                       [f"{EP}, row 0: 'length' must be an integer >= 1, got -1"]),
    "an episode listed twice": ("v3.0", lambda r: _parquet(r / EP, lambda row: row.update(episode_index=0)),
                                [f"{EP}, row 1: episode_index 0 is listed twice"]),
    "no state column": ("v3.0", lambda r: _parquet(r / DATA, lambda row: row.pop("observation.state")),
                        [f"{DATA}: no column 'observation.state' (it has: index"]),
    "strings for timestamps": ("v3.0", lambda r: _parquet(r / DATA, lambda row: row.update(timestamp="0.1")),
                               [f"{DATA}: column 'timestamp' must hold numbers (seconds), it holds string"]),
    "strings for episode indices": ("v3.0", lambda r: _parquet(r / DATA, lambda row: row.update(episode_index="0")),
                                    [f"{DATA}: column 'episode_index' must hold integers"]),
    "NaN in a state": ("v3.0", lambda r: _parquet(r / DATA, lambda row: row.update(
        {"observation.state": [float("nan"), 1.0, 2.0]} if row["index"] == 1 else {})),
        [f"{DATA}, episode 0, frame 1: column 'observation.state' holds NaN or inf"]),
    "a broken JSON line": ("v2.1", lambda r: (r / "meta/episodes.jsonl").write_text('{"episode_index": 0}\n{\n'),
                           ["meta/episodes.jsonl, line 2: not valid JSON at column 2"]),
    "a list for an episode line": ("v2.1", lambda r: (r / "meta/episodes.jsonl").write_text("[0, 3]\n"),
                                   ["meta/episodes.jsonl, line 1: expected an object with 'episode_index', got list"]),
    "an episode line without a length": ("v2.1", lambda r: (r / "meta/episodes.jsonl").write_text(
        '{"episode_index": 0}\n'), ["meta/episodes.jsonl, line 1: no 'length' (it has: episode_index)"]),
    "no episodes.jsonl": ("v2.1", lambda r: (r / "meta/episodes.jsonl").unlink(), ["no meta/episodes.jsonl"]),
    "chunks_size 0": ("v2.1", _info(lambda d: d.update(chunks_size=0)),
                      ["meta/info.json: 'chunks_size' must be an integer >= 1, got 0"]),
    "a string for an episode index": ("v2.1", lambda r: (r / "meta/episodes.jsonl").write_text(
        '{"episode_index": "a", "length": 3}\n'), ["episodes.jsonl, line 1: 'episode_index' must be an integer"]),
}


@pytest.mark.parametrize("case", list(LEROBOT_CASES))
def test_lerobot_schema_errors(cli, tmp_path, camera, case):
    version, edit, named = LEROBOT_CASES[case]
    root = write_lerobot(tmp_path / "src", version)
    edit(root)
    line = cli(["import", "lerobot", root, "--out", tmp_path / "out.zarr", "--camera", camera, "--depth-key", KEY],
               str(root), *named, watch=tmp_path)
    assert "out.zarr" not in line


@pytest.mark.parametrize("kwargs,named", [
    ({"state": lambda t: []}, "/joint_states message at step 0 has an empty position: no state values"),
    ({"state": lambda t: [float("nan")] * 3 if t == 2 else [1.0, 2.0, 3.0]}, "/joint_states, frame 2: state holds NaN"),
    ({"action": lambda t: [float("inf"), 0.0]}, "/command, frame 0: action holds NaN or inf"),
])
def test_bag_message_fields(cli, tmp_path, camera, kwargs, named):
    bag = write_bag(tmp_path / "bag", **kwargs)
    line = cli(["import", "rosbag", bag, *BAG, "--out", tmp_path / "out.zarr", "--camera", camera],
               f"{bag}, episode 0: {named}", watch=tmp_path)
    assert "out.zarr" not in line


def _dp3(path: Path, edit=None) -> Path:
    import zarr

    rng = np.random.default_rng(0)
    data = {"point_cloud": rng.random((10, 8, 6), np.float32), "state": rng.random((10, 3), np.float32),
            "action": rng.random((10, 2), np.float32)}
    if edit:
        edit(data)
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    for k, v in data.items():
        root.create_array(f"data/{k}", data=v)
    root.create_array("meta/episode_ends", data=np.array([4, 10]))
    return path


@pytest.mark.parametrize("extra,named", [
    (["--camera", "camera.yaml"], ["import dp3 takes no --camera", "finished clouds and no intrinsics"]),
    (["--camera", "missing.yaml"], ["import dp3 takes no --camera"]),
    (["--skip-bad-frames"], ["import dp3 takes no --skip-bad-frames"]),
    (["--depth-topic", "/d"], ["import dp3 takes no --depth-topic (it is read by import rosbag)"]),
    (["--state-key", "q"], ["import dp3 takes no --state-key (it is read by import lerobot)"]),
])
def test_import_dp3_refuses_what_it_would_ignore(cli, tmp_path, camera, extra, named):
    src = _dp3(tmp_path / "dp3.zarr")
    extra = [str(tmp_path / e) if e.endswith(".yaml") else e for e in extra]
    cli(["import", "dp3", src, "--out", tmp_path / "out.zarr", *extra], *named, watch=tmp_path)


@pytest.mark.parametrize("fmt,extra,named", [
    ("frames", ["--tolerance", "0.5"], "import frames takes no --tolerance (it is read by import rosbag)"),
    ("frames", ["--depth-key", "d"], "import frames takes no --depth-key (it is read by import lerobot)"),
    ("lerobot", ["--state-prefix", "q"], "import lerobot takes no --state-prefix (it is read by import frames)"),
])
def test_options_of_another_format_are_refused(cli, tmp_path, camera, fmt, extra, named):
    root = write_frames(tmp_path / "src") if fmt == "frames" else write_lerobot(tmp_path / "src")
    key = ["--depth-key", KEY] if fmt == "lerobot" else []
    cli(["import", fmt, root, "--out", tmp_path / "out.zarr", "--camera", camera, *key, *extra], named,
        watch=tmp_path)


@pytest.mark.parametrize("edit,named", [
    (lambda d: d.update(state=d["state"][:, 0].copy()), "data/state is (10,); DP3 stores (N, D)"),
    (lambda d: d["state"].__setitem__((3, 0), np.nan), "array data/state has NaN or inf at step 3"),
    (lambda d: d.update(point_cloud=d["point_cloud"][:, :, 0].copy()), "point_cloud is (10, 8)"),
])
def test_dp3_shapes_and_values_name_the_source(cli, tmp_path, edit, named):
    src = _dp3(tmp_path / "dp3.zarr", edit)
    line = cli(["import", "dp3", src, "--out", tmp_path / "out.zarr"], str(src), named, watch=tmp_path)
    assert "out.zarr" not in line


def test_import_overwrite_onto_a_symlink_writes_through_it(tmp_path, camera, capsys):
    from mamba_policy.cli import main
    from mamba_policy.data.replay_buffer import ReplayBuffer

    (tmp_path / "store").mkdir()
    real = write_demos(tmp_path / "store" / "d.zarr")
    os.symlink("store/d.zarr", tmp_path / "link.zarr")
    root = write_frames(tmp_path / "src")
    args = ["import", "frames", str(root), "--out", str(tmp_path / "link.zarr"), "--camera", str(camera)]
    assert main(args + ["--overwrite"]) == 0
    assert os.readlink(tmp_path / "link.zarr") == "store/d.zarr"
    assert ReplayBuffer.load(real).n_episodes == 2 and ReplayBuffer.load(real).attrs["source"] == "frame folder"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["camera.yaml", "link.zarr", "src", "store"]
    assert sorted(p.name for p in (tmp_path / "store").iterdir()) == ["d.zarr"]
    before = tree(tmp_path)
    assert main(args) == 2  # and without --overwrite the dataset behind the link is kept
    assert "store/d.zarr already exists" in capsys.readouterr().err
    assert tree(tmp_path) == before


def test_import_into_a_folder_that_is_not_a_dataset_is_refused_before_reading(cli, tmp_path, camera):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("mine")
    missing = tmp_path / "nothing-here"  # never read: the --out is refused first
    cli(["import", "frames", missing, "--out", notes, "--camera", camera, "--overwrite"],
        "replaces only a demonstration dataset", "todo.txt", watch=tmp_path)


def test_a_second_import_into_one_out_refuses_at_once(cli, tmp_path, camera):
    root = write_frames(tmp_path / "src")
    target = tmp_path / "out.zarr"
    with exclusive(target):
        cli(["import", "frames", root, "--out", target, "--camera", camera], "being written by another process",
            str(os.getpid()))
    assert not target.exists() and not (tmp_path / ".out.zarr.lock").exists()


@pytest.mark.slow
def test_collect_overwrite_onto_a_symlink_keeps_the_link_and_leaves_nothing(tmp_path):
    from mamba_policy.collect import collect_demos
    from mamba_policy.data.replay_buffer import ReplayBuffer

    (tmp_path / "store").mkdir()
    real = write_demos(tmp_path / "store" / "d.zarr")
    os.symlink("store/d.zarr", tmp_path / "link.zarr")
    collect_demos("metaworld/reach", 1, tmp_path / "link.zarr", points=32, overwrite=True, progress=False)
    assert os.readlink(tmp_path / "link.zarr") == "store/d.zarr"
    assert ReplayBuffer.load(real).n_episodes == 1  # the collected one, not the two written before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.zarr", "store"]
    assert sorted(p.name for p in (tmp_path / "store").iterdir()) == ["d.zarr"]
