"""A study set against a paper table: which readings reproduce which of the paper's numbers,
and under which conditions the paper's claim holds (a study's ``[paper]`` section).

A method's *readings* are its distinct sets of runs in a study: conditions whose evaluation
jobs of that method have the same keys ran the same episodes (a key the method does not read
changes none of them, :func:`~stigmarl.experiments.protocol.plan_jobs`), so they are one
reading, named by the values of the factors that do change its jobs (:func:`read_keys`).
Only global-comm conditions count, as in the paper's Table 4.

- :func:`paper_rows`: for every cell of the paper table (method x metric of the study), the
  paper's mean and std, ours under the study's default reading (:attr:`Study.defaults`) and
  under the reading whose mean lands nearest the paper's mean, each with its 95 % CI.
- :func:`claim_rows`: per condition, the reference against each method of ``beats`` on each
  metric of ``on``: it *beats* a method on a metric when its mean is higher and the
  difference is significant (Holm-corrected Welch p below :data:`ALPHA`); the claim holds in
  a condition when it beats every one on every metric.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from stigmarl.analysis.tables import PAPER_TABLE4

if TYPE_CHECKING:
    from stigmarl.experiments.study import Condition, Study

__all__ = ["ALPHA", "PAPER_TABLES", "claim_rows", "paper_rows", "read_keys", "readings"]

ALPHA = 0.05
PAPER_TABLES: dict[str, dict[str, dict[str, tuple[float, float]]]] = {"table4": PAPER_TABLE4}
"""A ``[paper]`` table name -> ``{method: {metric: (mean, std)}}``."""

PAPER_COLUMNS = (
    "method",
    "metric",
    "paper_mean",
    "paper_std",
    "default_condition",
    "default_mean",
    "default_ci_low",
    "default_ci_high",
    "nearest_condition",
    "nearest_reading",
    "nearest_mean",
    "nearest_ci_low",
    "nearest_ci_high",
    "nearest_gap",
)
"""Columns of ``paper.csv`` (:func:`paper_rows`)."""


def _global(study: Study) -> list[Condition]:
    return [c for c in study.conditions if not c.comm.local]


def _jobs(cond: Condition, method: str) -> tuple[str, ...]:
    return tuple(j.key for j in cond.evals if j.method == method)


def read_keys(study: Study, method: str) -> tuple[str, ...]:
    """The factors that change ``method``'s jobs: ``k`` is one when two conditions that
    differ only in ``k`` give the method different job keys."""
    conds = study.conditions
    keys = []
    for k in study.factors:
        for a in conds:
            if any(
                b.comm == a.comm
                and b.values[k] != a.values[k]
                and all(b.values[o] == a.values[o] for o in study.factors if o != k)
                and _jobs(a, method) != _jobs(b, method)
                for b in conds
            ):
                keys.append(k)
                break
    return tuple(keys)


def readings(study: Study, method: str) -> list[tuple[Condition, dict[str, Any]]]:
    """``method``'s distinct readings in the global-comm conditions: the first condition of
    each and the values of the factors it reads (:func:`read_keys`), in condition order."""
    keys = read_keys(study, method)
    seen: set[tuple[str, ...]] = set()
    out = []
    for cond in _global(study):
        jobs = _jobs(cond, method)
        if jobs not in seen:
            seen.add(jobs)
            out.append((cond, {k: cond.values[k] for k in keys}))
    return out


def reading_label(study: Study, values: Mapping[str, Any]) -> str:
    """``k=v, ...`` of a reading, or ``default`` when every value is the study's default."""
    if all(study.defaults.get(k) == v for k, v in values.items()):
        return "default"
    return ", ".join(f"{k}={v}" for k, v in values.items() if study.defaults.get(k) != v)


def paper_rows(study: Study, summary: Sequence[dict]) -> list[dict[str, Any]]:
    """One row per cell of the study's paper table (module docstring; :data:`PAPER_COLUMNS`).
    A cell without a global-comm default condition has empty default fields."""
    table = PAPER_TABLES[study.spec["paper"]["table"]]
    index = {(r["condition"], r["method"], r["metric"]): r for r in summary}
    default = study.default_condition
    rows = []
    for method in study.methods:
        for metric in study.metrics:
            if metric not in table.get(method, {}):
                continue
            paper_mean, paper_std = table[method][metric]
            row: dict[str, Any] = {
                "method": method,
                "metric": metric,
                "paper_mean": paper_mean,
                "paper_std": paper_std,
            }
            d = index.get((default.id, method, metric)) if default is not None else None
            row["default_condition"] = d["condition"] if d and not default.comm.local else ""
            for name in ("mean", "ci_low", "ci_high"):
                value = d[name if name == "mean" else f"mean_{name}"] if d else float("nan")
                row[f"default_{name}"] = value
            best = None
            for cond, values in readings(study, method):
                r = index[cond.id, method, metric]
                gap = r["mean"] - paper_mean
                if np.isfinite(gap) and (best is None or abs(gap) < abs(best[2])):
                    best = (r, values, gap)
            if best is None:
                rows.append(
                    {
                        **row,
                        "nearest_condition": "",
                        "nearest_reading": "",
                        **{f"nearest_{n}": float("nan") for n in ("mean", "ci_low", "ci_high")},
                        "nearest_gap": float("nan"),
                    }
                )
                continue
            r, values, gap = best
            rows.append(
                {
                    **row,
                    "nearest_condition": r["condition"],
                    "nearest_reading": reading_label(study, values),
                    "nearest_mean": r["mean"],
                    "nearest_ci_low": r["mean_ci_low"],
                    "nearest_ci_high": r["mean_ci_high"],
                    "nearest_gap": gap,
                }
            )
    return rows


def claim_columns(study: Study) -> tuple[str, ...]:
    """Columns of ``paper_claim.csv`` (:func:`claim_rows`)."""
    paper = study.spec["paper"]
    pairs = [f"{m}_{metric}" for m in paper["beats"] for metric in paper["on"]]
    cols = ["condition", *study.factors]
    for p in pairs:
        cols += [f"{p}_diff", f"{p}_p_holm", f"{p}_beaten"]
    return (*cols, "claim_holds", "smallest_margin")


def claim_rows(study: Study, comparisons: Sequence[dict]) -> list[dict[str, Any]]:
    """Per global-comm condition: the reference against every method of ``beats`` on every
    metric of ``on`` (module docstring). ``*_diff`` is reference minus method (positive: the
    reference is ahead); ``smallest_margin`` the smallest of them."""
    paper = study.spec["paper"]
    index = {(r["condition"], r["method"], r["metric"]): r for r in comparisons}
    rows = []
    for cond in _global(study):
        row: dict[str, Any] = {"condition": cond.id, **cond.values}
        holds = True
        margins = []
        for method in paper["beats"]:
            for metric in paper["on"]:
                c = index[cond.id, method, metric]
                diff = -c["mean_diff"]  # comparisons hold method - reference
                beaten = bool(diff > 0 and c["p_holm"] < ALPHA)
                holds = holds and beaten
                margins.append(diff)
                row[f"{method}_{metric}_diff"] = diff
                row[f"{method}_{metric}_p_holm"] = c["p_holm"]
                row[f"{method}_{metric}_beaten"] = beaten
        row["claim_holds"] = holds
        row["smallest_margin"] = float(min(margins))
        rows.append(row)
    return rows
