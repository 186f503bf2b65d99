"""The policy registry: every policy family, and the only place that names their classes.

A checkpoint's config.json records its family in ``policy.type`` (checkpoints written before families
existed have none and load as ``diffusion``). Build a policy with :func:`make_policy` and load one with
:func:`load_policy`; both pick the class from the config, so training, distillation, evaluation, serving
and export work for every family without naming one.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..config import PolicyConfig
    from .base import Policy

# family name -> "module:Class" (imported on first use, so loading one family never imports another)
FAMILIES: dict[str, str] = {
    "diffusion": "mamba_policy.policies.diffusion:DiffusionPolicy",
    "flow": "mamba_policy.policies.flow:FlowPolicy",
}


def policy_class(family: str) -> type["Policy"]:
    """The class of policy family ``family``, or a ValueError listing the families."""
    if family not in FAMILIES:
        raise ValueError(f"unknown policy type {family!r}; registered: {', '.join(FAMILIES)}")
    module, name = FAMILIES[family].split(":")
    return getattr(importlib.import_module(module), name)


def make_policy(config: "PolicyConfig", normalizer: Any = None, fast: bool = True) -> "Policy":
    """A new policy of ``config``'s family (``config.type``), untrained unless given a fitted normalizer."""
    return policy_class(getattr(config, "type", "diffusion"))(config, normalizer, fast=fast)


def load_policy(directory: str | os.PathLike, map_location: Any = "cpu", fast: bool = True) -> "Policy":
    """The policy saved in checkpoint folder ``directory``, of whichever family it records."""
    from .base import Policy

    return Policy.from_pretrained(directory, map_location=map_location, fast=fast)


def check_policy_config(config: "PolicyConfig") -> None:
    """Raise ValueError naming the setting when ``config`` cannot make a working policy of its family; run
    before any work (collecting, loading data), so a bad override is not found an hour later."""
    policy_class(getattr(config, "type", "diffusion")).check_config(config)


def config_class(family: str) -> type:
    """The config dataclass of ``family`` (its policy class's ``config_class``)."""
    return policy_class(family).config_class


__all__ = ["FAMILIES", "policy_class", "make_policy", "load_policy", "check_policy_config", "config_class"]
