"""table.csv (one row per task × method) and cells.csv (one row per seed): rates as fractions, blanks where a
figure does not exist, floats rounded to 6 places."""

from __future__ import annotations

import csv
import io
from typing import Any

from .load import KS
from .stats import Sweep


def table_csv(s: Sweep) -> str:
    header = ["task", "method", "label", "seeds", "n_seeds"]
    for k in KS:
        header += [f"{k}_mean", f"{k}_std"]
    header += ["final_mean", "final_std", "final_pooled_successes", "final_pooled_episodes",
               "final_pooled_ci95_lo", "final_pooled_ci95_hi", *[f"gap_{k}" for k in KS]]
    rows = []
    for t, m, g in s.present:
        r: list[Any] = [t, m, g.label, " ".join(map(str, g.seeds)), g.n]
        for k in KS:
            r += [g.sr_mean[k], g.sr_std[k]]
        p = g.pooled or {}
        r += [g.final_mean, g.final_std, p.get("successes"), p.get("episodes"),
              *(p.get("ci95") or [None, None]), *[g.gap[k] for k in KS]]
        rows.append(r)
    return _csv_text(header, rows)


def cells_csv(s: Sweep) -> str:
    header = ["task", "method", "label", "seed", "steps", "epochs", "train_seconds", "evaluations", *KS,
              "final_success_rate", "final_successes", "final_episodes", "final_ci95_lo", "final_ci95_hi"]
    rows = []
    for c in sorted(s.cells, key=lambda c: (s.tasks.index(c.task), s.methods.index(c.method), c.seed)):
        f = c.final or {}
        rows.append([c.task, c.method, c.label, c.seed, c.steps, c.epochs, c.train_seconds, len(c.history),
                     *[c.sr[k] for k in KS], f.get("success_rate"), f.get("successes"), f.get("episodes"),
                     *(f.get("ci95") or [None, None])])
    return _csv_text(header, rows)


def _csv_text(header: list[str], rows: list[list[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if v is None else (round(v, 6) if isinstance(v, float) else v) for v in r])
    return buf.getvalue()
