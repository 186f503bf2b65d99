"""Files a user hands us (camera files, policy presets, experiment files): alias bombs, syntax errors, deep
nesting and schema errors end at once in one line naming the file and the line or key, exit 2, nothing written."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mamba_policy.config import load_policy_config
from mamba_policy.real.camera import CameraConfig, Intrinsics
from mamba_policy.real.errors import RealDataError
from mamba_policy.sweep import load_experiment
from mamba_policy.user_files import MAX_DEPTH, MAX_EXPANDED_NODES, UserFileError, parse_yaml

from hostile_helpers import TASK

INTRINSICS = "intrinsics: {width: 640, height: 480, fx: 600.0, fy: 600.0, cx: 319.5, cy: 239.5, depth_scale: 0.001}\n"
CAMERA = INTRINSICS + "near: 0.1\nfar: 2.0\nnum_points: 512\n"
POLICY_FILE = "base: mamba_policy_small\n"
EXPERIMENT = f"tasks: [{TASK}]\nmethods: [dp3]\nseeds: [0]\nfinal_eval_episodes: 0\n"


def alias_bomb(key: str, levels: int = 9) -> str:
    """"Billion laughs": 9 levels of 9 aliases each, 9**10 strings when expanded, in one key's value."""
    parts = ["&a0 [" + ", ".join(['"lol"'] * 9) + "]"]
    parts += [f"&a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, levels + 1)]
    return f"{key}: [" + ", ".join(parts) + "]\n"


def block_nesting(key: str, depth: int) -> str:
    return f"{key}:\n" + "".join("  " * (i + 1) + f"k{i}:\n" for i in range(depth)) + "  " * (depth + 1) + "x: 1\n"


def command(kind: str, path: Path, tmp: Path) -> list:
    """The CLI call that reads ``path`` as a ``kind`` file, with a place to write that must stay empty."""
    if kind == "camera":
        (tmp / "frames").mkdir(exist_ok=True)
        return ["import", "frames", tmp / "frames", "--camera", path, "--out", tmp / "out.zarr"]
    if kind == "policy":
        return ["info", "--policy", path, "--task", TASK]
    return ["sweep", path, "--dry-run", "--out", tmp / "sweep"]


GOOD = {"camera": CAMERA, "policy": POLICY_FILE, "experiment": EXPERIMENT}
KINDS = list(GOOD)


def write(tmp_path: Path, text: str, name: str = "file.yaml") -> Path:
    path = tmp_path / "in" / name
    path.parent.mkdir(exist_ok=True)
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------------------- YAML itself


@pytest.mark.parametrize("kind", KINDS)
def test_an_alias_bomb_is_refused_at_once(cli, tmp_path, kind):
    key = {"camera": "name", "policy": "description", "experiment": "description"}[kind]
    path = write(tmp_path, GOOD[kind] + alias_bomb(key))
    line = GOOD[kind].count("\n") + 1
    cli(command(kind, path, tmp_path), str(path), f"line {line}, column ", "alias", str(MAX_EXPANDED_NODES),
        watch=tmp_path)
    load = {"camera": CameraConfig.load, "policy": load_policy_config, "experiment": load_experiment}[kind]
    start = time.perf_counter()
    with pytest.raises(ValueError, match="alias bomb"):
        load(path)
    elapsed = time.perf_counter() - start
    assert elapsed < 1.0, f"{elapsed:.2f} s to refuse the bomb"


@pytest.mark.parametrize("kind", KINDS)
def test_a_recursive_alias_is_refused(cli, tmp_path, kind):
    path = write(tmp_path, GOOD[kind] + "name: &x [*x]\n")
    cli(command(kind, path, tmp_path), str(path), "refers to the value that contains it", watch=tmp_path)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("broken,line,column", [
    ("near: [1, 2\n", 2, 1),  # an unclosed list, found at the end of the file
    ("  bad: indent\n", 1, 6),
    ("key: \"open\n", 2, 1),
    ("\tnear: 1\n", 1, 1),
])
def test_every_syntax_error_names_the_file_line_and_column(cli, tmp_path, kind, broken, line, column):
    text = GOOD[kind]
    path = write(tmp_path, text + broken)
    n = text.count("\n")
    cli(command(kind, path, tmp_path), str(path), f", line {n + line}, column {column}: ", watch=tmp_path)


@pytest.mark.parametrize("kind", KINDS)
def test_a_repeated_key_is_refused_not_silently_replaced(cli, tmp_path, kind):
    first = GOOD[kind].splitlines()[0].split(":")[0]
    path = write(tmp_path, GOOD[kind] + f"{first}: again\n")
    n = GOOD[kind].count("\n")
    cli(command(kind, path, tmp_path), str(path), f"line {n + 1}", f"key '{first}' appears twice", watch=tmp_path)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("style", ["block", "flow", "json", "aliases"])
def test_deep_nesting_is_a_named_error_not_a_recursion_error(cli, tmp_path, kind, style):
    deep = 5000
    if style == "block":
        text = GOOD[kind] + block_nesting("name", 600)
    elif style == "flow":
        text = GOOD[kind] + "name: " + "[" * deep + "]" * deep + "\n"
    elif style == "json":
        text = json.dumps({"name": 1})[:-1] + ', "x": ' + "[" * deep + "]" * deep + "}"
    else:  # each alias one level deeper than the last: shallow as written, 100 levels deep when expanded
        text = GOOD[kind] + "name: [" + ", ".join(["&a0 [0]"] + [f"&a{i} [*a{i - 1}]" for i in range(1, 100)]) + "]\n"
    path = write(tmp_path, text, "deep.json" if style == "json" else "deep.yaml")
    msg = cli(command(kind, path, tmp_path), str(path), "line ", watch=tmp_path)
    assert "nest" in msg and "Recursion" not in msg, msg


def test_the_reader_refuses_control_characters_and_non_utf8(cli, tmp_path):
    path = write(tmp_path, CAMERA + "name: \x07bell\n")
    cli(command("camera", path, tmp_path), str(path), "#x0007", watch=tmp_path)
    path.write_bytes(CAMERA.encode() + b"name: \xff\xfe\n")
    cli(command("camera", path, tmp_path), str(path), "not UTF-8", watch=tmp_path)


def test_limits_leave_real_files_alone():
    """Anchors used as intended (a few shared values, merge keys) and nesting as deep as a real file still load."""
    text = "base: &b {x: 1, y: [1, 2]}\nother: {<<: *b, z: 3}\nlist: [*b, *b]\n" + block_nesting("deep", MAX_DEPTH - 4)
    data = parse_yaml(text, "f.yaml")
    assert data["other"] == {"x": 1, "y": [1, 2], "z": 3} and data["list"][1]["y"] == [1, 2]
    assert parse_yaml("lr: 1e-4\nn: 5\ns: '1e-4'\n", "f.yaml") == {"lr": 1e-4, "n": 5, "s": "1e-4"}
    with pytest.raises(UserFileError, match=r"f.yaml, line 1, column \d+: YAML aliases expand"):
        parse_yaml("a: [" + ", ".join(["&a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]"] + [f"&a{i} [{', '.join([f'*a{i - 1}'] * 10)}]"
                                                                                for i in range(1, 4)]) + "]", "f.yaml")


# ------------------------------------------------------------------------------------------- camera schema


@pytest.mark.parametrize("text,named", [
    ("near: 0.1\n", ["needs intrinsics"]),
    ("intrinsics: {width: 640, height: 480, fx: 600.0, cx: 319.5, cy: 239.5}\n", ["missing key intrinsics.fy"]),
    (CAMERA + "nearr: 0.2\n", ["unknown camera config keys ['nearr']"]),
    (INTRINSICS.replace("fx: 600.0", "fx: 600.0, f: 1") + "\n", ["unknown key intrinsics.f", "known: width"]),
    (CAMERA.replace("far: 2.0", "far: far"), ["far must be a number, got a string 'far'"]),
    (CAMERA + "T_base_cam: 1.0\n", ["T_base_cam must be a list of lists of numbers, got a number 1.0"]),
    (CAMERA + "T_base_cam: [1, 0, 0, 0]\n", ["T_base_cam must be a list of lists of numbers, got a list [1, 0, 0, 0]"]),
    ("intrinsics: 5\n", ["intrinsics must be a mapping with keys width, height"]),
    (CAMERA.replace("width: 640", "width: 640.5"), ["intrinsics.width must be an integer, got a number 640.5"]),
    (CAMERA.replace("num_points: 512", "num_points: 512.5"), ["num_points must be an integer, got a number 512.5"]),
    (CAMERA + "crop: [1, 2]\n", ["crop must be a list of lists of numbers or null"]),
    (CAMERA + "crop: 0.5\n", ["crop must be a list of lists of numbers or null, got a number 0.5"]),
    (CAMERA + "fps: fast\n", ["fps must be one of 'bucket', 'exact', got 'fast'"]),
    (CAMERA + "too_few: [pad]\n", ["too_few must be one of 'error', 'pad', got a list ['pad']"]),
    (CAMERA + "min_neighbours: 2.5\n", ["min_neighbours must be an integer, got a number 2.5"]),
    (CAMERA + "voxel: true\n", ["voxel must be a number or null"]),
    (CAMERA + "crop: [[0, 0, 0], [1, 1]]\n", ["crop box needs 3 lower and 3 upper bounds"]),
    (CAMERA.replace("far: 2.0", "far: .nan"), ["need 0 <= near < far"]),
    ("- 1\n- 2\n", ["must hold a mapping of camera settings"]),
    ("just a string\n", ["must hold a mapping of camera settings"]),
])
def test_camera_file_schema_errors_name_the_file_and_key(cli, tmp_path, text, named):
    path = write(tmp_path, text, "camera.yaml")
    cli(command("camera", path, tmp_path), f"camera file {path}", *named, watch=tmp_path)


def test_a_good_camera_file_still_loads_and_hashes_as_before(tmp_path):
    path = write(tmp_path, CAMERA + "crop: [[-1, -1, 0], [1, 1, 2]]\nfps: exact\n", "camera.yaml")
    cam = CameraConfig.load(path)
    assert cam.intrinsics.width == 640 and cam.crop.high == (1.0, 1.0, 2.0) and cam.fps == "exact"
    assert CameraConfig.from_dict(cam.to_dict()) == cam and CameraConfig.from_dict(cam.to_dict()).hash() == cam.hash()
    json_path = write(tmp_path, json.dumps(cam.to_dict()), "camera.json")
    assert CameraConfig.load(json_path).hash() == cam.hash()


def test_the_python_api_refuses_fractional_sizes_instead_of_truncating():
    with pytest.raises(RealDataError, match="width must be a whole number of pixels, got 640.5"):
        Intrinsics(640.5, 480, 600, 600, 319.5, 239.5)
    intr = Intrinsics(640, 480, 600, 600, 319.5, 239.5)
    with pytest.raises(RealDataError, match="num_points must be a positive integer, got 512.5"):
        CameraConfig(intr, num_points=512.5)
    with pytest.raises(RealDataError, match="dataset attrs: intrinsics.height must be an integer"):
        CameraConfig.from_dict({"intrinsics": {**intr.__dict__, "height": "tall"}}, "dataset attrs")


VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10, 1000), st.floats(allow_nan=True),
                   st.text(max_size=5), st.lists(st.floats(-2, 2), max_size=5),
                   st.lists(st.lists(st.integers(-1, 1), max_size=4), max_size=4))
KEYS = st.sampled_from(["near", "far", "crop", "voxel", "num_points", "fps", "too_few", "T_base_cam", "name",
                        "min_neighbours", "frame", "aligned_to", "intrinsics", "width", "nope"])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(changes=st.dictionaries(KEYS, VALUES, max_size=4),
       intr=st.dictionaries(st.sampled_from(["width", "height", "fx", "cx", "depth_scale", "extra"]), VALUES,
                            max_size=2))
def test_any_camera_mapping_loads_or_is_one_named_error(changes, intr):
    good = {"width": 640, "height": 480, "fx": 600.0, "fy": 600.0, "cx": 319.5, "cy": 239.5}
    data = {"intrinsics": {**good, **intr}, "near": 0.1, "far": 2.0, **changes}
    try:
        cam = CameraConfig.from_dict(data, "camera file c.yaml")
    except RealDataError as err:
        text = str(err)
        assert text.startswith("camera file c.yaml") and "\n" not in text.strip() and "object_type" not in text
    else:
        assert isinstance(cam.intrinsics.width, int) and isinstance(cam.num_points, int)
        assert CameraConfig.from_dict(cam.to_dict()).hash() == cam.hash()


# ------------------------------------------------------------------------------------------- policy presets


@pytest.mark.parametrize("text,named", [
    ("num_points: 512.5\n", "policy.num_points must be an integer, got a number 512.5"),
    ("down_dims: [16.5, 32, 64]\n", "policy.down_dims[0] must be an integer, got a number 16.5"),
    ("down_dims: 64\n", "policy.down_dims must be a list of integers, got an integer 64"),
    ("horizon: abc\n", "policy.horizon must be an integer, got a string 'abc'"),
    ("block: {drop_path: .inf}\n", "policy.block.drop_path must be a finite number, got inf"),
    ("block: {nope: 1}\n", "unknown key policy.block.nope; known: kind"),
    ("num_pointz: 5\n", "unknown key policy.num_pointz"),
])
def test_policy_file_type_errors_name_the_file_and_key(cli, tmp_path, text, named):
    path = write(tmp_path, POLICY_FILE + text, "policy.yaml")
    cli(command("policy", path, tmp_path), str(path), named, watch=tmp_path)


@pytest.mark.parametrize("override,named", [
    ("policy.num_points=512.5", "policy.num_points must be an integer, got a number 512.5"),
    ("policy.down_dims=[16.5,32,64]", "policy.down_dims[0] must be an integer"),
    ("policy.block.drop_path=inf", "override block.drop_path=inf: policy.block.drop_path must be a finite number"),
    ("train.lr=inf", "train.lr"), ("train.lr=nan", "train.lr"),
    ("train.betas=[0.9,inf]", "train.betas[1] must be a finite number, got inf"),
    ("train.batch_size=16.5", "train.batch_size must be an integer, got a number 16.5"),
])
def test_overrides_are_refused_not_truncated(cli, demos, tmp_path, override, named):
    cli(["train", "--policy", "mamba_policy_small", "--task", TASK, "--train-preset", "cpu", "--data", demos,
         "--out", tmp_path / "run", override], named, watch=tmp_path)
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------------------------------- experiment files


@pytest.mark.parametrize("text,named", [
    (f"tasks: {TASK}\nmethods: [dp3]\n", "tasks must be a list of strings, got a string"),
    (f"tasks: [{TASK}]\nmethods: [dp3, 5]\n", "methods[1] must be a mapping with keys name, preset"),
    (f"tasks: [{TASK}]\nmethods: [dp3, {{name: b, overrides: policy.horizon=8}}]\n",
     "methods[1].overrides must be a list of strings, got a string 'policy.horizon=8'"),
    (f"tasks: [{TASK}]\nmethods: [dp3]\nseeds: [0.5]\n", "seeds[0] must be an integer, got a number 0.5"),
    (f"tasks: [{TASK}]\nmethods: [dp3]\nfinal_eval_episodes: 2.5\n", "final_eval_episodes must be an integer"),
    (f"tasks: [{TASK}]\nmethods: [dp3]\nbudgets: {{cpu: 5}}\n", "budgets.cpu must be a mapping with keys"),
    (f"tasks: [{TASK}]\nmethods: [dp3]\nviews: [{{title: a, nope: 1}}]\n", "unknown key views[0].nope; known: title"),
    (f"tasks: [{TASK}]\nmethods: [dp3]\nslurm: {{mem_gb: .inf}}\n", "slurm.mem_gb must be a finite number, got inf"),
    (f"tasks: [{TASK}]\nmethods: [dp3]\nseedz: [1]\n", "unknown key seedz; known: name"),
])
def test_experiment_file_schema_errors_name_the_file_and_key(cli, tmp_path, text, named):
    path = write(tmp_path, text, "exp.yaml")
    cli(command("experiment", path, tmp_path), f"invalid experiment {path}", named, watch=tmp_path)
