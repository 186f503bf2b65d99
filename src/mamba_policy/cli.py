"""The `mamba-policy` command. Each subcommand lives in the module that does the job.

A module joins the CLI by defining ``add_cli(subparsers)``, which registers its parser and sets
``func`` to a callable taking the parsed namespace and returning an exit code. Modules are imported
lazily only as far as needed to build the parsers, so `--help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .user_files import run_command

# Order is the order shown in --help.
COMMAND_MODULES = (
    "mamba_policy.info",
    "mamba_policy.collect",
    "mamba_policy.expert",
    "mamba_policy.show",
    "mamba_policy.viz.cli",
    "mamba_policy.real.cli",
    "mamba_policy.train",
    "mamba_policy.train.distill",
    "mamba_policy.evaluate",
    "mamba_policy.deploy.serve",
    "mamba_policy.export",
    "mamba_policy.quickstart",
    "mamba_policy.sweep", "mamba_policy.report",
    "mamba_policy.bench",
    "mamba_policy.doctor",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mamba-policy",
        description="3D diffusion policies (Mamba Policy, DP3) for robot manipulation: "
        "collect demonstrations, train, evaluate, benchmark.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name == name:  # this command is not written yet
                continue
            raise
        module.add_cli(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
