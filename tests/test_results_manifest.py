"""The run files under results/ are the ones results/MANIFEST.json lists, and the tables of docs/results.md
that come from them say what those files say.

The report tables are rebuilt here with `mamba-policy report`'s own code from each experiment's archived
cells, the horizon table with benchmarks/horizon_figure.py's, and every doc table must equal a rebuilt one
on the doc's columns; the hand-written time-budget table is compared number by number with its cells.
"""

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
DOC = ROOT / "docs" / "results.md"


def load_script(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module
    spec.loader.exec_module(module)
    return module


manifest_script = load_script(ROOT / "scripts" / "results_manifest.py")


def md_tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """Every markdown table of ``text``: (header, rows), cells stripped."""
    tables, block = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            block.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif block:
            if len(block) >= 2 and set("".join(block[1])) <= set("-: "):
                tables.append((block[0], block[2:]))
            block = []
    return tables


def doc_sections() -> dict[str, str]:
    """docs/results.md's ``## `` sections by title."""
    parts = re.split(r"^## (.+)$", DOC.read_text(), flags=re.M)
    return dict(zip(parts[1::2], parts[2::2]))


def project(table, columns):
    header, rows = table
    idx = [header.index(c) for c in columns]
    return [[r[i] for i in idx] for r in rows]


def assert_matches_one(doc_table, rebuilt, where):
    """The doc's table equals one rebuilt table on the doc's columns (same rows, same order)."""
    header, rows = doc_table
    candidates = [t for t in rebuilt if set(header) <= set(t[0])]
    assert candidates, f"{where}: no rebuilt table has the columns {header}"
    projected = [project(t, header) for t in candidates]
    assert rows in projected, (f"{where}: the table with columns {header} differs from every rebuilt one; "
                               f"first row in the doc {rows[0]}, rebuilt first rows {[p[0] for p in projected]}")


# ---------------------------------------------------------------------------------------------- the files


def test_manifest_lists_every_results_file_with_its_size_and_hash():
    written = json.loads((RESULTS / "MANIFEST.json").read_text())
    assert manifest_script.differences(written, manifest_script.build()) == []
    assert len(written["files"]) > 100  # the four experiments' cells, tables and plots
    for f in written["files"]:
        exp = written["experiments"][f["path"].split("/")[0]]
        assert f["made_by"] in exp["commands"], f  # each file names the command that wrote it


def test_manifest_check_notices_a_changed_missing_or_extra_file(tmp_path):
    exp = tmp_path / "main_table-cpu"
    (exp / "cells").mkdir(parents=True)
    (exp / "report.md").write_text("# a report\n")
    (exp / "cells" / "sweep.json").write_text("{}")
    written = manifest_script.build(tmp_path)
    assert manifest_script.differences(written, manifest_script.build(tmp_path)) == []
    (exp / "report.md").write_text("# a report, edited by hand\n")
    (exp / "table.csv").write_text("task\n")
    (exp / "cells" / "sweep.json").unlink()
    diff = "\n".join(manifest_script.differences(written, manifest_script.build(tmp_path)))
    assert "main_table-cpu/report.md: bytes" in diff and "main_table-cpu/report.md: sha256" in diff
    assert "main_table-cpu/table.csv: present but not listed" in diff
    assert "main_table-cpu/cells/sweep.json: listed but missing" in diff
    (tmp_path / "unknown").mkdir()
    (tmp_path / "unknown" / "x.json").write_text("{}")
    with pytest.raises(ValueError, match="no known experiment folder"):
        manifest_script.build(tmp_path)


def test_docs_hold_only_what_readers_read():
    kept = {".md", ".png", ".jpg", ".jpeg", ".svg", ".gif"}
    stray = [p.relative_to(ROOT) for p in (ROOT / "docs").rglob("*") if p.is_file() and p.suffix not in kept]
    assert stray == [], f"run files belong under results/: {stray}"


def test_every_link_into_results_resolves():
    seen = 0
    for md in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)[^)]*\)", md.read_text()):
            path = (md.parent / target).resolve()
            if RESULTS in path.parents or path == RESULTS:
                seen += 1
                assert path.exists(), f"{md.relative_to(ROOT)} links to {target}, which does not exist"
    assert seen >= 10  # docs/results.md's figures and cell folders


def test_the_docs_commands_that_write_results_are_the_manifests():
    commands = {c for e in manifest_script.EXPERIMENTS.values() for c in e["commands"].values()}
    quoted = [line.strip() for line in DOC.read_text().splitlines() if re.search(r"--out results/", line)]
    assert quoted, "docs/results.md quotes no command that writes into results/"
    for line in quoted:
        assert line in commands, f"docs/results.md runs `{line}`, which results/MANIFEST.json does not record"


# --------------------------------------------------------------------------------------------- the numbers


@pytest.fixture(scope="module")
def rebuilt(tmp_path_factory):
    """Each experiment's report.md as `mamba-policy report` writes it from the archived cells now (its plots
    skipped where the module that writes the report draws them by name: they carry no quoted numbers)."""
    from mamba_policy.report import make_report

    module = sys.modules[make_report.__module__]
    saved = {name: getattr(module, name) for name in ("draw_curves", "draw_bars") if hasattr(module, name)}
    for name in saved:
        setattr(module, name, lambda *a, **k: None)
    try:
        out = {}
        for exp in ("main_table-cpu", "equal_compute", "horizon-cpu", "main_table_cpu"):
            dest = tmp_path_factory.mktemp(exp)
            make_report(RESULTS / exp / "cells", dest)
            out[exp] = md_tables((dest / "report.md").read_text())
        return out
    finally:
        for name, fn in saved.items():
            setattr(module, name, fn)


def test_equal_width_tables_are_the_reports(rebuilt):
    tables = md_tables(doc_sections()["Equal widths at a 400-step budget"])
    assert len(tables) >= 5  # the paper's metric, SR_K of both tasks, the honest metric, the cells
    for t in tables:
        assert_matches_one(t, rebuilt["main_table-cpu"], "equal widths")


def test_equal_compute_view_tables_are_the_reports(rebuilt):
    section = doc_sections()["Paper sizes at equal compute"]
    views = [t for t in md_tables(section) if "final pooled [95% CI]" in t[0]]
    assert len(views) == 2  # equal compute, equal steps
    for t in views:
        assert_matches_one(t, rebuilt["equal_compute"], "equal compute")


def test_main_table_at_cpu_scale_tables_are_the_reports(rebuilt):
    section = doc_sections()["Main table at CPU scale"]
    report = [t for t in md_tables(section) if t[0][:2] in (["Method", "Hammer"], ["Task", "Method"])]
    assert len(report) == 2  # the paper's metric and the honest metric
    for t in report:
        assert_matches_one(t, rebuilt["main_table_cpu"], "main table at CPU scale")
    # the hand-made table beside the paper quotes the same pooled finals
    (header, rows), = [t for t in md_tables(section) if "here: final, pooled" in t[0]]
    honest = [t for t in report if t[0][0] == "Task"][0]
    pooled = {(r[0].split("/")[-1], r[1]): r[4] for r in honest[1] if r[1].startswith("Mamba Policy (")}
    for r in rows:
        final = r[header.index("here: final, pooled")].replace("**", "")
        if final:
            assert pooled[(r[0], "Mamba Policy (47.9 M)")] == final, r


def test_time_budget_table_is_its_cells():
    from mamba_policy.report import load_sweep

    _, cells, _ = load_sweep(RESULTS / "equal_compute_minutes" / "cells")
    by = {(c.task.split("/")[-1], c.label, c.seed): c for c in cells}
    section = doc_sections()["Paper sizes at equal compute"]
    (header, rows), = [t for t in md_tables(section) if "s / step" in t[0]]
    assert len(rows) == len(cells)
    col = {name: header.index(name) for name in header}
    for r in rows:
        c = by[r[col["Task"]], r[col["Method"]], int(r[col["seed"]])]
        assert int(r[col["steps"]]) == c.steps
        assert float(r[col["s / step"]]) == pytest.approx(c.cpu_per_step, abs=0.005)
        assert r[col["evaluations (10 episodes each)"]] == ", ".join(
            f"{100 * h['success_rate']:.0f}" for h in c.history) + " %"
        assert float(r[col["SR_5"]]) == pytest.approx(100 * c.sr["SR_5"], abs=0.05)
        k, n, lo, hi = re.fullmatch(r"(\d+)/(\d+) \[([\d.]+), ([\d.]+)\]", r[col["final [95% CI]"]]).groups()
        f = c.final
        assert (int(k), int(n)) == (f["successes"], f["episodes"])
        assert [float(lo), float(hi)] == pytest.approx([100 * x for x in f["ci95"]], abs=0.05)


def test_horizon_table_is_the_cells_and_the_measured_memory(rebuilt):
    fig = load_script(ROOT / "benchmarks" / "horizon_figure.py")
    exp = RESULTS / "horizon-cpu"
    table = fig.success_by_horizon(fig.finished_cells(exp / "cells"))
    rows = json.loads((exp / "horizon.json").read_text())["rows"]
    memory = {p: {int(t): r["memory"] for t, r in by_t.items()} for p, by_t in rows.items()}
    wide = {p: {int(t): r["memory_preset_widths"] for t, r in by_t.items()} for p, by_t in rows.items()}
    lines = fig.table_lines(table, memory, wide)
    regenerated = md_tables("\n".join(lines))
    written = md_tables((exp / "horizon.md").read_text())
    doc = [t for t in md_tables(doc_sections()["The horizon"]) if "T" in t[0]]
    assert len(doc) == 1 and len(doc[0][1]) == 6  # two policies × T = 4, 8, 16
    assert doc == written == regenerated
    assert len(rows) == 2 and all(len(by_t) == 3 for by_t in rows.values())
