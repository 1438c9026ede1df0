"""Tables 4–6 and the Welch comparisons, ours beside the paper's (SPEC §10).

Each ``*_rows`` function returns a list of flat dicts (one per table row, keys in the order of
the matching ``*_COLUMNS`` constant, rows in a fixed order); :func:`write_tables` writes them
as CSV under ``out_dir/tables/``. A value that does not exist (a paper value the paper does
not give, a method absent from the data) is ``None`` and an empty CSV cell; a statistic that
is undefined for the data (a std over one seed) is NaN and ``nan`` in the CSV. Floats are
written with ``repr`` so they read back exactly.

Methods missing from the data are skipped (a smoke run may lack some), so a table may have
fewer rows than the paper's, or none (the CSV then has only its header).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from stigmarl.analysis.stats import bootstrap_ci, cohens_d, pooled_values, summary, welch
from stigmarl.io import atomic_write_text
from stigmarl.methods import get_method, method_names

__all__ = [
    "FALLBACK_COLOUR",
    "PAPER_TABLE4",
    "PAPER_TABLE5",
    "PAPER_TABLE6",
    "PAPER_WELCH",
    "TABLE4_COLUMNS",
    "TABLE4_METHODS",
    "TABLE4_METRICS",
    "TABLE5_COLUMNS",
    "TABLE5_METHODS",
    "TABLE5_METRICS",
    "TABLE6_COLUMNS",
    "TABLE6_METHODS",
    "TABLE6_METRICS",
    "TABLE_COLUMNS",
    "WELCH_COLUMNS",
    "WELCH_METRICS",
    "WELCH_OTHERS",
    "COMPARE_STATS",
    "build_tables",
    "compare",
    "csv_text",
    "local_dropouts",
    "method_colour",
    "method_label",
    "method_order",
    "paper_table6",
    "table4_rows",
    "table5_rows",
    "table6_rows",
    "welch_rows",
    "write_tables",
]

FALLBACK_COLOUR = "#17becf"
"""Colour of a method that is not registered (e.g. one read from an old ``episodes.csv``)."""


def method_label(method: str) -> str:
    """Display name of ``method``: its registry label (:mod:`stigmarl.methods`; the paper's
    row labels for the paper's methods), or the name itself if it is not registered."""
    try:
        return get_method(method).label
    except ValueError:
        return method


def method_colour(method: str) -> str:
    """Figure colour of ``method``: its registry colour, or :data:`FALLBACK_COLOUR`."""
    try:
        return get_method(method).colour
    except ValueError:
        return FALLBACK_COLOUR


def method_order(first: Sequence[str]) -> Callable[[str], tuple]:
    """Sort key of method names: those in ``first`` in that order, then the other registered
    methods in registry order, then unregistered ones by name."""
    rank = {m: i for i, m in enumerate(first)}
    for m in method_names():
        rank.setdefault(m, len(rank))
    return lambda m: (rank.get(m, len(rank)), m)


TABLE4_METHODS = ("random", "frontier", "stigmergy", "rl_only", "hybrid")
TABLE4_METRICS = ("coverage_pct", "victims_pct", "first_victim_step")
TABLE5_METHODS = ("hybrid", "no_gradient", "no_density")
TABLE5_METRICS = ("coverage_pct", "victims_pct")
TABLE6_METHODS = ("hybrid", "rl_only")
TABLE6_METRICS = ("coverage_pct", "victims_pct")
WELCH_OTHERS = ("random", "frontier", "stigmergy", "rl_only", "no_gradient", "no_density")
WELCH_METRICS = ("coverage_pct", "victims_pct")

PAPER_TABLE4: dict[str, dict[str, tuple[float, float]]] = {
    "random": {
        "coverage_pct": (80.5, 8.2),
        "victims_pct": (69.9, 13.1),
        "first_victim_step": (10.0, 12.3),
    },
    "frontier": {
        "coverage_pct": (85.8, 12.9),
        "victims_pct": (77.8, 17.4),
        "first_victim_step": (2.7, 0.2),
    },
    "stigmergy": {
        "coverage_pct": (86.5, 11.7),
        "victims_pct": (77.7, 11.2),
        "first_victim_step": (2.8, 0.3),
    },
    "rl_only": {
        "coverage_pct": (81.8, 10.8),
        "victims_pct": (71.7, 14.3),
        "first_victim_step": (5.8, 1.4),
    },
    "hybrid": {
        "coverage_pct": (98.9, 2.7),
        "victims_pct": (93.3, 7.1),
        "first_victim_step": (3.2, 0.0),
    },
}
"""Paper Table 4: ``{method: {metric: (mean, std)}}``."""

PAPER_TABLE5: dict[str, dict[str, tuple[float, float]]] = {
    "hybrid": {"coverage_pct": (98.9, 2.7), "victims_pct": (93.3, 7.1)},
    "no_gradient": {"coverage_pct": (82.3, 3.0), "victims_pct": (71.7, 3.5)},
    "no_density": {"coverage_pct": (99.2, 0.5), "victims_pct": (94.3, 2.2)},
}
"""Paper Table 5: ``{method: {metric: (mean, std)}}``."""

PAPER_TABLE6: dict[float, dict[str, dict[str, float]]] = {
    0.0: {
        "hybrid": {"coverage_pct": 99.3, "victims_pct": 93.7},
        "rl_only": {"coverage_pct": 84.4, "victims_pct": 73.7},
    },
    0.25: {
        "hybrid": {"coverage_pct": 99.0, "victims_pct": 93.3},
        "rl_only": {"coverage_pct": 84.6, "victims_pct": 73.3},
    },
    0.5: {
        "hybrid": {"coverage_pct": 99.3, "victims_pct": 93.6},
        "rl_only": {"coverage_pct": 85.0, "victims_pct": 73.9},
    },
    0.75: {
        "hybrid": {"coverage_pct": 98.9, "victims_pct": 93.2},
        "rl_only": {"coverage_pct": 84.9, "victims_pct": 74.6},
    },
    1.0: {
        "hybrid": {"coverage_pct": 99.1, "victims_pct": 91.8},
        "rl_only": {"coverage_pct": 87.5, "victims_pct": 76.9},
    },
}
"""Paper Table 6 (means only; the paper gives no std): ``{dropout: {method: {metric: mean}}}``."""

PAPER_WELCH: dict[tuple[str, str], dict[str, float]] = {
    ("rl_only", "coverage_pct"): {"t": 18.88, "df": 168.0, "d": 2.18},
    ("rl_only", "victims_pct"): {"t": 16.49, "df": 218.0, "d": 1.90},
}
"""Paper §4.2, hybrid vs rl_only: ``{(other, metric): {"t", "df", "d"}}``."""

_STAT_KEYS = ("mean_seeds", "std_seeds", "mean_pooled", "std_pooled")


def _metric_columns(metric: str) -> list[str]:
    return [f"{metric}_{k}" for k in _STAT_KEYS] + [
        f"{metric}_paper_mean",
        f"{metric}_paper_std",
        f"{metric}_diff",
    ]


TABLE4_COLUMNS = (
    "method",
    "n_seeds",
    "n_runs",
    *(c for m in TABLE4_METRICS for c in _metric_columns(m)),
    "first_victim_found_pct",
)
"""Columns of ``table4.csv``; ``*_diff`` is our pooled mean minus the paper's mean;
``first_victim_found_pct`` is the % of runs that found a victim (the others count
``first_victim_step = max_steps``)."""
TABLE5_COLUMNS = (
    "method",
    "n_seeds",
    "n_runs",
    *(c for m in TABLE5_METRICS for c in _metric_columns(m)),
)
"""Columns of ``table5.csv`` (as Table 4's)."""
TABLE6_COLUMNS = (
    "dropout",
    "dropout_pct",
    *(
        c
        for meth in TABLE6_METHODS
        for c in (
            f"{meth}_n_seeds",
            f"{meth}_n_runs",
            *(
                f"{meth}_{metric}_{k}"
                for metric in TABLE6_METRICS
                for k in ("mean_pooled", "std_pooled", "mean_seeds", "std_seeds", "paper", "diff")
            ),
        )
    ),
)
"""Columns of ``table6.csv``, one row per dropout of the local-comm sweep; ``*_paper`` is the
paper's Table 6 mean (no std given) and ``*_diff`` our pooled mean minus it."""
WELCH_COLUMNS = (
    "other",
    "metric",
    "mean_hybrid",
    "mean_other",
    "mean_diff",
    "t",
    "df",
    "p",
    "cohens_d",
    "ci_low",
    "ci_high",
    "n_hybrid",
    "n_other",
    "paper_t",
    "paper_df",
    "paper_d",
)
"""Columns of ``welch.csv``: hybrid minus ``other`` on pooled global-comm runs; Welch t-test,
Cohen's d and the bootstrap CI of the mean difference; ``paper_*`` only for ``rl_only``."""


def _methods_present(records: Sequence[dict], comm: str) -> set[str]:
    return {r["method"] for r in records if r["comm"] == comm}


def _diff(ours: float, paper: float | None) -> float | None:
    return None if paper is None else float(ours) - float(paper)


def _summary_rows(
    records: Sequence[dict],
    methods: Sequence[str],
    metrics: Sequence[str],
    paper: dict[str, dict[str, tuple[float, float]]],
) -> list[dict]:
    present = _methods_present(records, "global")
    rows = []
    for method in methods:
        if method not in present:
            continue
        row: dict = {"method": method}
        for i, metric in enumerate(metrics):
            s = summary(records, method, metric, comm="global")
            if i == 0:
                row["n_seeds"], row["n_runs"] = s["n_seeds"], s["n_runs"]
            p_mean, p_std = paper.get(method, {}).get(metric, (None, None))
            for k in _STAT_KEYS:
                row[f"{metric}_{k}"] = s[k]
            row[f"{metric}_paper_mean"] = p_mean
            row[f"{metric}_paper_std"] = p_std
            row[f"{metric}_diff"] = _diff(s["mean_pooled"], p_mean)
        rows.append(row)
    return rows


def table4_rows(records: Sequence[dict]) -> list[dict]:
    """Table 4 (benchmark, global comm): one row per method of :data:`TABLE4_METHODS` present,
    then one per other registered method present that no paper table holds (a method of a
    user's own; its paper columns are empty).

    Args:
        records: run records (``RECORD_COLUMNS`` dicts).

    Returns:
        rows with the keys of :data:`TABLE4_COLUMNS`, in the paper's row order, then in the
        registry's.
    """
    paper = (*TABLE4_METHODS, *TABLE5_METHODS)
    methods = (*TABLE4_METHODS, *(m for m in method_names() if m not in paper))
    rows = _summary_rows(records, methods, TABLE4_METRICS, PAPER_TABLE4)
    for row in rows:
        found = pooled_values(records, row["method"], "first_victim_found", "global")
        row["first_victim_found_pct"] = float(100.0 * np.mean(found)) if found.size else None
    return rows


def table5_rows(records: Sequence[dict]) -> list[dict]:
    """Table 5 (ablation, global comm): one row per method of :data:`TABLE5_METHODS` present.

    Returns:
        rows with the keys of :data:`TABLE5_COLUMNS`, in the paper's row order.
    """
    return _summary_rows(records, TABLE5_METHODS, TABLE5_METRICS, PAPER_TABLE5)


def local_dropouts(records: Sequence[dict]) -> list[float]:
    """Sorted distinct dropouts of the local-comm runs of :data:`TABLE6_METHODS` (the sweep)."""
    values: list[float] = []
    for r in records:
        if r["comm"] == "local" and r["method"] in TABLE6_METHODS:
            d = float(r["dropout"])
            if not any(math.isclose(d, v, rel_tol=0.0, abs_tol=1e-9) for v in values):
                values.append(d)
    return sorted(values)


def paper_table6(dropout: float, method: str, metric: str) -> float | None:
    """The paper's Table 6 mean at ``dropout``, or ``None`` if the paper has no such row."""
    for d, row in PAPER_TABLE6.items():
        if math.isclose(d, dropout, rel_tol=0.0, abs_tol=1e-9):
            return row[method][metric]
    return None


def table6_rows(records: Sequence[dict]) -> list[dict]:
    """Table 6 (dropout sweep, local comm): one row per dropout present, ascending.

    A method with no runs at a dropout gets ``None`` in its columns (the paper's value is
    still given).

    Returns:
        rows with the keys of :data:`TABLE6_COLUMNS`.
    """
    rows = []
    for d in local_dropouts(records):
        row: dict = {"dropout": d, "dropout_pct": 100.0 * d}
        for meth in TABLE6_METHODS:
            s0 = summary(records, meth, TABLE6_METRICS[0], comm="local", dropout=d)
            has = s0["n_runs"] > 0
            row[f"{meth}_n_seeds"] = s0["n_seeds"]
            row[f"{meth}_n_runs"] = s0["n_runs"]
            for metric in TABLE6_METRICS:
                s = summary(records, meth, metric, comm="local", dropout=d)
                paper = paper_table6(d, meth, metric)
                for k in ("mean_pooled", "std_pooled", "mean_seeds", "std_seeds"):
                    row[f"{meth}_{metric}_{k}"] = s[k] if has else None
                row[f"{meth}_{metric}_paper"] = paper
                row[f"{meth}_{metric}_diff"] = _diff(s["mean_pooled"], paper) if has else None
        rows.append(row)
    return rows


def welch_rows(records: Sequence[dict], seed: int = 0, n_resamples: int = 2000) -> list[dict]:
    """Hybrid vs every other method present, global comm, pooled runs (SPEC §10).

    One row per (other method in :data:`WELCH_OTHERS` order, metric in
    :data:`WELCH_METRICS`): Welch's t-test, Cohen's d and the bootstrap 95 % CI of
    ``mean(hybrid) - mean(other)``. Every comparison's bootstrap uses ``seed``. No rows if
    hybrid is absent.

    Returns:
        rows with the keys of :data:`WELCH_COLUMNS`.
    """
    present = _methods_present(records, "global")
    if "hybrid" not in present:
        return []
    rows = []
    for other in WELCH_OTHERS:
        if other not in present:
            continue
        for metric in WELCH_METRICS:
            c = compare(records, "hybrid", other, metric, seed, n_resamples)
            paper = PAPER_WELCH.get((other, metric), {})
            rows.append(
                {
                    "other": other,
                    "metric": metric,
                    "mean_hybrid": c["mean_base"],
                    "mean_other": c["mean_other"],
                    **{k: c[k] for k in COMPARE_STATS},
                    "n_hybrid": c["n_base"],
                    "n_other": c["n_other"],
                    "paper_t": paper.get("t"),
                    "paper_df": paper.get("df"),
                    "paper_d": paper.get("d"),
                }
            )
    return rows


COMPARE_STATS = ("mean_diff", "t", "df", "p", "cohens_d", "ci_low", "ci_high")
"""The statistics of :func:`compare` between its means and its sample sizes."""


def compare(
    records: Sequence[dict],
    base: str,
    other: str,
    metric: str,
    seed: int = 0,
    n_resamples: int = 2000,
) -> dict:
    """``base`` against ``other`` on ``metric``, pooled global-comm runs: the two means, their
    difference ``mean(base) - mean(other)``, Welch's t-test, Cohen's d, the bootstrap 95 % CI
    of the difference (``seed``, the two methods resampled independently) and the sample sizes
    (``mean_base``, ``mean_other``, :data:`COMPARE_STATS`, ``n_base``, ``n_other``)."""
    a = pooled_values(records, base, metric, "global")
    b = pooled_values(records, other, metric, "global")
    w = welch(a, b)
    lo, hi = bootstrap_ci(a, b, seed=seed, n_resamples=n_resamples)
    return {
        "mean_base": float(np.mean(a)),
        "mean_other": float(np.mean(b)),
        "mean_diff": float(np.mean(a) - np.mean(b)),
        "t": w["t"],
        "df": w["df"],
        "p": w["p"],
        "cohens_d": cohens_d(a, b),
        "ci_low": lo,
        "ci_high": hi,
        "n_base": int(a.size),
        "n_other": int(b.size),
    }


def build_tables(records: Sequence[dict], seed: int = 0) -> dict[str, list[dict]]:
    """All four tables: ``{"table4", "table5", "table6", "welch": rows}``."""
    records = list(records)
    return {
        "table4": table4_rows(records),
        "table5": table5_rows(records),
        "table6": table6_rows(records),
        "welch": welch_rows(records, seed=seed),
    }


TABLE_COLUMNS = {
    "table4": TABLE4_COLUMNS,
    "table5": TABLE5_COLUMNS,
    "table6": TABLE6_COLUMNS,
    "welch": WELCH_COLUMNS,
}


def _cell(v: object) -> object:
    if v is None:
        return ""
    if isinstance(v, bool | np.bool_):
        return str(bool(v))
    if isinstance(v, float | np.floating):
        return repr(float(v))
    if isinstance(v, int | np.integer):
        return str(int(v))
    return v


def csv_text(rows: Sequence[dict], columns: Sequence[str]) -> str:
    """CSV text of ``rows`` with header ``columns`` (floats via ``repr``, ``None`` empty)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    return buf.getvalue()


def write_tables(
    out_dir: str | Path,
    records: Sequence[dict] | None = None,
    *,
    seed: int = 0,
    tables: dict[str, list[dict]] | None = None,
) -> list[Path]:
    """Write ``out_dir/tables/{table4,table5,table6,welch}.csv`` (atomically).

    Args:
        out_dir: output folder.
        records: run records; used unless ``tables`` is given.
        seed: bootstrap seed of the Welch table.
        tables: prebuilt :func:`build_tables` output (avoids recomputing the bootstrap).

    Returns:
        the written paths, in the order table4, table5, table6, welch.
    """
    if tables is None:
        if records is None:
            raise ValueError("write_tables: give records or tables")
        tables = build_tables(records, seed=seed)
    folder = Path(out_dir) / "tables"
    return [
        atomic_write_text(folder / f"{name}.csv", csv_text(tables[name], columns))
        for name, columns in TABLE_COLUMNS.items()
    ]
