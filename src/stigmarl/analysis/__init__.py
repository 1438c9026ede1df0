"""Analysis layer: statistics, the paper's tables and figures, and the reproduction report.

- :mod:`stigmarl.analysis.stats`: per-seed and pooled summaries, Welch's t-test, Cohen's d,
  bootstrap confidence intervals (pure functions, explicit seeds).
- :mod:`stigmarl.analysis.tables`: Tables 4–6 and the Welch comparisons beside the paper's
  values, written as CSV.
- :mod:`stigmarl.analysis.figures`: Figs. 2–6 as byte-reproducible PNG and SVG.
- :mod:`stigmarl.analysis.report`: ``report.md`` and a self-contained ``report.html``.
- :mod:`stigmarl.analysis.document`: the generic block model and its Markdown / HTML writers.
"""

from __future__ import annotations

from stigmarl.analysis.figures import FigureSet, write_figures
from stigmarl.analysis.report import write_report
from stigmarl.analysis.stats import (
    bootstrap_ci,
    cohens_d,
    moving_average,
    seed_means,
    summary,
    welch,
)
from stigmarl.analysis.tables import build_tables, write_tables

__all__ = [
    "FigureSet",
    "bootstrap_ci",
    "build_tables",
    "cohens_d",
    "moving_average",
    "seed_means",
    "summary",
    "welch",
    "write_figures",
    "write_report",
    "write_tables",
]
