"""Tests of the analysis layer: statistics, tables, figures and the report."""

from __future__ import annotations

import base64
import csv
import math
import os
import re
import struct
import subprocess
import sys
import xml.etree.ElementTree as ET
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg

from stigmarl.analysis import stats
from stigmarl.analysis.figures import FIGURES, fig2_training_reward, write_figures
from stigmarl.analysis.report import METADATA_HEADING, write_report
from stigmarl.analysis.tables import (
    PAPER_TABLE4,
    PAPER_TABLE5,
    PAPER_WELCH,
    TABLE4_COLUMNS,
    TABLE5_COLUMNS,
    TABLE6_COLUMNS,
    WELCH_COLUMNS,
    build_tables,
    paper_table6,
    table4_rows,
    table5_rows,
    table6_rows,
    welch_rows,
    write_tables,
)
from stigmarl.evaluation import RECORD_COLUMNS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
ALL_METHODS = ("random", "frontier", "stigmergy", "rl_only", "hybrid", "no_gradient", "no_density")
LEARNED = ("hybrid", "rl_only", "no_gradient", "no_density")
# (coverage mean, coverage sd, victims mean, victims sd, mean first-victim step) per method
PROFILE = {
    "random": (80.0, 8.0, 70.0, 13.0, 10.0),
    "frontier": (86.0, 12.0, 78.0, 17.0, 3.0),
    "stigmergy": (86.0, 11.0, 78.0, 11.0, 3.0),
    "rl_only": (82.0, 10.0, 72.0, 14.0, 6.0),
    "hybrid": (98.0, 2.5, 93.0, 7.0, 3.0),
    "no_gradient": (82.0, 3.0, 72.0, 3.5, 5.0),
    "no_density": (99.0, 0.5, 94.0, 2.0, 3.0),
}


# ----------------------------------------------------------------------------- synthetic data


def _run(
    rng: np.random.Generator,
    method: str,
    seed: int,
    k: int,
    comm: str,
    dropout: float,
    max_steps: int,
) -> tuple[dict, np.ndarray]:
    cov_m, cov_s, vic_m, vic_s, fv = PROFILE[method]
    cov = float(np.clip(rng.normal(cov_m - 5 * dropout, cov_s), 1.0, 100.0))
    vic = float(5 * np.round(np.clip(rng.normal(vic_m, vic_s), 0, 100) / 5))
    found = vic > 0
    tau = max_steps / 6
    t = np.arange(1, max_steps + 1)
    curve = cov * (1 - np.exp(-t / tau)) / (1 - np.exp(-max_steps / tau))
    reached = np.nonzero(curve >= 90)[0]
    rec = {
        "method": method,
        "run_seed": seed,
        "map_index": k,
        "comm": comm,
        "dropout": float(dropout),
        "coverage_pct": cov,
        "victims_pct": vic,
        "first_victim_step": int(rng.integers(1, 2 * fv + 1)) if found else max_steps,
        "first_victim_found": bool(found),
        "steps_to_90_coverage": int(reached[0] + 1) if reached.size else max_steps,
        "collisions": int(rng.integers(0, 50)),
        "hazard_entries": int(rng.integers(0, 10)),
        "team_return": float(rng.normal(100, 20)),
    }
    assert tuple(rec) == RECORD_COLUMNS
    return rec, curve


def make_dataset(
    methods: tuple[str, ...] = ALL_METHODS,
    seeds: tuple[int, ...] = (0, 1),
    maps: int = 4,
    dropouts: tuple[float, ...] = (0.0, 0.5, 1.0),
    max_steps: int = 60,
    episodes: int = 250,
    seed: int = 7,
):
    """Records, curves and training logs shaped like the runner's (all methods × seeds × maps
    global, plus hybrid/rl_only local at ``dropouts``)."""
    rng = np.random.default_rng(seed)
    records, curves = [], []
    for method in methods:
        for s in seeds:
            for k in range(maps):
                rec, curve = _run(rng, method, s, k, "global", 0.0, max_steps)
                records.append(rec)
                curves.append(curve)
    for method in ("hybrid", "rl_only"):
        if method not in methods:
            continue
        for d in dropouts:
            for s in seeds:
                for k in range(maps):
                    rec, curve = _run(rng, method, s, k, "local", d, max_steps)
                    records.append(rec)
                    curves.append(curve)
    e = np.arange(episodes)
    train_logs = {}
    for method in methods:
        if method in LEARNED:
            top = 150.0 if method in ("hybrid", "no_density") else 90.0
            for s in seeds:
                train_logs[(method, s)] = top * (1 - np.exp(-e / 60)) + rng.normal(0, 10, episodes)
    meta = {
        "preset": "smoke",
        "versions": {"stigmarl": "0.1.0", "numpy": np.__version__},
        "seeds": list(seeds),
        "config_hash": "abc123",
        "wall_time_s": {"train": 12.5, "evaluate": 3.25},
        "machine": "test-host",
    }
    return records, np.array(curves), train_logs, meta


@pytest.fixture(scope="module")
def data():
    return make_dataset()


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory: pytest.TempPathFactory, data) -> tuple[Path, list[Path]]:
    out = tmp_path_factory.mktemp("report")
    return out, write_report(out, *data)


# ----------------------------------------------------------------------------- stats


A = [1.0, 2.0, 3.0, 4.0]
B = [2.0, 4.0, 6.0, 8.0, 10.0]


def _hand_moments(a: list[float]) -> tuple[float, float, int]:
    n = len(a)
    m = sum(a) / n
    v = sum((x - m) ** 2 for x in a) / (n - 1)
    return m, v, n


def test_welch_matches_textbook_formula() -> None:
    ma, va, na = _hand_moments(A)  # 2.5, 5/3, 4
    mb, vb, nb = _hand_moments(B)  # 6.0, 10.0, 5
    se2 = va / na + vb / nb
    t = (ma - mb) / math.sqrt(se2)
    df = se2**2 / ((va / na) ** 2 / (na - 1) + (vb / nb) ** 2 / (nb - 1))
    res = stats.welch(A, B)
    assert res["t"] == pytest.approx(t, rel=1e-12)
    assert res["df"] == pytest.approx(df, rel=1e-12)
    assert res["df"] != pytest.approx(na + nb - 2)  # Welch df, not Student's
    # p from the t distribution with df degrees of freedom (two-sided)
    from scipy.stats import t as t_dist

    assert res["p"] == pytest.approx(2 * t_dist.sf(abs(t), df), rel=1e-10)
    assert t == pytest.approx(-2.2514363231593695, rel=1e-12)
    assert all(type(v) is float for v in res.values())


def test_cohens_d_matches_textbook_formula() -> None:
    ma, va, na = _hand_moments(A)
    mb, vb, nb = _hand_moments(B)
    sp = math.sqrt(((na - 1) * va + (nb - 1) * vb) / (na + nb - 2))
    assert stats.cohens_d(A, B) == pytest.approx((ma - mb) / sp, rel=1e-12)
    assert stats.cohens_d(B, A) == pytest.approx((mb - ma) / sp, rel=1e-12)


def test_bootstrap_ci_contains_true_difference_and_is_reproducible() -> None:
    rng = np.random.default_rng(123)
    a = rng.normal(10.0, 2.0, 300)
    b = rng.normal(7.0, 3.0, 250)
    lo, hi = stats.bootstrap_ci(a, b, seed=5)
    assert lo < 3.0 < hi
    assert lo < np.mean(a) - np.mean(b) < hi
    assert hi - lo < 2.0  # a real interval, not the whole line
    assert stats.bootstrap_ci(a, b, seed=5) == (lo, hi)
    assert stats.bootstrap_ci(a, b, seed=6) != (lo, hi)
    lo99, hi99 = stats.bootstrap_ci(a, b, seed=5, confidence=0.99)
    assert lo99 < lo and hi99 > hi


def test_degenerate_inputs_give_nan_not_errors() -> None:
    for res in (stats.welch([1.0], B), stats.welch(A, []), stats.welch([3.0] * 4, [5.0] * 3)):
        assert all(math.isnan(v) for v in res.values())
    assert math.isnan(stats.cohens_d([1.0], B))
    assert math.isnan(stats.cohens_d([2.0, 2.0], [2.0, 2.0, 2.0]))
    assert all(math.isnan(v) for v in stats.bootstrap_ci([1.0], B))
    # constant samples: the percentile interval is the degenerate point, not NaN
    assert stats.bootstrap_ci([1.0] * 5, [3.0] * 4) == (-2.0, -2.0)
    # one constant sample still gives a finite Welch test with df = n_other - 1
    res = stats.welch([2.0] * 3, B)
    assert res["df"] == pytest.approx(len(B) - 1)
    assert math.isnan(stats.sample_std([4.0]))


def test_seed_means_and_summary_by_hand() -> None:
    recs = [
        {"method": "hybrid", "run_seed": 1, "comm": "global", "dropout": 0.0, "x": 10.0},
        {"method": "hybrid", "run_seed": 0, "comm": "global", "dropout": 0.0, "x": 2.0},
        {"method": "hybrid", "run_seed": 0, "comm": "global", "dropout": 0.0, "x": 4.0},
        {"method": "hybrid", "run_seed": 1, "comm": "global", "dropout": 0.0, "x": 14.0},
        {"method": "hybrid", "run_seed": 1, "comm": "global", "dropout": 0.0, "x": 12.0},
        {"method": "hybrid", "run_seed": 0, "comm": "local", "dropout": 0.5, "x": 99.0},
        {"method": "rl_only", "run_seed": 0, "comm": "global", "dropout": 0.0, "x": 50.0},
    ]
    sm = stats.seed_means(recs, "hybrid", "x")
    assert sm == {0: 3.0, 1: 12.0}
    assert list(sm) == [0, 1]
    s = stats.summary(recs, "hybrid", "x")
    pooled = [10.0, 2.0, 4.0, 14.0, 12.0]
    assert s["mean_seeds"] == pytest.approx(7.5)
    assert s["std_seeds"] == pytest.approx(math.sqrt(((3 - 7.5) ** 2 + (12 - 7.5) ** 2) / 1))
    assert s["mean_pooled"] == pytest.approx(8.4)
    m = sum(pooled) / 5
    assert s["std_pooled"] == pytest.approx(math.sqrt(sum((x - m) ** 2 for x in pooled) / 4))
    assert (s["n_seeds"], s["n_runs"]) == (2, 5)
    local = stats.summary(recs, "hybrid", "x", comm="local", dropout=0.5)
    assert local["mean_pooled"] == 99.0 and local["n_runs"] == 1
    assert math.isnan(local["std_seeds"]) and math.isnan(local["std_pooled"])
    assert stats.summary(recs, "hybrid", "x", comm="local", dropout=0.25)["n_runs"] == 0
    assert math.isnan(stats.summary(recs, "frontier", "x")["mean_pooled"])


def test_moving_average_by_hand() -> None:
    x = [1.0, 2.0, 3.0, 4.0, 10.0]
    np.testing.assert_allclose(stats.moving_average(x, 2), [1.5, 2.5, 3.5, 7.0])
    np.testing.assert_allclose(stats.moving_average(x, 5), [4.0])
    with pytest.raises(ValueError):
        stats.moving_average(x, 6)


def test_select_matches_dropout_to_one_in_a_billion() -> None:
    recs = [
        {"method": "hybrid", "comm": "local", "dropout": d, "run_seed": 0, "x": x}
        for d, x in ((0.25, 1.0), (0.25 + 1e-12, 2.0), (0.251, 3.0), (0.75, 4.0))
    ]
    # 0.25 + 1e-12 is within the 1e-9 tolerance; 0.251 is a different dropout
    assert [r["x"] for r in stats.select(recs, "hybrid", "local", 0.25)] == [1.0, 2.0]
    assert list(stats.pooled_values(recs, "hybrid", "x", "local", 0.251)) == [3.0]


def test_seed_means_are_means_not_medians() -> None:
    # seed 0: 1, 2, 9 -> mean 4 (median 2); seed 1: 5; seed 2: 12
    recs = [
        {"method": "hybrid", "run_seed": s, "comm": "global", "dropout": 0.0, "x": x}
        for s, x in ((0, 1.0), (0, 2.0), (0, 9.0), (1, 5.0), (2, 12.0))
    ]
    assert stats.seed_means(recs, "hybrid", "x") == {0: 4.0, 1: 5.0, 2: 12.0}
    s = stats.summary(recs, "hybrid", "x")
    assert s["mean_seeds"] == pytest.approx(7.0)  # (4 + 5 + 12) / 3; the median would be 5
    assert s["std_seeds"] == pytest.approx(math.sqrt(19.0))  # (9 + 4 + 25) / 2
    assert s["mean_pooled"] == pytest.approx(5.8)  # 29 / 5


def test_cohens_d_of_two_different_constant_samples_is_nan() -> None:
    # pooled SD 0 with a nonzero mean difference: undefined, not -inf
    assert math.isnan(stats.cohens_d([1.0, 1.0], [3.0, 3.0, 3.0]))


def test_bootstrap_ci_is_the_documented_scipy_percentile_interval() -> None:
    from scipy.stats import bootstrap

    rng = np.random.default_rng(9)
    a, b = rng.exponential(2.0, 12), rng.exponential(1.0, 9)  # skewed: methods disagree
    for confidence in (0.95, 0.8):
        want = bootstrap(
            (a, b),
            lambda x, y, axis: np.mean(x, axis=axis) - np.mean(y, axis=axis),
            n_resamples=300,
            vectorized=True,
            paired=False,
            confidence_level=confidence,
            method="percentile",
            random_state=np.random.default_rng(11),
        ).confidence_interval
        got = stats.bootstrap_ci(a, b, seed=11, n_resamples=300, confidence=confidence)
        assert got == (float(want.low), float(want.high)), confidence
        if confidence == 0.95:  # the default level
            assert stats.bootstrap_ci(a, b, seed=11, n_resamples=300) == got


def test_moving_average_refuses_a_window_of_zero() -> None:
    with pytest.raises(ValueError):
        stats.moving_average([1.0, 2.0, 3.0], 0)


# ----------------------------------------------------------------------------- tables


def test_paper_reference_values_match_spec() -> None:
    # typed again from SPEC §10 "Paper values", independently of the module's constants
    spec_t4 = """random 80.5 8.2 69.9 13.1 10.0 12.3
    frontier 85.8 12.9 77.8 17.4 2.7 0.2
    stigmergy 86.5 11.7 77.7 11.2 2.8 0.3
    rl_only 81.8 10.8 71.7 14.3 5.8 1.4
    hybrid 98.9 2.7 93.3 7.1 3.2 0.0"""
    t4 = {}
    for line in spec_t4.splitlines():
        name, *v = line.split()
        v = [float(x) for x in v]
        t4[name] = {
            "coverage_pct": (v[0], v[1]),
            "victims_pct": (v[2], v[3]),
            "first_victim_step": (v[4], v[5]),
        }
    assert t4 == PAPER_TABLE4
    assert PAPER_TABLE5 == {
        "hybrid": {"coverage_pct": (98.9, 2.7), "victims_pct": (93.3, 7.1)},
        "no_gradient": {"coverage_pct": (82.3, 3.0), "victims_pct": (71.7, 3.5)},
        "no_density": {"coverage_pct": (99.2, 0.5), "victims_pct": (94.3, 2.2)},
    }
    spec_t6 = {
        0.0: (99.3, 93.7, 84.4, 73.7),
        0.25: (99.0, 93.3, 84.6, 73.3),
        0.5: (99.3, 93.6, 85.0, 73.9),
        0.75: (98.9, 93.2, 84.9, 74.6),
        1.0: (99.1, 91.8, 87.5, 76.9),
    }
    for d, (hc, hv, rc, rv) in spec_t6.items():
        got = tuple(
            paper_table6(d, m, k)
            for m in ("hybrid", "rl_only")
            for k in ("coverage_pct", "victims_pct")
        )
        assert got == (hc, hv, rc, rv), d
    assert paper_table6(0.3, "hybrid", "coverage_pct") is None
    assert PAPER_WELCH == {
        ("rl_only", "coverage_pct"): {"t": 18.88, "df": 168.0, "d": 2.18},
        ("rl_only", "victims_pct"): {"t": 16.49, "df": 218.0, "d": 1.90},
    }


def test_table4_rows_columns_and_paper_values(data) -> None:
    records = data[0]
    rows = table4_rows(records)
    assert [r["method"] for r in rows] == ["random", "frontier", "stigmergy", "rl_only", "hybrid"]
    for row in rows:
        assert tuple(row) == TABLE4_COLUMNS
        assert (row["n_seeds"], row["n_runs"]) == (2, 8)
        for metric in ("coverage_pct", "victims_pct", "first_victim_step"):
            mean, std = PAPER_TABLE4[row["method"]][metric]
            assert row[f"{metric}_paper_mean"] == mean
            assert row[f"{metric}_paper_std"] == std
            s = stats.summary(records, row["method"], metric)
            assert row[f"{metric}_mean_pooled"] == s["mean_pooled"]
            assert row[f"{metric}_std_seeds"] == s["std_seeds"]
            assert row[f"{metric}_diff"] == pytest.approx(s["mean_pooled"] - mean)
    hybrid = rows[-1]
    assert hybrid["coverage_pct_paper_mean"] == 98.9 and hybrid["victims_pct_paper_std"] == 7.1
    assert rows[0]["first_victim_step_paper_mean"] == 10.0
    # the global rows only: the local sweep (dropout up to 1.0) must not leak in
    glob = [r["coverage_pct"] for r in records if r["method"] == "hybrid" and r["comm"] == "global"]
    assert hybrid["coverage_pct_mean_pooled"] == pytest.approx(np.mean(glob))


def test_table5_and_table6_rows(data) -> None:
    records = data[0]
    t5 = table5_rows(records)
    assert [r["method"] for r in t5] == ["hybrid", "no_gradient", "no_density"]
    assert all(tuple(r) == TABLE5_COLUMNS for r in t5)
    assert t5[2]["coverage_pct_paper_mean"] == PAPER_TABLE5["no_density"]["coverage_pct"][0]
    t6 = table6_rows(records)
    assert [r["dropout"] for r in t6] == [0.0, 0.5, 1.0]
    assert [r["dropout_pct"] for r in t6] == [0.0, 50.0, 100.0]
    assert all(tuple(r) == TABLE6_COLUMNS for r in t6)
    assert [r["hybrid_coverage_pct_paper"] for r in t6] == [99.3, 99.3, 99.1]
    assert [r["rl_only_victims_pct_paper"] for r in t6] == [73.7, 73.9, 76.9]
    for row in t6:
        s = stats.summary(records, "rl_only", "victims_pct", comm="local", dropout=row["dropout"])
        assert row["rl_only_victims_pct_mean_pooled"] == s["mean_pooled"]
        assert row["rl_only_n_runs"] == 8
        assert row["rl_only_victims_pct_diff"] == pytest.approx(
            s["mean_pooled"] - row["rl_only_victims_pct_paper"]
        )


def test_table6_dropout_the_paper_lacks(data) -> None:
    records, *_ = make_dataset(dropouts=(0.1,), methods=("hybrid",))
    (row,) = table6_rows(records)
    assert row["dropout"] == 0.1
    assert row["hybrid_coverage_pct_paper"] is None and row["hybrid_coverage_pct_diff"] is None
    assert row["hybrid_n_runs"] == 8
    assert row["rl_only_n_runs"] == 0 and row["rl_only_coverage_pct_mean_pooled"] is None


def test_welch_rows(data) -> None:
    records = data[0]
    rows = welch_rows(records, seed=3)
    others = ["random", "frontier", "stigmergy", "rl_only", "no_gradient", "no_density"]
    assert [(r["other"], r["metric"]) for r in rows] == [
        (o, m) for o in others for m in ("coverage_pct", "victims_pct")
    ]
    for row in rows:
        assert tuple(row) == WELCH_COLUMNS
        a = stats.pooled_values(records, "hybrid", row["metric"])
        b = stats.pooled_values(records, row["other"], row["metric"])
        assert row["t"] == stats.welch(a, b)["t"]
        assert row["cohens_d"] == stats.cohens_d(a, b)
        assert (row["ci_low"], row["ci_high"]) == stats.bootstrap_ci(a, b, seed=3)
        assert row["ci_low"] <= row["mean_diff"] <= row["ci_high"]
        assert (row["n_hybrid"], row["n_other"]) == (8, 8)
        if row["other"] == "rl_only":
            expected = (
                (18.88, 168.0, 2.18) if row["metric"] == "coverage_pct" else (16.49, 218.0, 1.90)
            )
            assert (row["paper_t"], row["paper_df"], row["paper_d"]) == expected
        else:
            assert row["paper_t"] is None and row["paper_d"] is None


def test_write_tables_csv(tmp_path: Path, data) -> None:
    records = data[0]
    paths = write_tables(tmp_path, records)
    assert [p.name for p in paths] == ["table4.csv", "table5.csv", "table6.csv", "welch.csv"]
    expected = {
        "table4.csv": (TABLE4_COLUMNS, 5),
        "table5.csv": (TABLE5_COLUMNS, 3),
        "table6.csv": (TABLE6_COLUMNS, 3),
        "welch.csv": (WELCH_COLUMNS, 12),
    }
    tables = build_tables(records)
    for p in paths:
        with p.open(newline="") as fh:
            rows = list(csv.reader(fh))
        columns, n = expected[p.name]
        assert tuple(rows[0]) == columns
        assert len(rows) == n + 1
    # floats read back exactly (repr), None is an empty cell
    with (tmp_path / "tables" / "table4.csv").open(newline="") as fh:
        first = next(csv.DictReader(fh))
    assert (
        float(first["coverage_pct_mean_pooled"]) == tables["table4"][0]["coverage_pct_mean_pooled"]
    )
    assert "np.float64" not in (tmp_path / "tables" / "welch.csv").read_text()
    with (tmp_path / "tables" / "welch.csv").open(newline="") as fh:
        welch_csv = list(csv.DictReader(fh))
    assert welch_csv[0]["paper_t"] == "" and welch_csv[6]["paper_t"] == "18.88"
    assert float(welch_csv[6]["p"]) == tables["welch"][6]["p"]


def test_missing_methods_are_skipped() -> None:
    records, *_ = make_dataset(methods=("random", "hybrid", "no_gradient"))
    assert [r["method"] for r in table4_rows(records)] == ["random", "hybrid"]
    assert [r["method"] for r in table5_rows(records)] == ["hybrid", "no_gradient"]
    assert [r["other"] for r in welch_rows(records)] == ["random"] * 2 + ["no_gradient"] * 2
    no_hybrid, *_ = make_dataset(methods=("random", "frontier"))
    assert welch_rows(no_hybrid) == [] and table6_rows(no_hybrid) == []
    assert table4_rows([]) == [] and build_tables([])["welch"] == []


def _hand(method, seed, comm, dropout, cov, vic, step, found) -> dict:  # noqa: ANN001
    return {
        "method": method,
        "run_seed": seed,
        "comm": comm,
        "dropout": dropout,
        "coverage_pct": cov,
        "victims_pct": vic,
        "first_victim_step": step,
        "first_victim_found": found,
    }


# unequal runs per seed, so pooled and across-seed means differ
HAND_RECORDS = [
    # hybrid, global: coverage pooled 378 / 4 = 94.5, per seed 90 and 96 -> 93.0;
    # victims pooled 275 / 4 = 68.75, per seed 80 and 65 -> 72.5; found 3 of 4 = 75 %
    _hand("hybrid", 0, "global", 0.0, 90.0, 80.0, 3, True),
    _hand("hybrid", 1, "global", 0.0, 96.0, 100.0, 5, True),
    _hand("hybrid", 1, "global", 0.0, 99.0, 0.0, 60, False),
    _hand("hybrid", 1, "global", 0.0, 93.0, 95.0, 4, True),
    _hand("rl_only", 0, "global", 0.0, 80.0, 70.0, 6, True),
    _hand("rl_only", 1, "global", 0.0, 84.0, 74.0, 7, True),
    # hybrid, local 0.5: coverage pooled 344 / 4 = 86.0, sample std sqrt(66 / 3);
    # per seed 80 and 88 -> mean 84.0, std sqrt(32); no victim found
    _hand("hybrid", 0, "local", 0.5, 80.0, 70.0, 60, False),
    _hand("hybrid", 1, "local", 0.5, 85.0, 75.0, 60, False),
    _hand("hybrid", 1, "local", 0.5, 88.0, 80.0, 60, False),
    _hand("hybrid", 1, "local", 0.5, 91.0, 85.0, 60, False),
    _hand("hybrid", 0, "local", 0.45, 70.0, 60.0, 60, False),  # a dropout of its own
    _hand("stigmergy", 0, "local", 0.75, 50.0, 40.0, 9, True),  # not a Table 6 method
]


def test_table4_and_table5_diffs_are_pooled_mean_minus_paper_by_hand() -> None:
    rows = {r["method"]: r for r in table4_rows(HAND_RECORDS)}
    assert list(rows) == ["rl_only", "hybrid"]
    hybrid = rows["hybrid"]
    assert (hybrid["n_seeds"], hybrid["n_runs"]) == (2, 4)
    assert hybrid["coverage_pct_mean_pooled"] == 94.5
    assert hybrid["coverage_pct_mean_seeds"] == 93.0
    assert hybrid["coverage_pct_diff"] == pytest.approx(94.5 - 98.9)
    assert hybrid["victims_pct_diff"] == pytest.approx(68.75 - 93.3)
    (t5,) = table5_rows(HAND_RECORDS)
    assert t5["victims_pct_mean_seeds"] == 72.5
    assert t5["victims_pct_diff"] == pytest.approx(68.75 - 93.3)


def test_table4_first_victim_found_pct_is_a_percentage_of_the_global_runs() -> None:
    rows = {r["method"]: r for r in table4_rows(HAND_RECORDS)}
    # hybrid: 3 of its 4 global runs found a victim (none of its local runs did)
    assert rows["hybrid"]["first_victim_found_pct"] == 75.0
    assert rows["rl_only"]["first_victim_found_pct"] == 100.0


def test_table6_rows_by_hand() -> None:
    rows = table6_rows(HAND_RECORDS)
    # one row per dropout of hybrid / rl_only (0.45 and 0.5 kept apart); stigmergy's is not one
    assert [r["dropout"] for r in rows] == [0.45, 0.5]
    row = rows[1]
    assert (row["hybrid_n_seeds"], row["hybrid_n_runs"]) == (2, 4)
    assert row["hybrid_coverage_pct_mean_pooled"] == 86.0
    assert row["hybrid_coverage_pct_std_pooled"] == pytest.approx(math.sqrt(22.0))
    assert row["hybrid_coverage_pct_mean_seeds"] == 84.0
    assert row["hybrid_coverage_pct_std_seeds"] == pytest.approx(math.sqrt(32.0))
    assert row["hybrid_coverage_pct_paper"] == 99.3
    assert row["hybrid_coverage_pct_diff"] == pytest.approx(86.0 - 99.3)
    assert row["rl_only_n_runs"] == 0 and row["rl_only_coverage_pct_diff"] is None


def test_welch_rows_carry_the_means_and_scipy_welch_statistics() -> None:
    from scipy.stats import ttest_ind

    rows = welch_rows(HAND_RECORDS, seed=3, n_resamples=200)
    assert [(r["other"], r["metric"]) for r in rows] == [
        ("rl_only", "coverage_pct"),
        ("rl_only", "victims_pct"),
    ]
    cov = rows[0]
    a, b = [90.0, 96.0, 99.0, 93.0], [80.0, 84.0]
    assert (cov["mean_hybrid"], cov["mean_other"], cov["mean_diff"]) == (94.5, 82.0, 12.5)
    ref = ttest_ind(a, b, equal_var=False)
    assert cov["t"] == pytest.approx(ref.statistic, rel=1e-12)
    assert cov["df"] == pytest.approx(ref.df, rel=1e-12)
    assert cov["p"] == pytest.approx(ref.pvalue, rel=1e-12)
    # the bootstrap uses the table's seed and number of resamples
    assert (cov["ci_low"], cov["ci_high"]) == stats.bootstrap_ci(a, b, seed=3, n_resamples=200)


# ----------------------------------------------------------------------------- figures


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_SIGNATURE
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    return struct.unpack(">II", data[16:24])


@pytest.mark.slow
def test_figures_are_valid_png_and_svg(report_dir) -> None:
    out, _ = report_dir
    for name in FIGURES:
        png = out / "figures" / f"{name}.png"
        width, height = _png_size(png.read_bytes())
        img = mpimg.imread(png)
        assert img.shape[:2] == (height, width)
        assert width > 400 and height > 300
        assert img[..., :3].std() > 0.01  # something is drawn
        root = ET.parse(out / "figures" / f"{name}.svg").getroot()
        assert root.tag == "{http://www.w3.org/2000/svg}svg"
        svg_text = (out / "figures" / f"{name}.svg").read_text()
        assert "<dc:date>" not in svg_text
    assert b"Software" not in (out / "figures" / "fig4_benchmark.png").read_bytes()


def test_figures_skip_absent_data(tmp_path: Path) -> None:
    records, curves, logs, _ = make_dataset(methods=("random", "frontier"), dropouts=())
    # a stale file of a now-skipped figure is removed
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "fig6_dropout.png").write_bytes(b"old")
    figs = write_figures(tmp_path, records, curves, logs)
    assert sorted(figs.skipped) == ["fig2_training_reward", "fig5_ablation", "fig6_dropout"]
    assert list(figs.written) == ["fig3_coverage_over_time", "fig4_benchmark"]
    assert not (tmp_path / "figures" / "fig6_dropout.png").exists()
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == [
        "fig3_coverage_over_time.png",
        "fig3_coverage_over_time.svg",
        "fig4_benchmark.png",
        "fig4_benchmark.svg",
    ]


def test_fig2_moving_average_window_and_seed_mean() -> None:
    rng = np.random.default_rng(0)
    logs = {("rl_only", 1): rng.normal(size=160), ("rl_only", 0): rng.normal(size=150)}
    fig = fig2_training_reward(logs)
    (line,) = fig.axes[0].get_lines()
    x, y = line.get_data()
    np.testing.assert_array_equal(x, np.arange(100, 151))  # cut to the shortest seed
    by_hand = [
        np.mean([np.mean(logs[("rl_only", s)][e - 100 : e]) for s in (0, 1)])
        for e in range(100, 151)
    ]
    np.testing.assert_allclose(y, by_hand, rtol=1e-12)
    assert "2 seeds" in line.get_label()
    assert fig.axes[0].get_xlabel() == "training episode"
    short = fig2_training_reward({("hybrid", 0): np.arange(40.0)})
    assert "window 40" in short.axes[0].get_title()
    assert fig2_training_reward({}) is None


def test_curves_must_align_with_records(tmp_path: Path, data) -> None:
    records, curves, logs, meta = data
    with pytest.raises(ValueError, match="curves"):
        write_report(tmp_path, records, curves[:-1], logs, meta)


# ----------------------------------------------------------------------------- report


class _Tags(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict]] = []

    def handle_starttag(self, tag: str, attrs: list) -> None:
        self.tags.append((tag, dict(attrs)))


@pytest.mark.slow
def test_report_files_and_contents(report_dir) -> None:
    out, paths = report_dir
    names = [p.relative_to(out).as_posix() for p in paths]
    assert names[:4] == [
        "tables/table4.csv",
        "tables/table5.csv",
        "tables/table6.csv",
        "tables/welch.csv",
    ]
    assert names[-2:] == ["report.md", "report.html"]
    assert len(names) == 4 + 2 * len(FIGURES) + 2
    assert all(p.is_file() for p in paths)
    md = (out / "report.md").read_text()
    for heading in (
        "## Table 4",
        "## Table 5",
        "## Table 6",
        "## Welch tests",
        "## Known inconsistencies",
        "## About these numbers",
        f"## {METADATA_HEADING}",
    ):
        assert heading in md
    # ours beside the paper's: paper values and a signed difference
    assert "98.9 ± 2.7" in md and "82.3 ± 3.0" in md and "| 99.3 |" in md
    assert re.search(r"\| [+-]\d+\.\d\d \|", md)
    assert "18.88" in md and "168" in md and "16.49" in md
    # the three inconsistencies
    assert "99.2" in md and "reduce" in md
    assert "0 % dropout row" in md and "84.4" in md and "81.8" in md
    assert "18 vs 9" in md and "Eq. (2)" in md
    assert "tuned" in md
    # the study that asks which readings move these numbers is named, with its command
    assert "`stigmarl study studies/paper-sensitivity.toml`" in md
    assert (Path(__file__).resolve().parents[2] / "studies" / "paper-sensitivity.toml").is_file()
    # metadata rendered (nested keys flattened) in the final section only
    meta_part = md.split(f"## {METADATA_HEADING}")[1]
    assert "`wall_time_s.train` | 12.5" in meta_part and "test-host" in meta_part
    assert "test-host" not in md.split(f"## {METADATA_HEADING}")[0]
    assert md.index(f"## {METADATA_HEADING}") > md.index("## About these numbers")
    for name in FIGURES:
        assert f"figures/{name}.png" in md
    html_text = (out / "report.html").read_text()
    assert html_text.startswith("<!DOCTYPE html>")
    assert "<table>" in html_text and "Known inconsistencies" in html_text
    assert "98.9 ± 2.7" in html_text and "test-host" in html_text


@pytest.mark.slow
def test_report_html_is_self_contained(report_dir) -> None:
    out, _ = report_dir
    text = (out / "report.html").read_text()
    parser = _Tags()
    parser.feed(text)
    tags = parser.tags
    assert not [t for t, _ in tags if t in ("script", "link", "iframe", "object", "embed")]
    imgs = [a for t, a in tags if t == "img"]
    assert len(imgs) == len(FIGURES)
    for attrs in imgs:
        src = attrs["src"]
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == PNG_SIGNATURE
    for _, attrs in tags:
        for key in ("src", "href", "data", "action", "poster"):
            value = attrs.get(key) or ""
            assert not re.match(r"\s*(https?:)?//", value), (key, value)
    # no http anywhere outside the data URIs, except an SVG/XHTML namespace
    stripped = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", text)
    leftovers = re.findall(r"https?://[^\s\"'<>)]*", stripped)
    assert all(u.startswith("http://www.w3.org/") for u in leftovers), leftovers
    assert "url(" not in stripped and "@import" not in stripped


_SUBPROCESS_REPORT = """
import sys
sys.path.insert(0, sys.argv[1])
from test_analysis import make_dataset
from stigmarl.analysis.report import write_report
write_report(sys.argv[2], *make_dataset())
"""


@pytest.mark.slow
def test_report_is_byte_identical_for_identical_inputs(tmp_path: Path, report_dir) -> None:
    out, paths = report_dir
    # a fresh process with another hash seed (set/dict-order or id randomness would show)
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    other = tmp_path / "b"
    subprocess.run(
        [sys.executable, "-c", _SUBPROCESS_REPORT, str(Path(__file__).parent), str(other)],
        check=True,
        env=env,
    )
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(out) for p in paths)
    assert files == sorted(p.relative_to(other) for p in other.rglob("*") if p.is_file())
    for rel in files:
        assert (out / rel).read_bytes() == (other / rel).read_bytes(), rel
    # rewriting into the same folder in this process gives the same bytes too
    again = write_report(other, *make_dataset())
    assert [p.relative_to(other) for p in again] == [p.relative_to(out) for p in paths]
    for rel in files:
        assert (out / rel).read_bytes() == (other / rel).read_bytes(), rel


@pytest.mark.slow
def test_only_metadata_section_depends_on_meta(tmp_path: Path, data, report_dir) -> None:
    out, _ = report_dir
    records, curves, logs, meta = data
    other = {**meta, "wall_time_s": {"train": 99.0, "evaluate": 1.0}, "machine": "elsewhere"}
    write_report(tmp_path, records, curves, logs, other)
    for name in ("report.md", "report.html"):
        a = (out / name).read_text()
        b = (tmp_path / name).read_text()
        assert a != b
        assert a.count(METADATA_HEADING) == b.count(METADATA_HEADING) == 1
        assert a.split(METADATA_HEADING)[0] == b.split(METADATA_HEADING)[0]
        assert "elsewhere" in b.split(METADATA_HEADING)[1]
    for sub in ("tables", "figures"):
        for p in sorted((out / sub).iterdir()):
            assert p.read_bytes() == (tmp_path / sub / p.name).read_bytes()


@pytest.mark.slow
def test_report_with_missing_methods_and_no_sweep(tmp_path: Path) -> None:
    records, curves, logs, meta = make_dataset(methods=("random", "hybrid"), dropouts=())
    paths = write_report(tmp_path, records, curves, logs, meta)
    md = (tmp_path / "report.md").read_text()
    assert "No dropout sweep in the data" in md
    assert "`fig6_dropout`: no local-comm runs" in md
    assert "Not in the data (skipped): `frontier`, `stigmergy`, `rl_only`" in md
    assert not (tmp_path / "figures" / "fig6_dropout.png").exists()
    assert (tmp_path / "figures" / "fig5_ablation.png").exists()  # hybrid alone still drawn
    assert (tmp_path / "report.html").read_text().count("<img ") == 4
    assert len(paths) == 4 + 2 * 4 + 2
    with (tmp_path / "tables" / "table6.csv").open() as fh:
        assert len(fh.read().splitlines()) == 1  # header only


def test_report_of_empty_inputs(tmp_path: Path) -> None:
    paths = write_report(tmp_path, [], np.zeros((0, 0)), {}, {})
    md = (tmp_path / "report.md").read_text()
    assert "No metadata was given." in md and "No training logs were given." in md
    assert [p.name for p in paths] == [
        "table4.csv",
        "table5.csv",
        "table6.csv",
        "welch.csv",
        "report.md",
        "report.html",
    ]


# ----------------------------------------------------------------------------- the registry


@pytest.fixture
def sweeper(monkeypatch: pytest.MonkeyPatch) -> str:
    """A rule-based method registered for one test only."""
    from stigmarl import methods
    from stigmarl.policies.kernels import random_decide

    m = methods.Method("sweeper", "rule", random_decide, "Sweeper", "#123456")
    monkeypatch.setitem(methods._REGISTRY, m.name, m)
    return m.name


def test_labels_colours_and_order_come_from_the_registry(sweeper) -> None:
    from stigmarl.analysis.report import METHOD_ORDER
    from stigmarl.analysis.tables import (
        FALLBACK_COLOUR,
        method_colour,
        method_label,
        method_order,
    )

    assert (method_label(sweeper), method_colour(sweeper)) == ("Sweeper", "#123456")
    assert (method_label("hybrid"), method_colour("hybrid")) == ("Hybrid", "#1f77b4")
    # a method read from an old CSV that is not registered: its name, the fallback colour
    assert method_label("old_method") == "old_method"
    assert method_colour("old_method") == FALLBACK_COLOUR
    names = ["aaa_old", sweeper, *reversed(METHOD_ORDER)]
    assert sorted(names, key=method_order(METHOD_ORDER)) == [*METHOD_ORDER, sweeper, "aaa_old"]
    fig = fig2_training_reward({(sweeper, 0): np.arange(120.0), ("hybrid", 0): np.arange(120.0)})
    lines = fig.axes[0].get_lines()
    assert [ln.get_label() for ln in lines] == ["Hybrid (1 seed)", "Sweeper (1 seed)"]
    assert [ln.get_color() for ln in lines] == ["#1f77b4", "#123456"]


@pytest.mark.slow
def test_report_labels_and_orders_a_registered_method(tmp_path: Path, sweeper) -> None:
    records, curves, logs, meta = make_dataset(methods=("random", "hybrid"), dropouts=())
    extra = [dict(r, method=name) for name in ("aaa_old", sweeper) for r in records[:2]]
    write_report(
        tmp_path, records + extra, np.concatenate([curves, curves[:2], curves[:2]]), logs, meta
    )
    md = (tmp_path / "report.md").read_text()
    rows = [
        line.split("|")[1].strip()
        for line in md.splitlines()
        if re.match(r"\| .* \| `\w+` \| global \|", line)
    ]
    assert rows == ["Random walk", "Hybrid", "Sweeper", "aaa_old"]
