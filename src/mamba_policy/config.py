"""Typed configuration loaded from YAML presets with dotted overrides: one loader for every kind of preset.

The paper's configurations are presets (``presets/<kind>/*.yaml``), not code paths. Policies, training
settings and experiments load the same way: a preset (or a YAML file) may name a ``base`` preset and change a
few keys, and ``key=value`` overrides from the command line are merged last through OmegaConf, which also
type-checks them against the kind's dataclass.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Optional

from omegaconf import OmegaConf

from .nn.blocks import BlockConfig
from .user_files import describe_config_error, merge_located, non_finite, read_yaml

PRESET_DIR = resources.files("mamba_policy") / "presets"


@dataclass
class PolicyConfig:
    """Everything needed to rebuild a policy; stored in each checkpoint's config.json."""

    name: str = "mamba_policy"
    description: str = ""
    type: str = "diffusion"  # the policy family (mamba_policy.policies.FAMILIES); absent in older checkpoints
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
    timestep_spacing: str = "leading"  # DDIM: "leading" (1 step at t = 0, the reference's) or "trailing" (t = 99)
    sampler: str = "ddim"  # "lcm": a consistency-distilled policy, sampled as diffusers' LCMScheduler
    lcm_grid_steps: int = 10  # lcm: the distillation grid (LCMScheduler's original_inference_steps)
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
        """A config of the family ``data`` names (its ``type``), checked against that family's dataclass."""
        merged = OmegaConf.merge(OmegaConf.structured(cls.schema_for(data)), OmegaConf.create(data))
        return OmegaConf.to_object(merged)

    @staticmethod
    def schema_for(node: Any) -> type:
        """The config dataclass of the family a preset or config.json names in ``type`` (diffusion when
        absent), looked up in the policy registry by name, as the other preset kinds' schemas are."""
        family = node.get("type", "diffusion") if hasattr(node, "get") else "diffusion"
        if family == "diffusion":
            return PolicyConfig
        return importlib.import_module("mamba_policy.policies").config_class(str(family))


@dataclass(frozen=True)
class PresetKind:
    """Where a kind's presets live, the dataclass they fill and how its errors name them."""

    folder: str
    what: str  # how messages name one
    schema: str  # "module:Class", imported on first use (the schemas' modules import this one)
    unknown: str  # format fields: name, names
    invalid: str  # format fields: source, err
    bad_override: str  # format field: bad
    named: bool = False  # a preset loaded by name gets that name in its ``name`` field unless it sets one
    key_prefix: str = ""  # how the command line spells its keys in errors (``train.lr``)


PRESET_KINDS: dict[str, PresetKind] = {
    "policy": PresetKind("policy", "policy preset", "mamba_policy.config:PolicyConfig",
                         "unknown policy preset {name!r}; available: {names}",
                         "invalid policy configuration: {err}",
                         "overrides must look like key=value, got {bad}", named=True, key_prefix="policy."),
    "train": PresetKind("train", "train preset", "mamba_policy.train.config:TrainConfig",
                        "unknown train preset {name!r}; available: {names}",
                        "invalid training configuration: {err}",
                        "overrides must look like key=value, got {bad}", key_prefix="train."),
    "experiment": PresetKind("experiments", "experiment", "mamba_policy.sweep.experiment:Experiment",
                             "unknown experiment {name!r}; presets: {names} (or pass a YAML file)",
                             "invalid experiment {source}: {err}",
                             "--set takes key=value (e.g. seeds=[0], final_eval_episodes=20), got {bad}"),
    "cluster": PresetKind("clusters", "cluster profile", "mamba_policy.sweep.cluster:ClusterProfile",
                          "unknown cluster profile {name!r}; profiles: {names} (or pass a YAML file)",
                          "invalid cluster profile {source}: {err}",
                          "overrides must look like key=value, got {bad}", named=True),
}


def _kind(kind: str) -> PresetKind:
    if kind not in PRESET_KINDS:
        raise ValueError(f"unknown preset kind {kind!r}; kinds: {', '.join(PRESET_KINDS)}")
    return PRESET_KINDS[kind]


def _schema(kind: str) -> type:
    module, name = _kind(kind).schema.split(":")
    return getattr(importlib.import_module(module), name)


def list_presets(kind: str = "policy") -> list[str]:
    folder = PRESET_DIR / _kind(kind).folder
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def _is_file_source(kind: str, source: str | os.PathLike) -> bool:
    if isinstance(source, os.PathLike) or str(source).endswith((".yaml", ".yml")):
        return True
    return not (PRESET_DIR / _kind(kind).folder / f"{source}.yaml").is_file() and Path(source).is_file()


def _preset_node(kind: str, source: str | os.PathLike, seen: tuple[str, ...] = ()):
    """The YAML mapping of a preset or file with its ``base`` chain merged under it (nearest last)."""
    k = _kind(kind)
    what = k.what
    if _is_file_source(kind, source):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"no {what} file {path}")
        key, here = str(path.resolve()), path.parent
    else:
        path = PRESET_DIR / k.folder / f"{source}.yaml"
        if not path.is_file():
            raise ValueError(k.unknown.format(name=str(source), names=", ".join(list_presets(kind))))
        key, here = str(source), None
    if key in seen:
        raise ValueError(f"{kind} preset {str(source)!r} inherits from itself ({' -> '.join(seen + (key,))})")
    data = read_yaml(path, what)  # alias, nesting and repeated-key limits; errors name the file and line
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"{what} {source} must be a YAML mapping")
    try:
        node = OmegaConf.create(data)
    except Exception as err:  # a value OmegaConf cannot hold (a date): name the file
        raise ValueError(f"{what} {path}: {' '.join(str(err).split())}") from None
    base = node.pop("base", None)
    if base is None:
        return node
    # a base written as a file path is relative to the file that names it
    if here is not None and str(base).endswith((".yaml", ".yml")) and not Path(base).is_absolute():
        base = here / base
    return OmegaConf.merge(_preset_node(kind, base, seen + (key,)), node)


def apply_overrides(config: Any, overrides: list[str] | tuple[str, ...], kind: str, source: str = "") -> Any:
    """``key=value`` overrides merged onto a loaded configuration (type-checked against its dataclass)."""
    k = _kind(kind)
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise ValueError(k.bad_override.format(bad=bad))
    if not overrides:
        return config
    dotlist = None
    try:
        dotlist = OmegaConf.from_dotlist(list(overrides))
        merged = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(config), dotlist))
    except Exception as err:  # omegaconf raises its own error types; name the key and what it must be
        raise ValueError(k.invalid.format(source=source, err=_described(
            k, err, type(config), dotlist, "override " + _override_of(err, overrides)))) from None
    _check_finite(k, merged, source, overrides)
    return merged


def _override_of(err: Exception | str, overrides) -> str:
    """The ``key=value`` override an OmegaConf error (or a key) is about (or all of them when none matches)."""
    key = err if isinstance(err, str) else str(getattr(err, "full_key", "") or "")
    for o in overrides:
        name = o.split("=", 1)[0].strip()
        if key and (name == key or key.startswith(name + ".") or key.startswith(name + "[")):
            return o
    return ", ".join(overrides)


def _described(k: PresetKind, err: Exception, schema: type, data: Any, where: str) -> str:
    """``where: key must be ...``; the kind's message adds the source when it names it itself."""
    detail = describe_config_error(err, schema, data, prefix=k.key_prefix)
    return detail if "{source}" in k.invalid else f"{where}: {detail}"


def _check_finite(k: PresetKind, config: Any, source: str, overrides=None) -> None:
    """NaN and infinity are never a setting: a learning rate of inf trains to NaN weights."""
    found = non_finite(config)
    if found is not None:
        key, value = found
        where = source if overrides is None else "override " + _override_of(key, overrides)
        detail = f"{k.key_prefix}{key} must be a finite number, got {value}"
        raise ValueError(k.invalid.format(source=source, err=detail if "{source}" in k.invalid
                                          else f"{where}: {detail}"))


def load_preset(kind: str, name_or_path: str | os.PathLike, overrides: list[str] | tuple[str, ...] = ()) -> Any:
    """A preset of ``kind`` (policy, train, experiment, cluster) by name or YAML path, its ``base`` chain, then
    ``key=value`` overrides; returns the kind's dataclass."""
    k = _kind(kind)
    schema = _schema(kind)
    node = _preset_node(kind, name_or_path)
    if k.named and not _is_file_source(kind, name_or_path):
        node.setdefault("name", str(name_or_path))
    pick = getattr(schema, "schema_for", None)  # a kind whose presets choose their own dataclass
    if pick is not None:
        schema = pick(node)
    prepare = getattr(schema, "prepare_preset", None)
    if prepare is not None:
        node = prepare(node)
    try:
        config = OmegaConf.to_object(merge_located(schema, node))
    except Exception as err:
        raise ValueError(k.invalid.format(source=name_or_path, err=_described(
            k, err, schema, node, str(name_or_path)))) from None
    _check_finite(k, config, str(name_or_path))
    return apply_overrides(config, overrides, kind, str(name_or_path))


def load_policy_config(preset: str | Path, overrides: list[str] | tuple[str, ...] = (),
                       task: str | None = None) -> PolicyConfig:
    """A preset name (or a YAML file path), then ``key=value`` overrides, then the task's shapes."""
    config: PolicyConfig = load_preset("policy", preset, overrides)
    if type(config) is not PolicyConfig.schema_for({"type": config.type}):  # an override changed the family
        config = PolicyConfig.from_dict(config.to_dict())
    if task is not None:
        from .tasks import get_task

        spec = get_task(task)
        config.task, config.state_dim, config.action_dim = spec.task_id, spec.state_dim, spec.action_dim
    return config
