"""A study's statistics, figures and report (``summary.csv``, ``comparisons.csv``,
``figures/``, ``report.md``, ``report.html``), from its ``episodes.csv`` rows.

Statistics, per condition, method and metric, over the pooled runs (every seed on every
evaluation map):

- ``n``, ``mean``, ``std`` (sample, ``ddof=1``), ``iqm`` (:func:`~stigmarl.analysis.stats.iqm`),
  each with a 95 % stratified-bootstrap percentile CI
  (:func:`~stigmarl.analysis.stats.stratified_bootstrap_ci`): the strata are the evaluation
  maps, so a resample redraws, for every map, that map's runs (one per seed) with replacement,
  and pools the maps. :data:`BOOTSTRAP_RESAMPLES` resamples from
  ``np.random.default_rng(BOOTSTRAP_SEED)``, a fresh generator for every interval. As in
  rliable (maps in the role of its tasks), the interval is conditional on the study's set of
  evaluation maps: it measures the spread over run seeds only, so a method whose runs on a
  map do not depend on the seed gets a zero-width interval; more maps, not this interval,
  answer how far the numbers generalise to other maps.
- Every method against the study's reference in the same condition: Welch's t, df and p
  (:func:`~stigmarl.analysis.stats.welch` on the pooled runs), ``p_holm`` (Holm's correction
  over every comparison of the study, all conditions and metrics together), Cohen's d, and
  the stratified-bootstrap CI of ``mean(method) - mean(reference)``
  (:func:`~stigmarl.analysis.stats.stratified_diff_ci`). The maps are shared, so the samples
  are not truly independent; like the reproduction report, we treat them as independent.

Numbers in the CSV files are ``repr`` of Python floats (``nan`` when undefined).
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from stigmarl.analysis.document import (
    Block,
    Fig,
    Heading,
    Items,
    Para,
    Table,
    render_html,
    render_markdown,
)
from stigmarl.analysis.figures import render_figure
from stigmarl.analysis.readings import (
    ALPHA,
    PAPER_COLUMNS,
    claim_columns,
    claim_rows,
    paper_rows,
)
from stigmarl.analysis.stats import (
    STATISTICS,
    cohens_d,
    holm,
    stratified_bootstrap_ci,
    stratified_diff_ci,
    welch,
)
from stigmarl.io import atomic_write_bytes, atomic_write_text
from stigmarl.methods import get_method

if TYPE_CHECKING:
    from stigmarl.experiments.study import Study

__all__ = ["comparison_rows", "summary_rows", "write_study_analysis"]

BOOTSTRAP_SEED = 0
BOOTSTRAP_RESAMPLES = 2000
CONFIDENCE = 0.95

METRIC_LABELS = {
    "coverage_pct": "Coverage (%)",
    "victims_pct": "Victims found (%)",
    "first_victim_step": "Time to first victim (steps)",
    "first_victim_found": "First victim found (fraction)",
    "steps_to_90_coverage": "Steps to 90 % coverage",
    "collisions": "Collisions",
    "hazard_entries": "Hazard entries",
    "team_return": "Team return",
}


def _values(rows: Sequence[dict], metric: str) -> tuple[np.ndarray, list[int]]:
    """The ``metric`` values of ``rows`` and their maps; a run without the metric (a fault
    metric of a condition whose model is off, ``coverage_at_first_failure`` of a run where no
    drone failed) is left out."""
    kept = [r for r in rows if r.get(metric) is not None]
    return (
        np.array([float(r[metric]) for r in kept], dtype=np.float64),
        [int(r["map_index"]) for r in kept],
    )


def _groups(records: Sequence[dict]) -> dict[tuple[str, str], list[dict]]:
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        groups.setdefault((r["condition"], r["method"]), []).append(r)
    return groups


def _head(study: Study, cond_id: str) -> dict[str, Any]:
    cond = next(c for c in study.conditions if c.id == cond_id)
    return {"condition": cond.id, **cond.values, **cond.comm.as_dict()}


def summary_rows(study: Study, records: Sequence[dict]) -> list[dict[str, Any]]:
    """One row per condition x method x metric (module docstring)."""
    groups = _groups(records)
    rows = []
    for cond in study.conditions:
        for method in study.methods:
            runs = groups.get((cond.id, method), [])
            for metric in study.metrics:
                x, maps = _values(runs, metric)
                row = {**_head(study, cond.id), "method": method, "metric": metric, "n": x.size}
                for name, fn in STATISTICS.items():
                    row[name] = float(fn(x[None, :])[0]) if x.size else float("nan")
                    lo, hi = stratified_bootstrap_ci(
                        x, maps, name, BOOTSTRAP_SEED, BOOTSTRAP_RESAMPLES, CONFIDENCE
                    )
                    row[f"{name}_ci_low"], row[f"{name}_ci_high"] = lo, hi
                rows.append(row)
    return rows


def comparison_rows(study: Study, records: Sequence[dict]) -> list[dict[str, Any]]:
    """Every method against the reference, per condition and metric (module docstring)."""
    groups = _groups(records)
    rows = []
    for cond in study.conditions:
        ref = groups.get((cond.id, study.reference), [])
        for method in study.methods:
            if method == study.reference:
                continue
            runs = groups.get((cond.id, method), [])
            for metric in study.metrics:
                x, mx = _values(runs, metric)
                y, my = _values(ref, metric)
                lo, hi = stratified_diff_ci(
                    x, mx, y, my, BOOTSTRAP_SEED, BOOTSTRAP_RESAMPLES, CONFIDENCE
                )
                diff = float(x.mean() - y.mean()) if x.size and y.size else float("nan")
                rows.append(
                    {
                        **_head(study, cond.id),
                        "method": method,
                        "reference": study.reference,
                        "metric": metric,
                        "n": x.size,
                        "n_reference": y.size,
                        "mean_diff": diff,
                        "diff_ci_low": lo,
                        "diff_ci_high": hi,
                        **welch(x, y),
                        "cohens_d": cohens_d(x, y),
                    }
                )
    for row, adjusted in zip(rows, holm([r["p"] for r in rows]), strict=True):
        row["p_holm"] = adjusted
    return rows


def _csv(rows: Sequence[dict], columns: Sequence[str]) -> str:
    import csv

    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(columns)
    for r in rows:
        writer.writerow(
            [
                repr(float(v))
                if isinstance(v, float)
                else v
                if isinstance(v, str)
                else json.dumps(v)
                for v in (r[c] for c in columns)
            ]
        )
    return text.getvalue()


# ---------------------------------------------------------------------- figures
def _hashable(value: Any) -> Any:
    """A factor's value as a set member or dict key: a list or table (``failure_schedule``'s
    pairs) as its JSON text, anything else as it is."""
    return json.dumps(value) if isinstance(value, list | dict) else value


def _axis_values(study: Study, key: str) -> list[Any]:
    values: list[Any] = []
    for cond in study.conditions:
        if cond.values[key] not in values:
            values.append(cond.values[key])
    return values


MAX_PANELS = 6
"""Most panels of a factor figure (:func:`factor_figure`)."""


def _sliced(study: Study, key: str) -> bool:
    """Whether :func:`factor_figure` of ``key`` shows only the slice through the other axes'
    defaults: one panel per combination of their values would be more than
    :data:`MAX_PANELS`."""
    others = [k for k in study.axes if k != key]
    combos = {(*(_hashable(c.values[k]) for k in others), c.comm) for c in study.conditions}
    return len(combos) > MAX_PANELS


def _anchor(study: Study, key: str) -> Any:
    """``key``'s default, if a condition takes it, else its first value."""
    values = _axis_values(study, key)
    return study.defaults.get(key) if study.defaults.get(key) in values else values[0]


def factor_figure(study: Study, summary: Sequence[dict], key: str, stat: str = "mean"):
    """Each metric (rows) against ``key``'s values (an axis, ``Study.axes``), one panel per
    combination of the other axes and the comm condition that occurs (columns), one line per
    method with its ``stat`` and CI band. With more combinations than :data:`MAX_PANELS`,
    only the conditions whose other axes take their defaults (``Study.defaults``; an axis
    without its default: its first value): one panel per comm condition."""
    others = [k for k in study.axes if k != key]
    conditions = study.conditions
    sliced = _sliced(study, key)
    if sliced:
        conditions = tuple(
            c for c in conditions if all(c.values[k] == _anchor(study, k) for k in others)
        )
    panels = list(
        dict.fromkeys(
            (*(_hashable(c.values[k]) for k in others), (c.comm.mode, c.comm.dropout))
            for c in conditions
        )
    )
    xs = _axis_values(study, key)
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in xs)
    pos = np.array(xs if numeric else range(len(xs)), dtype=np.float64)
    # (categorical values, e.g. condition labels: a wider panel and slanted names)
    width = 3.4 if numeric else max(3.4, 0.45 * len(xs))
    fig = Figure(figsize=(width * len(panels), 2.6 * len(study.metrics)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(study.metrics), len(panels), squeeze=False)
    index = {(r["condition"], r["method"], r["metric"]): r for r in summary}
    for col, panel in enumerate(panels):
        *fixed, (mode, dropout) = panel
        conds = {}
        for cond in conditions:
            same = all(_hashable(cond.values[k]) == v for k, v in zip(others, fixed, strict=True))
            if same and (cond.comm.mode, cond.comm.dropout) == (mode, dropout):
                conds[xs.index(cond.values[key])] = cond.id
        title = (
            f"{mode}; other factors at their defaults"
            if sliced
            else ", ".join([*(f"{k}={v}" for k, v in zip(others, fixed, strict=True)), mode])
        )
        for row, metric in enumerate(study.metrics):
            ax = axes[row][col]
            for method in study.methods:
                m = get_method(method)
                pts = [(pos[i], index[conds[i], method, metric]) for i in sorted(conds)]
                x = np.array([p for p, _ in pts])
                y = np.array([r[stat] for _, r in pts])
                lo = np.array([r[f"{stat}_ci_low"] for _, r in pts])
                hi = np.array([r[f"{stat}_ci_high"] for _, r in pts])
                ax.plot(x, y, marker="o", color=m.colour, label=m.label)
                ax.fill_between(x, lo, hi, color=m.colour, alpha=0.2, linewidth=0)
            if numeric:
                ax.set_xticks(pos, [str(v) for v in xs])
            else:
                ax.set_xticks(pos, [str(v) for v in xs], rotation=40, ha="right", fontsize=7)
            ax.set_xlabel(key)
            if col == 0:
                ax.set_ylabel(METRIC_LABELS.get(metric, metric))
            if row == 0:
                ax.set_title(title, fontsize=9)
    axes[0][0].legend(fontsize=7)
    return fig


def heatmap_figure(study: Study, summary: Sequence[dict], metric: str):
    """For a study with two axes: ``metric``'s mean over the grid of the two axes' values, one
    panel per method (columns) and comm condition (rows), the value written in each cell."""
    kx, ky = study.axes
    xs, ys = _axis_values(study, kx), _axis_values(study, ky)
    comms = list(dict.fromkeys(c.comm for c in study.conditions))
    index = {(r["condition"], r["method"], r["metric"]): r for r in summary}
    fig = Figure(
        figsize=(2.2 + 0.55 * len(xs) * len(study.methods), 0.6 + 0.5 * len(ys) * len(comms)),
        layout="constrained",
    )
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(comms), len(study.methods), squeeze=False)
    values = [r["mean"] for r in summary if r["metric"] == metric and np.isfinite(r["mean"])]
    lo, hi = (min(values), max(values)) if values else (0.0, 1.0)
    image = None
    for row, comm in enumerate(comms):
        for col, method in enumerate(study.methods):
            grid = np.full((len(ys), len(xs)), np.nan)
            for cond in study.conditions:
                if cond.comm == comm:
                    i, j = ys.index(cond.values[ky]), xs.index(cond.values[kx])
                    grid[i, j] = index[cond.id, method, metric]["mean"]
            ax = axes[row][col]
            image = ax.imshow(grid, origin="lower", cmap="viridis", vmin=lo, vmax=hi, aspect="auto")
            for (i, j), v in np.ndenumerate(grid):
                if np.isfinite(v):
                    light = hi > lo and (v - lo) / (hi - lo) > 0.6  # viridis is light there
                    colour = "black" if light else "white"
                    ax.text(j, i, f"{v:.0f}", ha="center", va="center", fontsize=6, color=colour)
            ax.set_xticks(range(len(xs)), [str(v) for v in xs], fontsize=7)
            ax.set_yticks(range(len(ys)), [str(v) for v in ys], fontsize=7)
            ax.set_xlabel(kx, fontsize=7)
            if col == 0:
                ax.set_ylabel(f"{ky} ({comm})" if len(comms) > 1 else ky, fontsize=7)
            if row == 0:
                ax.set_title(get_method(method).label, fontsize=8)
    fig.colorbar(image, ax=axes, label=METRIC_LABELS.get(metric, metric), shrink=0.8)
    return fig


# ---------------------------------------------------------------------- report
def _fmt(v: float, nd: int = 2) -> str:
    return "—" if not np.isfinite(v) else f"{v:.{nd}f}"


def _ci(r: Mapping, name: str) -> str:
    return f"{_fmt(r[name])} [{_fmt(r[name + '_ci_low'])}, {_fmt(r[name + '_ci_high'])}]"


def _p(v: float) -> str:
    return "—" if not np.isfinite(v) else ("< 0.001" if v < 0.001 else f"{v:.3f}")


def _blocks(study, summary, comparisons, figs, meta, paper=None) -> list[Block]:
    blocks: list[Block] = [
        Heading(f"stigmarl — study {study.name}", level=1),
        Para(
            f"{len(study.conditions)} conditions x {len(study.methods)} methods, "
            f"{study.spec['seeds']} seeds x {study.spec['maps']} evaluation maps per method and "
            f"condition (eval seed {study.spec['eval_seed']}), preset `{study.spec['preset']}`; "
            f"{meta['jobs']} distinct jobs (a job that several conditions share runs once)."
        ),
        Para(
            "Per condition and method: mean, sample std and interquartile mean (IQM, "
            "`scipy.stats.trim_mean(x, 0.25)`) over the pooled runs, each with a 95 % "
            "stratified-bootstrap percentile CI (strata: evaluation maps; within each map the "
            f"runs are resampled with replacement, maps pooled; {BOOTSTRAP_RESAMPLES} "
            f"resamples, seed {BOOTSTRAP_SEED}). The maps are fixed, like rliable's tasks: an "
            "interval shows the spread over run seeds on these maps (zero width for a method "
            "whose runs do not depend on the seed), not over other maps. Comparisons: each "
            "method minus the reference "
            f"`{study.reference}`, Welch's t-test (`scipy.stats.ttest_ind`, `equal_var=False`) "
            "with p Holm-corrected over every comparison of the study, Cohen's d (pooled SD), "
            "and the stratified-bootstrap CI of the mean difference."
        ),
        *(
            [Para(f"Every condition sets ([base]): {_base_text(kept)}.")]
            if (kept := {k: v for k, v in study.spec["base"].items() if k not in study.factors})
            else []
        ),
        Heading("Conditions"),
        Table(
            ("Condition", *study.factors, "comm"),
            tuple(
                (c.id, *(str(v) for v in c.values.values()), str(c.comm)) for c in study.conditions
            ),
        ),
    ]
    jobs = {(c.id, m): _method_jobs(c, m) for c in study.conditions for m in study.methods}
    shown = _first_of_runs(summary, lambda r: (r["metric"], jobs[r["condition"], r["method"]]))
    if len(shown) < len(summary):
        blocks.append(
            Para(
                "A method's row is shown once per distinct set of runs, under the first "
                "condition that has it: a condition that changes none of that method's jobs "
                "(a key it does not read) repeats the same numbers. `summary.csv` and "
                "`comparisons.csv` list every condition."
            )
        )
    for metric in study.metrics:
        blocks.append(Heading(f"Summary — {METRIC_LABELS.get(metric, metric)}"))
        blocks.append(
            Table(
                ("Condition", "Method", "n", "Mean [95 % CI]", "IQM [95 % CI]", "Std"),
                tuple(
                    (
                        r["condition"],
                        get_method(r["method"]).label,
                        str(r["n"]),
                        _ci(r, "mean"),
                        _ci(r, "iqm"),
                        _fmt(r["std"]),
                    )
                    for r in shown
                    if r["metric"] == metric
                ),
            )
        )
    ref = study.reference
    pairs = _first_of_runs(
        comparisons,
        lambda r: (r["metric"], jobs[r["condition"], r["method"]], jobs[r["condition"], ref]),
    )
    blocks.append(Heading(f"Comparisons with {get_method(study.reference).label}"))
    blocks.append(
        Table(
            ("Condition", "Method", "Metric", "Δ mean [95 % CI]", "t", "df", "p", "p (Holm)", "d"),
            tuple(
                (
                    r["condition"],
                    get_method(r["method"]).label,
                    r["metric"],
                    f"{_fmt(r['mean_diff'])} [{_fmt(r['diff_ci_low'])}, {_fmt(r['diff_ci_high'])}]",
                    _fmt(r["t"]),
                    _fmt(r["df"], 1),
                    _p(r["p"]),
                    _p(r["p_holm"]),
                    _fmt(r["cohens_d"]),
                )
                for r in pairs
            ),
        )
    )
    blocks.append(Heading("Figures"))
    for name, (caption, png) in figs.items():
        blocks.append(Fig(name, caption, png))
    if not figs:
        blocks.append(Para("No figures: the study varies no key."))
    blocks.append(Heading("Run metadata"))
    blocks.append(Items(tuple(f"{k}: {v}" for k, v in meta.items())))
    if paper is not None:
        blocks.extend(_paper_blocks(study, *paper))
    return blocks


def _base_text(base: Mapping[str, Any]) -> str:
    """``[base]``'s keys (those no condition sets) as Markdown code spans ``key = value``
    (JSON values), in order."""
    return ", ".join(f"`{k} = {json.dumps(v)}`" for k, v in base.items())


def _method_jobs(cond, method: str) -> tuple[str, ...]:  # noqa: ANN001
    return tuple(j.key for j in cond.evals if j.method == method)


def _first_of_runs(rows: Sequence[dict], runs_of) -> list[dict]:  # noqa: ANN001
    """The rows whose ``runs_of(row)`` (the jobs behind the numbers) has not come before."""
    seen: set = set()
    out = []
    for r in rows:
        key = runs_of(r)
        if key not in seen:
            seen.add(key)
            out.append(r)
    return out


def _paper_blocks(study: Study, rows: Sequence[dict], claims: Sequence[dict]) -> list[Block]:
    """The report's last section: the paper table cell by cell, and the claim's answer."""
    paper = study.spec["paper"]
    ref = get_method(study.reference).label
    default = study.default_condition
    out: list[Block] = [
        Heading("Against the paper"),
        Para(
            f"Every cell of the paper's {paper['table'].replace('table', 'Table ')} that this "
            "study measures: the paper's mean (std), ours under the study's default reading "
            f"(condition {default.id if default else '—'}: "
            + ", ".join(f"{k}={v}" for k, v in study.defaults.items())
            + ") and under the reading of that method whose mean lands nearest the paper's, "
            "each with its 95 % CI (global comm; a reading names only the keys that change "
            "the method's runs, and the ones that differ from the default). `paper.csv` "
            "holds the same rows."
        ),
        Table(
            (
                "Method",
                "Metric",
                "Paper",
                "Default reading",
                "Nearest reading",
                "Nearest [95 % CI]",
            ),
            tuple(
                (
                    get_method(r["method"]).label,
                    METRIC_LABELS.get(r["metric"], r["metric"]),
                    f"{r['paper_mean']:.1f} ({r['paper_std']:.1f})",
                    _ci(
                        {
                            "m": r["default_mean"],
                            "m_ci_low": r["default_ci_low"],
                            "m_ci_high": r["default_ci_high"],
                        },
                        "m",
                    ),
                    r["nearest_reading"] or "—",
                    _ci(
                        {
                            "m": r["nearest_mean"],
                            "m_ci_low": r["nearest_ci_low"],
                            "m_ci_high": r["nearest_ci_high"],
                        },
                        "m",
                    ),
                )
                for r in rows
            ),
        ),
    ]
    beaten = " and ".join(get_method(m).label for m in paper["beats"])
    metrics = " and ".join(METRIC_LABELS.get(m, m).lower() for m in paper["on"])
    held = [c for c in claims if c["claim_holds"]]
    ahead = [c for c in claims if c["smallest_margin"] > 0]

    def reading(c: Mapping) -> str:
        changed = [f"{k}={c[k]}" for k in study.factors if c[k] != study.defaults.get(k)]
        return ", ".join(changed) or "the default reading"

    question = (
        f"Under which readings, if any, does {ref} beat {beaten} on {metrics}? "
        f"(Beats: a higher mean, with Holm-corrected Welch p < {ALPHA} over every comparison "
        "of the study.)"
    )
    if not claims:
        answer = "The study has no global-comm condition."
    elif held:
        answer = (
            f"In {len(held)} of the {len(claims)} global-comm conditions: "
            + "; ".join(f"{c['condition']} ({reading(c)})" for c in held)
            + "."
        )
    else:
        best = max(claims, key=lambda c: c["smallest_margin"])
        answer = (
            f"Under none of the {len(claims)} global-comm conditions. The nearest is "
            f"{best['condition']} ({reading(best)}), where {ref}'s smallest lead over them is "
            f"{best['smallest_margin']:.2f} points (negative: behind)."
        )
    answer += (
        f" Without the significance test, {ref}'s mean is above all of theirs on every one of "
        f"these metrics in {len(ahead)} of the {len(claims)} conditions. `paper_claim.csv` "
        "gives every condition's differences and p values."
    )
    out += [Para(question), Para(answer)]
    return out


SUMMARY_STATS = tuple(f"{s}{suffix}" for s in STATISTICS for suffix in ("", "_ci_low", "_ci_high"))


def write_study_analysis(
    out: str | Path, study: Study, records: Sequence[dict], meta: Mapping[str, Any]
) -> None:
    """Write ``summary.csv``, ``comparisons.csv``, ``figures/by_<key>.png|svg`` (one per
    axis; with two axes also ``figures/heatmap_<metric>.png|svg``), with a ``[paper]``
    section ``paper.csv`` and ``paper_claim.csv`` (:mod:`stigmarl.analysis.readings`), and
    ``report.md`` / ``report.html`` under ``out``."""
    out = Path(out)
    head = ("condition", *study.factors, "comm", "dropout")
    summary = summary_rows(study, records)
    comparisons = comparison_rows(study, records)
    atomic_write_text(
        out / "summary.csv", _csv(summary, (*head, "method", "metric", "n", *SUMMARY_STATS))
    )
    comp_cols = (*head, "method", "reference", "metric", "n", "n_reference", "mean_diff")
    comp_cols += ("diff_ci_low", "diff_ci_high", "t", "df", "p", "p_holm", "cohens_d")
    atomic_write_text(out / "comparisons.csv", _csv(comparisons, comp_cols))
    figs: dict[str, tuple[str, bytes]] = {}
    for key in study.axes:
        name = f"by_{key}"
        png = _write_figure(factor_figure(study, summary, key), out / "figures", name)
        panels = (
            "the other factors at their defaults"
            if _sliced(study, key)
            else "one panel per value of the other factors"
        )
        caption = (
            f"Each metric against {key}: mean over the pooled runs with its 95 % "
            f"stratified-bootstrap CI band, one line per method; {panels}."
        )
        figs[name] = (caption, png)
    if len(study.axes) == 2:
        for metric in study.metrics:
            name = f"heatmap_{metric}"
            png = _write_figure(heatmap_figure(study, summary, metric), out / "figures", name)
            caption = (
                f"{METRIC_LABELS.get(metric, metric)}: mean over the pooled runs for every "
                f"{study.axes[0]} x {study.axes[1]} condition, one panel per method."
            )
            figs[name] = (caption, png)
    paper = None
    if "paper" in study.spec:
        rows = paper_rows(study, summary)
        claims = claim_rows(study, comparisons)
        atomic_write_text(out / "paper.csv", _csv(rows, PAPER_COLUMNS))
        atomic_write_text(out / "paper_claim.csv", _csv(claims, claim_columns(study)))
        paper = (rows, claims)
    blocks = _blocks(study, summary, comparisons, figs, dict(meta), paper)
    atomic_write_text(out / "report.md", render_markdown(blocks))
    atomic_write_text(out / "report.html", render_html(blocks))


def _write_figure(fig: Figure, folder: Path, name: str) -> bytes:
    """Write ``fig`` as ``folder/name.png`` and ``.svg``; return the PNG's bytes."""
    png, svg = render_figure(fig)
    fig.clear()
    atomic_write_bytes(folder / f"{name}.png", png)
    atomic_write_bytes(folder / f"{name}.svg", svg)
    return png


def cost_fit(work: Sequence[float], seconds: Sequence[float]) -> tuple[float, float]:
    """``(exponent, prefactor)`` of the least-squares line ``log s = b log w + log a`` through
    the points with ``w, s > 0`` (``np.polyfit`` of degree 1 on the logs); NaN for fewer than
    two distinct ``w``."""
    w = np.asarray(work, dtype=np.float64)
    s = np.asarray(seconds, dtype=np.float64)
    keep = (w > 0) & (s > 0)
    if np.unique(w[keep]).size < 2:
        return float("nan"), float("nan")
    slope, intercept = np.polyfit(np.log(w[keep]), np.log(s[keep]), 1)
    return float(slope), float(np.exp(intercept))


def write_timing_figure(out: str | Path, rows: Sequence[Mapping[str, Any]]) -> float:
    """``timing.png``: seconds per evaluation episode against cells x drones x steps, log-log,
    one colour per method, with the fitted line of every method together; returns the fitted
    exponent (NaN when it cannot be fitted, and then no figure). ``rows`` are ``timing.csv``
    rows; the figure, like that file, differs between runs."""
    evals = [r for r in rows if r["kind"] == "eval"]
    work = [r["cells"] * r["drones"] * r["steps"] for r in evals]
    secs = [r["seconds_per_episode"] for r in evals]
    exponent, prefactor = cost_fit(work, secs)
    path = Path(out) / "timing.png"
    if not np.isfinite(exponent):
        path.unlink(missing_ok=True)
        return exponent
    fig = Figure(figsize=(5.0, 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for method in dict.fromkeys(r["method"] for r in evals):
        m = get_method(method)
        pts = [(w, s) for w, s, r in zip(work, secs, evals, strict=True) if r["method"] == method]
        ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=12, color=m.colour, label=m.label)
    line = np.array([min(work), max(work)], dtype=np.float64)
    ax.plot(
        line, prefactor * line**exponent, color="black", lw=1, label=f"fit: exponent {exponent:.2f}"
    )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("cells x drones x steps")
    ax.set_ylabel("seconds per evaluation episode")
    ax.legend(fontsize=7)
    png, _ = render_figure(fig)
    fig.clear()
    atomic_write_bytes(path, png)
    return exponent
