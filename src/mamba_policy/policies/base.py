"""What every policy family is: normalise → encode observations → sample an action horizon → unnormalise.

A family (diffusion, flow matching) shares the observation encoder (DP3's), the conditional UNet of the
preset's blocks (XMamba, DP3's, ...), the checkpoint format and all closed-loop use; it brings its own
config checks, training loss and :class:`~mamba_policy.policies.sampler.Sampler`.

The **denoiser interface** is what every sampler and deployment backend calls, and all they may call:
:meth:`Policy.precompute` turns checked observations into the conditioning of every denoiser call of one
chunk (the UNet's FiLM table), and :meth:`Policy.step` runs one call from one row of it. A backend that
runs the step elsewhere (ONNX Runtime, OpenVINO) passes its own ``step`` to :meth:`Policy.predict_trajectory`.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from ..config import PolicyConfig
from ..nn.encoders import DP3Encoder
from ..nn.fast import use_fast_paths
from ..nn.unet import ConditionalUnet1D
from ..normalizer import LinearNormalizer
from . import policy_class
from .checkpoint import check_device, check_state, read_config, read_tensors, write_checkpoint
from .sampler import Sampler

OBS_KEYS = ("point_cloud", "agent_pos")
# an observation this many training ranges out that makes NaN is the observation's fault, not the weights'
OVERFLOW_REACH = 1e4

Step = Callable[[Tensor, Tensor], Tensor]  # (sample, one row of the conditioning) -> denoiser output


def as_float_tensor(name: str, value: Any, device: torch.device) -> Tensor:
    if isinstance(value, np.ndarray):
        if value.dtype.kind != "f":  # object, string, int arrays: torch's own message names no argument
            raise ValueError(f"{name} must be a floating-point array, got dtype {value.dtype}")
        value = torch.from_numpy(np.ascontiguousarray(value))  # negative strides (a flipped view) too
    elif not isinstance(value, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor or numpy array, got {type(value).__name__}")
    if not value.is_floating_point():
        raise ValueError(f"{name} must be a floating-point array, got dtype {value.dtype}")
    return value.to(device=device, dtype=torch.float32)


def check_shapes(c: PolicyConfig) -> None:
    """The checks every family shares: sizes, horizon, network widths."""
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


class Policy(nn.Module):
    """The base of every family. Subclasses set :attr:`family` and implement :meth:`make_sampler` and
    :meth:`compute_loss` (and may add config checks in :meth:`check_config`)."""

    family: ClassVar[str] = ""
    config_class: ClassVar[type] = PolicyConfig  # a family with settings of its own subclasses PolicyConfig

    def __init__(self, config: PolicyConfig, normalizer: LinearNormalizer | None = None, fast: bool = True) -> None:
        """``fast=False`` keeps the plain modules of ``nn`` (the reference math, e.g. to count FLOPs);
        the default switches on their CPU fast paths (``nn.fast``), which compute the same values."""
        super().__init__()
        self.check_config(config)
        self.config = config
        self.encoder = DP3Encoder(config.state_dim, config.encoder_output_dim, tuple(config.state_mlp),
                                  use_pc_color=config.use_pc_color)
        self.model = ConditionalUnet1D(
            config.action_dim, self.encoder.output_dim * config.n_obs_steps, list(config.down_dims), config.block,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim, simple=config.simple_unet,
        )
        self.normalizer = normalizer if normalizer is not None else LinearNormalizer()
        self.configure_sampling(config)
        use_fast_paths(self, fast)
        self.reset()

    # ------------------------------------------------------------------ what a family provides

    @classmethod
    def check_config(cls, config: PolicyConfig) -> None:
        """Raise ValueError naming the setting when ``config`` cannot make a working policy of this family."""
        if getattr(config, "type", "diffusion") != cls.family:
            raise ValueError(f"policy.type is {config.type!r}, but this is the {cls.family!r} family")
        check_shapes(config)

    def make_sampler(self, config: PolicyConfig) -> Sampler:
        """The family's sampler for ``config``'s step count and sampler name."""
        raise NotImplementedError

    def compute_loss(self, batch: Mapping[str, Any]) -> Tensor:
        raise NotImplementedError

    def configure_sampling(self, config: PolicyConfig) -> None:
        """Sample as ``config`` says from now on (its step count, sampler, spacing)."""
        self.sampler = self.make_sampler(config)

    # ------------------------------------------------------------------ sampling settings

    @property
    def num_inference_steps(self) -> int:
        return self.config.num_inference_steps

    @num_inference_steps.setter
    def num_inference_steps(self, steps: int) -> None:
        self.set_sampling(steps=steps)

    def set_sampling(self, steps: int | None = None, spacing: str | None = None,
                     sampler: str | None = None) -> "Policy":
        """Sample with ``steps`` denoiser calls, timestep ``spacing`` and ``sampler`` from now on (None keeps
        a setting). The config follows (a new object: an EMA twin may share the old one), so a checkpoint
        saved afterwards samples the same way; backends made earlier follow too."""
        changes = {k: v for k, v in (("num_inference_steps", steps), ("timestep_spacing", spacing),
                                     ("sampler", sampler)) if v is not None}
        if changes:
            config = dataclasses.replace(self.config, **changes)
            self.configure_sampling(config)
            self.config = config
        return self

    def with_sampling(self, steps: int | None = None, spacing: str | None = None,
                      sampler: str | None = None) -> "Policy":
        """A second view of this policy, sharing its weights, that samples with other settings."""
        view = copy.copy(self)
        view.reset()
        return view.set_sampling(steps, spacing, sampler)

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
        pc = as_float_tensor("point_cloud", obs["point_cloud"], device)
        pos = as_float_tensor("agent_pos", obs["agent_pos"], device)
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

    def check_training_batch(self, batch: Mapping[str, Any]) -> tuple[dict[str, Tensor], Tensor]:
        """A batch of windows checked: its observations and its normalised actions (B, T, Da)."""
        c = self.config
        obs = self.check_obs(batch, exact=False)
        if "action" not in batch:
            raise ValueError(f"batch is missing key 'action'; expected shape (B, {c.horizon}, {c.action_dim})")
        action = as_float_tensor("action", batch["action"], self.device)
        B = obs["point_cloud"].shape[0]
        if tuple(action.shape) != (B, c.horizon, c.action_dim):
            raise ValueError(f"action must have shape ({B}, {c.horizon}, {c.action_dim}), got {tuple(action.shape)}")
        if not torch.isfinite(action).all():
            raise ValueError("action contains NaN or inf")
        return obs, self.normalizer.normalize("action", action)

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

    def forward(self, batch: Mapping[str, Any]) -> Tensor:
        """The training loss; ``forward`` so that DistributedDataParallel wraps it."""
        return self.compute_loss(batch)

    # ------------------------------------------------------------------ the denoiser interface

    def precompute(self, obs: Mapping[str, Tensor]) -> Tensor:
        """Checked observations → the conditioning of each denoiser call of one chunk, (S, B, cond_width):
        the UNet's FiLM table at the sampler's timesteps."""
        return self.model.film_table(self.sampler.timesteps, self.encode_obs(obs))

    def step(self, x: Tensor, cond: Tensor) -> Tensor:
        """One denoiser call: sample (B, T, Da) and one row (B, cond_width) of :meth:`precompute` → output."""
        return self.model.denoise(x, cond)

    @property
    def cond_width(self) -> int:
        return self.model.film_width

    # ------------------------------------------------------------------ sampling

    @torch.no_grad()
    def predict_trajectory(self, obs: Mapping[str, Any], noise: Tensor | None = None,
                           generator: torch.Generator | None = None, known: Tensor | None = None,
                           mask: Tensor | None = None, step: Step | None = None) -> Tensor:
        """The whole sampled horizon (B, T, Da), unnormalised; obs holds exactly To steps. With ``known``
        (B, T, Da) unnormalised actions and a ``mask`` (B, T) of the steps they fix, those steps are
        inpainted (:meth:`Sampler.run`). ``step`` replaces :meth:`step` (a deployment backend's)."""
        obs = self.check_obs(obs)
        noise = self.initial_noise(obs["point_cloud"].shape[0], noise, generator)
        cond = self.precompute(obs)
        if not torch.isfinite(cond).all():
            self._refuse_non_finite(obs)
        step = step or self.step
        x0 = None if mask is None else self.normalizer.normalize("action", known.to(noise.dtype))
        x = self.sampler.run(lambda x, i: step(x, cond[i]), noise, x0, mask)
        actions = self.normalizer.unnormalize("action", x)
        if not torch.isfinite(actions).all():
            self._refuse_non_finite(obs)
        return actions

    def predict_action_chunk(self, obs: Mapping[str, Any], noise: Tensor | None = None,
                             generator: torch.Generator | None = None) -> Tensor:
        """Ta actions (B, Ta, Da) starting at the current (last observed) step."""
        start = self.config.n_obs_steps - 1
        return self.predict_trajectory(obs, noise, generator)[:, start:start + self.config.n_action_steps]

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
                         "normalizer are broken (load_policy checks a saved checkpoint)")

    def initial_noise(self, batch: int, noise: Tensor | None = None,
                      generator: torch.Generator | None = None) -> Tensor:
        """The sampler's starting point: the given noise (checked) or a fresh draw, (B, T, Da) float32."""
        shape = (batch, self.config.horizon, self.config.action_dim)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        if noise is None:
            noise = torch.randn(shape, generator=generator, device=self.device if generator is None else "cpu")
        noise = as_float_tensor("noise", noise, self.device)
        if tuple(noise.shape) != shape:
            raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}")
        if not torch.isfinite(noise).all():
            raise ValueError("noise contains NaN or inf")
        return noise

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
        pc = as_float_tensor("point_cloud", obs["point_cloud"], self.device)
        pos = as_float_tensor("agent_pos", obs["agent_pos"], self.device)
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

    def save_pretrained(self, directory: str | os.PathLike):
        """Write config.json, model.safetensors and normalizer.safetensors atomically into ``directory``."""
        return write_checkpoint(self, directory)

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, map_location: str | torch.device = "cpu",
                        fast: bool = True) -> "Policy":
        """The policy saved in ``directory``, of the family its config records (``Policy.from_pretrained``
        and ``load_policy`` load any family; a family's own class refuses another family's checkpoint)."""
        device = check_device(map_location)
        config = read_config(directory)
        family = policy_class(config.type)
        if cls is not Policy and not issubclass(family, cls):
            raise ValueError(f"{directory} holds a {config.type!r} policy, not a {cls.family!r} one; "
                             f"load it with mamba_policy.policies.load_policy")
        normalizer, state = read_tensors(Path(directory), config, device)
        policy = family(config, normalizer, fast=fast)
        check_state(policy, state, Path(directory) / "model.safetensors")
        policy.load_state_dict(state, strict=False)
        return policy.to(device)

