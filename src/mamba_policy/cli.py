"""The `mamba-policy` command. Each subcommand lives in the module that does the job.

A module joins the CLI by defining ``add_cli(subparsers)``, which registers its parser and sets
``func`` to a callable taking the parsed namespace and returning an exit code. Modules are imported
lazily only as far as needed to build the parsers, so `--help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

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
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except Exception as err:  # noqa: BLE001 - only bad input is turned into a message, see _is_bad_input
        if not _is_bad_input(err):
            raise
        print(f"mamba-policy {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return 2


def _is_bad_input(err: Exception) -> bool:
    """Errors that mean the user's input (arguments, files, overrides) is wrong, not a bug: they get one
    line and exit code 2; anything else keeps its traceback."""
    if isinstance(err, (ValueError, OSError)):
        return True
    return type(err).__module__.startswith("omegaconf")  # a bad override (unknown key, wrong type)


def _one_line(err: Exception) -> str:
    text = " ".join(str(err).split())
    if isinstance(err, OSError) and err.filename and str(err.filename) not in text:
        text = f"{err.filename}: {text}"
    return text or type(err).__name__


if __name__ == "__main__":
    sys.exit(main())
