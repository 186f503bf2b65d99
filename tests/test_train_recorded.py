"""Training on a recorded robot's data with no simulator: a ROS 2 bag of a 9-D state and an 8-D action,
imported with the real importer, trains with no --task; the run takes its sizes, control rate, action range
and camera from the dataset, writes them to config.json, evaluates offline on held-out episodes that the
training never saw, and imports no simulator."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mamba_policy.data.replay_buffer import ReplayBuffer, write_zarr
from mamba_policy.real.camera import CameraConfig, Intrinsics
from mamba_policy.real.cloud import CropBox
from mamba_policy.real.rosbag import import_rosbag

sys.path.insert(0, str(Path(__file__).parent / "real"))
from real_writers import write_bag  # noqa: E402

pytestmark = pytest.mark.timeout(240)

ROOT = Path(__file__).resolve().parents[1]
TINY = ["policy.down_dims=[16,32,64]", "policy.diffusion_step_embed_dim=32", "policy.encoder_output_dim=16",
        "policy.state_mlp=[16,16]", "policy.num_inference_steps=3"]
HZ = 10.0
SIM_MODULES = ("metaworld", "mujoco", "mamba_policy.sim", "gymnasium_robotics", "mujoco_py")


def top_camera(points: int = 32) -> CameraConfig:
    """A 64x48 camera 1 m above the table looking straight down; the crop keeps what stands on the table."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 1.0
    return CameraConfig(Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5, 0.001), T_base_cam=T, near=0.1, far=3.0,
                        crop=CropBox((-1.0, -1.0, 0.02), (1.0, 1.0, 0.5)), num_points=points, name="top")


def episode(e: int, length: int) -> dict:
    """A box moving over the table; every state and action differs from every other step's."""
    t = np.arange(length)
    depth = np.full((length, 48, 64), 1000, np.uint16)
    for i in range(length):
        u, v = 8 + (3 * i + 2 * e) % 44, 12 + i % 24
        depth[i, v:v + 10, u:u + 10] = 880 - 10 * e
    phase = 0.7 * e + np.arange(9)[None, :] * 0.4
    state = np.sin(0.3 * t[:, None] + phase).astype(np.float32)
    action = (0.5 * np.cos(0.3 * t[:, None] + phase[:, :8]) + 0.1 * e).astype(np.float32)
    return {"depth": depth, "state": state, "action": action, "timestamp": 5.0 * e + (t + 1) / HZ}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """Three episodes, one bag each, through ``import_rosbag``."""
    root = tmp_path_factory.mktemp("recorded")
    camera = top_camera()
    bags = [write_bag(root / f"ep{e}", episode(e, n), camera) for e, n in enumerate((14, 12, 13))]
    return import_rosbag(bags, root / "robot.zarr", camera, depth_topic="/depth", state_topic="/joint_states",
                         action_topic="/command", camera_info_topic="/camera_info",
                         log_time_topics=("/command",))  # a Float64MultiArray has no header


def _env():
    import os

    return dict(os.environ, PYTHONPATH=str(ROOT / "src"), OMP_NUM_THREADS="1")


# the CLI in a fresh process, which then lists any simulator module it imported
CLI_AND_MODULES = ("import sys, json; from mamba_policy.cli import main; rc = main(sys.argv[1:]); "
                   "print('MODULES ' + json.dumps(sorted(sys.modules))); sys.exit(rc)")


def train_cli(data: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", CLI_AND_MODULES, "train", "--data", str(data), "--policy", "mamba_policy_small",
           "--train-preset", "cpu", "--out", str(out), *TINY, "train.max_steps=6", "train.batch_size=8",
           "train.warmup_steps=2", "train.eval_every=0", "train.progress=false", "train.threads=1", *extra]
    return subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=200)


@pytest.mark.slow
def test_train_without_task_takes_the_robot_from_the_dataset(recorded, tmp_path):
    buf = ReplayBuffer.load(recorded)
    out = tmp_path / "run"
    res = train_cli(recorded, out)
    assert res.returncode == 0, res.stderr[-3000:]
    modules = json.loads(res.stdout.split("MODULES ", 1)[1])
    assert not [m for m in modules if m.split(".")[0] in SIM_MODULES or m.startswith("mamba_policy.sim")]

    cfg = json.loads((out / "checkpoints" / "last" / "config.json").read_text())
    pol = cfg["policy"]
    assert (pol["state_dim"], pol["action_dim"], pol["num_points"], pol["task"]) == (9, 8, 32, None)
    assert cfg["control_hz"] == pytest.approx(HZ, rel=1e-6)
    assert cfg["camera_config_hash"] == buf.attrs["camera_config_hash"] == top_camera().hash()
    assert np.allclose(cfg["action_range"]["low"], buf.data["action"].min(0))
    assert np.allclose(cfg["action_range"]["high"], buf.data["action"].max(0))

    run = json.loads((out / "run.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    split = run["recorded"]["split"]
    held, trained = summary["held_out_episodes"], summary["train_episodes"]
    assert held == split["held_out_episodes"] and trained == split["train_episodes"]
    assert held and trained and not set(held) & set(trained) and sorted(held + trained) == [0, 1, 2]
    assert "SR_1" not in summary  # no success rate without a simulator

    m = summary["offline_eval"]
    chunk = pol["horizon"] - pol["n_obs_steps"] + 1
    assert m["held_out_episodes"] == held
    assert m["windows"] == int(sum(buf.episode_lengths[e] for e in held))
    assert len(m["mse_by_position"]) == len(m["mae_by_position"]) == chunk
    assert len(m["mae_by_dimension"]) == 8
    values = [m["mse"], m["mae"], m["mse_executed"], *m["mse_by_position"], *m["mae_by_position"]]
    assert np.all(np.isfinite(values)) and all(v > 0 for v in values)
    # past an episode's end there is nothing recorded to compare with: the last positions count fewer chunks
    assert m["windows_by_position"] == [m["windows"] - len(held) * k for k in range(chunk)]
    # the baseline: holding the command in force drifts further from the recording the further ahead it is
    assert np.isfinite(m["hold_mse"]) and len(m["hold_mse_by_position"]) == chunk
    assert m["hold_mse_by_position"][-1] > m["hold_mse_by_position"][0]
    ev = out / "offline_eval"
    assert json.loads((ev / "metrics.json").read_text())["mse"] == m["mse"]
    for png in ("actions.png", "error_by_position.png"):
        assert (ev / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"({png})" in (ev / "report.md").read_text()

    from mamba_policy.evaluate import evaluate_checkpoint

    with pytest.raises(ValueError, match=r"trained on the recorded dataset .*robot.zarr with no simulator"):
        evaluate_checkpoint(out / "checkpoints" / "last", episodes=1, out=tmp_path / "eval")

    # what serve announces comes from the same checkpoint
    from mamba_policy.deploy.server import PolicyService
    from mamba_policy.policy import DiffusionPolicy

    service = PolicyService(DiffusionPolicy.from_pretrained(out / "checkpoints" / "last"),
                            checkpoint=out / "checkpoints" / "last", control_hz=cfg["control_hz"])
    try:
        assert service.info["action_dim"] == 8 and service.info["obs_spec"]["shapes"]["agent_pos"] == [9]
        assert np.allclose(service.info["action_bounds"]["low"], buf.data["action"].min(0), atol=1e-6)
        assert service.info["preprocessing"]["camera_config_hash"] == top_camera().hash()
    finally:
        service.close()


def test_held_out_episodes_never_reach_a_training_batch(recorded, tmp_path, monkeypatch):
    """Every state the loop trains on is looked up: none is from a held-out episode."""
    from mamba_policy.data import dataset
    from mamba_policy.train import train
    from mamba_policy.train.config import load_recorded_run_config

    seen = []
    original = dataset.PointCloudDataset.get_batch

    def spy(self, indices):
        batch = original(self, indices)
        seen.append(batch["agent_pos"].numpy().reshape(-1, 9).copy())
        return batch

    monkeypatch.setattr(dataset.PointCloudDataset, "get_batch", spy)
    run = load_recorded_run_config(str(recorded), "mamba_policy_small", "cpu",
                                   [*TINY, "train.max_steps=4", "train.batch_size=4", "train.warmup_steps=1",
                                    "train.eval_every=0", "train.progress=false", "train.threads=1",
                                    "train.val_ratio=0.34"])
    summary = train(run, tmp_path / "run")
    held = summary["held_out_episodes"]
    assert len(held) == 1 and summary["offline_eval"]["windows"] > 0
    buf = ReplayBuffer.load(recorded)
    # the offline evaluation reads its observations directly, not through get_batch: every batch trained
    trained = {tuple(r) for r in np.concatenate(seen).round(6)}
    rows = {e: {tuple(r) for r in buf.episode(e)["state"].round(6)} for e in range(buf.n_episodes)}
    assert trained and trained <= set().union(*(rows[e] for e in rows if e not in held))
    assert not trained & rows[held[0]]


def test_what_a_dataset_lacks_is_named(recorded, tmp_path):
    from mamba_policy.train.config import load_recorded_run_config
    from mamba_policy.train.recorded import read_recorded_spec

    spec = read_recorded_spec(recorded)
    assert (spec.state_dim, spec.action_dim, spec.num_points, spec.episodes) == (9, 8, 32, 3)
    assert spec.control_hz == pytest.approx(HZ) and spec.control_hz_from == "data/timestamp"

    # another robot: a 14-D state and a 7-D action from a folder of frames
    from real_writers import write_frames

    from mamba_policy.real.frames import import_frames

    other = [{**episode(e, 6), "state": np.random.default_rng(e).normal(size=(6, 14)).astype(np.float32),
              "action": np.random.default_rng(9 + e).normal(size=(6, 7)).astype(np.float32)} for e in range(2)]
    frames = import_frames(write_frames(tmp_path / "frames", other), tmp_path / "other.zarr", top_camera(16))
    spec = read_recorded_spec(frames)
    assert (spec.state_dim, spec.action_dim, spec.num_points, spec.episodes) == (14, 7, 16, 2)
    assert spec.control_hz == pytest.approx(HZ)
    run = load_recorded_run_config(str(frames), "mamba_policy_small", "cpu")
    assert (run.policy.state_dim, run.policy.action_dim, run.policy.num_points) == (14, 7, 16)

    buf = ReplayBuffer.load(recorded)
    plain = write_zarr(tmp_path / "dp3.zarr", {k: buf.data[k] for k in ("point_cloud", "state", "action")},
                       buf.episode_ends, {"source": "dp3 zarr"})
    with pytest.raises(ValueError, match="records no camera_config"):
        read_recorded_spec(plain)
    attrs = {k: buf.attrs[k] for k in ("camera_config", "camera_config_hash")}
    no_time = write_zarr(tmp_path / "no_time.zarr", {k: buf.data[k] for k in ("point_cloud", "state", "action")},
                         buf.episode_ends, attrs)
    with pytest.raises(ValueError, match="neither a control_hz attribute nor data/timestamp: pass --control-hz"):
        read_recorded_spec(no_time)
    assert read_recorded_spec(no_time, control_hz=15).control_hz == 15
    with pytest.raises(ValueError, match=r"--control-hz 30 disagrees with .*data/timestamp \(10 Hz\)"):
        read_recorded_spec(recorded, control_hz=30)
    no_action = write_zarr(tmp_path / "no_action.zarr", {k: buf.data[k] for k in ("point_cloud", "state")},
                           buf.episode_ends, attrs)
    with pytest.raises(ValueError, match=r"no array data/action \(it has: point_cloud, state\)"):
        read_recorded_spec(no_action)
    stamps = buf.data["timestamp"].copy()
    stamps[3] = stamps[2]
    frozen = write_zarr(tmp_path / "frozen.zarr", {**buf.data, "timestamp": stamps}, buf.episode_ends, attrs)
    with pytest.raises(ValueError, match="does not increase in episode 0 at frame 3"):
        read_recorded_spec(frozen)
    with pytest.raises(ValueError, match="policy.action_dim=4 cannot be overridden: .* come from the dataset"):
        load_recorded_run_config(str(recorded), "mamba_policy_small", "cpu", ["policy.action_dim=4"])
    with pytest.raises(ValueError, match="policy.num_points=64 cannot be overridden"):
        load_recorded_run_config(str(recorded), "mamba_policy_small", "cpu", ["policy.num_points=64"])


def test_the_command_line_names_what_is_missing(tmp_path):
    res = subprocess.run([sys.executable, "-m", "mamba_policy.cli", "train", "--policy", "mamba_policy_small"],
                         env=_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert "pass --task TASK (a simulator's demonstrations), --data DATASET.zarr" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    res = subprocess.run([sys.executable, "-m", "mamba_policy.cli", "train", "--data", str(tmp_path / "none.zarr")],
                         env=_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and f"no dataset at {tmp_path / 'none.zarr'}" in res.stderr


def test_the_documented_commands_parse():
    """Every command of the docs' "Train on your robot's data" parses, and its runner snippet compiles."""
    import re
    import shlex

    from mamba_policy.cli import build_parser

    text = (ROOT / "docs" / "real-data.md").read_text().split("## Train on your robot's data", 1)[1]
    blocks = re.findall(r"^    (mamba-policy (?:.*\\\n)*.*)$", text, re.M)
    commands = [shlex.split(c.replace("\\\n", " ")) for c in blocks]
    assert [c[1] for c in commands] == ["import", "train", "serve"]
    parser = build_parser()
    for c in commands:
        assert parser.parse_args(c[1:]).func is not None
    train_args = parser.parse_args(commands[1][1:])
    assert train_args.task is None and train_args.data == "data/franka.zarr"
    snippet = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    compile(snippet, "real-data.md", "exec")
    assert "SafetyConfig(low=" in snippet and "current_action" in snippet


def test_a_recorded_run_resumes_only_on_its_own_data(recorded, tmp_path):
    """run.json keeps the dataset's description and the split: a resumed run checks both."""
    import shutil

    from mamba_policy.train import run_config_from_dict, train
    from mamba_policy.train.config import load_recorded_run_config

    data = tmp_path / "robot.zarr"
    shutil.copytree(recorded, data)
    over = [*TINY, "train.epochs=3", "train.batch_size=8", "train.warmup_steps=1", "train.eval_every=0",
            "train.checkpoint_every=1", "train.progress=false", "train.threads=1"]
    out = tmp_path / "run"
    train(load_recorded_run_config(str(data), "mamba_policy_small", "cpu", over), out, stop_after_epochs=1)
    spec = json.loads((out / "run.json").read_text())
    assert spec["task"] is None and spec["recorded"]["spec"]["action_dim"] == 8
    summary = train(run_config_from_dict(spec), out, resume=True)
    assert summary["epochs"] == 3 and np.isfinite(summary["offline_eval"]["mse"])

    buf = ReplayBuffer.load(data)  # the same file with one episode fewer
    keep = int(buf.episode_ends[1])
    shutil.rmtree(data)
    write_zarr(data, {k: v[:keep] for k, v in buf.data.items()}, buf.episode_ends[:2], buf.attrs)
    with pytest.raises(ValueError, match=r"robot.zarr changed since the run started \(episodes: 3 then, 2 now\)"):
        train(run_config_from_dict(spec), out, resume=True)
