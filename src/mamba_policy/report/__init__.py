"""`mamba-policy report`: the tables and plots of a sweep, with the paper's metric beside the honest one.

The paper's metric is SR_K, the mean of the K best evaluation success rates seen during one training run,
averaged over seeds with the **population** std (docs/reference.md §7.2). It selects checkpoints with the same
episodes it reports on, so it is optimistic. The honest metric is the success rate of the final EMA
checkpoint on ``final_eval_episodes`` episodes that no training evaluation used, per seed with its Wilson 95%
interval, and its mean over seeds. The report shows both and their gap (SR_K − final, percentage points).

Reads a sweep folder (``sweep.json`` and the cells' ``cell_done.json``) and writes ``report.md``,
``table.csv`` (one row per task × method), ``cells.csv`` (one row per seed), ``training_curves.png`` and
``bars.png``. Rates in the CSV files are fractions; the Markdown shows percentages.

The pieces, in the order a report is made: :mod:`.load` (the sweep folder into cell results),
:mod:`.stats` (grouped by task × method, statistics over seeds), :mod:`.render` (report.md),
:mod:`.tables` (the CSV files), :mod:`.plots` (the figures), :mod:`.make` (all of it), :mod:`.cli`.
"""

from .cli import add_cli
from .load import KS, CellResult, archive_cells, load_sweep
from .make import make_report
from .render import budget_section, machine_name, machine_section, view_sections
from .stats import GroupStats, Sweep, group_stats, tabulate

__all__ = ["KS", "CellResult", "GroupStats", "Sweep", "add_cli", "archive_cells", "budget_section", "group_stats",
           "load_sweep", "machine_name", "machine_section", "make_report", "tabulate", "view_sections"]
