"""The diffusion policy: normalise → encode observations → denoise an action horizon → unnormalise.

One class serves every preset (Mamba Policy, its ablations, DP3, Simple DP3); the preset only changes the
denoiser's blocks. Checkpoints are a directory of ``config.json`` + ``model.safetensors`` +
``normalizer.safetensors``; nothing is ever unpickled.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import shutil
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import PolicyConfig
from .fileio import replace_dir, temp_dir_beside
from .nn.encoders import DP3Encoder
from .nn.fast import use_fast_paths
from .nn.unet import ConditionalUnet1D
from .normalizer import LinearNormalizer
from .sampling import lcm_step, lcm_table, make_scheduler, renoise_draws

OBS_KEYS = ("point_cloud", "agent_pos")
CHECKPOINT_FORMAT = 1
# an observation this many training ranges out that makes NaN is the observation's fault, not the weights'
OVERFLOW_REACH = 1e4


def _as_float_tensor(name: str, value: Any, device: torch.device) -> Tensor:
    if isinstance(value, np.ndarray):
        if value.dtype.kind != "f":  # object, string, int arrays: torch's own message names no argument
            raise ValueError(f"{name} must be a floating-point array, got dtype {value.dtype}")
        value = torch.from_numpy(np.ascontiguousarray(value))  # negative strides (a flipped view) too
    elif not isinstance(value, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor or numpy array, got {type(value).__name__}")
    if not value.is_floating_point():
        raise ValueError(f"{name} must be a floating-point array, got dtype {value.dtype}")
    return value.to(device=device, dtype=torch.float32)


BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")


def check_policy_config(config: PolicyConfig) -> None:
    """Raise ValueError naming the setting when ``config`` cannot make a working policy; run before any
    work (collecting, loading data), so a bad override is not found an hour later."""
    c = config
    if c.state_dim is None or c.action_dim is None:
        raise ValueError("PolicyConfig needs state_dim and action_dim: load it with task=... "
                         "(e.g. load_policy_config('mamba_policy', task='metaworld/assembly'))")
    positive = {"state_dim": c.state_dim, "action_dim": c.action_dim, "num_points": c.num_points,
                "encoder_output_dim": c.encoder_output_dim, "diffusion_step_embed_dim": c.diffusion_step_embed_dim,
                "num_train_timesteps": c.num_train_timesteps, "num_inference_steps": c.num_inference_steps}
    for name, value in positive.items():
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"policy.{name} must be a positive integer, got {value!r}")
    for name, dims in (("down_dims", c.down_dims), ("state_mlp", c.state_mlp)):
        if not dims or any(isinstance(d, bool) or not isinstance(d, int) or d <= 0 for d in dims):
            raise ValueError(f"policy.{name} must be a non-empty list of positive integers, got {list(dims)}")
    T, To, Ta = c.horizon, c.n_obs_steps, c.n_action_steps
    if not (1 <= To <= T and Ta >= 1 and To - 1 + Ta <= T):
        raise ValueError(f"need 1 ≤ n_obs_steps ≤ horizon and n_obs_steps−1+n_action_steps ≤ horizon; "
                         f"got horizon {T}, n_obs_steps {To}, n_action_steps {Ta}")
    multiple = 2 ** (len(c.down_dims) - 1)
    if T % multiple:
        raise ValueError(f"horizon {T} must be divisible by {multiple} for {len(c.down_dims)} UNet levels")
    if c.prediction_type not in ("sample", "epsilon"):
        raise ValueError(f"prediction_type must be 'sample' or 'epsilon', got {c.prediction_type!r}")
    if c.num_inference_steps > c.num_train_timesteps:
        raise ValueError(f"policy.num_inference_steps ({c.num_inference_steps}) cannot exceed "
                         f"policy.num_train_timesteps ({c.num_train_timesteps})")
    if c.beta_schedule not in BETA_SCHEDULES:
        raise ValueError(f"policy.beta_schedule must be one of {', '.join(BETA_SCHEDULES)}, got {c.beta_schedule!r}")


class DiffusionPolicy(nn.Module):
    def __init__(self, config: PolicyConfig, normalizer: LinearNormalizer | None = None, fast: bool = True) -> None:
        """``fast=False`` keeps the plain modules of ``nn`` (the reference math, e.g. to count FLOPs);
        the default switches on their CPU fast paths (``nn.fast``), which compute the same values."""
        super().__init__()
        check_policy_config(config)
        To = config.n_obs_steps
        self.config = config
        self.encoder = DP3Encoder(config.state_dim, config.encoder_output_dim, tuple(config.state_mlp),
                                  use_pc_color=config.use_pc_color)
        self.model = ConditionalUnet1D(
            config.action_dim, self.encoder.output_dim * To, list(config.down_dims), config.block,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim, simple=config.simple_unet,
        )
        self.normalizer = normalizer if normalizer is not None else LinearNormalizer()
        self.noise_scheduler = self._make_scheduler()
        use_fast_paths(self, fast)
        self.reset()

    # ------------------------------------------------------------------ diffusion

    def _make_scheduler(self, config: PolicyConfig | None = None):
        return make_scheduler(config or self.config)  # DDIM (either spacing) or LCM: sampling.py

    @property
    def num_inference_steps(self) -> int:
        return self.config.num_inference_steps

    @num_inference_steps.setter
    def num_inference_steps(self, steps: int) -> None:
        self.set_sampling(steps=steps)

    def set_sampling(self, steps: int | None = None, spacing: str | None = None,
                     sampler: str | None = None) -> "DiffusionPolicy":
        """Sample with ``steps`` denoiser calls, DDIM timestep ``spacing`` and ``sampler`` (ddim, lcm) from
        now on (None keeps a setting). The config follows (a new object: an EMA twin may share the old one),
        so a checkpoint saved afterwards samples the same way; samplers made earlier follow too."""
        changes = {k: v for k, v in (("num_inference_steps", steps), ("timestep_spacing", spacing),
                                     ("sampler", sampler)) if v is not None}
        if changes:
            config = dataclasses.replace(self.config, **changes)
            self.noise_scheduler = self._make_scheduler(config)
            self.config = config
        return self

    def with_sampling(self, steps: int | None = None, spacing: str | None = None,
                      sampler: str | None = None) -> "DiffusionPolicy":
        """A second view of this policy, sharing its weights, that samples with other settings."""
        view = copy.copy(self)
        view.reset()
        return view.set_sampling(steps, spacing, sampler)

    def sampling_table(self) -> list[tuple[float, ...]] | None:
        """Per-step coefficients of :meth:`sampling_step`, computed once per sampler: :meth:`ddim_alphas`,
        or for ``sampler="lcm"`` (ᾱ_t, ᾱ_next, c_skip, c_out)."""
        return lcm_table(self.noise_scheduler) if self.config.sampler == "lcm" else self.ddim_alphas()

    def sampling_noise(self, noise: Tensor) -> Tensor | None:
        """The re-noising draws of multi-step consistency sampling (sampling.renoise_draws); None where
        there are none (DDIM, one step)."""
        steps = len(self.noise_scheduler.timesteps)
        return renoise_draws(noise, steps) if self.config.sampler == "lcm" and steps > 1 else None

    def predicted_x0(self, model_out: Tensor, x: Tensor, a_t) -> Tensor:
        """x̂0 from the denoiser's output at ᾱ_t (a float or a tensor broadcastable against x), unclipped."""
        if self.config.prediction_type == "epsilon":
            return (x - (1 - a_t) ** 0.5 * model_out) / a_t ** 0.5
        return model_out

    def sampling_step(self, model_out: Tensor, i: int, x: Tensor, table: list | None,
                      renoise: Tensor | None = None) -> Tensor:
        """Step i of the policy's sampler given :meth:`sampling_table`: :meth:`ddim_update`, or for
        ``sampler="lcm"`` LCMScheduler.step's update (sampling.lcm_step) with the re-noising draws ``renoise``."""
        if self.config.sampler != "lcm":
            return self.ddim_update(model_out, i, x, table)
        x0 = self.predicted_x0(model_out, x, table[i][0])
        if self.config.clip_sample:
            clip = self.noise_scheduler.config.clip_sample_range
            x0 = x0.clamp(-clip, clip)
        return lcm_step(x0, i, x, table, renoise)

    def ddim_alphas(self) -> list[tuple[float, float]] | None:
        """(ᾱ_t, ᾱ_prev) for every inference step, computed once per sampler; None where
        :meth:`ddim_update`'s closed form does not cover the scheduler's configuration (thresholding, other
        prediction types), which then falls back to diffusers' ``step()``. prev = t − T // steps for both
        spacings (diffusers' rule), below 0 after the last step, where ᾱ_prev is the final ᾱ = 1."""
        sched, c = self.noise_scheduler, self.config
        released_x0 = c.ddim_released_bug and c.prediction_type == "sample"  # 0.11.1 had no thresholding
        if not released_x0 and (sched.config.thresholding or c.prediction_type not in ("sample", "epsilon")):
            return None
        stride = sched.config.num_train_timesteps // sched.num_inference_steps
        acp = sched.alphas_cumprod
        return [(float(acp[t]), float(acp[t - stride]) if t - stride >= 0 else float(sched.final_alpha_cumprod))
                for t in sched.timesteps.tolist()]

    def ddim_update(self, model_out: Tensor, i: int, x: Tensor, alphas: list[tuple[float, float]] | None) -> Tensor:
        """Step i of deterministic DDIM (η = 0), given :meth:`ddim_alphas`: the update of diffusers'
        DDIMScheduler.step in five tensor ops, without its general-purpose bookkeeping (which costs more
        per call than the rest of a fast step outside the denoiser); equal within float rounding.

        With ``ddim_released_bug`` and x0 prediction it is the update of the released code, diffusers 0.11.1
        (huggingface/diffusers#1486), which used the raw model output as the direction term:
        x_prev = √ᾱ_prev·clip(x̂0) + √(1−ᾱ_prev)·x̂0. The alphas may be tensors broadcastable against x
        (a batch at different steps: distillation's teacher solve)."""
        sched, c = self.noise_scheduler, self.config
        if alphas is None:
            return sched.step(model_out, int(sched.timesteps[i]), x).prev_sample
        a_t, a_prev = alphas[i]
        if c.prediction_type == "epsilon":
            eps = model_out
            x0 = (x - (1 - a_t) ** 0.5 * model_out) / a_t ** 0.5
        else:
            x0 = model_out
            eps = model_out if c.ddim_released_bug else (x - a_t ** 0.5 * model_out) / (1 - a_t) ** 0.5
        if c.clip_sample:
            clip = sched.config.clip_sample_range
            x0 = x0.clamp(-clip, clip)
        return a_prev ** 0.5 * x0 + (1 - a_prev) ** 0.5 * eps

    # ------------------------------------------------------------------ validation

    def check_obs(self, obs: Mapping[str, Any], min_steps: int | None = None, exact: bool = True
                  ) -> dict[str, Tensor]:
        """obs as float32 tensors on the policy's device, or a ValueError that names the shape expected:
        exactly (``exact``) or at least ``min_steps`` (default n_obs_steps) steps, finite values."""
        c, device = self.config, self.device
        if min_steps is None:
            min_steps = c.n_obs_steps
        if not isinstance(obs, Mapping):
            raise ValueError(f"observation must be a dict with 'point_cloud' and 'agent_pos', got {type(obs).__name__}")
        missing = [k for k in OBS_KEYS if k not in obs]
        if missing:
            raise ValueError(f"observation is missing key(s) {missing}; expected 'point_cloud' (B, To, P, "
                             f"{6 if c.use_pc_color else 3}) and 'agent_pos' (B, To, {c.state_dim})")
        pc = _as_float_tensor("point_cloud", obs["point_cloud"], device)
        pos = _as_float_tensor("agent_pos", obs["agent_pos"], device)
        steps = f"{c.n_obs_steps}" if exact else f"≥{min_steps}"
        channels = 6 if c.use_pc_color else 3
        if (pc.dim() != 4 or pc.shape[-1] not in (channels, 6) or (exact and pc.shape[1] != min_steps)
                or pc.shape[1] < min_steps or pc.shape[0] == 0 or pc.shape[2] == 0):
            raise ValueError(f"point_cloud must have shape (B, {steps}, P, {channels if channels == 6 else '3 or 6'})"
                             f" with B, P ≥ 1, got {tuple(pc.shape)}")
        if (pos.dim() != 3 or pos.shape[-1] != c.state_dim or pos.shape[:2] != pc.shape[:2]):
            raise ValueError(f"agent_pos must have shape ({pc.shape[0]}, {pc.shape[1]}, {c.state_dim}) to match "
                             f"point_cloud {tuple(pc.shape)}, got {tuple(pos.shape)}")
        for name, t in (("point_cloud", pc), ("agent_pos", pos)):
            if not torch.isfinite(t).all():
                raise ValueError(f"{name} contains NaN or inf")
        fitted = (self.normalizer._get("point_cloud", "scale").shape[-1]
                  if "point_cloud" in self.normalizer.keys else pc.shape[-1])
        if pc.shape[-1] != fitted:
            raise ValueError(f"point_cloud has {pc.shape[-1]} channels but this policy's normalizer was fitted on "
                             f"{fitted}-channel clouds" + (" (xyz only): pass point_cloud[..., :3]"
                                                          if fitted == 3 else ""))
        return {"point_cloud": pc, "agent_pos": pos}

    # ------------------------------------------------------------------ networks

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def encode_obs(self, obs: Mapping[str, Tensor]) -> Tensor:
        """Normalised obs of the first To steps → global condition (B, To·(64+64))."""
        To = self.config.n_obs_steps
        pc = self.normalizer.normalize("point_cloud", obs["point_cloud"][:, :To])
        pos = self.normalizer.normalize("agent_pos", obs["agent_pos"][:, :To])
        B = pc.shape[0]
        feats = self.encoder(pc.flatten(0, 1), pos.flatten(0, 1))
        return feats.reshape(B, -1)

    def compute_loss(self, batch: Mapping[str, Any], noise: Tensor | None = None,
                     timesteps: Tensor | None = None) -> Tensor:
        """MSE of the denoiser's target (x0 for 'sample', ε for 'epsilon') on a batch of windows.

        batch: point_cloud (B, ≥To, P, 3), agent_pos (B, ≥To, Ds), action (B, T, Da).
        """
        c = self.config
        obs = self.check_obs(batch, exact=False)
        if "action" not in batch:
            raise ValueError(f"batch is missing key 'action'; expected shape (B, {c.horizon}, {c.action_dim})")
        action = _as_float_tensor("action", batch["action"], self.device)
        B = obs["point_cloud"].shape[0]
        if tuple(action.shape) != (B, c.horizon, c.action_dim):
            raise ValueError(f"action must have shape ({B}, {c.horizon}, {c.action_dim}), got {tuple(action.shape)}")
        if not torch.isfinite(action).all():
            raise ValueError("action contains NaN or inf")
        x0 = self.normalizer.normalize("action", action)
        cond = self.encode_obs(obs)
        if noise is None:
            noise = torch.randn_like(x0)
        if timesteps is None:
            timesteps = torch.randint(0, c.num_train_timesteps, (B,), device=x0.device)
        noisy = self.noise_scheduler.add_noise(x0, noise, timesteps)
        pred = self.model(noisy, timesteps, cond)
        target = x0 if c.prediction_type == "sample" else noise
        return F.mse_loss(pred, target)

    def forward(self, batch: Mapping[str, Any]) -> Tensor:
        """The training loss; ``forward`` so that DistributedDataParallel wraps it."""
        return self.compute_loss(batch)

    @torch.no_grad()
    def predict_trajectory(self, obs: Mapping[str, Any], noise: Tensor | None = None,
                           generator: torch.Generator | None = None) -> Tensor:
        """The whole denoised horizon (B, T, Da), unnormalised. obs holds exactly To steps."""
        obs = self.check_obs(obs)
        B = obs["point_cloud"].shape[0]
        cond = self.encode_obs(obs)
        if not torch.isfinite(cond).all():
            self._refuse_non_finite(obs)
        x = self.initial_noise(B, noise, generator)
        table, renoise = self.sampling_table(), self.sampling_noise(x)
        for i, t in enumerate(self.noise_scheduler.timesteps.tolist()):
            x = self.sampling_step(self.model(x, torch.full((B,), t, device=self.device), cond), i, x, table, renoise)
        actions = self.normalizer.unnormalize("action", x)
        if not torch.isfinite(actions).all():
            self._refuse_non_finite(obs)
        return actions

    def _refuse_non_finite(self, obs: Mapping[str, Tensor]) -> None:
        """NaN or inf inside the network from a finite observation: an observation far outside the
        training range (|normalised| > OVERFLOW_REACH) overflowed it, and the message names that input and
        how far out it is; otherwise the weights or normalizer are to blame."""
        reach = {k: float(self.normalizer.normalize(k, obs[k][:, :self.config.n_obs_steps]).abs().max())
                 for k in OBS_KEYS}
        worst = max(reach, key=lambda k: reach[k])
        if reach[worst] > OVERFLOW_REACH:
            raise ValueError(f"the observation overflowed the policy: {worst} reaches {reach[worst]:.3g} after "
                             f"normalisation, where the training data spans -1..1; check its units and range")
        raise ValueError("the policy produced NaN or inf actions from a finite observation: its weights or "
                         "normalizer are broken (DiffusionPolicy.from_pretrained checks a saved checkpoint)")

    def initial_noise(self, batch: int, noise: Tensor | None = None,
                      generator: torch.Generator | None = None) -> Tensor:
        """The sampler's starting point: the given noise (checked) or a fresh draw, (B, T, Da) float32."""
        shape = (batch, self.config.horizon, self.config.action_dim)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        if noise is None:
            noise = torch.randn(shape, generator=generator, device=self.device if generator is None else "cpu")
        noise = _as_float_tensor("noise", noise, self.device)
        if tuple(noise.shape) != shape:
            raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}")
        if not torch.isfinite(noise).all():
            raise ValueError("noise contains NaN or inf")
        return noise

    def predict_action_chunk(self, obs: Mapping[str, Any], noise: Tensor | None = None,
                             generator: torch.Generator | None = None) -> Tensor:
        """Ta actions (B, Ta, Da) starting at the current (last observed) step."""
        start = self.config.n_obs_steps - 1
        return self.predict_trajectory(obs, noise, generator)[:, start:start + self.config.n_action_steps]

    # ------------------------------------------------------------------ closed-loop use

    def reset(self) -> None:
        """Forget the observation history and the queued actions (call at each episode start)."""
        self._obs_history: deque = deque(maxlen=self.config.n_obs_steps)
        self._action_queue: deque = deque()

    def select_action(self, obs: Mapping[str, Any], generator: torch.Generator | None = None) -> Tensor:
        """One observation step in, one action out; a new chunk is predicted when the queue runs dry.

        obs: point_cloud (P, 3) or (B, P, 3), agent_pos (Ds,) or (B, Ds). After ``reset`` the first
        observation is repeated to fill the history, as DP3's multi-step wrapper does.
        """
        if not isinstance(obs, Mapping):
            raise ValueError(f"observation must be a dict with 'point_cloud' and 'agent_pos', got {type(obs).__name__}")
        missing = [k for k in OBS_KEYS if k not in obs]
        if missing:
            raise ValueError(f"observation is missing key(s) {missing}")
        pc = _as_float_tensor("point_cloud", obs["point_cloud"], self.device)
        pos = _as_float_tensor("agent_pos", obs["agent_pos"], self.device)
        unbatched = pc.dim() == 2
        if unbatched:
            pc, pos = pc.unsqueeze(0), pos.unsqueeze(0)
        if pc.dim() != 3 or pos.dim() != 2:
            raise ValueError(f"select_action takes one step: point_cloud (P, 3) or (B, P, 3) and agent_pos (Ds,) "
                             f"or (B, Ds); got {tuple(pc.shape)} and {tuple(pos.shape)}")
        # Checked before it joins the history: a rejected step must not poison the next ones.
        step = self.check_obs({"point_cloud": pc.unsqueeze(1), "agent_pos": pos.unsqueeze(1)}, min_steps=1)
        pc, pos = step["point_cloud"][:, 0], step["agent_pos"][:, 0]
        if self._obs_history and self._obs_history[-1][0].shape != pc.shape:
            raise ValueError(f"observation shape {tuple(pc.shape)} differs from the previous step's "
                             f"{tuple(self._obs_history[-1][0].shape)} (batch or points changed); call reset() first")
        if not self._obs_history:
            for _ in range(self.config.n_obs_steps - 1):
                self._obs_history.append((pc, pos))
        self._obs_history.append((pc, pos))
        if not self._action_queue:
            stacked = {"point_cloud": torch.stack([h[0] for h in self._obs_history], 1),
                       "agent_pos": torch.stack([h[1] for h in self._obs_history], 1)}
            chunk = self.predict_action_chunk(stacked, generator=generator)
            self._action_queue.extend(chunk.unbind(1))
        action = self._action_queue.popleft()
        return action[0] if unbatched else action

    # ------------------------------------------------------------------ save / load

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write config.json, model.safetensors and normalizer.safetensors atomically into ``directory``."""
        from safetensors.torch import save_file

        if not self.normalizer.keys:
            raise ValueError("the normalizer is not fitted; fit it on the demonstrations before saving")
        target = Path(directory)
        tmp = temp_dir_beside(target)
        try:
            state = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()
                     if not k.startswith("normalizer.")}
            save_file(state, str(tmp / "model.safetensors"), metadata={"format": "pt"})
            save_file(self.normalizer.to_tensors(), str(tmp / "normalizer.safetensors"))
            meta = {"format_version": CHECKPOINT_FORMAT, "policy": self.config.to_dict()}
            (tmp / "config.json").write_text(json.dumps(meta, indent=2))
            replace_dir(tmp, target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return target

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, map_location: str | torch.device = "cpu",
                        fast: bool = True) -> "DiffusionPolicy":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        if not isinstance(directory, (str, os.PathLike)):
            raise ValueError(f"directory must be the path of a checkpoint folder, got {type(directory).__name__}")
        device = _check_device(map_location)
        root = Path(directory)
        for name in ("config.json", "model.safetensors", "normalizer.safetensors"):
            if not (root / name).is_file():
                raise FileNotFoundError(f"{root} is not a policy checkpoint: {name} is missing")
        where = root / "config.json"
        try:
            meta = json.loads(where.read_text())
            version = meta.get("format_version") if isinstance(meta, dict) else None
            if version != CHECKPOINT_FORMAT:
                raise ValueError(f"unknown format_version {version!r} (this version reads {CHECKPOINT_FORMAT})")
            config = PolicyConfig.from_dict(meta["policy"])
            check_policy_config(config)
        except RecursionError:
            raise ValueError(f"{where} is not a valid policy config: nested too deeply") from None
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{where} is not a valid policy config: {_one_line(err)}") from None
        for name in ("normalizer.safetensors", "model.safetensors"):
            check_safetensors(root / name)
        try:
            tensors = load_file(str(root / "normalizer.safetensors"))
            state = load_file(str(root / "model.safetensors"), device=str(device))
        except (SafetensorError, OSError) as err:
            raise ValueError(f"{root}: cannot read safetensors file: {err}") from None
        normalizer = LinearNormalizer.from_tensors(tensors, where=str(root / "normalizer.safetensors"))
        normalizer.check({"point_cloud": 6 if config.use_pc_color else 3, "agent_pos": config.state_dim,
                          "action": config.action_dim}, str(root / "normalizer.safetensors"))
        policy = cls(config, normalizer, fast=fast)
        check_state(policy, state, root / "model.safetensors")
        policy.load_state_dict(state, strict=False)
        return policy.to(device)


def check_state(policy: nn.Module, state: Mapping[str, Tensor], where: Path | str) -> None:
    """One line naming the first tensor of ``state`` (weights saved without the normalizer) that is
    missing, unexpected, of another shape than ``policy``'s, or not finite."""
    expected = {k: v for k, v in policy.state_dict().items() if not k.startswith("normalizer.")}
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        raise ValueError(f"{where} does not match the config: missing {missing[:5]}, unexpected {unexpected[:5]}")
    for name, want in expected.items():
        got = state[name]
        if tuple(got.shape) != tuple(want.shape):
            raise ValueError(f"{where}: tensor {name} has shape {tuple(got.shape)} but the config makes "
                             f"{tuple(want.shape)}")
        if got.is_floating_point() and not torch.isfinite(got).all():
            raise ValueError(f"{where}: tensor {name} contains NaN or inf")


def _check_device(map_location: Any) -> torch.device:
    """``map_location`` as a device this machine has, or a ValueError naming it (torch's own errors about
    pinned memory or a missing driver say nothing about the argument)."""
    try:
        device = torch.device(map_location)
    except (TypeError, RuntimeError, ValueError):
        raise ValueError(f"map_location {map_location!r} is not a device (e.g. 'cpu', 'cuda', 'cuda:1')") from None
    if device.type == "cpu":
        return device
    backend = getattr(torch, device.type, None)
    available = bool(backend is not None and getattr(backend, "is_available", lambda: False)())
    count = backend.device_count() if available and hasattr(backend, "device_count") else int(available)
    if not available:
        raise ValueError(f"map_location {str(map_location)!r}: this machine has no {device.type} device "
                         f"(torch.{device.type}.is_available() is False); use 'cpu'")
    if device.index is not None and device.index >= count:
        raise ValueError(f"map_location {str(map_location)!r}: this machine has {count} {device.type} device(s)")
    return device


# safetensors' dtype names and their sizes in bytes
_SAFETENSORS_BYTES = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2, "F16": 2,
                      "BF16": 2, "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8}
MAX_SAFETENSORS_HEADER = 100_000_000  # the safetensors format's own limit


def check_safetensors(path: str | os.PathLike) -> None:
    """Check a safetensors file's header against the file's size before any tensor is read: a header
    length, shape or offset that claims more bytes than the file has is named here instead of being
    read until memory runs out."""
    path = Path(path)
    bad = f"{path}: cannot read safetensors file: "
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise ValueError(f"{bad}not a safetensors file ({size} bytes, shorter than its 8-byte header length)")
        n = int.from_bytes(head, "little")
        if n > min(size - 8, MAX_SAFETENSORS_HEADER):
            raise ValueError(f"{bad}the header claims {n} bytes but the file has {size - 8} after its length "
                             f"(a truncated or damaged file)")
        raw = f.read(n)
    try:
        header = json.loads(raw)
    except RecursionError:
        raise ValueError(f"{bad}the safetensors header is nested too deeply") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{bad}the safetensors header is not JSON: {_one_line(err)}") from None
    if not isinstance(header, dict):
        raise ValueError(f"{bad}the safetensors header is a {type(header).__name__}, not a table of tensors")
    data = size - 8 - n
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype, shape, (begin, end) = entry["dtype"], entry["shape"], entry["data_offsets"]
            width = _SAFETENSORS_BYTES[dtype]
            if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (*shape, begin, end)):
                raise TypeError
        except (TypeError, KeyError, ValueError):
            raise ValueError(f"{bad}tensor {name!r} has a malformed header entry {str(entry)[:200]}") from None
        if not begin <= end <= data:
            raise ValueError(f"{bad}tensor {name!r} claims bytes {begin}..{end} but the file holds {data} bytes "
                             f"of tensor data (a truncated or damaged file)")
        if end - begin != math.prod(shape) * width:
            raise ValueError(f"{bad}tensor {name!r} of shape {shape} ({dtype}) needs "
                             f"{math.prod(shape) * width} bytes but its offsets give {end - begin}")


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__
