"""The paper's Figures 2–6 regenerated from our runs (SPEC §10), as PNG and SVG.

Figures are built with :class:`matplotlib.figure.Figure` on the Agg canvas, never through
``pyplot``: no display is needed, no global figure registry is touched (so there is nothing
to close), and the process-wide backend is left alone. Each figure is drawn and saved inside
:func:`figure_style` (matplotlib's default style, whatever the user's ``matplotlibrc``, with a
fixed SVG hash salt), and saved without timestamps or version strings, so identical inputs
give byte-identical PNG and SVG files.

Conventions: bands and error bars are ± 1 sample std (``ddof=1``) and are left out where the
std is undefined (a single seed or run). The paper's values, where it gives them, are drawn
as black diamonds for comparison. (The deep learners' learning curves, which no paper figure
has, show a 95 % Student-t CI of the seeds' mean instead: :mod:`stigmarl.analysis.deep`.)
"""

from __future__ import annotations

import io
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib
import matplotlib.style
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from stigmarl.analysis.stats import moving_average, select, summary
from stigmarl.analysis.tables import (
    PAPER_TABLE4,
    PAPER_TABLE5,
    TABLE4_METHODS,
    TABLE5_METHODS,
    TABLE6_METHODS,
    local_dropouts,
    method_colour,
    method_label,
    method_order,
    paper_table6,
)
from stigmarl.io import atomic_write_bytes

__all__ = [
    "FIGURES",
    "FIGURE_CAPTIONS",
    "FigureSet",
    "fig2_training_reward",
    "fig3_coverage_over_time",
    "fig4_benchmark",
    "fig5_ablation",
    "fig6_dropout",
    "figure_style",
    "render_figure",
    "write_figures",
]

FIGURES = (
    "fig2_training_reward",
    "fig3_coverage_over_time",
    "fig4_benchmark",
    "fig5_ablation",
    "fig6_dropout",
)
"""File stems of the figures, in the paper's order."""

FIGURE_CAPTIONS = {
    "fig2_training_reward": "Fig. 2. Training reward: team return per training episode, "
    "100-episode uniform moving average, mean ± 1 std over training seeds.",
    "fig3_coverage_over_time": "Fig. 3. Area coverage over time (global comm), "
    "mean ± 1 std over evaluation runs.",
    "fig4_benchmark": "Fig. 4. Benchmark (global comm): coverage, victims found and time to "
    "first victim (lower is better), mean ± 1 std over runs; diamonds: the paper's Table 4.",
    "fig5_ablation": "Fig. 5. Ablation (global comm): coverage and victims found, mean ± 1 std "
    "over runs; diamonds: the paper's Table 5.",
    "fig6_dropout": "Fig. 6. Area coverage vs communication-link failure probability (local "
    "comm), mean ± 1 std over runs; diamonds: the paper's Table 6.",
}
"""One-sentence caption of each figure (used by the report)."""

LEARNED_ORDER = ("hybrid", "rl_only", "no_gradient", "no_density")
"""Order of the paper's learned methods in Fig. 2 (method colours and labels: the registry)."""
DPI = 120
PNG_METADATA = {"Software": None}
SVG_METADATA = {"Date": None, "Creator": "stigmarl"}
_RC = {"svg.hashsalt": "stigmarl", "svg.fonttype": "path", "font.size": 10.0}


@contextmanager
def figure_style() -> Iterator[None]:
    """Matplotlib's default style plus a fixed SVG hash salt, for this block only."""
    with matplotlib.style.context("default"), matplotlib.rc_context(_RC):
        yield


def _new_figure(width: float, height: float, ncols: int = 1) -> tuple[Figure, list[Axes]]:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, list(axes)


def _band(ax: Axes, x: np.ndarray, mean: np.ndarray, std: np.ndarray | None, color: str) -> None:
    if std is not None:
        ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, linewidth=0)


def fig2_training_reward(train_logs: Mapping[tuple[str, int], np.ndarray]) -> Figure | None:
    """Fig. 2: moving-average team return per training episode, mean ± 1 std over seeds.

    Args:
        train_logs: ``{(method, seed): (episodes,) team return per training episode}``.
            Learned methods are drawn in the order hybrid, rl_only, no_gradient, no_density,
            then any others in registry order (unregistered ones by name). Seeds of one method
            with different numbers of episodes are cut to the shortest.

    Returns:
        the figure, or ``None`` if there is no non-empty log. The window is
        ``min(100, episodes)``; point ``x`` is the mean of episodes ``x - window + 1 .. x``
        (1-based).
    """
    by_method: dict[str, list[np.ndarray]] = {}
    for method, seed in sorted(train_logs, key=lambda k: (k[0], int(k[1]))):
        log = np.asarray(train_logs[(method, seed)], dtype=np.float64).ravel()
        if log.size:
            by_method.setdefault(method, []).append(log)
    if not by_method:
        return None
    order = sorted(by_method, key=method_order(LEARNED_ORDER))
    with figure_style():
        fig, (ax,) = _new_figure(7.5, 4.5)
        windows = set()
        for method in order:
            logs = by_method[method]
            n = min(log.size for log in logs)
            window = min(100, n)
            windows.add(window)
            smooth = np.stack([moving_average(log[:n], window) for log in logs])
            x = np.arange(window, n + 1)
            mean = smooth.mean(axis=0)
            std = smooth.std(axis=0, ddof=1) if len(logs) > 1 else None
            color = method_colour(method)
            seeds = f"{len(logs)} seed{'s' if len(logs) > 1 else ''}"
            ax.plot(x, mean, color=color, linewidth=1.5, label=f"{method_label(method)} ({seeds})")
            _band(ax, x, mean, std, color)
        ax.set_xlabel("training episode")
        ax.set_ylabel("team return (100-episode moving average)")
        w = ", ".join(str(v) for v in sorted(windows))
        ax.set_title(f"Fig. 2 — Training reward (window {w} episodes, mean ± 1 std over seeds)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
    return fig


def fig3_coverage_over_time(records: Sequence[dict], curves: np.ndarray) -> Figure | None:
    """Fig. 3: coverage % after each step for the five benchmark methods (global comm).

    Args:
        records: run records, row-aligned with ``curves``.
        curves: ``(runs, max_steps) float64`` coverage % after every step.

    Returns:
        the figure (mean ± 1 std over each method's runs), or ``None`` if no benchmark
        method has a global-comm run or ``curves`` is empty.

    Raises:
        ValueError: if ``curves`` is not row-aligned with ``records``.
    """
    curves = np.asarray(curves, dtype=np.float64)
    if curves.ndim != 2 or curves.size == 0:
        return None
    if curves.shape[0] != len(records):
        raise ValueError(f"curves: {curves.shape[0]} rows for {len(records)} records")
    present = []
    for method in TABLE4_METHODS:
        idx = [i for i, r in enumerate(records) if r["method"] == method and r["comm"] == "global"]
        if idx:
            present.append((method, curves[idx]))
    if not present:
        return None
    with figure_style():
        fig, (ax,) = _new_figure(7.5, 4.5)
        x = np.arange(1, curves.shape[1] + 1)
        for method, c in present:
            mean = c.mean(axis=0)
            std = c.std(axis=0, ddof=1) if c.shape[0] > 1 else None
            color = method_colour(method)
            ax.plot(
                x,
                mean,
                color=color,
                linewidth=1.5,
                label=f"{method_label(method)} (n = {c.shape[0]})",
            )
            _band(ax, x, mean, std, color)
        ax.set_xlabel("step")
        ax.set_ylabel("area coverage (%)")
        ax.set_ylim(0, 105)
        ax.set_xlim(1, max(2, curves.shape[1]))
        ax.set_title("Fig. 3 — Coverage over time (global comm, mean ± 1 std over runs)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
    return fig


def _bars(
    ax: Axes,
    records: Sequence[dict],
    methods: Sequence[str],
    metric: str,
    paper: Mapping[str, Mapping[str, tuple[float, float]]],
    paper_label: str | None,
) -> None:
    x = np.arange(len(methods), dtype=np.float64)
    stats = [summary(records, m, metric, comm="global") for m in methods]
    mean = np.array([s["mean_pooled"] for s in stats])
    std = np.array([s["std_pooled"] for s in stats])
    ax.bar(x, mean, color=[method_colour(m) for m in methods], width=0.65)
    ok = np.isfinite(std)
    if ok.any():
        ax.errorbar(
            x[ok], mean[ok], yerr=std[ok], fmt="none", ecolor="black", capsize=4, linewidth=1
        )
    px = [i for i, m in enumerate(methods) if metric in paper.get(m, {})]
    if px:
        py = [paper[methods[i]][metric][0] for i in px]
        ax.scatter(x[px], py, marker="D", color="black", s=28, zorder=3, label=paper_label)
    ax.set_xticks(x, [method_label(m) for m in methods], rotation=25, ha="right")
    ax.grid(True, axis="y", alpha=0.3)


_BAR_PANELS = {
    "coverage_pct": ("Coverage", "area coverage (%)"),
    "victims_pct": ("Victims found", "victims found (%)"),
    "first_victim_step": ("Time to first victim (lower is better)", "time to first victim (steps)"),
}


def _global_methods(records: Sequence[dict], methods: Sequence[str]) -> list[str]:
    return [m for m in methods if select(records, m, comm="global")]


def _bar_figure(
    records: Sequence[dict],
    methods: Sequence[str],
    metrics: Sequence[str],
    paper: dict,
    paper_label: str,
    width: float,
    title: str,
) -> Figure:
    """One bar panel per metric for ``methods``, the paper's values as markers."""
    with figure_style():
        fig, axes = _new_figure(width, 4.6, ncols=len(metrics))
        for ax, metric in zip(axes, metrics, strict=True):
            _bars(ax, records, methods, metric, paper, paper_label if ax is axes[0] else None)
            panel_title, ylabel = _BAR_PANELS[metric]
            ax.set_title(panel_title)
            ax.set_ylabel(ylabel)
        fig.legend(loc="outside upper right")
        fig.suptitle(title)
    return fig


def fig4_benchmark(records: Sequence[dict]) -> Figure | None:
    """Fig. 4: benchmark bars, three panels (coverage %, victims %, first-victim step).

    Error bars: ± 1 std over runs (global comm). A run without a detection counts
    ``first_victim_step = max_steps``. ``None`` if no benchmark method has a global-comm run.
    """
    methods = _global_methods(records, TABLE4_METHODS)
    if not methods:
        return None
    title = "Fig. 4 — Benchmark comparison (global comm, mean ± 1 std over runs)"
    return _bar_figure(
        records,
        methods,
        ("coverage_pct", "victims_pct", "first_victim_step"),
        PAPER_TABLE4,
        "paper (Table 4)",
        13.0,
        title,
    )


def fig5_ablation(records: Sequence[dict]) -> Figure | None:
    """Fig. 5: ablation bars (hybrid, no_gradient, no_density): coverage and victims.

    ``None`` if none of the three has a global-comm run.
    """
    methods = _global_methods(records, TABLE5_METHODS)
    if not methods:
        return None
    return _bar_figure(
        records,
        methods,
        ("coverage_pct", "victims_pct"),
        PAPER_TABLE5,
        "paper (Table 5)",
        9.0,
        "Fig. 5 — Ablation study (global comm, mean ± 1 std over runs)",
    )


def fig6_dropout(records: Sequence[dict]) -> Figure | None:
    """Fig. 6: coverage vs link-failure probability, hybrid and rl_only, local comm.

    Points are the dropouts present in the data; error bars ± 1 std over runs. ``None`` if
    there is no local-comm run of hybrid or rl_only.
    """
    dropouts = local_dropouts(records)
    if not dropouts:
        return None
    with figure_style():
        fig, (ax,) = _new_figure(7.5, 4.5)
        paper_drawn = False
        for method in TABLE6_METHODS:
            pts = []
            for d in dropouts:
                s = summary(records, method, "coverage_pct", comm="local", dropout=d)
                if s["n_runs"]:
                    pts.append((100.0 * d, s["mean_pooled"], s["std_pooled"]))
            if not pts:
                continue
            x, mean, std = (np.array(v) for v in zip(*pts, strict=True))
            color = method_colour(method)
            ax.plot(x, mean, color=color, marker="o", linewidth=1.5, label=method_label(method))
            ok = np.isfinite(std)
            if ok.any():
                ax.errorbar(x[ok], mean[ok], yerr=std[ok], fmt="none", ecolor=color, capsize=4)
            paper = [(100.0 * d, paper_table6(d, method, "coverage_pct")) for d in dropouts]
            paper = [(px, py) for px, py in paper if py is not None]
            if paper:
                px, py = zip(*paper, strict=True)
                ax.plot(px, py, linestyle="--", color=color, linewidth=1, alpha=0.7)
                ax.scatter(
                    px,
                    py,
                    marker="D",
                    color="black",
                    s=22,
                    zorder=3,
                    label=None if paper_drawn else "paper (Table 6)",
                )
                paper_drawn = True
        ax.set_xticks([100.0 * d for d in dropouts])
        ax.set_xlabel("link failure probability (%)")
        ax.set_ylabel("area coverage (%)")
        ax.set_title("Fig. 6 — Coverage vs communication dropout (local comm, ± 1 std)")
        ax.grid(True, alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        last = [i for i, lab in enumerate(labels) if lab.startswith("paper")]
        keep = [i for i in range(len(labels)) if i not in last] + last
        ax.legend([handles[i] for i in keep], [labels[i] for i in keep], loc="lower left")
    return fig


def render_figure(fig: Figure) -> tuple[bytes, bytes]:
    """``(png, svg)`` bytes of ``fig``: PNG at :data:`DPI`, both without timestamps."""
    with figure_style():
        png, svg = io.BytesIO(), io.BytesIO()
        fig.savefig(png, format="png", dpi=DPI, metadata=PNG_METADATA)
        fig.savefig(svg, format="svg", metadata=SVG_METADATA)
    return png.getvalue(), svg.getvalue()


@dataclass
class FigureSet:
    """What :func:`write_figures` produced.

    Attributes:
        written: ``{name: (png path, svg path)}`` in :data:`FIGURES` order.
        png: ``{name: PNG bytes}`` of the written figures (for embedding).
        skipped: ``{name: reason}`` of the figures whose data is absent.
    """

    written: dict[str, tuple[Path, Path]] = field(default_factory=dict)
    png: dict[str, bytes] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)

    @property
    def paths(self) -> list[Path]:
        """Every written file, PNG then SVG per figure."""
        return [p for pair in self.written.values() for p in pair]


def _skip_reason(name: str) -> str:
    return {
        "fig2_training_reward": "no training logs",
        "fig3_coverage_over_time": "no coverage curves of random, frontier, stigmergy, "
        "rl_only or hybrid under global comm",
        "fig4_benchmark": "no global-comm runs of random, frontier, stigmergy, rl_only or hybrid",
        "fig5_ablation": "no global-comm runs of hybrid, no_gradient or no_density",
        "fig6_dropout": "no local-comm runs of hybrid or rl_only (no dropout sweep)",
    }[name]


def write_figures(
    out_dir: str | Path,
    records: Sequence[dict],
    curves: np.ndarray,
    train_logs: Mapping[tuple[str, int], np.ndarray],
) -> FigureSet:
    """Draw Figs. 2–6 and write ``out_dir/figures/<name>.png`` and ``.svg`` (atomically).

    A figure whose data is absent is skipped (recorded in ``FigureSet.skipped``), and a file
    of that name left over from an earlier run in the same folder is removed, so the folder
    never shows a figure of other data.

    Args:
        out_dir: output folder.
        records: run records (``RECORD_COLUMNS`` dicts), row-aligned with ``curves``.
        curves: ``(runs, max_steps) float64`` coverage % after every step.
        train_logs: ``{(method, seed): (episodes,) team return per training episode}``.
    """
    records = list(records)
    folder = Path(out_dir) / "figures"
    builders = {
        "fig2_training_reward": lambda: fig2_training_reward(train_logs),
        "fig3_coverage_over_time": lambda: fig3_coverage_over_time(records, curves),
        "fig4_benchmark": lambda: fig4_benchmark(records),
        "fig5_ablation": lambda: fig5_ablation(records),
        "fig6_dropout": lambda: fig6_dropout(records),
    }
    result = FigureSet()
    for name in FIGURES:
        fig = builders[name]()
        if fig is None:
            result.skipped[name] = _skip_reason(name)
            for ext in ("png", "svg"):
                (folder / f"{name}.{ext}").unlink(missing_ok=True)
            continue
        png, svg = render_figure(fig)
        fig.clear()
        result.written[name] = (
            atomic_write_bytes(folder / f"{name}.png", png),
            atomic_write_bytes(folder / f"{name}.svg", svg),
        )
        result.png[name] = png
    return result
