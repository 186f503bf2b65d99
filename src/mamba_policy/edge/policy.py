"""An exported policy on the robot's computer: numpy and ONNX Runtime or OpenVINO, never torch.

``mamba-policy export`` writes a folder (see :mod:`mamba_policy.export`) holding two graphs, the encoder
(raw observations → the normaliser → DP3's encoder → the UNet's FiLM table at every sampling step) and one
denoiser step, with the sampler as coefficients (``manifest.json``'s ``sampling``), the normaliser
(``normalizer.safetensors``) and the checkpoint's config (its camera, when it was trained on recorded data).
:class:`EdgePolicy` runs them as the eager policy runs its denoiser interface: ``precompute`` once a chunk,
``step`` per call, the sampler's update in numpy.
"""

from __future__ import annotations

import json
import os
from collections import deque
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Mapping

import numpy as np

from . import sampling
from .runtime import Graph

MANIFEST_FORMAT = "mamba-policy-edge"
MANIFEST_VERSION = 1
OBS_KEYS = ("point_cloud", "agent_pos")


def read_manifest(directory: str | os.PathLike) -> dict:
    """The manifest of an exported policy, or an error naming what is wrong with the folder."""
    path = Path(directory) / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"{directory} is not an exported policy: manifest.json is missing "
                                f"(make one with: mamba-policy export CHECKPOINT --out {directory})")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != MANIFEST_FORMAT or manifest.get("version") != MANIFEST_VERSION:
        raise ValueError(f"{path}: not a version-{MANIFEST_VERSION} {MANIFEST_FORMAT} manifest "
                         f"(format {manifest.get('format')!r}, version {manifest.get('version')!r})")
    return manifest


def read_normalizer(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """key → {stat → float32 array} from a checkpoint's normalizer.safetensors, with safetensors' numpy reader."""
    from safetensors.numpy import load_file

    out: dict[str, dict[str, np.ndarray]] = {}
    for name, value in load_file(str(path)).items():
        key, _, stat = name.rpartition("__")
        out.setdefault(key, {})[stat] = value.astype(np.float32)
    for key in ("action", *OBS_KEYS):
        if key not in out or not {"scale", "offset"} <= set(out[key]):
            raise ValueError(f"{path}: the normaliser has no scale and offset for {key!r}")
    return out


class EdgePolicy:
    """The exported policy in ``directory``: ``select_action(obs)`` (one step in, one action out, as
    ``Policy.select_action``), ``predict_trajectory``, and ``select_action_from_depth`` (a depth frame and the
    joint state). Batch 1; ``threads`` inference threads."""

    def __init__(self, directory: str | os.PathLike, threads: int = 1, precision: str | None = None) -> None:
        self.directory = Path(directory)
        self.manifest = m = read_manifest(directory)
        meta = json.loads((self.directory / "config.json").read_text())
        self.meta = meta
        self.config = SimpleNamespace(**meta["policy"])
        self.backend = m["backend"]
        self.precision = precision or m["precision"]
        self.threads = threads
        self.checkpoint_sha256 = m.get("checkpoint_sha256")
        self.normalizer = read_normalizer(self.directory / "normalizer.safetensors")
        self.form = m["sampling"]
        self.encoder = Graph(self.directory / m["graphs"]["encoder"], self.backend, threads, self.precision)
        self.denoiser = Graph(self.directory / m["graphs"]["step"], self.backend, threads, self.precision)
        self.inputs = {k: tuple(v) for k, v in m["inputs"].items()}
        self._camera = None
        self.reset()

    # ------------------------------------------------------------------ the denoiser interface

    def check_obs(self, obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """Observations as float32 arrays of the exported shapes ((1, To, P, C) and (1, To, Ds)), finite."""
        if not isinstance(obs, Mapping) or any(k not in obs for k in OBS_KEYS):
            raise ValueError(f"observation must be a dict with {list(OBS_KEYS)}")
        out = {}
        for key in OBS_KEYS:
            a = np.asarray(obs[key])
            if a.dtype.kind != "f":
                raise ValueError(f"{key} must be a floating-point array, got dtype {a.dtype}")
            if a.shape != self.inputs[key]:
                raise ValueError(f"{key} must have shape {self.inputs[key]} (the exported graph's), got {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"{key} contains NaN or inf")
            out[key] = np.ascontiguousarray(a, np.float32)
        return out

    def precompute(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Checked raw observations → the FiLM table (S, 1, cond_width) of one chunk (normaliser included)."""
        return self.encoder(point_cloud=obs["point_cloud"], agent_pos=obs["agent_pos"])

    def step(self, x: np.ndarray, cond_row: np.ndarray) -> np.ndarray:
        return self.denoiser(x=x, film=cond_row)

    def predict_trajectory(self, obs: Mapping[str, Any], noise: np.ndarray | None = None,
                           known: np.ndarray | None = None, mask: np.ndarray | None = None,
                           renoise: np.ndarray | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
        """The sampled horizon (1, T, Da), unnormalised; ``known``/``mask`` inpaint as the eager policy does."""
        c = self.config
        obs = self.check_obs(obs)
        shape = (1, c.horizon, c.action_dim)
        if noise is None:
            noise = (rng or np.random.default_rng()).standard_normal(shape, dtype=np.float32)
        noise = np.asarray(noise, np.float32)
        if noise.shape != shape:
            raise ValueError(f"noise must have shape {shape}, got {noise.shape}")
        cond = self.precompute(obs)
        if not np.isfinite(cond).all():
            raise ValueError("the exported policy produced NaN or inf from a finite observation")
        a = self.normalizer["action"]
        x0 = None if known is None else np.asarray(known, np.float32) * a["scale"] + a["offset"]
        x = sampling.run(self.form, lambda x, i: self.step(x, cond[i]), noise, x0, mask, renoise)
        actions = (x - a["offset"]) / a["scale"]
        if not np.isfinite(actions).all():
            raise ValueError("the exported policy produced NaN or inf actions")
        return actions.astype(np.float32)

    def predict_action_chunk(self, obs: Mapping[str, Any], noise: np.ndarray | None = None, **kw: Any) -> np.ndarray:
        start = self.config.n_obs_steps - 1
        return self.predict_trajectory(obs, noise, **kw)[:, start:start + self.config.n_action_steps]

    # ------------------------------------------------------------------ closed-loop use

    def reset(self) -> None:
        """Forget the observation history and the queued actions (call at each episode start)."""
        self._history: deque = deque(maxlen=self.config.n_obs_steps)
        self._queue: deque = deque()

    def select_action(self, obs: Mapping[str, Any], rng: np.random.Generator | None = None) -> np.ndarray:
        """One step in (point_cloud (P, C), agent_pos (Ds,)), one action (Da,) out; a chunk is sampled when
        the queue runs dry, the first observation repeated after a reset (as ``Policy.select_action``)."""
        if not isinstance(obs, Mapping) or any(k not in obs for k in OBS_KEYS):
            raise ValueError(f"observation must be a dict with {list(OBS_KEYS)}")
        pc, pos = np.asarray(obs["point_cloud"], np.float32), np.asarray(obs["agent_pos"], np.float32)
        want_pc, want_pos = self.inputs["point_cloud"][2:], self.inputs["agent_pos"][2:]
        if pc.shape != want_pc or pos.shape != want_pos:
            raise ValueError(f"select_action takes one step: point_cloud {want_pc} and agent_pos {want_pos}, "
                             f"got {pc.shape} and {pos.shape}")
        if not (np.isfinite(pc).all() and np.isfinite(pos).all()):
            raise ValueError("observation contains NaN or inf")  # before it joins the history
        while len(self._history) < self.config.n_obs_steps - 1:
            self._history.append((pc, pos))
        self._history.append((pc, pos))
        if not self._queue:
            stacked = {"point_cloud": np.stack([h[0] for h in self._history])[None],
                       "agent_pos": np.stack([h[1] for h in self._history])[None]}
            self._queue.extend(self.predict_action_chunk(stacked, rng=rng)[0])
        return self._queue.popleft()

    @property
    def camera(self):
        """The camera the checkpoint was trained with (its config.json's camera_config), or None."""
        if self._camera is None and "camera_config" in self.meta:
            from ..geometry import CameraConfig

            self._camera = CameraConfig.from_dict(self.meta["camera_config"])
        return self._camera

    def cloud(self, depth: np.ndarray, camera=None, T_base_cam: np.ndarray | None = None) -> np.ndarray:
        """A depth frame → the policy's (P, 3) cloud with ``geometry.depth_to_cloud`` (crop, FPS), through
        ``camera`` or the checkpoint's own."""
        from ..geometry import depth_to_cloud

        camera = camera or self.camera
        if camera is None:
            raise ValueError("this policy was not trained on recorded data and records no camera: pass camera=")
        if camera.num_points != self.config.num_points:
            raise ValueError(f"camera samples {camera.num_points} points, the policy takes {self.config.num_points}")
        channels = self.inputs["point_cloud"][-1]
        if channels != 3:
            raise ValueError(f"this policy takes {channels}-channel clouds: pass the colour cloud to select_action")
        return depth_to_cloud(depth, camera, T_base_cam=T_base_cam).points.astype(np.float32)

    def select_action_from_depth(self, depth: np.ndarray, joint_state: np.ndarray, camera=None,
                                 rng: np.random.Generator | None = None) -> np.ndarray:
        """Raw depth and the joint state → one action, as :meth:`select_action` after :meth:`cloud`."""
        return self.select_action({"point_cloud": self.cloud(depth, camera), "agent_pos": joint_state}, rng)

    # ------------------------------------------------------------------ what a PolicyService asks of its model

    def stats(self, key: str) -> dict[str, np.ndarray]:
        """The normaliser's statistics of ``key`` as float64 arrays (KeyError when it has none)."""
        if key not in self.normalizer:
            raise KeyError(key)
        return {k: v.astype(np.float64) for k, v in self.normalizer[key].items()}

    def generator(self, seed: int | None = None) -> np.random.Generator:
        return np.random.default_rng(seed)

    def noise(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        return rng.standard_normal(shape, dtype=np.float32)

    def trajectory(self, obs, noise, known=None, mask=None) -> np.ndarray:
        return self.predict_trajectory(obs, noise, known, mask)
