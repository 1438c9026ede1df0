"""The deep learners beside the paper's methods (issue 13, item 5): tables, learning curves
and the report's section, when a run holds deep methods (the ``deep`` presets).

Two tables, written as ``tables/deep.csv`` and ``tables/deep_welch.csv``, and one figure,
``figures/deep_learning_curves``, all global comm on the same evaluation maps:

- every method of the comparison (the rule-based baselines, ``hybrid``, each deep method):
  pooled and across-seed mean ± std of coverage, victims and time to the first victim;
- Welch tests of ``hybrid`` against each deep method and, the deep version of the paper's
  ablation (Table 5), of ``mappo`` (the hybrid observation) against MAPPO on the ``rl_only``
  and ``patch`` observations: does a hand-made gradient still help once a network can learn
  its own features from the raw window?
- return against agent-steps during training, mean and 95 % CI over training seeds.

A run without deep methods writes none of these (and removes any left from an earlier run in
the same folder), so the paper reproduction's outputs are unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from scipy import stats as _st

from stigmarl.analysis.document import Block, Fig, Heading, Items, Para, Table
from stigmarl.analysis.figures import _band, _new_figure, figure_style, render_figure
from stigmarl.analysis.stats import summary
from stigmarl.analysis.tables import (
    COMPARE_STATS,
    _methods_present,
    compare,
    csv_text,
    method_colour,
    method_label,
    method_order,
)
from stigmarl.io import atomic_write_bytes, atomic_write_text
from stigmarl.methods import get_method, method_names

__all__ = [
    "ABLATION",
    "BASELINES",
    "DEEP_COLUMNS",
    "DEEP_METRICS",
    "DEEP_WELCH_COLUMNS",
    "DeepLogs",
    "deep_blocks",
    "deep_curves_figure",
    "deep_rows",
    "deep_welch_rows",
    "write_deep",
]

DeepLogs = Mapping[tuple[str, int], tuple[np.ndarray, np.ndarray]]
"""``{(method, seed): (agent_steps, team_return)}``, one entry per iteration of a deep
method's training log (``train_log.csv``)."""

BASELINES = ("random", "frontier", "stigmergy", "hybrid")
"""The paper's methods the deep learners are shown beside (those present)."""
ABLATION = ("mappo", "mappo_rl_only", "mappo_patch")
"""The deep ablation: MAPPO on the ``hybrid``, ``rl_only`` and ``patch`` observations; its
tests compare the first with each other one."""
DEEP_METRICS = ("coverage_pct", "victims_pct", "first_victim_step", "team_return")
WELCH_METRICS = ("coverage_pct", "victims_pct")
_STATS = ("mean_pooled", "std_pooled", "mean_seeds", "std_seeds")

DEEP_COLUMNS = (
    "method",
    "kind",
    "n_seeds",
    "n_runs",
    *(f"{m}_{k}" for m in DEEP_METRICS for k in _STATS),
)
"""Columns of ``deep.csv``: one row per method of the comparison (``kind`` from the registry:
``rule``, ``learned`` or ``deep``)."""
DEEP_WELCH_COLUMNS = (
    "comparison",
    "base",
    "other",
    "metric",
    "mean_base",
    "mean_other",
    *COMPARE_STATS,
    "n_base",
    "n_other",
)
"""Columns of ``deep_welch.csv``: ``comparison`` is ``vs_hybrid`` (``hybrid`` against a deep
method) or ``ablation`` (``mappo`` against MAPPO on another observation); ``mean_diff`` is
``mean(base) - mean(other)``."""

FIGURE = "deep_learning_curves"
CAPTION = (
    "Deep learners' training: team return (the mean over a rollout's worlds of the episode's "
    "summed rewards of all drones) against agent-steps, mean and 95 % CI (Student t) over "
    "training seeds."
)
_FIGURE_FILES = (f"figures/{FIGURE}.png", f"figures/{FIGURE}.svg")
_FILES = ("tables/deep.csv", "tables/deep_welch.csv", *_FIGURE_FILES)


def _remove(out: Path, names: Sequence[str]) -> None:
    """Delete the files ``names`` under ``out`` that exist (outputs of an earlier run)."""
    for name in names:
        (out / name).unlink(missing_ok=True)


def _deep_present(records: Sequence[dict]) -> list[str]:
    present = _methods_present(records, "global")
    return [m for m in method_names() if m in present and get_method(m).deep]


def deep_rows(records: Sequence[dict]) -> list[dict]:
    """``deep.csv``: the baselines present, then each deep method present (registry order);
    no rows when no deep method is present."""
    deep = _deep_present(records)
    if not deep:
        return []
    present = _methods_present(records, "global")
    rows = []
    for method in (*(m for m in BASELINES if m in present), *deep):
        row: dict = {"method": method, "kind": get_method(method).kind}
        for i, metric in enumerate(DEEP_METRICS):
            s = summary(records, method, metric, comm="global")
            if i == 0:
                row["n_seeds"], row["n_runs"] = s["n_seeds"], s["n_runs"]
            row.update({f"{metric}_{k}": s[k] for k in _STATS})
        rows.append(row)
    return rows


def deep_welch_rows(records: Sequence[dict], seed: int = 0, n_resamples: int = 2000) -> list[dict]:
    """``deep_welch.csv``: ``hybrid`` against each deep method present (``vs_hybrid``), then
    ``mappo`` against ``mappo_rl_only`` and ``mappo_patch`` (``ablation``), each pair present;
    every bootstrap with ``seed``."""
    present = _methods_present(records, "global")
    pairs = [("vs_hybrid", "hybrid", m) for m in _deep_present(records)]
    pairs += [("ablation", ABLATION[0], m) for m in ABLATION[1:]]
    rows = []
    for comparison, base, other in pairs:
        if base not in present or other not in present:
            continue
        for metric in WELCH_METRICS:
            c = compare(records, base, other, metric, seed, n_resamples)
            rows.append(
                {"comparison": comparison, "base": base, "other": other, "metric": metric, **c}
            )
    return rows


def _t_band(runs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Mean over rows and the half-width of its 95 % Student-t CI (None for one row)."""
    mean = runs.mean(axis=0)
    if runs.shape[0] < 2:
        return mean, None
    sem = runs.std(axis=0, ddof=1) / np.sqrt(runs.shape[0])
    return mean, float(_st.t.ppf(0.975, runs.shape[0] - 1)) * sem


def deep_curves_figure(logs: DeepLogs) -> Figure | None:
    """Return against agent-steps per deep method, mean and 95 % CI over seeds (seeds of one
    method with different numbers of iterations cut to the shortest); None without logs."""
    by_method: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for method, seed in sorted(logs, key=lambda k: (k[0], int(k[1]))):
        steps, returns = logs[(method, seed)]
        if np.asarray(steps).size:
            by_method.setdefault(method, []).append((np.asarray(steps), np.asarray(returns)))
    if not by_method:
        return None
    with figure_style():
        fig, (ax,) = _new_figure(7.5, 4.5)
        for method in sorted(by_method, key=method_order(())):
            runs = by_method[method]
            n = min(s.size for s, _ in runs)
            x = runs[0][0][:n].astype(np.float64)
            mean, half = _t_band(np.stack([r[:n].astype(np.float64) for _, r in runs]))
            color = method_colour(method)
            seeds = f"{len(runs)} seed{'s' if len(runs) > 1 else ''}"
            ax.plot(x, mean, color=color, linewidth=1.5, label=f"{method_label(method)} ({seeds})")
            _band(ax, x, mean, half, color)
        ax.set_xlabel("agent-steps")
        ax.set_ylabel("team return per episode")
        ax.set_title("Deep learners — training return (mean, 95 % CI over seeds)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    return fig


def _pm(mean: float, std: float, nd: int = 2) -> str:
    if mean != mean:
        return "n/a"
    return f"{mean:.{nd}f}" + ("" if std != std else f" ± {std:.{nd}f}")


def _p(v: float) -> str:
    return "n/a" if v != v else (f"{v:.2e}" if v < 1e-3 else f"{v:.3f}")


def _num(v: float, nd: int = 2) -> str:
    return "n/a" if v != v else f"{v:.{nd}f}"


_LABELS = {"coverage_pct": "Coverage (%)", "victims_pct": "Victims (%)"}


def _welch_table(rows: Sequence[dict]) -> Table:
    out = tuple(
        (
            f"{method_label(r['base'])} vs {method_label(r['other'])}",
            _LABELS[r["metric"]],
            f"{r['mean_diff']:+.2f}" if r["mean_diff"] == r["mean_diff"] else "n/a",
            f"[{_num(r['ci_low'])}, {_num(r['ci_high'])}]",
            _num(r["t"]),
            _num(r["df"], 1),
            _p(r["p"]),
            _num(r["cohens_d"]),
            f"{r['n_base']} / {r['n_other']}",
        )
        for r in rows
    )
    headers = ("Comparison", "Metric", "Δ mean", "95 % CI", "t", "df", "p", "Cohen's d", "n")
    return Table(headers, out)


def _budgets(logs: DeepLogs) -> tuple[str, ...]:
    by_method: dict[str, list[np.ndarray]] = {}
    for (method, _seed), (steps, _ret) in logs.items():
        by_method.setdefault(method, []).append(np.asarray(steps))
    lines = []
    for method in sorted(by_method, key=method_order(())):
        runs = by_method[method]
        done = sorted({int(s[-1]) if s.size else 0 for s in runs})
        iters = sorted({int(s.size) for s in runs})
        lines.append(
            f"{method_label(method)} (`{method}`): {len(runs)} training seed"
            f"{'s' if len(runs) != 1 else ''} × {'–'.join(f'{d:,}' for d in done)} agent-steps "
            f"({'–'.join(str(i) for i in iters)} iterations)"
        )
    return tuple(lines)


def deep_blocks(rows: Sequence[dict], welch_rows: Sequence[dict], logs: DeepLogs) -> list[Block]:
    """The report's section on the deep learners (empty without deep rows)."""
    if not rows:
        return []
    blocks: list[Block] = [
        Heading("Deep learners beside the paper's methods (beyond the paper)"),
        Para(
            "Each deep method trains with its learner's default hyper-parameters "
            "(`stigmarl.deep`, cited in their docstrings) but for the protocol's `deep_config` "
            "(listed in the run metadata; the `deep` preset's values keep MAPPO's rollout "
            "states and QMIX's replay buffer under their memory limits) for a fixed budget of "
            "agent-steps, "
            "without the fault models, and is evaluated on the same maps and run streams as "
            "the other methods, global comm, sampling its policy. “Pooled” is the mean ± sample "
            "std over all runs, “across seeds” that of the per-seed means. The team return "
            "(the reward the learners maximise, SPEC §7, summed over the drones and steps) "
            "is not the coverage: a method may rank differently on the two. A run that finds no "
            "victim counts `max_steps` as its time to the first victim (as in Table 4)."
        ),
    ]
    if logs:
        blocks += [Para("Training budgets:"), Items(_budgets(logs))]
    out = []
    for r in rows:
        out.append(
            (
                method_label(r["method"]),
                r["kind"],
                *(_pm(r[f"{m}_mean_pooled"], r[f"{m}_std_pooled"]) for m in DEEP_METRICS),
                _pm(r["coverage_pct_mean_seeds"], r["coverage_pct_std_seeds"]),
                f"{r['n_seeds']} / {r['n_runs']}",
            )
        )
    headers = (
        "Method",
        "Kind",
        "Coverage (%), pooled",
        "Victims (%), pooled",
        "1st victim (steps), pooled",
        "Team return, pooled",
        "Coverage (%), across seeds",
        "Seeds / runs",
    )
    blocks.append(Table(headers, tuple(out)))
    vs = [r for r in welch_rows if r["comparison"] == "vs_hybrid"]
    abl = [r for r in welch_rows if r["comparison"] == "ablation"]
    note = (
        "Two-sided Welch t-tests on the pooled runs (`scipy.stats.ttest_ind`, "
        "`equal_var=False`), Cohen's d with the pooled SD, 95 % percentile bootstrap CI of the "
        "mean difference (as in the paper's Welch table). Δ = mean(first) − mean(second)."
    )
    if vs:
        blocks += [Heading("Hybrid against each deep learner", level=3), Para(note)]
        blocks.append(_welch_table(vs))
    if abl:
        blocks += [
            Heading("Deep ablation — MAPPO on the hybrid, RL-only and patch observations", level=3),
            Para(
                "MAPPO on the `hybrid` observation (the directional gradients) against MAPPO on "
                "the pheromone values only (`rl_only`) and on the raw window of the four layers "
                "and the masks (`patch`, a conv net), the paper's ablation with a network in "
                "place of the Q-table. " + note
            ),
            _welch_table(abl),
        ]
    return blocks


def write_deep(
    out_dir: str | Path, records: Sequence[dict], logs: DeepLogs, seed: int = 0
) -> tuple[list[Block], list[Path]]:
    """Write ``deep.csv``, ``deep_welch.csv`` and the learning-curve figure when ``records``
    hold deep methods (else remove those files, so the folder never shows other data's):
    the report section's blocks (its figure last) and the written paths."""
    out = Path(out_dir)
    rows = deep_rows(records)
    if not rows:
        _remove(out, _FILES)
        return [], []
    welch_rows = deep_welch_rows(records, seed=seed)
    paths = [
        atomic_write_text(out / "tables" / "deep.csv", csv_text(rows, DEEP_COLUMNS)),
        atomic_write_text(
            out / "tables" / "deep_welch.csv", csv_text(welch_rows, DEEP_WELCH_COLUMNS)
        ),
    ]
    blocks = deep_blocks(rows, welch_rows, logs)
    fig = deep_curves_figure(logs)
    if fig is None:  # (no training logs: an earlier run's figure must not stay)
        _remove(out, _FIGURE_FILES)
    else:
        png, svg = render_figure(fig)
        fig.clear()
        paths += [
            atomic_write_bytes(out / "figures" / f"{FIGURE}.png", png),
            atomic_write_bytes(out / "figures" / f"{FIGURE}.svg", svg),
        ]
        blocks.append(Fig(FIGURE, CAPTION, png))
    return blocks, paths
