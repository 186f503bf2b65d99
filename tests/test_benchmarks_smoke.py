"""Every benchmark script the docs quote runs end to end with ``--smoke`` (tiny sizes, one thread), so a
renamed API breaks here rather than in the hands of the next person who runs it. What is checked is the
shape of each script's output (its keys, columns and lines, every number finite), never its values.

benchmarks/step_runtimes.py and gpu_table.sh are not here (a GPU machine's script, and one with its own
test); scripts that need an optional extra skip, naming it, when it is missing.
"""

import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from script_server import ScriptServer

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
NUMBER = r"[-+]?\d[\d,]*\.?\d*(?:e[-+]?\d+)?"


def needs(*modules: str, extra: str):
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    return pytest.mark.skipif(bool(missing), reason=f"needs the {extra} extra ({', '.join(missing)} missing)")


ENV = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
_server: list[ScriptServer] = []


@pytest.fixture(scope="module", autouse=True)
def _close_the_script_server():
    yield
    while _server:
        _server.pop().close()


def run(script: str, *args: str, cwd: Path, timeout: float = 120, fresh: bool = False) -> str:
    """stdout of ``python benchmarks/SCRIPT --smoke ARGS`` (run from ``cwd``); its stderr on failure. The
    script runs in a fork of a process that has imported torch and the package (tests/script_server.py),
    or with ``fresh`` in a new interpreter (a script that times its own start-up)."""
    if fresh:
        proc = subprocess.run([sys.executable, str(BENCH / script), "--smoke", *args], cwd=cwd, env=ENV,
                              capture_output=True, text=True, timeout=timeout)
        rc, stdout, stderr = proc.returncode, proc.stdout, proc.stderr
    else:
        if not _server:
            _server.append(ScriptServer(BENCH, ENV))
        rc, stdout, stderr = _server[0].run(BENCH / script, ["--smoke", *args], cwd, timeout)
    assert rc == 0, f"{script} --smoke failed (exit {rc}):\n{stderr[-3000:]}"
    return stdout


def finite(value, where="") -> None:
    """Every number inside ``value`` (a JSON document) is finite."""
    if isinstance(value, dict):
        for k, v in value.items():
            finite(v, f"{where}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            finite(v, f"{where}[{i}]")
    elif isinstance(value, float):
        assert math.isfinite(value), f"{where} is {value}"


def numbers(line: str) -> list[float]:
    found = [float(x.replace(",", "")) for x in re.findall(NUMBER, line)]
    assert all(math.isfinite(x) for x in found), line
    return found


def md_table(text: str) -> tuple[list[str], list[list[str]]]:
    """The first markdown table in ``text``."""
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in text.splitlines()
            if line.startswith("|")]
    assert len(rows) >= 3 and set("".join(rows[1])) <= set("-: "), f"no markdown table in:\n{text[-2000:]}"
    return rows[0], rows[2:]


def assert_p50_p95(line: str) -> None:
    p50, p95 = (float(x) for x in re.search(rf"p50 ({NUMBER}) ms, p95 ({NUMBER}) ms", line).groups())
    assert 0 < p50 <= p95 and math.isfinite(p95), line


def line_with(text: str, pattern: str) -> str:
    found = [line for line in text.splitlines() if re.search(pattern, line)]
    assert found, f"no line matching {pattern!r} in:\n{text[-2000:]}"
    return found[0]


# ---------------------------------------------------------------------------- seconds: in every run


def test_data_loader(tmp_path):
    out = run("data_loader.py", cwd=tmp_path)
    lines = re.findall(rf"T=\s*(\d+) To=2 Ta=\d+: (\d+) windows, batch 16, workers 0: ({NUMBER}) windows/s", out)
    assert [t for t, _, _ in lines] == ["4", "16"]
    assert all(int(n) > 0 and float(rate.replace(",", "")) > 0 for _, n, rate in lines)


def test_mixers(tmp_path):
    run("mixers.py", "--json", str(tmp_path / "m.json"), cwd=tmp_path)
    res = json.loads((tmp_path / "m.json").read_text())
    assert {"batch", "rounds", "threads", "torch", "results"} <= res.keys() and res["threads"] == 1
    finite(res)
    mixers = {r["mixer"] for r in res["results"]}
    assert mixers == {"mamba1", "mamba1_naive", "mamba2", "bimamba", "hydra"}
    assert {(r["d"], r["L"]) for r in res["results"]} == {(32, 1), (32, 4)}
    assert all(r["fwd"] > 0 and r["fwd_bwd"] > 0 for r in res["results"])


def test_real_cloud(tmp_path):
    out = run("real_cloud.py", cwd=tmp_path)
    frame = re.search(r"^848x480 frame: (\d+) valid pixels, (\d+) in the crop, (\d+) after the 5 mm voxel grid "
                      r"-> 1024 points$", out, flags=re.M)
    assert frame, out
    valid, cropped, sampled = map(int, frame.groups())
    assert valid >= cropped >= sampled > 0
    assert_p50_p95(line_with(out, r"^depth_to_cloud: p50 .* over 3 frames"))


def test_moving_camera(tmp_path):
    out = run("moving_camera.py", cwd=tmp_path)
    for label in ("fixed pose", "new pose every frame"):
        assert_p50_p95(line_with(out, rf"^{label}: p50 .* ms wall .* over 3 frames; \d+ pixels"))


def test_recorder(tmp_path):
    run("recorder.py", "--json", str(tmp_path / "r.json"), cwd=tmp_path)
    res = json.loads((tmp_path / "r.json").read_text())
    finite(res)
    for key in ("ticks", "episodes", "recorded", "dropped", "refused", "peak_frames_held", "end_episode_ms",
                "add_ms", "late_ticks_over_5ms", "loop_wall_s", "cpu_per_frame_ms", "rss_growth_peak_mb",
                "disk_mb", "baseline"):
        assert key in res, key
    assert res["ticks"] == 30 and res["recorded"] + res["dropped"] + res["refused"] == res["ticks"]
    assert res["episodes"] == 2 and {"p50", "p99", "max"} <= res["add_ms"].keys()


def test_metaworld_crop(tmp_path):
    out = run("metaworld_crop.py", cwd=tmp_path)
    assert line_with(out, r"^task\s+arm\+object px kept")
    kept, object_px, scene_px, in_box = numbers(line_with(out, r"^drawer-open\s"))
    assert 0 <= kept <= 100 and object_px > 0 and scene_px >= 0 and in_box > 0


@needs("scipy", extra="scipy (speckle's KD-tree)")
def test_speckle(tmp_path):
    out = run("speckle.py", cwd=tmp_path)
    assert numbers(line_with(out, r"^cropped pixels per frame: the noise adds"))
    for k in (0, 3):
        mean, most, cm, frames = numbers(line_with(out, rf"^min_neighbours {k}: points > 3 cm"))[2:]
        assert 0 <= mean <= most and frames == 1 and cm >= 0


@needs("websockets", "msgpack", extra="serve")
def test_robot_latency(tmp_path):
    res = json.loads(run("robot_latency.py", cwd=tmp_path))
    finite(res)
    assert res["requests"] == 5 and res["errors"] == [] and res["cpu_threads"] == 1
    for key in ("round_trip_ms", "sampler_ms", "overhead_ms", "of_which_in_server_ms", "of_which_transport_ms"):
        assert res[key].keys() == {"p50", "p95"}, key
    assert res["round_trip_ms"]["p50"] > 0 and res["obs"]["point_cloud"][0] == 2


# ----------------------------------------------------------------- tens of seconds: marked slow


@pytest.mark.slow
def test_horizon_figure(tmp_path):
    out = tmp_path / "fig"
    run("horizon_figure.py", str(ROOT / "results" / "horizon-cpu" / "cells"), "--out", str(out), "--paper-widths",
        cwd=tmp_path)
    res = json.loads((out / "horizon.json").read_text())
    finite(res)
    assert res["threads"] == 1 and set(res["rows"]) == {"dp3", "mamba_policy"}
    for by_t in res["rows"].values():
        assert set(by_t) == {"4", "8", "16"}
        for row in by_t.values():
            assert row["memory"]["batch"] == 2 and row["memory"]["train_peak_mem_mb"] >= 0
            assert row["memory_preset_widths"]["down_dims"] == [16, 32, 64]
    header, rows = md_table((out / "horizon.md").read_text())
    assert header[:3] == ["policy", "T", "seeds"] and header[-1] == "at the preset's widths, batch 128"
    assert len(rows) == 6 and (out / "horizon.png").stat().st_size > 0


@pytest.mark.slow
def test_allocator(tmp_path):
    out = run("allocator.py", cwd=tmp_path)
    for mode in ("default", "kept"):
        ms, processes, faults = numbers(line_with(out, rf"^{mode}\s+step .* ms \(median of 1 processes\)"))
        assert ms > 0 and processes == 1 and faults >= 0


@pytest.mark.slow
def test_training_shortcuts(tmp_path):
    run("training_shortcuts.py", "--out", str(tmp_path / "t.md"), cwd=tmp_path)
    header, rows = md_table((tmp_path / "t.md").read_text())
    assert header[0] == "variant" and [r[0] for r in rows] == [
        "default", "without short-conv matmuls", "without the two-step scan"]
    assert all(numbers(r[1])[0] > 0 and numbers(r[2])[0] > 0 for r in rows)


@pytest.mark.slow
def test_delay_study(tmp_path):
    out = run("delay_study.py", "--delays", "1", "2", cwd=tmp_path)
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert [(r["delay_ticks"], r["join"]) for r in rows] == [
        (d, j) for d in (1, 2) for j in ("replace", "ensemble", "inpaint")]
    for r in rows:
        finite(r)
        assert r["episodes"] == 1 and r["steps_mean"] > 0 and 0 <= r["ci95"][0] <= r["success"] <= r["ci95"][1]
    assert md_table(out)[0][:2] == ["delay (ticks)", "join"]


@pytest.mark.slow
@needs("websockets", "msgpack", extra="serve")
def test_robot_eval_server(tmp_path):
    run("robot_eval.py", "--mode", "server", "--json", str(tmp_path / "e.json"), cwd=tmp_path)
    res = json.loads((tmp_path / "e.json").read_text())
    assert res.keys() == {"task", "episodes", "direct_success", "server_success", "episodes_with_the_same_outcome"}
    finite(res)
    assert res["episodes"] == 1 and 0 <= res["episodes_with_the_same_outcome"] <= 1


@pytest.mark.slow
@needs("websockets", "msgpack", "onnxruntime", extra="edge")
def test_robot_eval_simrobot(tmp_path):
    # through the torch-free runtime (the torch server is the server mode's, above)
    run("robot_eval.py", "--mode", "simrobot", "--edge", str(tmp_path / "edge"), "--json", str(tmp_path / "e.json"),
        cwd=tmp_path)
    res = json.loads((tmp_path / "e.json").read_text())
    finite(res)
    (row,) = res["rows"]
    assert row["edge"] and row["inference"] == "onnx"  # the exported folder answered, not the torch sampler
    for key in ("success", "empty_queue_ticks", "missed_steps", "dropped_steps", "rtt_ms_p50", "covers_delay",
                "commands_outside_limits", "safety_stops", "episode_steps_mean"):
        assert key in row, key
    assert row["episode_steps_mean"] > 0 and row["rtt_ms_p50"] > 0


@pytest.mark.slow
@needs("openvino", "nncf", extra="int8")
def test_reduced_precision(tmp_path):
    header, rows = md_table(run("reduced_precision.py", cwd=tmp_path, timeout=240))
    assert header == ["variant", "chunk ms (median)", "vs eager", "action error max / mean"]
    assert len(rows) == 5 and rows[0][0] == "eager (PyTorch)"
    for r in rows:
        ms, ratio = numbers(r[1])[0], numbers(r[2])[0]
        err_max, err_mean = numbers(r[3])
        assert ms > 0 and ratio > 0 and err_max >= err_mean >= 0


@pytest.mark.slow
def test_bf16(tmp_path):
    out = run("bf16.py", "--out", str(tmp_path), cwd=tmp_path, timeout=300)
    res = json.loads((tmp_path / "bf16_cpu.json").read_text())
    finite(res)
    assert set(res["train"]) == {"mamba_policy_small", "dp3_small"} and set(res["chunk"]) == {"2", "1"}
    for e in res["train"].values():
        assert e["fp32"]["step_ms"] > 0 and e["bf16"]["step_ms"] > 0 and e["speedup"] > 0
        assert len(e["fp32"]["probe_gflops"]) == len(e["bf16"]["probe_gflops"]) == 1  # one probe per step
    for modes in res["chunk"].values():
        assert {"eager", "torch_bf16"} <= set(modes) and modes["eager"]["action_err_max"] == 0
        assert 0 < modes["torch_bf16"]["action_err_max"] < 0.1
    header, rows = md_table(out)
    assert header == ["policy", "fp32 ms (× floor)", "bf16 ms (× floor)", "bf16 speed-up"]
    assert [r[0] for r in rows[:2]] == ["`mamba_policy_small`", "`dp3_small`"]
    chunk_rows = [r for r in rows if len(r) == 5 and r[0].isdigit()]  # the chunk table: steps, variant, ms, ×, error
    assert len(chunk_rows) == 2 * len(res["chunk"]["1"]) and all(numbers(r[2])[0] > 0 for r in chunk_rows)


@pytest.mark.slow
def test_bf16_loss(tmp_path):
    out = run("bf16_loss.py", "--out", str(tmp_path), cwd=tmp_path, timeout=300)
    res = json.loads((tmp_path / "bf16_loss.json").read_text())
    finite(res)
    assert [(r["precision"], r["seed"]) for r in res["runs"]] == [("fp32", 0), ("bf16", 0)]
    assert all(len(r["loss"]) == res["steps"] == 10 for r in res["runs"])
    assert (tmp_path / "bf16_loss.png").stat().st_size > 10_000
    assert len([line for line in out.splitlines() if "mean loss of the last" in line]) == 2


@pytest.mark.slow
def test_efficiency(efficiency_smoke):
    """The run is shared with tests/test_bench.py, which checks the figures in its JSON."""
    tmp_path = efficiency_smoke
    res = json.loads((tmp_path / "efficiency_cpu.json").read_text())
    finite(res)
    assert set(res["policies"]) == {"mamba_policy_small", "dp3_small"}
    for e in res["policies"].values():
        assert {"params", "train_step_ms", "chunk_ms"} <= e.keys()
    assert md_table((tmp_path / "efficiency_cpu.md").read_text())[1]
    assert (tmp_path / "efficiency_cpu.png").stat().st_size > 0


@pytest.mark.slow
def test_few_step(tmp_path):
    run("few_step.py", "--out", str(tmp_path / "fs"), cwd=tmp_path, timeout=300)
    res = json.loads((tmp_path / "fs" / "few_step.json").read_text())
    finite(res)
    (row,) = res["rows"]
    assert (row["task"], row["steps"], row["spacing"], row["episodes"]) == ("metaworld/drawer-open", 1, "trailing", 1)
    assert row["chunk_ms_p50"] > 0 and len(row["ci95"]) == 2
    info = json.loads((Path(row["checkpoint"]).parents[2] / "eval_k1_trailing" / "eval_info.json").read_text())
    assert [e["steps"] for e in info["per_episode"]] == [12]  # the smoke's short episode reached the env
    header, rows = md_table((tmp_path / "fs" / "few_step.md").read_text())
    assert header[:3] == ["task", "seed", "1 trailing"] and len(rows) == 1


@pytest.mark.slow
def test_noisy_camera(tmp_path):
    run("noisy_camera.py", "--out", str(tmp_path / "nc"), cwd=tmp_path, timeout=300)
    res = json.loads((tmp_path / "nc" / "report.json").read_text())
    finite(res)
    assert {"noise", "demos", "attempts", "record_seconds", "train_seconds", "steps", "success_rate", "ci95",
            "episodes", "eval_seconds"} <= res.keys()
    assert res["demos"] == 2 and res["attempts"] >= 2 and res["steps"] == 2 and res["episodes"] == 1


@pytest.mark.slow
def test_revision_pair(tmp_path):
    """HEAD against the working tree: both sides run, their losses and actions are compared, timings tabled."""
    if subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    out = run("revision_pair.py", "--old", "HEAD", "--json", str(tmp_path / "pair.json"), cwd=tmp_path, timeout=300)
    res = json.loads((tmp_path / "pair.json").read_text())
    finite(res)
    assert {"train_step_ms", "eager_chunk_10_ms", "eager_chunk_1_ms", "torch_chunk_1_ms"} <= res["timings"].keys()
    assert {"loss", "actions_10", "actions_1"} <= res["differences"].keys()
    header, rows = md_table(out)
    assert header[0] == "figure" and len(rows) == len(res["timings"])


@pytest.mark.slow
@needs("rerun", extra="viz")
def test_viz_cost(tmp_path):
    out = run("viz_cost.py", "--out", str(tmp_path / "viz"), cwd=tmp_path, timeout=300)
    res = json.loads(out[out.index("{"):])
    finite(res)
    assert res["rollout"]["episode_steps"] == 12 and res["rollout"]["write_seconds"] > 0
    assert res["runner"]["ticks"] >= 1 and res["runner"]["telemetry_ms_per_tick"] > 0
    assert (tmp_path / "viz" / "rollout.rrd").is_file() and (tmp_path / "viz" / "runner.jsonl").is_file()


@pytest.mark.slow
@needs("gymnasium_robotics", "metaworld", extra="adroit and metaworld")
def test_adroit_diagnosis(tmp_path):
    run("adroit_diagnosis.py", "--json", str(tmp_path / "d.json"), cwd=tmp_path, timeout=300)
    res = json.loads((tmp_path / "d.json").read_text())
    finite(res)
    assert set(res["smoothness"]) == set(res["replay"]) == set(res["state_bc"]) == {"door", "drawer-open"}
    for s in res["smoothness"].values():
        assert s["episodes"] == 2 and s["d1"] > 0 and s["d2"] > 0 and s["reversals_per_100"] >= 0
    for b in res["state_bc"].values():
        assert {"raw", "filtered"} <= b.keys() and all(0 <= b[k]["success"] <= b[k]["n"] for k in ("raw", "filtered"))
    door = res["coverage"]["door"]
    for cam in ("fixed", "top"):
        assert door[cam]["frames"] == 3 and abs(sum(door[cam]["points"].values()) - 512) < 1e-6
        assert door[cam]["points"].get("handle", 0) > 0  # the handle is in view at reset
    rounds = res["dagger"]["door"]["rounds"]
    assert [r["round"] for r in rounds] == [0, 1] and rounds[1]["labelled_steps"] > rounds[0]["labelled_steps"]
    assert set(res["expert"]["door"]) == {"demo file", "step_size=0.5,smooth_window=3"}


@needs("gymnasium_robotics", "metaworld", extra="adroit and metaworld")
def test_adroit_diagnosis_dart(tmp_path):
    run("adroit_diagnosis.py", "--sections", "state_bc", "--expert", "execute_noise=0.3", "--json",
        str(tmp_path / "d.json"), cwd=tmp_path, timeout=300)
    res = json.loads((tmp_path / "d.json").read_text())
    finite(res)
    r = res["expert"]["door"]["execute_noise=0.3"]
    assert r["overrides"] == {"execute_noise": 0.3} and 0 <= r["success"] <= r["n"] == 2
    assert r["smoothness"]["d1"] > 0  # of the stored labels
    if r["success"] < r["n"]:  # the failed noisy episodes' labels are trained on too
        assert 0 <= r["state_bc_all"]["raw"]["success"] <= r["state_bc_all"]["raw"]["n"]
    if r["success"]:
        assert 0 <= r["state_bc"]["raw"]["success"] <= r["state_bc"]["raw"]["n"]


@needs("gymnasium_robotics", "metaworld", extra="adroit and metaworld")
def test_task_step_cost(tmp_path):
    run("task_step_cost.py", "--presets", "mamba_policy", "--tasks", "metaworld/assembly", "adroit/door",
        "--json", str(tmp_path / "c.json"), cwd=tmp_path)
    res = json.loads((tmp_path / "c.json").read_text())
    finite(res)
    rows = {r["task"]: r for r in res["rows"]}
    assert (rows["metaworld/assembly"]["action_dim"], rows["adroit/door"]["action_dim"]) == (4, 28)  # each task's shapes
    assert rows["metaworld/assembly"]["ratio_to_first"] == 1.0 and rows["adroit/door"]["median_s"] > 0
    assert res["rounds"] * res["steps_per_round"] == 4


@needs("gymnasium_robotics", extra="adroit")
def test_hammer_failures(tmp_path):
    run("hammer_failures.py", "--json", str(tmp_path / "h.json"), cwd=tmp_path)
    rows = {r["name"]: r for r in json.loads((tmp_path / "h.json").read_text())["rows"]}
    finite(rows)
    script, still = rows["script"]["summary"], rows["constant zero action"]["summary"]
    assert script["episodes"] == still["episodes"] == 2
    assert script["lifted"] == 2 and still["lifted"] == 0  # the script carries the hammer by step 30; zeros do not
    assert script["median_first_aim_steps"] > 0 and script["median_closest_m"] < still["median_closest_m"]


def test_every_script_the_docs_quote_has_a_smoke_test():
    quoted = set()
    for md in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]:
        quoted |= set(re.findall(r"benchmarks/(\w+)\.py", md.read_text()))
    quoted -= {"step_runtimes"}
    tested = {name[len("test_"):] for name in globals() if name.startswith("test_")}
    tested |= {"robot_eval"} if {"robot_eval_server", "robot_eval_simrobot"} <= tested else set()
    assert quoted - tested == set(), f"benchmarks the docs quote without a --smoke test: {quoted - tested}"
    for name in quoted:
        assert "--smoke" in (BENCH / f"{name}.py").read_text(), f"benchmarks/{name}.py has no --smoke"


@pytest.mark.slow
@needs("onnxruntime", extra="edge")
def test_edge_latency(tmp_path):
    out = json.loads(run("edge_latency.py", "--out", str(tmp_path / "edge.json"), cwd=tmp_path, timeout=300,
                         fresh=True))  # it times cold starts: a new interpreter, as a robot starts it
    finite(out)
    assert out["frame"] == [848, 480] and [r["pixel_stride"] for r in out["rows"]] == [1, 2]
    for row in out["rows"]:
        assert row["steps"] == 1 and row["action_err_max"] < 1e-4
        assert 0 < row["1t_p50_ms"] <= row["1t_p95_ms"] and 0 < row["2t_p50_ms"] <= row["2t_p95_ms"]
        assert 0 < row["cloud_p50_ms"]
    full, strided = (r["cropped_pixels"] for r in out["rows"])
    assert 0.2 * full < strided < 0.3 * full  # a quarter of the pixels at stride 2
    assert all(0 < r["cover_mean_mm"] <= r["cover_max_mm"] for r in out["rows"])


@pytest.mark.slow
@needs("openvino", "onnxruntime", extra="openvino")
def test_openvino_snippets(tmp_path):
    out = json.loads(run("openvino_snippets.py", cwd=tmp_path))
    finite(out)
    off, on = "snippets off (the package's)", "snippets on (OpenVINO's default)"
    assert out["steps_compared"] == 2 * 10  # two observations, the tiny policy's 10 sampling steps
    assert out["step_err_max"][off] < 1e-4 and out["step_err_max"]["onnxruntime"] < 1e-4
    assert all(v > 0 for v in out["step_ms_p50"].values())
    k = out["snippet_kernels"]
    assert k[on] > 0  # the plugin fuses this graph when let: the zeros below are not vacuous
    assert k[off] == k["edge runtime (edge.runtime.Graph)"] == k["torch side (deploy.openvino_sampler)"] == 0
