"""The study statistics against hand-computed values: IQM, Holm, stratified bootstrap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stigmarl.analysis.stats import (
    STATISTICS,
    holm,
    iqm,
    stratified_bootstrap_ci,
    stratified_diff_ci,
)
from stigmarl.analysis.study import comparison_rows, cost_fit, summary_rows


def test_iqm_hand_values() -> None:
    assert iqm([8, 1, 7, 2, 6, 3, 5, 4]) == 4.5  # middle four of 1..8: 3, 4, 5, 6
    assert iqm([1, 2, 3, 4, 100]) == 3.0  # floor(0.25 * 5) = 1 cut each side: 2, 3, 4
    assert iqm([1, 2, 3]) == 2.0  # nothing cut: the mean
    assert math.isnan(iqm([]))


def test_holm_known_vector() -> None:
    # sorted 0.005, 0.01, 0.03, 0.04 -> 4 x 0.005 = 0.02, 3 x 0.01 = 0.03, 2 x 0.03 = 0.06,
    # max(0.06, 1 x 0.04) = 0.06
    got = holm([0.01, 0.04, 0.03, 0.005])
    assert got == pytest.approx([0.03, 0.06, 0.06, 0.02], abs=1e-15)
    nan_kept = holm([0.2, float("nan"), 0.9])  # m = 2: 0.4, max(0.4, 0.9) = 0.9
    assert nan_kept[0] == pytest.approx(0.4) and nan_kept[2] == pytest.approx(0.9)
    assert math.isnan(nan_kept[1])
    assert holm([0.6, 0.7]) == [1.0, 1.0]  # capped at 1


def test_stratified_bootstrap_resamples_within_strata() -> None:
    # each stratum constant: every stratified resample has mean (1 + 1 + 3 + 3) / 4 = 2
    assert stratified_bootstrap_ci([1, 1, 3, 3], [0, 0, 1, 1], "mean") == (2.0, 2.0)
    # an unstratified resample of the same values would vary
    assert stratified_bootstrap_ci([1, 1, 3, 3], [0, 0, 0, 0], "mean") != (2.0, 2.0)


def test_stratified_bootstrap_matches_the_documented_draws() -> None:
    values = np.array([0.0, 10.0, 1.0, 5.0, 7.0])
    strata = ["b", "a", "b", "a", "a"]
    rng = np.random.default_rng(7)
    a, b = values[[1, 3, 4]], values[[0, 2]]  # strata in sorted order: "a" then "b"
    pooled = np.concatenate(
        [a[rng.integers(0, 3, size=(50, 3))], b[rng.integers(0, 2, size=(50, 2))]], axis=1
    )
    want = np.percentile(pooled.mean(axis=1), [2.5, 97.5])
    got = stratified_bootstrap_ci(values, strata, "mean", seed=7, n_resamples=50)
    assert got == (float(want[0]), float(want[1]))
    assert got == stratified_bootstrap_ci(values, strata, "mean", seed=7, n_resamples=50)
    assert got != stratified_bootstrap_ci(values, strata, "mean", seed=8, n_resamples=50)


def test_stratified_bootstrap_statistics_and_degenerate_input() -> None:
    lo, hi = stratified_bootstrap_ci([1, 2, 3, 4, 5, 6, 7, 8], [0] * 4 + [1] * 4, "iqm")
    assert 1.0 <= lo <= 4.5 <= hi <= 8.0
    assert stratified_bootstrap_ci([5, 5], [0, 1], "std") == (0.0, 0.0)
    assert all(math.isnan(v) for v in stratified_bootstrap_ci([5], [0], "std"))
    assert all(math.isnan(v) for v in stratified_bootstrap_ci([], [], "mean"))


def test_stratified_diff_ci() -> None:
    # constant within strata: every resample difference is 2 - 0.5 = 1.5
    assert stratified_diff_ci([1, 1, 3, 3], [0, 0, 1, 1], [0, 1], [0, 1]) == (1.5, 1.5)
    lo, hi = stratified_diff_ci([0, 4, 1, 5], [0, 0, 1, 1], [0, 0, 0, 0], [0, 0, 1, 1], seed=3)
    assert lo < 2.5 < hi
    assert all(math.isnan(v) for v in stratified_diff_ci([], [], [1], [0]))


def test_cost_fit_recovers_a_power_law() -> None:
    work = [10.0, 100.0, 1000.0]
    exponent, prefactor = cost_fit(work, [3.0 * w**1.5 for w in work])
    assert exponent == pytest.approx(1.5) and prefactor == pytest.approx(3.0)
    assert all(math.isnan(v) for v in cost_fit([5.0, 5.0], [1.0, 2.0]))


def test_iqm_cuts_a_quarter_of_four_values() -> None:
    assert iqm([10, 1, 3, 2]) == 2.5  # floor(0.25 * 4) = 1 cut each side: 2, 3 (not the mean 4)


def test_summary_statistics_of_resample_rows_by_hand() -> None:
    x = np.array([[1.0, 2.0, 3.0, 10.0], [4.0, 4.0, 4.0, 8.0]])
    np.testing.assert_allclose(STATISTICS["mean"](x), [4.0, 5.0])
    # squared deviations 9 + 4 + 1 + 36 = 50 and 1 + 1 + 1 + 9 = 12, over n - 1 = 3
    np.testing.assert_allclose(STATISTICS["std"](x), [math.sqrt(50 / 3), 2.0])
    np.testing.assert_allclose(STATISTICS["iqm"](x), [2.5, 4.0])  # middle two of each row


def test_stratified_diff_ci_matches_the_documented_draws() -> None:
    a, strata_a = np.array([0.0, 10.0, 1.0, 6.0]), ["x", "y", "x", "y"]
    b, strata_b = np.array([5.0, 7.0, 2.0]), [0, 0, 0]
    rng = np.random.default_rng(4)
    ax, ay = a[[0, 2]], a[[1, 3]]  # a first, strata in sorted order, then b
    ra = np.concatenate(
        [ax[rng.integers(0, 2, size=(60, 2))], ay[rng.integers(0, 2, size=(60, 2))]], axis=1
    )
    rb = b[rng.integers(0, 3, size=(60, 3))]
    want = np.percentile(ra.mean(axis=1) - rb.mean(axis=1), [2.5, 97.5])
    got = stratified_diff_ci(a, strata_a, b, strata_b, seed=4, n_resamples=60)
    assert got == pytest.approx(tuple(want), rel=1e-12)  # (up to the order of summation)


def _study_records(study) -> list[dict]:  # noqa: ANN001
    """Two runs per map: random constant on each map, frontier varying (one value 0)."""
    values = {
        ("random", "coverage_pct"): ((10.0, 10.0), (30.0, 30.0)),
        ("frontier", "coverage_pct"): ((0.0, 4.0), (40.0, 44.0)),
        ("random", "victims_pct"): ((50.0, 50.0), (50.0, 50.0)),
        ("frontier", "victims_pct"): ((60.0, 70.0), (80.0, 90.0)),
    }
    (cond,) = study.conditions
    return [
        {
            "condition": cond.id,
            "method": method,
            "map_index": k,
            "coverage_pct": values[method, "coverage_pct"][k][s],
            "victims_pct": values[method, "victims_pct"][k][s],
        }
        for method in study.methods
        for k in (0, 1)
        for s in (0, 1)
    ]


@pytest.fixture(scope="module")
def small_study():
    from stigmarl.experiments.study import parse_study

    return parse_study(
        {
            "preset": "smoke",
            "methods": ["random", "frontier"],
            "reference": "random",
            "seeds": 2,
            "maps": 2,
            "metrics": ["coverage_pct", "victims_pct"],
        }
    )


def test_study_summary_rows_by_hand(small_study) -> None:
    rows = {
        (r["method"], r["metric"]): r
        for r in summary_rows(small_study, _study_records(small_study))
    }
    ref = rows["random", "coverage_pct"]
    assert (ref["n"], ref["mean"], ref["iqm"]) == (4, 20.0, 20.0)
    assert ref["std"] == pytest.approx(math.sqrt(400 / 3))  # deviations -10, -10, 10, 10
    # the maps are the strata and each map's runs are equal: every resample's mean is 20
    assert (ref["mean_ci_low"], ref["mean_ci_high"]) == (20.0, 20.0)
    other = rows["frontier", "coverage_pct"]
    assert (other["n"], other["mean"]) == (4, 22.0)  # a run's value 0 still counts
    # stratified: a resample takes 2 of {0, 4} and 2 of {40, 44}, so its mean is in [20, 24]
    assert 20.0 <= other["mean_ci_low"] < other["mean_ci_high"] <= 24.0


def test_study_comparison_rows_by_hand(small_study) -> None:
    rows = comparison_rows(small_study, _study_records(small_study))
    assert [(r["method"], r["metric"]) for r in rows] == [
        ("frontier", "coverage_pct"),
        ("frontier", "victims_pct"),
    ]
    cov = rows[0]
    # frontier - random: means 22 - 20; sample variances 1616 / 3 and 400 / 3, n = 4 each
    se2 = (1616 / 3 + 400 / 3) / 4  # 168
    assert cov["mean_diff"] == 2.0
    assert cov["t"] == pytest.approx(2.0 / math.sqrt(se2))
    assert cov["df"] == pytest.approx(se2**2 / (((1616 / 12) ** 2 + (400 / 12) ** 2) / 3))
    assert cov["cohens_d"] == pytest.approx(2.0 / math.sqrt((1616 + 400) / 6))
    # random is constant per map, so the difference's resamples lie in [20, 24] - 20
    assert 0.0 <= cov["diff_ci_low"] < cov["diff_ci_high"] <= 4.0
    # Holm over both comparisons of the study
    p = [r["p"] for r in rows]
    assert rows[1]["p"] < p[0]
    assert rows[1]["p_holm"] == pytest.approx(min(1.0, 2 * rows[1]["p"]))
    assert cov["p_holm"] == pytest.approx(max(rows[1]["p_holm"], min(1.0, p[0])))
