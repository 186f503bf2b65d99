"""Typed configuration of a policy, loaded from YAML presets with dotted overrides.

The paper's configurations are presets (``presets/policy/*.yaml``), not code paths: a preset may name a
``base`` preset and change a few keys, and ``key=value`` overrides from the command line are merged last
through OmegaConf, which also type-checks them against these dataclasses.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Optional

from omegaconf import OmegaConf

from .nn.blocks import BlockConfig

PRESET_DIR = resources.files("mamba_policy") / "presets"


@dataclass
class PolicyConfig:
    """Everything needed to rebuild a policy; stored in each checkpoint's config.json."""

    name: str = "mamba_policy"
    description: str = ""
    # horizon T, observation steps To, executed action steps Ta (actions [To-1, To-1+Ta) of the horizon)
    horizon: int = 4
    n_obs_steps: int = 2
    n_action_steps: int = 3
    # denoiser
    down_dims: list[int] = field(default_factory=lambda: [128, 256, 512])
    simple_unet: bool = False
    diffusion_step_embed_dim: int = 128
    block: BlockConfig = field(default_factory=BlockConfig)
    # observation encoder
    encoder_output_dim: int = 64
    state_mlp: list[int] = field(default_factory=lambda: [64, 64])
    use_pc_color: bool = False
    num_points: int = 512
    # diffusion
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    prediction_type: str = "sample"  # "sample" (x0, the reference) or "epsilon"
    ddim_released_bug: bool = False  # reproduce diffusers 0.11.1's DDIM update with x0 prediction
    # shapes, filled in from the task
    task: Optional[str] = None
    state_dim: Optional[int] = None
    action_dim: Optional[int] = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PolicyConfig":
        merged = OmegaConf.merge(OmegaConf.structured(cls), OmegaConf.create(data))
        return OmegaConf.to_object(merged)


def list_presets(kind: str = "policy") -> list[str]:
    return sorted(p.name[:-5] for p in (PRESET_DIR / kind).iterdir() if p.name.endswith(".yaml"))


def _preset_tree(kind: str, name: str, seen: tuple[str, ...] = ()):
    path = PRESET_DIR / kind / f"{name}.yaml"
    if not path.is_file():
        raise ValueError(f"unknown {kind} preset {name!r}; available: {', '.join(list_presets(kind))}")
    if name in seen:
        raise ValueError(f"{kind} preset {name!r} inherits from itself ({' -> '.join(seen + (name,))})")
    node = OmegaConf.create(path.read_text())
    base = node.pop("base", None)
    if base is None:
        return node
    return OmegaConf.merge(_preset_tree(kind, base, seen + (name,)), node)


def load_policy_config(preset: str | Path, overrides: list[str] | tuple[str, ...] = (),
                       task: str | None = None) -> PolicyConfig:
    """A preset name (or a YAML file path), then ``key=value`` overrides, then the task's shapes."""
    schema = OmegaConf.structured(PolicyConfig)
    if isinstance(preset, Path) or str(preset).endswith((".yaml", ".yml")):
        node = OmegaConf.load(str(preset))
        node.pop("base", None)
    else:
        node = _preset_tree("policy", str(preset))
        node.setdefault("name", str(preset))
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise ValueError(f"overrides must look like key=value, got {bad}")
    try:
        cfg = OmegaConf.merge(schema, node, OmegaConf.from_dotlist(list(overrides)))
    except Exception as err:  # omegaconf raises its own error types; name the problem plainly
        raise ValueError(f"invalid policy configuration: {err}") from None
    config: PolicyConfig = OmegaConf.to_object(cfg)
    if task is not None:
        from .tasks import get_task

        spec = get_task(task)
        config.task, config.state_dim, config.action_dim = spec.task_id, spec.state_dim, spec.action_dim
    return config
