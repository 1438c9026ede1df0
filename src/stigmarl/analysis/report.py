"""The reproduction report: tables, figures, ``report.md`` and a self-contained ``report.html``.

The report is built once as a list of blocks (headings, paragraphs, lists, tables, figures)
and rendered twice, to Markdown and to HTML, so the two always say the same thing. The HTML
is self-contained: inline CSS, figures embedded as base64 PNG data URIs, no scripts and no
external resources. The block types and the two writers are in
:mod:`stigmarl.analysis.document`; this module holds what the report says.

Determinism: every part of the report is a function of ``(records, curves, train_logs,
meta)``. Nothing in it reads the clock or the machine; whatever differs between two runs of
the same inputs (wall times, host, dates) can only come from ``meta``, and ``meta`` is
rendered only in the final "Run metadata" section. Identical inputs give byte-identical
files.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stigmarl.analysis.deep import DeepLogs, write_deep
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
from stigmarl.analysis.figures import FIGURE_CAPTIONS, FIGURES, FigureSet, write_figures
from stigmarl.analysis.tables import (
    PAPER_TABLE4,
    PAPER_WELCH,
    TABLE4_METRICS,
    TABLE5_METRICS,
    TABLE6_METHODS,
    TABLE6_METRICS,
    build_tables,
    method_label,
    method_order,
    write_tables,
)
from stigmarl.config import LOCAL_COMM_KEYS
from stigmarl.io import atomic_write_text

__all__ = ["METADATA_HEADING", "build_blocks", "render_html", "render_markdown", "write_report"]

METADATA_HEADING = "Run metadata"
"""Heading of the final section, the only one that renders ``meta``."""

METRIC_LABELS = {
    "coverage_pct": "Coverage (%)",
    "victims_pct": "Victims (%)",
    "first_victim_step": "1st victim (steps)",
}
METHOD_ORDER = ("random", "frontier", "stigmergy", "rl_only", "hybrid", "no_gradient", "no_density")
"""The report's order of the paper's methods; other methods follow in registry order."""
BOOTSTRAP_RESAMPLES = 2000


# ----------------------------------------------------------------------------- formatting


def _num(v: float | int | None, nd: int = 2) -> str:
    if v is None:
        return "—"
    v = float(v)
    if math.isnan(v):
        return "n/a"
    return f"{v:.{nd}f}"


def _pm(mean: float | None, std: float | None, nd: int = 2) -> str:
    if mean is None:
        return "—"
    return f"{_num(mean, nd)} ± {_num(std, nd)}"


def _signed(v: float | None, nd: int = 2) -> str:
    if v is None:
        return "—"
    if math.isnan(float(v)):
        return "n/a"
    return f"{float(v):+.{nd}f}"


def _p(v: float) -> str:
    if math.isnan(v):
        return "n/a"
    return f"{v:.3g}"


def _seed_list(seeds: Sequence[int]) -> str:
    seeds = sorted(seeds)
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}–{seeds[-1]}"
    return ", ".join(str(s) for s in seeds)


def _meta_value(v: object) -> str:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_meta_value(x) for x in v) + "]"
    return str(v)


def _flatten(meta: Mapping, prefix: str = "") -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    for key, value in meta.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.extend(_flatten(value, f"{name}."))
        else:
            out.append((name, _meta_value(value)))
    return out


# ----------------------------------------------------------------------------- sections


def _intro(
    records: Sequence[dict], curves: np.ndarray, train_logs: Mapping, meta: Mapping
) -> list[Block]:
    groups: dict[tuple[str, str, float], dict[str, set[int]]] = {}
    runs: dict[tuple[str, str, float], int] = {}
    for r in records:
        key = (r["method"], r["comm"], float(r["dropout"]))
        g = groups.setdefault(key, {"seeds": set(), "maps": set()})
        g["seeds"].add(int(r["run_seed"]))
        g["maps"].add(int(r["map_index"]))
        runs[key] = runs.get(key, 0) + 1
    rank = method_order(METHOD_ORDER)

    def order(key: tuple[str, str, float]) -> tuple:
        method, comm, dropout = key
        return (comm != "global", *rank(method), dropout)

    run_rows = tuple(
        (
            method_label(m),
            f"`{m}`",
            comm,
            _num(100.0 * d, 0),
            _seed_list(groups[(m, comm, d)]["seeds"]),
            str(len(groups[(m, comm, d)]["maps"])),
            str(runs[(m, comm, d)]),
        )
        for (m, comm, d) in sorted(groups, key=order)
    )
    preset = meta.get("preset") if isinstance(meta.get("preset"), str) else None
    steps = int(np.asarray(curves).shape[1]) if np.asarray(curves).ndim == 2 else 0
    text = (
        "This report compares our reimplementation of “Directional Pheromone Gradient "
        "Observations for Decentralized Multi-Agent Reinforcement Learning in Swarm Drone "
        "Search and Rescue” (preprint, 2026) with the paper's Tables 4–6, its Welch tests "
        "and Figs. 2–6. "
    )
    text += f"Preset: `{preset}`. " if preset else ""
    text += (
        f"{len(records)} evaluation runs"
        + (f" of {steps} steps each" if steps else "")
        + "; the main evaluation uses global communication, the dropout sweep local "
        "communication. Rule-based methods use policy seeds in place of training seeds."
    )
    blocks: list[Block] = [Heading("What was run"), Para(text)]
    faults = meta.get("fault_models")
    if isinstance(faults, Mapping) and faults:
        blocks.append(Para(_faults_text(faults)))
    if run_rows:
        blocks.append(
            Table(("Method", "Name", "Comm", "Dropout (%)", "Seeds", "Maps", "Runs"), run_rows)
        )
    training = []
    by_method: dict[str, list[int]] = {}
    for (method, _seed), log in sorted(train_logs.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        by_method.setdefault(method, []).append(int(np.asarray(log).size))
    for method in sorted(by_method, key=rank):
        lens = by_method[method]
        eps = str(lens[0]) if min(lens) == max(lens) else f"{min(lens)}–{max(lens)}"
        training.append(
            f"{method_label(method)} (`{method}`): {len(lens)} training seed"
            f"{'s' if len(lens) != 1 else ''} × {eps} episodes"
        )
    if training:
        blocks.append(Para("Training logs (team return per training episode):"))
        blocks.append(Items(tuple(training)))
    else:
        blocks.append(Para("No training logs were given."))
    return blocks


def _faults_text(faults: Mapping[str, Any]) -> str:
    """The sentence naming the fault and sensing models a run's evaluations ran under."""
    keys = ", ".join(f"`{k} = {json.dumps(v)}`" for k, v in faults.items())
    links = [k for k in faults if k in LOCAL_COMM_KEYS]
    text = f"Fault and sensing models on (README, “Fault and sensing models”): {keys}. "
    if links:
        text += (
            f"{', '.join(f'`{k}`' for k in links)} {'acts' if len(links) == 1 else 'act'} on "
            "the local-comm runs only (global communication has no links). "
        )
    return text + "The evaluations run under them; the training runs without them."


_COLUMN_NOTE = (
    "“Ours, pooled” is the mean ± sample std (ddof = 1) over all runs; “ours, across seeds” "
    "the mean ± sample std of the per-seed means (n/a with one seed); “paper” the paper's "
    "value (its captions say mean ± std across 5 seeds); Δ = our pooled mean − the paper's "
    "mean."
)


def _summary_table(rows: Sequence[dict], metrics: Sequence[str]) -> Table:
    out = []
    for row in rows:
        for metric in metrics:
            out.append(
                (
                    method_label(row["method"]),
                    METRIC_LABELS[metric],
                    f"{_pm(row[f'{metric}_mean_pooled'], row[f'{metric}_std_pooled'])} "
                    f"(n = {row['n_runs']})",
                    f"{_pm(row[f'{metric}_mean_seeds'], row[f'{metric}_std_seeds'])} "
                    f"(n = {row['n_seeds']})",
                    _pm(row[f"{metric}_paper_mean"], row[f"{metric}_paper_std"], 1),
                    _signed(row[f"{metric}_diff"]),
                )
            )
    headers = ("Method", "Metric", "Ours, pooled", "Ours, across seeds", "Paper", "Δ")
    return Table(headers, tuple(out))


def _table4(rows: Sequence[dict]) -> list[Block]:
    blocks: list[Block] = [Heading("Table 4 — benchmark (global comm)")]
    if not rows:
        return blocks + [Para("No global-comm runs of the benchmark methods in the data.")]
    missing = [m for m in PAPER_TABLE4 if m not in {r["method"] for r in rows}]
    blocks += [Para(_COLUMN_NOTE), _summary_table(rows, TABLE4_METRICS)]
    found = "; ".join(
        f"{method_label(r['method'])} {_num(r['first_victim_found_pct'], 1)} %" for r in rows
    )
    blocks.append(
        Para(
            "Time to first victim: a run that detects no victim counts `max_steps` (it is not "
            f"dropped). Runs with at least one detection: {found}."
        )
    )
    if missing:
        blocks.append(Para("Not in the data (skipped): " + ", ".join(f"`{m}`" for m in missing)))
    return blocks


def _table5(rows: Sequence[dict]) -> list[Block]:
    blocks: list[Block] = [Heading("Table 5 — ablation (global comm)")]
    if not rows:
        return blocks + [Para("No global-comm runs of hybrid, no_gradient or no_density.")]
    blocks += [Para(_COLUMN_NOTE), _summary_table(rows, TABLE5_METRICS)]
    missing = [
        m for m in ("hybrid", "no_gradient", "no_density") if m not in {r["method"] for r in rows}
    ]
    if missing:
        blocks.append(Para("Not in the data (skipped): " + ", ".join(f"`{m}`" for m in missing)))
    return blocks


def _table6(rows: Sequence[dict]) -> list[Block]:
    blocks: list[Block] = [Heading("Table 6 — communication-dropout sweep (local comm)")]
    if not rows:
        return blocks + [
            Para("No dropout sweep in the data (no local-comm runs of hybrid or rl_only).")
        ]
    blocks.append(
        Para(
            "Each drone keeps its own pheromone map and max-merges it over the links that are "
            "up; every link within range fails independently each step with the given "
            "probability. The paper gives means only (no std). Δ = our pooled mean − the "
            "paper's mean."
        )
    )
    out = []
    for row in rows:
        for meth in TABLE6_METHODS:
            cells = [
                f"{_num(row['dropout_pct'], 0)} %",
                method_label(meth),
                str(row[f"{meth}_n_runs"]),
            ]
            for metric in TABLE6_METRICS:
                k = f"{meth}_{metric}"
                cells += [
                    _pm(row[f"{k}_mean_pooled"], row[f"{k}_std_pooled"]),
                    _pm(row[f"{k}_mean_seeds"], row[f"{k}_std_seeds"]),
                    _num(row[f"{k}_paper"], 1),
                    _signed(row[f"{k}_diff"]),
                ]
            out.append(tuple(cells))
    headers = (
        "Dropout",
        "Method",
        "Runs",
        "Coverage, pooled",
        "Coverage, across seeds",
        "Coverage, paper",
        "Δ coverage",
        "Victims, pooled",
        "Victims, across seeds",
        "Victims, paper",
        "Δ victims",
    )
    blocks.append(Table(headers, tuple(out)))
    return blocks


def _welch(rows: Sequence[dict], seed: int) -> list[Block]:
    blocks: list[Block] = [Heading("Welch tests — hybrid vs each other method (global comm)")]
    if not rows:
        return blocks + [Para("Not computed: hybrid or every other method is absent.")]
    blocks.append(
        Para(
            "Pooled runs of each method; two-sided Welch t-test (`scipy.stats.ttest_ind`, "
            "`equal_var=False`) with the Welch–Satterthwaite df; Cohen's d with the pooled SD; "
            f"95 % percentile bootstrap CI of the mean difference ({BOOTSTRAP_RESAMPLES} "
            f"resamples, seed {seed}, the two methods resampled independently). Δ = mean(hybrid) "
            "− mean(other). The evaluation maps are shared by all methods, so a paired test "
            "would be possible; like the paper we treat the samples as independent."
        )
    )
    out = tuple(
        (
            f"hybrid vs {method_label(r['other'])}",
            METRIC_LABELS[r["metric"]],
            _signed(r["mean_diff"]),
            f"[{_num(r['ci_low'])}, {_num(r['ci_high'])}]",
            _num(r["t"]),
            _num(r["df"], 1),
            _p(r["p"]),
            _num(r["cohens_d"]),
            f"{r['n_hybrid']} / {r['n_other']}",
            _num(r["paper_t"]),
            _num(r["paper_df"], 0),
            _num(r["paper_d"]),
        )
        for r in rows
    )
    headers = (
        "Comparison",
        "Metric",
        "Δ mean",
        "95 % CI",
        "t",
        "df",
        "p",
        "Cohen's d",
        "n (hybrid / other)",
        "Paper t",
        "Paper df",
        "Paper d",
    )
    blocks.append(Table(headers, out))
    return blocks


def _figures(figs: FigureSet) -> list[Block]:
    blocks: list[Block] = [Heading("Figures")]
    for name in FIGURES:
        if name in figs.png:
            blocks.append(Fig(name, FIGURE_CAPTIONS[name], figs.png[name]))
    if figs.skipped:
        blocks.append(Para("Figures not drawn because their data is absent:"))
        blocks.append(Items(tuple(f"`{n}`: {reason}" for n, reason in figs.skipped.items())))
    return blocks


def _paper_welch_check() -> list[str]:
    """Welch t, df and d recomputed from Table 4's means and stds with n = 150 per method."""
    out = []
    n = 150
    for metric in ("coverage_pct", "victims_pct"):
        (ma, sa), (mb, sb) = PAPER_TABLE4["hybrid"][metric], PAPER_TABLE4["rl_only"][metric]
        va, vb = sa**2 / n, sb**2 / n
        t = (ma - mb) / math.sqrt(va + vb)
        df = (va + vb) ** 2 / (va**2 / (n - 1) + vb**2 / (n - 1))
        d = (ma - mb) / math.sqrt(((n - 1) * sa**2 + (n - 1) * sb**2) / (2 * n - 2))
        paper = PAPER_WELCH[("rl_only", metric)]
        out.append(
            f"{METRIC_LABELS[metric]}: t = {t:.2f}, df = {df:.1f}, d = {d:.2f} "
            f"(paper: t = {paper['t']:.2f}, df = {paper['df']:.0f}, d = {paper['d']:.2f})"
        )
    return out


def _inconsistencies() -> list[Block]:
    items = (
        "Table 5 / §4.4: removing neighbour density is said to “reduce” coverage by 0.2 pp "
        "“from 98.9 % to 99.2 %” and victim detection by 1.0 pp “from 93.3 % to 94.3 %”; both "
        "are increases, so the text contradicts its own table.",
        "Table 6's 0 % dropout row (hybrid 99.3 % coverage / 93.7 % victims, RL-only 84.4 % / "
        "73.7 %) differs from Table 4 (hybrid 98.9 % / 93.3 %, RL-only 81.8 % / 71.7 %). The "
        "paper does not say why. (The sweep uses per-drone local maps merged only over links "
        "within range, which is not the same as the global map of Table 4 even at 0 % "
        "dropout, so the two rows need not agree; the paper does not state this either.)",
        "Table 3 gives “18 vs 9” total state dimensions. 18 and 9 are the lengths of the "
        "continuous Eq. (2) observation vectors of hybrid and RL-only, not of Table 3's own "
        "discrete features: 8 rows for hybrid and 5 for RL-only (11 and 8 values counting the "
        "four obstacle bits one by one; τm, in Eq. (2), is not in Table 3).",
    )
    check = _paper_welch_check()
    return [
        Heading("Known inconsistencies in the paper"),
        Items(items),
        Para(
            "Our own arithmetic, from the paper's numbers only: Welch's t, df and Cohen's d "
            "recomputed from Table 4's hybrid and RL-only mean ± std with n = 150 runs each "
            "agree with the reported values to within the rounding of Table 4's one-decimal "
            "numbers, which suggests Table 4's ± is the std over the 150 "
            "pooled runs rather than “across 5 seeds” as its caption says:"
        ),
        Items(tuple(check)),
    ]


def _honesty() -> list[Block]:
    return [
        Heading("About these numbers"),
        Para(
            "Every value labelled “ours” is what the code produced for these records. No "
            "definition, parameter, seed or metric was tuned toward the paper's values; where "
            "the paper is silent the choices of SPEC.md and the README's “Modelling choices” "
            "were fixed before any comparison. Differences from the paper are reported as they "
            "are, not explained away."
        ),
        Para(
            "Which of the paper's unstated choices move which of these numbers (greedy or "
            "epsilon-greedy evaluation, training length, what the frontier baseline knows, "
            "whether the random walk hovers, shared or per-drone Q-tables) is the question of "
            "the study `studies/paper-sensitivity.toml` in the stigmarl repository: "
            "`stigmarl study studies/paper-sensitivity.toml` reports, for every Table 4 cell, "
            "the paper's value, ours under these readings and the reading that lands nearest "
            "the paper's, and whether hybrid beats frontier and stigmergy under any of them "
            "(README, “Studies”)."
        ),
    ]


def _metadata(meta: Mapping) -> list[Block]:
    blocks: list[Block] = [
        Heading(METADATA_HEADING),
        Para(
            "Package and dependency versions, configuration, machine and timings of this run. "
            "This is the only section that may differ between two runs of the same inputs."
        ),
    ]
    rows = tuple((f"`{k}`", v) for k, v in _flatten(meta))
    if rows:
        blocks.append(Table(("Key", "Value"), rows))
    else:
        blocks.append(Para("No metadata was given."))
    return blocks


def build_blocks(
    records: Sequence[dict],
    curves: np.ndarray,
    train_logs: Mapping[tuple[str, int], np.ndarray],
    meta: Mapping,
    tables: Mapping[str, list[dict]],
    figs: FigureSet,
    seed: int = 0,
    deep: Sequence[Block] = (),
) -> list[Block]:
    """The report as blocks, in order; the last section is :data:`METADATA_HEADING`.
    ``deep``: the section on the deep learners (:func:`stigmarl.analysis.deep.write_deep`)."""
    return [
        Heading("stigmarl — reproduction report", level=1),
        *_intro(records, curves, train_logs, meta),
        *_table4(tables["table4"]),
        *_table5(tables["table5"]),
        *_table6(tables["table6"]),
        *_welch(tables["welch"], seed),
        *deep,
        *_figures(figs),
        *_inconsistencies(),
        *_honesty(),
        *_metadata(meta),
    ]


# ----------------------------------------------------------------------------- entry point


def write_report(
    out_dir: str | Path,
    records: Sequence[dict],
    curves: np.ndarray,
    train_logs: Mapping[tuple[str, int], np.ndarray],
    meta: Mapping,
    *,
    seed: int = 0,
    deep_logs: DeepLogs | None = None,
) -> list[Path]:
    """Write the tables, figures, ``report.md`` and ``report.html`` under ``out_dir``.

    Args:
        out_dir: output folder (created if needed); files go to ``tables/``, ``figures/``
            and the folder itself.
        records: run records (``RECORD_COLUMNS`` dicts), one per evaluation run.
        curves: ``(runs, max_steps) float64`` coverage % after every step, row-aligned with
            ``records`` (an empty array skips Fig. 3).
        train_logs: ``{(method, seed): (episodes,) team return per training episode}``.
        meta: run metadata, rendered (flattened, in insertion order) only in the final
            section.
        seed: bootstrap seed of the Welch table.
        deep_logs: ``{(method, seed): (agent_steps, team_return)}`` per iteration of each
            deep method's training; with deep methods in ``records`` the report gains their
            section, tables and learning curves (:mod:`stigmarl.analysis.deep`).

    Returns:
        every written path: the four CSV tables, the PNG and SVG of each drawn figure, the
        deep learners' tables and figure (when there are deep runs), then ``report.md`` and
        ``report.html``.

    Raises:
        ValueError: if ``curves`` is non-empty and not row-aligned with ``records``.
    """
    out = Path(out_dir)
    records = list(records)
    curves = np.asarray(curves, dtype=np.float64)
    if curves.size and (curves.ndim != 2 or curves.shape[0] != len(records)):
        raise ValueError(f"curves: shape {curves.shape} does not match {len(records)} records")
    tables = build_tables(records, seed=seed)
    paths = write_tables(out, tables=tables)
    figs = write_figures(out, records, curves, train_logs)
    paths += figs.paths
    deep, deep_paths = write_deep(out, records, deep_logs or {}, seed=seed)
    paths += deep_paths
    blocks = build_blocks(records, curves, train_logs, meta, tables, figs, seed=seed, deep=deep)
    paths.append(atomic_write_text(out / "report.md", render_markdown(blocks)))
    paths.append(atomic_write_text(out / "report.html", render_html(blocks)))
    return paths
