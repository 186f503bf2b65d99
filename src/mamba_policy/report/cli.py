"""The `mamba-policy report` command."""

from __future__ import annotations

import argparse

from .load import archive_cells
from .make import make_report


def _run(args: argparse.Namespace) -> int:
    if args.archive:
        kept = archive_cells(args.sweep_dir, args.archive)
        print(f"copied {len(kept)} small files of the finished cells into {args.archive}")
    res = make_report(args.sweep_dir, args.out)
    for key in ("markdown", "table_csv", "cells_csv"):
        print(f"wrote {res[key]}")
    for p in res["plots"]:
        print(f"wrote {p}")
    if res["unfinished"]:
        print(f"{len(res['unfinished'])} cell(s) unfinished; rerun the sweep to complete them")
    return 0


def add_cli(sub) -> None:
    p = sub.add_parser(
        "report", help="tables and plots of a sweep: the paper's SR_K and the final checkpoint's success",
        description="Read a sweep folder and write report.md, table.csv, cells.csv, training_curves.png and "
        "bars.png: SR_1/SR_3/SR_5 per task and method (mean ± population std over seeds, the paper's tables), "
        "the final EMA checkpoint's success with Wilson 95% intervals, and the gap between them.",
    )
    p.add_argument("sweep_dir", help="the folder `mamba-policy sweep` wrote")
    p.add_argument("--out", help="output folder (default SWEEP_DIR/report)")
    p.add_argument("--archive", metavar="DIR",
                   help="also copy the finished cells' small files (no checkpoints) and sweep.json into DIR, "
                   "a folder to commit from which `report DIR` rebuilds the same tables")
    p.set_defaults(func=_run)
