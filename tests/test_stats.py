"""The shared statistics: Wilson intervals, mean ± population std, nearest-rank p95, ratios."""

import math
import subprocess
import sys

import pytest

from mamba_policy.stats import mean_std, p95, ratio, wilson_interval


def test_wilson_interval_has_its_closed_forms_at_none_and_all_successes():
    z2 = 1.96**2
    assert wilson_interval(0, 10) == (0.0, pytest.approx(z2 / (10 + z2)))
    assert wilson_interval(10, 10) == (pytest.approx(10 / (10 + z2)), 1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)  # no episodes: nothing is known


def test_wilson_interval_is_symmetric_holds_the_rate_and_narrows_with_more_episodes():
    lo, hi = wilson_interval(30, 100)
    lo_f, hi_f = wilson_interval(70, 100)  # the failures' interval mirrors the successes'
    assert (lo, hi) == (pytest.approx(1 - hi_f), pytest.approx(1 - lo_f))
    assert lo < 0.3 < hi
    lo_big, hi_big = wilson_interval(300, 1000)
    assert lo < lo_big < 0.3 < hi_big < hi


def test_mean_std_is_the_population_std_the_paper_reports():
    mean, std = mean_std([0.45, 0.60, 0.55])  # the paper's example: 53.3 ± 6.2
    assert mean == pytest.approx(1.6 / 3)
    assert std == pytest.approx(math.sqrt(sum((v - 1.6 / 3) ** 2 for v in (0.45, 0.60, 0.55)) / 3))
    assert f"{100 * mean:.1f} ± {100 * std:.1f}" == "53.3 ± 6.2"
    assert mean_std(x for x in (1.0, 3.0)) == (2.0, 1.0)  # any iterable, ddof 0


def test_p95_is_a_measured_value_by_nearest_rank():
    assert p95(range(20, 0, -1)) == 19  # rank round(0.95 * 19) = 18 of 0..19, whatever the input order
    assert p95([1, 2, 3, 4, 5]) == 5 and p95([7.5]) == 7.5
    assert p95([1.0, 2.0, 100.0]) == 100.0  # never interpolated between two values


def test_ratio_is_none_over_zero():
    assert ratio(3.0, 2.0) == 1.5 and ratio(1.0, 0) is None and ratio(0.0, 4.0) == 0.0


def test_stats_is_a_leaf_and_evaluate_uses_the_same_interval():
    code = ("import sys, mamba_policy.stats as s\n"
            "print(sorted(m for m in sys.modules if m.startswith('mamba_policy')), 'torch' in sys.modules)\n"
            "import mamba_policy.evaluate as e\n"
            "print(e.wilson_interval is s.wilson_interval)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "['mamba_policy', 'mamba_policy.stats'] False"
    assert out[1] == "True"
