"""The study statistics against hand-computed values: IQM, Holm, stratified bootstrap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stigmarl.analysis.stats import holm, iqm, stratified_bootstrap_ci, stratified_diff_ci
from stigmarl.analysis.study import cost_fit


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
