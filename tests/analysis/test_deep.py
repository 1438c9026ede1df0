"""The deep learners' tables, learning curves and report section (``stigmarl.analysis.deep``):
hand-made records with exact values, and a report without deep runs left as it was."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from scipy import stats as st

from stigmarl.analysis.deep import (
    DEEP_COLUMNS,
    DEEP_WELCH_COLUMNS,
    _t_band,
    deep_curves_figure,
    deep_rows,
    deep_welch_rows,
    write_deep,
)
from stigmarl.analysis.report import write_report
from tests.analysis.test_analysis import make_dataset


def _rec(method: str, seed: int, k: int, cov: float, vic: float, first: int = 3) -> dict:
    return {
        "method": method,
        "run_seed": seed,
        "map_index": k,
        "comm": "global",
        "dropout": 0.0,
        "coverage_pct": cov,
        "victims_pct": vic,
        "first_victim_step": first,
        "first_victim_found": True,
        "team_return": cov - vic,
    }


# coverage and victims of each method's four runs (seeds 0, 0, 1, 1)
SCENE = {
    "frontier": ([100.0, 100.0, 100.0, 100.0], [100.0, 75.0, 100.0, 100.0]),
    "hybrid": ([90.0, 80.0, 70.0, 60.0], [75.0, 50.0, 50.0, 25.0]),
    "mappo": ([50.0, 60.0, 70.0, 80.0], [25.0, 50.0, 50.0, 75.0]),
    "mappo_patch": ([40.0, 40.0, 50.0, 50.0], [25.0, 25.0, 50.0, 25.0]),
    "ippo": ([60.0, 60.0, 60.0, 70.0], [50.0, 50.0, 25.0, 50.0]),
}


def scene_records() -> list[dict]:
    return [
        _rec(m, i // 2, i % 2, cov[i], vic[i], first=i + 1)
        for m, (cov, vic) in SCENE.items()
        for i in range(4)
    ]


def test_deep_rows_list_the_baselines_then_the_deep_methods_with_exact_values():
    rows = deep_rows(scene_records())
    # baselines in BASELINES order, deep methods in registry order (ippo before mappo)
    assert [r["method"] for r in rows] == ["frontier", "hybrid", "ippo", "mappo", "mappo_patch"]
    assert [r["kind"] for r in rows] == ["rule", "learned", "deep", "deep", "deep"]
    mappo = rows[3]
    assert (mappo["n_seeds"], mappo["n_runs"]) == (2, 4)
    assert mappo["coverage_pct_mean_pooled"] == 65.0
    assert mappo["coverage_pct_std_pooled"] == pytest.approx(np.std([50, 60, 70, 80], ddof=1))
    assert mappo["coverage_pct_mean_seeds"] == 65.0  # seeds' means 55 and 75
    assert mappo["coverage_pct_std_seeds"] == pytest.approx(np.std([55, 75], ddof=1))
    assert mappo["first_victim_step_mean_pooled"] == 2.5
    assert mappo["team_return_mean_pooled"] == 65.0 - 50.0
    assert set(mappo) == set(DEEP_COLUMNS)


def test_no_deep_method_no_rows():
    recs = [r for r in scene_records() if r["method"] in ("frontier", "hybrid")]
    assert deep_rows(recs) == [] and deep_welch_rows(recs) == []


def test_welch_rows_are_hybrid_against_each_deep_method_then_the_ablation():
    rows = deep_welch_rows(scene_records(), seed=3, n_resamples=200)
    pairs = [(r["comparison"], r["base"], r["other"], r["metric"]) for r in rows]
    assert pairs == [
        ("vs_hybrid", "hybrid", "ippo", "coverage_pct"),
        ("vs_hybrid", "hybrid", "ippo", "victims_pct"),
        ("vs_hybrid", "hybrid", "mappo", "coverage_pct"),
        ("vs_hybrid", "hybrid", "mappo", "victims_pct"),
        ("vs_hybrid", "hybrid", "mappo_patch", "coverage_pct"),
        ("vs_hybrid", "hybrid", "mappo_patch", "victims_pct"),
        # mappo_rl_only is absent: only its present sibling is compared
        ("ablation", "mappo", "mappo_patch", "coverage_pct"),
        ("ablation", "mappo", "mappo_patch", "victims_pct"),
    ]
    abl = rows[6]
    a, b = [50.0, 60.0, 70.0, 80.0], [40.0, 40.0, 50.0, 50.0]
    ref = st.ttest_ind(a, b, equal_var=False)
    assert abl["mean_diff"] == 65.0 - 45.0
    assert abl["t"] == pytest.approx(ref.statistic) and abl["p"] == pytest.approx(ref.pvalue)
    assert (abl["n_base"], abl["n_other"]) == (4, 4)
    assert abl["ci_low"] <= 20.0 <= abl["ci_high"]
    assert set(abl) == set(DEEP_WELCH_COLUMNS)
    assert deep_welch_rows(scene_records(), seed=3, n_resamples=200) == rows  # seeded


def test_t_band_is_the_students_t_interval_of_the_seed_mean():
    runs = np.array([[1.0, 2.0], [3.0, 6.0], [5.0, 10.0]])
    mean, half = _t_band(runs)
    assert mean.tolist() == [3.0, 6.0]
    sem = np.array([2.0, 4.0]) / math.sqrt(3)
    assert half == pytest.approx(st.t.ppf(0.975, 2) * sem)
    one_mean, none = _t_band(runs[:1])
    assert one_mean.tolist() == [1.0, 2.0] and none is None


def test_learning_curves_need_a_log():
    assert deep_curves_figure({}) is None
    logs = {
        ("mappo", 0): (np.array([100, 200, 300]), np.array([1.0, 2.0, 3.0])),
        ("mappo", 1): (np.array([100, 200]), np.array([2.0, 4.0])),  # cut to the shortest
    }
    fig = deep_curves_figure(logs)
    line = fig.axes[0].lines[0]
    assert line.get_xdata().tolist() == [100.0, 200.0]
    assert line.get_ydata().tolist() == [1.5, 3.0]
    assert line.get_label() == "MAPPO (2 seeds)"


def test_write_deep_writes_the_tables_and_figure_and_removes_them_without_deep_runs(tmp_path):
    logs = {("mappo", s): (np.array([10, 20]), np.array([1.0, 2.0 + s])) for s in (0, 1)}
    blocks, paths = write_deep(tmp_path, scene_records(), logs)
    names = sorted(str(p.relative_to(tmp_path)) for p in paths)
    assert names == [
        "figures/deep_learning_curves.png",
        "figures/deep_learning_curves.svg",
        "tables/deep.csv",
        "tables/deep_welch.csv",
    ]
    with (tmp_path / "tables" / "deep.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["method"] for r in rows] == ["frontier", "hybrid", "ippo", "mappo", "mappo_patch"]
    assert float(rows[3]["coverage_pct_mean_pooled"]) == 65.0
    assert blocks[0].text.startswith("Deep learners beside")
    # deep runs without training logs: no figure, and none left from the run before
    assert write_deep(tmp_path, scene_records(), {})[1] == paths[:2]
    assert not (tmp_path / "figures" / "deep_learning_curves.png").exists()
    # the same folder with a run of no deep method: every deep file goes
    recs = [r for r in scene_records() if r["method"] in ("frontier", "hybrid")]
    assert write_deep(tmp_path, recs, {}) == ([], [])
    assert not any(p.exists() for p in paths)


def test_a_report_without_deep_runs_has_no_deep_section(tmp_path):
    records, curves, train_logs, meta = make_dataset()
    write_report(tmp_path / "a", records, curves, train_logs, meta)
    write_report(tmp_path / "b", records, curves, train_logs, meta, deep_logs={})
    for name in ("report.md", "report.html"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert "Deep learners" not in (tmp_path / "a" / "report.md").read_text()
    assert not (tmp_path / "a" / "tables" / "deep.csv").exists()


def test_a_report_with_deep_runs_has_their_section_and_figure(tmp_path):
    records, curves, train_logs, meta = make_dataset(methods=("frontier", "hybrid"), maps=4)
    extra = [r for r in scene_records() if r["method"] in ("mappo", "mappo_patch")]
    for r in extra:
        r.update(steps_to_90_coverage=60, collisions=0, hazard_entries=0, team_return=1.0)
    curves = np.concatenate([curves, np.zeros((len(extra), curves.shape[1]))])
    logs = {("mappo", 0): (np.array([10, 20]), np.array([1.0, 2.0]))}
    write_report(tmp_path, records + extra, curves, train_logs, meta, deep_logs=logs)
    md = (tmp_path / "report.md").read_text()
    assert "## Deep learners beside the paper's methods" in md
    assert "| Hybrid vs MAPPO | Coverage (%) |" in md
    assert "### Deep ablation" in md and "| MAPPO vs MAPPO, patch |" in md
    assert "- MAPPO (`mappo`): 1 training seed × 20 agent-steps (2 iterations)" in md
    assert md.index("Deep learners beside") < md.index("## Figures")
    assert "data:image/png;base64," in (tmp_path / "report.html").read_text()
