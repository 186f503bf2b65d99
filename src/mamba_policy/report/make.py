"""make_report: a sweep folder in, report.md, table.csv, cells.csv and the two plots out (load → stats →
render → plots)."""

from __future__ import annotations

import os
from pathlib import Path

from ..fileio import atomic_write_text
from ..layout import SweepLayout
from .load import load_sweep
from .plots import draw_bars, draw_curves
from .render import render_markdown
from .stats import tabulate
from .tables import cells_csv, table_csv


def make_report(sweep_dir: str | os.PathLike, out: str | os.PathLike | None = None) -> dict:
    """Write report.md, table.csv, cells.csv and the two plots; returns their paths and the statistics."""
    exp, cells, unfinished = load_sweep(sweep_dir)
    root = Path(sweep_dir)
    out_dir = Path(out) if out else SweepLayout(root).report
    out_dir.mkdir(parents=True, exist_ok=True)
    if not cells:
        raise ValueError(f"no cell of {root} has finished yet ({len(unfinished)} unfinished); rerun the sweep")
    s = tabulate(exp, cells, unfinished)
    curves, bars = out_dir / "training_curves.png", out_dir / "bars.png"
    text = render_markdown(s, exp.get("name") or root.name, curves.name, bars.name)
    draw_curves(s.groups, s.stats, s.tasks, s.methods, s.labels, curves)
    draw_bars(s.groups, s.stats, s.tasks, s.methods, s.labels, s.metric, bars)
    atomic_write_text(out_dir / "report.md", text)
    atomic_write_text(out_dir / "table.csv", table_csv(s))
    atomic_write_text(out_dir / "cells.csv", cells_csv(s))
    return {"markdown": str(out_dir / "report.md"), "table_csv": str(out_dir / "table.csv"),
            "cells_csv": str(out_dir / "cells.csv"), "plots": [str(curves), str(bars)],
            "stats": s.stats, "unfinished": unfinished}
