"""Training on a recorded robot's data: no simulator, so everything a simulator task would say comes from
the dataset, and the policy is judged offline on episodes it never trained on.

The dataset gives the state and action sizes, the cloud size, the control rate (its ``control_hz``
attribute, else the median step of ``data/timestamp``), the action range and the camera config; they go
into run.json and every checkpoint's config.json, so ``serve`` announces them to the robot. The offline
evaluation predicts a chunk at evenly spaced steps of each held-out episode and compares it with the
actions that were recorded there, position by position, in action units.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

NEEDED = ("point_cloud", "state", "action")
MAX_WINDOWS = 256  # chunks predicted per offline evaluation, spread evenly over the held-out steps
RATE_TOLERANCE = 0.01  # --control-hz and the dataset's own rate may differ by this fraction


@dataclass
class RecordedSpec:
    """What a recorded dataset says about its robot, as run.json and config.json keep it."""

    data: str
    state_dim: int
    action_dim: int
    num_points: int
    point_cloud_channels: int
    control_hz: float
    control_hz_from: str  # "attribute control_hz", "data/timestamp" or "--control-hz"
    action_low: list
    action_high: list
    camera_config: dict
    camera_config_hash: str
    episodes: int
    steps: int
    task_id: Optional[str] = None  # what the recording calls its task, if it says

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RecordedSpec":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})

    def checkpoint_config(self) -> dict[str, Any]:
        """The keys added to each checkpoint's config.json (``serve`` reads ``control_hz`` from there)."""
        return {"camera_config": self.camera_config, "camera_config_hash": self.camera_config_hash,
                "control_hz": self.control_hz,
                "action_range": {"low": self.action_low, "high": self.action_high},
                "recorded_data": {"data": self.data, "state_dim": self.state_dim, "action_dim": self.action_dim,
                                  "control_hz_from": self.control_hz_from, "task_id": self.task_id,
                                  "episodes": self.episodes}}


def _rate_from_timestamps(path: Path, stamps: np.ndarray, ends: np.ndarray) -> float:
    """1 / the median step of the timestamps within episodes; a step that does not move forward is an error."""
    steps = []
    start = 0
    for e, end in enumerate(ends):
        t = np.asarray(stamps[start:end], np.float64)
        d = np.diff(t)
        if d.size and not np.all(d > 0):
            i = int(np.flatnonzero(~(d > 0))[0])
            raise ValueError(f"{path}: data/timestamp does not increase in episode {e} at frame {i + 1} "
                             f"({t[i + 1]!r} after {t[i]!r}): the control rate cannot be measured")
        steps.append(d)
        start = int(end)
    steps = np.concatenate(steps) if steps else np.zeros(0)
    if steps.size == 0:
        raise ValueError(f"{path}: every episode has a single step, so data/timestamp gives no control rate: "
                         f"pass --control-hz HZ")
    return float(1.0 / np.median(steps))


def read_recorded_spec(path: str | os.PathLike, control_hz: float | None = None) -> RecordedSpec:
    """Read what training without a simulator needs from a dataset's attributes and arrays; anything
    missing is a one-line error naming the dataset and what it lacks."""
    import zarr

    from ..data.replay_buffer import ReplayBuffer, dataset_attrs
    from ..real.camera import CameraConfig

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no dataset at {p}")
    try:
        root = zarr.open_group(str(p), mode="r")
        have = sorted(name for name, _ in root["data"].arrays())
    except Exception:  # noqa: BLE001 - not a dataset: the loader says what is wrong with it
        ReplayBuffer.load(p)
        raise
    for name in NEEDED:
        if name not in have:
            raise ValueError(f"{p} has no array data/{name} (it has: {', '.join(have)}); training without "
                             f"--task needs data/point_cloud, data/state and data/action")
    buf = ReplayBuffer.load(p, keys=["state", "action"])  # checks episodes and NaN, naming step and episode
    state, action = buf.data["state"], buf.data["action"]
    for name, arr in (("state", state), ("action", action)):
        if arr.ndim != 2 or arr.shape[1] == 0:
            raise ValueError(f"{p}: data/{name} must be (steps, size), got shape {arr.shape}")
    cloud_shape = tuple(root["data"]["point_cloud"].shape)
    if len(cloud_shape) != 3 or cloud_shape[2] not in (3, 6):
        raise ValueError(f"{p}: data/point_cloud must be (steps, points, 3 or 6), got shape {cloud_shape}")
    attrs = dataset_attrs(p)
    if "camera_config" not in attrs:
        raise ValueError(f"{p} records no camera_config: training without --task takes the camera from the "
                         f"dataset (import it with `mamba-policy import` or record it with the Recorder); a "
                         f"simulator's demonstrations train with --task")
    try:
        camera = CameraConfig.from_attrs(attrs)
    except ValueError as err:
        raise ValueError(f"{p}: {err}") from None
    if camera.num_points != cloud_shape[1]:
        raise ValueError(f"{p}: data/point_cloud holds {cloud_shape[1]} points a step but its camera_config "
                         f"says num_points {camera.num_points}")

    measured, source = None, None
    if attrs.get("control_hz") is not None:
        hz = attrs["control_hz"]
        if isinstance(hz, bool) or not isinstance(hz, (int, float)) or not math.isfinite(hz) or hz <= 0:
            raise ValueError(f"{p}: attribute control_hz must be a positive number of Hz, got {hz!r}")
        measured, source = float(hz), "attribute control_hz"
    elif "timestamp" in have:
        stamps = ReplayBuffer.load(p, keys=["timestamp"]).data["timestamp"]
        measured, source = _rate_from_timestamps(p, stamps.reshape(len(stamps), -1)[:, 0], buf.episode_ends), \
            "data/timestamp"
    if control_hz is not None:
        if isinstance(control_hz, bool) or not math.isfinite(float(control_hz)) or float(control_hz) <= 0:
            raise ValueError(f"--control-hz must be a positive number of Hz, got {control_hz!r}")
        if measured is not None and abs(float(control_hz) - measured) > RATE_TOLERANCE * measured:
            raise ValueError(f"--control-hz {control_hz} disagrees with {p}'s {source} ({measured:.4g} Hz): a "
                             f"policy runs at the rate its demonstrations were recorded at")
        measured, source = float(control_hz), "--control-hz"
    if measured is None:
        raise ValueError(f"{p} records neither a control_hz attribute nor data/timestamp: pass --control-hz HZ, "
                         f"the rate its steps were recorded at")
    task_id = attrs.get("task_id")
    return RecordedSpec(
        data=str(p), state_dim=int(state.shape[1]), action_dim=int(action.shape[1]),
        num_points=int(cloud_shape[1]), point_cloud_channels=int(cloud_shape[2]),
        control_hz=round(measured, 6), control_hz_from=source,
        action_low=action.min(0).astype(float).tolist(), action_high=action.max(0).astype(float).tolist(),
        camera_config=camera.to_dict(), camera_config_hash=camera.hash(), episodes=buf.n_episodes,
        steps=buf.n_steps, task_id=str(task_id) if task_id is not None else None)


def check_same_dataset(spec: RecordedSpec, now: RecordedSpec) -> None:
    """A resumed run must find the dataset it started on (same sizes, camera, episodes, rate)."""
    for name in ("state_dim", "action_dim", "num_points", "camera_config_hash", "episodes", "steps", "control_hz"):
        if getattr(spec, name) != getattr(now, name):
            raise ValueError(f"{now.data} changed since the run started ({name}: {getattr(spec, name)!r} then, "
                             f"{getattr(now, name)!r} now); resume on the same data or start a new run")


# ------------------------------------------------------------------------------------ offline evaluation


def offline_windows(buffer, episodes, n_obs_steps: int, chunk_length: int, max_windows: int = MAX_WINDOWS,
                    use_pc_color: bool = False) -> dict[str, np.ndarray]:
    """Observation windows at evenly spaced steps of ``episodes`` and the actions recorded from each step on.

    The first steps of an episode repeat its first observation, as training pads them; positions past an
    episode's end are masked out rather than padded, so no error is measured against an invented action.
    """
    lengths = buffer.episode_lengths
    picks = [(int(e), t) for e in episodes for t in range(int(lengths[int(e)]))]
    if not picks:
        return {"episode": np.zeros(0, np.int64), "step": np.zeros(0, np.int64)}
    if len(picks) > max_windows:
        picks = [picks[i] for i in np.unique(np.linspace(0, len(picks) - 1, max_windows).round().astype(int))]
    pc_all, pos_all, act_all = buffer.data["point_cloud"], buffer.data["state"], buffer.data["action"]
    pcs, poss, targets, masks, held = [], [], [], [], []
    for e, t in picks:
        s = buffer.episode_slice(e)
        start, length = s.start, s.stop - s.start
        obs_idx = start + np.clip(np.arange(t - n_obs_steps + 1, t + 1), 0, length - 1)
        act_idx = np.arange(t, t + chunk_length)
        mask = act_idx < length
        pcs.append(pc_all[obs_idx] if use_pc_color else pc_all[obs_idx][..., :3])
        poss.append(pos_all[obs_idx])
        targets.append(act_all[start + np.minimum(act_idx, length - 1)])
        masks.append(mask)
        held.append(act_all[start + max(t - 1, 0)])  # the command in force when the chunk is asked for
    return {"episode": np.array([e for e, _ in picks]), "step": np.array([t for _, t in picks]),
            "point_cloud": np.stack(pcs).astype(np.float32), "agent_pos": np.stack(poss).astype(np.float32),
            "target": np.stack(targets).astype(np.float64), "mask": np.stack(masks),
            "hold": np.stack(held).astype(np.float64)}


def offline_eval(policy, buffer, episodes, *, seed: int = 0, max_windows: int = MAX_WINDOWS, batch: int = 64
                 ) -> dict[str, Any]:
    """Action error of ``policy`` on held-out ``episodes``: MSE and MAE (action units) per chunk position,
    per action dimension and overall, from chunks sampled with a seeded noise stream."""
    import torch

    c = policy.config
    chunk = c.horizon - c.n_obs_steps + 1  # what the server sends: the newest observation's tick onwards
    t0 = time.perf_counter()
    w = offline_windows(buffer, episodes, c.n_obs_steps, chunk, max_windows, c.use_pc_color)
    n = len(w["step"])
    result: dict[str, Any] = {"held_out_episodes": [int(e) for e in episodes], "windows": n,
                              "chunk_length": chunk, "n_action_steps": c.n_action_steps}
    if n == 0:
        return {**result, "mse": None, "mae": None, "mse_by_position": [], "mae_by_position": [],
                "mae_by_dimension": [], "seconds": time.perf_counter() - t0,
                "note": "no held-out episode (train.val_ratio is 0 or the dataset has one episode)"}
    gen = torch.Generator().manual_seed(int(seed))
    was_training = policy.training
    policy.eval()
    preds = []
    with torch.no_grad():
        for i in range(0, n, batch):
            obs = {k: torch.from_numpy(w[k][i:i + batch]).to(policy.device) for k in ("point_cloud", "agent_pos")}
            traj = policy.predict_trajectory(obs, generator=gen)
            preds.append(traj[:, c.n_obs_steps - 1:].double().cpu().numpy())
    policy.train(was_training)
    pred = np.concatenate(preds)
    err = pred - w["target"]  # (W, C, A)
    mask = w["mask"][..., None].astype(np.float64)
    per_pos_count = np.maximum(w["mask"].sum(0), 1)
    mse_pos = ((err ** 2) * mask).mean(-1).sum(0) / per_pos_count
    mae_pos = (np.abs(err) * mask).mean(-1).sum(0) / per_pos_count
    total = mask.sum() * err.shape[-1]
    # the baseline beside the policy: keep commanding what was in force (a robot that holds still)
    hold_err = w["hold"][:, None, :] - w["target"]
    ex = slice(0, c.n_action_steps)  # the positions the runner executes when replies come in time
    ex_count = max(float(w["mask"][:, ex].sum()) * err.shape[-1], 1.0)
    result.update({
        "mse": float(((err ** 2) * mask).sum() / total), "mae": float((np.abs(err) * mask).sum() / total),
        "mse_executed": float(((err[:, ex] ** 2) * mask[:, ex]).sum() / ex_count),
        "mae_executed": float((np.abs(err[:, ex]) * mask[:, ex]).sum() / ex_count),
        "mse_by_position": mse_pos.tolist(), "mae_by_position": mae_pos.tolist(),
        "mae_by_dimension": ((np.abs(err) * mask).sum((0, 1)) / mask.sum((0, 1))).tolist(),
        "windows_by_position": w["mask"].sum(0).astype(int).tolist(),
        "hold_mse": float(((hold_err ** 2) * mask).sum() / total),
        "hold_mse_by_position": (((hold_err ** 2) * mask).mean(-1).sum(0) / per_pos_count).tolist(),
        "seed": int(seed),
        "seconds": time.perf_counter() - t0})
    result["_arrays"] = {"episode": w["episode"], "step": w["step"], "pred": pred, "target": w["target"],
                         "mask": w["mask"]}
    return result


def write_offline_report(result: dict[str, Any], out_dir: Path, title: str = "") -> dict[str, Any]:
    """``metrics.json``, ``actions.png`` (predicted against recorded, one held-out episode),
    ``error_by_position.png`` and ``report.md`` in ``out_dir``; returns the metrics without the arrays."""
    import json

    from ..fileio import atomic_write_text
    from ..report.plots import draw_offline_actions, draw_offline_errors

    out_dir.mkdir(parents=True, exist_ok=True)
    arrays = result.pop("_arrays", None)
    metrics = dict(result)
    files = {}
    if arrays is not None:
        files["actions"] = draw_offline_actions(arrays, out_dir / "actions.png", title)
        files["error_by_position"] = draw_offline_errors(metrics, out_dir / "error_by_position.png", title)
    metrics["files"] = {k: str(Path(v).name) for k, v in files.items()}
    atomic_write_text(out_dir / "metrics.json", json.dumps(metrics, indent=2))
    atomic_write_text(out_dir / "report.md", _report_md(metrics, title))
    return metrics


def _report_md(m: dict[str, Any], title: str) -> str:
    lines = [f"# Offline evaluation{': ' + title if title else ''}", ""]
    if m.get("mse") is None:
        return "\n".join(lines + [m.get("note", "no held-out windows"), ""])
    lines += [f"Held-out episodes {', '.join(map(str, m['held_out_episodes']))}: {m['windows']} chunks of "
              f"{m['chunk_length']} actions, each compared with the actions recorded from its step on "
              f"(noise seed {m['seed']}).", "",
              f"- MSE {m['mse']:.4g}, MAE {m['mae']:.4g} (action units, all positions)",
              f"- over the {m['n_action_steps']} executed positions: MSE {m['mse_executed']:.4g}, "
              f"MAE {m['mae_executed']:.4g}",
              f"- holding the command in force instead (the baseline): MSE {m['hold_mse']:.4g}", "",
              "| position | MSE | MAE | hold MSE | chunks |", "|---|---|---|---|---|"]
    for k, (a, b, h, n) in enumerate(zip(m["mse_by_position"], m["mae_by_position"], m["hold_mse_by_position"],
                                          m["windows_by_position"])):
        lines.append(f"| {k} | {a:.4g} | {b:.4g} | {h:.4g} | {n} |")
    lines += ["", "| dimension | MAE |", "|---|---|"]
    lines += [f"| {d} | {v:.4g} |" for d, v in enumerate(m["mae_by_dimension"])]
    lines += [""] + [f"![{k}]({v})" for k, v in m.get("files", {}).items()] + [""]
    return "\n".join(lines)


__all__ = ["MAX_WINDOWS", "RecordedSpec", "check_same_dataset", "offline_eval", "offline_windows",
           "read_recorded_spec", "write_offline_report"]
