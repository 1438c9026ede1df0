"""Small, pure statistics for the evaluation records (SPEC §10), in the style of *rliable*.

Every function takes plain Python / NumPy data and returns plain Python floats (never NumPy
scalars, so ``repr`` gives ``1.5`` rather than ``np.float64(1.5)``). Nothing here draws from a
global random state: the bootstrap takes an explicit seed.

Conventions:

- "std" is always the *sample* standard deviation (``ddof=1``). It is NaN for fewer than two
  values (one seed, one run).
- Degenerate input never raises: a statistic that is undefined for it (a test with fewer than
  two values in a sample, a pooled SD of zero, a Welch denominator of zero) is returned as
  NaN. Each function's docstring says exactly when.
- ``records`` is a list of dicts with the columns of :data:`stigmarl.evaluation.RECORD_COLUMNS`;
  numeric fields may also be strings (rows read back from ``episodes.csv``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence

import numpy as np
from scipy import stats as _st

__all__ = [
    "STATISTICS",
    "bootstrap_ci",
    "cohens_d",
    "holm",
    "iqm",
    "moving_average",
    "pooled_values",
    "sample_std",
    "seed_means",
    "select",
    "stratified_bootstrap_ci",
    "stratified_diff_ci",
    "summary",
    "welch",
]

NAN = float("nan")


def _num(v: object) -> float:
    """A record field as a float (bools and ``"True"``/``"False"`` strings as 1/0)."""
    if isinstance(v, str) and v in ("True", "False"):
        return 1.0 if v == "True" else 0.0
    return float(v)  # type: ignore[arg-type]


def _same_dropout(a: float, b: float) -> bool:
    return math.isclose(float(a), float(b), rel_tol=0.0, abs_tol=1e-9)


def select(
    records: Iterable[dict],
    method: str,
    comm: str = "global",
    dropout: float | None = None,
) -> list[dict]:
    """The records of ``method`` under ``comm`` (and ``dropout``, if given), in input order.

    Args:
        records: run records (``RECORD_COLUMNS`` dicts).
        method: method name, e.g. ``"hybrid"``.
        comm: ``"global"`` or ``"local"``.
        dropout: keep only runs with this link-failure probability (compared with an absolute
            tolerance of 1e-9); ``None`` keeps every dropout.
    """
    return [
        r
        for r in records
        if r["method"] == method
        and r["comm"] == comm
        and (dropout is None or _same_dropout(r["dropout"], dropout))
    ]


def sample_std(values: Sequence[float] | np.ndarray) -> float:
    """Sample standard deviation (``ddof=1``) of a 1-D sample; NaN for fewer than 2 values."""
    x = np.asarray(values, dtype=np.float64)
    if x.size < 2:
        return NAN
    return float(np.std(x, ddof=1))


def pooled_values(
    records: Iterable[dict],
    method: str,
    metric: str,
    comm: str = "global",
    dropout: float | None = None,
) -> np.ndarray:
    """``(runs,) float64``: ``metric`` of every selected run (see :func:`select`), input order."""
    rows = select(records, method, comm, dropout)
    return np.array([_num(r[metric]) for r in rows], dtype=np.float64)


def seed_means(
    records: Iterable[dict],
    method: str,
    metric: str,
    comm: str = "global",
    dropout: float | None = None,
) -> dict[int, float]:
    """Per-seed mean of ``metric`` over the selected runs (see :func:`select`).

    Returns:
        ``{run_seed: mean over that seed's runs}``, keys in ascending order (a learned method's
        run seed is its training seed, a rule-based method's its policy seed). Empty if nothing
        is selected.
    """
    groups: dict[int, list[float]] = {}
    for r in select(records, method, comm, dropout):
        groups.setdefault(int(r["run_seed"]), []).append(_num(r[metric]))
    return {s: float(np.mean(groups[s])) for s in sorted(groups)}


def summary(
    records: Iterable[dict],
    method: str,
    metric: str,
    comm: str = "global",
    dropout: float | None = None,
) -> dict[str, float | int]:
    """Across-seed and pooled mean ± std of ``metric`` (SPEC §10).

    Returns:
        dict with ``mean_seeds`` (mean of the per-seed means), ``std_seeds`` (sample std of
        the per-seed means; NaN with one seed), ``mean_pooled`` and ``std_pooled`` (mean and
        sample std of all runs; std NaN with one run), ``n_seeds`` and ``n_runs``. Means are
        NaN when nothing is selected. With the same number of runs per seed the two means are
        equal (up to rounding).
    """
    rows = list(records)
    per_seed = np.array(list(seed_means(rows, method, metric, comm, dropout).values()))
    pooled = pooled_values(rows, method, metric, comm, dropout)
    return {
        "mean_seeds": float(np.mean(per_seed)) if per_seed.size else NAN,
        "std_seeds": sample_std(per_seed),
        "mean_pooled": float(np.mean(pooled)) if pooled.size else NAN,
        "std_pooled": sample_std(pooled),
        "n_seeds": int(per_seed.size),
        "n_runs": int(pooled.size),
    }


def _two_samples(a: Sequence[float], b: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(a, dtype=np.float64).ravel(), np.asarray(b, dtype=np.float64).ravel()


def welch(a: Sequence[float], b: Sequence[float]) -> dict[str, float]:
    """Welch's unequal-variance t-test of ``mean(a) - mean(b)`` (two-sided).

    Uses ``scipy.stats.ttest_ind(a, b, equal_var=False)``; ``df`` is the result's ``df``, the
    Welch–Satterthwaite degrees of freedom.

    Args:
        a, b: ``(n_a,)`` and ``(n_b,)`` samples.

    Returns:
        ``{"t", "df", "p"}``, all NaN when either sample has fewer than 2 values or both are
        constant (the standard error is zero, so t is undefined).
    """
    x, y = _two_samples(a, b)
    out = {"t": NAN, "df": NAN, "p": NAN}
    if x.size < 2 or y.size < 2:
        return out
    if np.var(x, ddof=1) / x.size + np.var(y, ddof=1) / y.size == 0.0:
        return out
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # precision notes on near-constant data
        res = _st.ttest_ind(x, y, equal_var=False)
    return {"t": float(res.statistic), "df": float(res.df), "p": float(res.pvalue)}


def cohens_d(a: Sequence[float], b: Sequence[float]) -> float:
    """Cohen's d of ``mean(a) - mean(b)`` with the pooled SD.

    ``d = (mean(a) - mean(b)) / sqrt(((n_a - 1) s_a^2 + (n_b - 1) s_b^2) / (n_a + n_b - 2))``
    with sample variances ``s^2`` (``ddof=1``).

    Args:
        a, b: ``(n_a,)`` and ``(n_b,)`` samples.

    Returns:
        d, or NaN when either sample has fewer than 2 values or the pooled SD is zero.
    """
    x, y = _two_samples(a, b)
    if x.size < 2 or y.size < 2:
        return NAN
    na, nb = x.size, y.size
    pooled = ((na - 1) * np.var(x, ddof=1) + (nb - 1) * np.var(y, ddof=1)) / (na + nb - 2)
    if pooled == 0.0:
        return NAN
    return float((np.mean(x) - np.mean(y)) / math.sqrt(pooled))


def _mean_diff(x: np.ndarray, y: np.ndarray, axis: int) -> np.ndarray:
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def bootstrap_ci(
    a: Sequence[float],
    b: Sequence[float],
    seed: int = 0,
    n_resamples: int = 2000,
    confidence: float = 0.95,
) -> tuple[float, float]:
    """Bootstrap confidence interval of ``mean(a) - mean(b)``.

    ``scipy.stats.bootstrap`` with ``(a, b)`` as two *independent* samples (each resampled
    with replacement on its own, ``paired=False``), a vectorised mean-difference statistic,
    ``random_state=np.random.default_rng(seed)`` and ``method="percentile"``. The percentile
    interval is chosen over scipy's default BCa because it is defined for every input,
    including constant samples (BCa's acceleration is then 0/0: scipy warns and returns NaN),
    and it is rliable's default interval too. The same inputs and ``seed`` give the
    same interval.

    Args:
        a, b: ``(n_a,)`` and ``(n_b,)`` samples.
        seed: seed of the resampling generator.
        n_resamples: number of bootstrap resamples.
        confidence: confidence level, e.g. 0.95.

    Returns:
        ``(low, high)``; ``(nan, nan)`` when either sample has fewer than 2 values. Two
        constant samples give the degenerate interval ``(d, d)`` with ``d`` the difference.
    """
    x, y = _two_samples(a, b)
    if x.size < 2 or y.size < 2:
        return NAN, NAN
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = _st.bootstrap(
            (x, y),
            _mean_diff,
            n_resamples=n_resamples,
            vectorized=True,
            paired=False,
            confidence_level=confidence,
            method="percentile",
            random_state=np.random.default_rng(seed),
        )
    ci = res.confidence_interval
    return float(ci.low), float(ci.high)


def moving_average(x: Sequence[float] | np.ndarray, window: int) -> np.ndarray:
    """Uniform (boxcar) moving average over complete windows.

    Args:
        x: ``(n,)`` series.
        window: window length, ``1 <= window <= n``.

    Returns:
        ``(n - window + 1,) float64``; element ``i`` is ``mean(x[i : i + window])``.
    """
    v = np.asarray(x, dtype=np.float64).ravel()
    if not 1 <= window <= v.size:
        raise ValueError(f"window: must be in 1..{v.size}, got {window}")
    return np.lib.stride_tricks.sliding_window_view(v, window).mean(axis=1)


# ------------------------------------------------------------ across-seed reporting (rliable)
def iqm(values: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: ``scipy.stats.trim_mean(x, 0.25)``, the mean of the values left
    after cutting ``floor(0.25 n)`` of the smallest and as many of the largest (rliable's
    definition); NaN for no values."""
    x = np.asarray(values, dtype=np.float64).ravel()
    return float(_st.trim_mean(x, 0.25)) if x.size else NAN


def _std_rows(x: np.ndarray) -> np.ndarray:
    if x.shape[-1] < 2:
        return np.full(x.shape[:-1], NAN)
    return np.std(x, ddof=1, axis=-1)


STATISTICS = {
    "mean": lambda x: np.mean(x, axis=-1),
    "std": _std_rows,
    "iqm": lambda x: _st.trim_mean(x, 0.25, axis=-1),
}
"""The summary statistics, each applied along the last axis of a ``(resamples, n)`` array."""


def _stratified_resamples(
    values: np.ndarray, strata: Sequence, rng: np.random.Generator, n_resamples: int
) -> np.ndarray:
    """``(n_resamples, n)``: each row resamples ``values`` with replacement within each
    stratum (strata in sorted order; per stratum of ``n_k`` values one
    ``rng.integers(0, n_k, size=(n_resamples, n_k))`` draw) and pools the strata."""
    labels = np.asarray(strata)
    parts = []
    for label in sorted(set(labels.tolist())):
        members = values[labels == label]
        draws = rng.integers(0, members.size, size=(n_resamples, members.size))
        parts.append(members[draws])
    return np.concatenate(parts, axis=1)


def _percentile_ci(stat: np.ndarray, confidence: float) -> tuple[float, float]:
    stat = stat[np.isfinite(stat)]
    if not stat.size:
        return NAN, NAN
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(stat, [tail, 100.0 - tail])
    return float(low), float(high)


def stratified_bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    strata: Sequence,
    statistic: str = "mean",
    seed: int = 0,
    n_resamples: int = 2000,
    confidence: float = 0.95,
) -> tuple[float, float]:
    """Percentile CI of ``statistic`` (a :data:`STATISTICS` name) by stratified bootstrap.

    rliable's stratified bootstrap: each resample draws, within every stratum (e.g. an
    evaluation map), as many values as it holds, with replacement, and pools them; the
    statistic of each pooled resample gives the bootstrap distribution, and the interval is
    its ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` percentiles (``np.percentile``,
    linear). The generator is ``np.random.default_rng(seed)``, so the same input and seed
    give the same interval. ``(nan, nan)`` for no values (or a statistic undefined on every
    resample, e.g. ``std`` of one value).
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    if not x.size:
        return NAN, NAN
    rng = np.random.default_rng(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        stat = STATISTICS[statistic](_stratified_resamples(x, strata, rng, n_resamples))
    return _percentile_ci(np.asarray(stat, dtype=np.float64), confidence)


def stratified_diff_ci(
    a: Sequence[float] | np.ndarray,
    strata_a: Sequence,
    b: Sequence[float] | np.ndarray,
    strata_b: Sequence,
    seed: int = 0,
    n_resamples: int = 2000,
    confidence: float = 0.95,
) -> tuple[float, float]:
    """Percentile CI of ``mean(a) - mean(b)``: ``a`` and ``b`` resampled independently, each
    stratified as in :func:`stratified_bootstrap_ci` (``a`` drawn first, then ``b``, from one
    ``np.random.default_rng(seed)``); ``(nan, nan)`` if either is empty."""
    x = np.asarray(a, dtype=np.float64).ravel()
    y = np.asarray(b, dtype=np.float64).ravel()
    if not x.size or not y.size:
        return NAN, NAN
    rng = np.random.default_rng(seed)
    ra = _stratified_resamples(x, strata_a, rng, n_resamples)
    rb = _stratified_resamples(y, strata_b, rng, n_resamples)
    return _percentile_ci(ra.mean(axis=1) - rb.mean(axis=1), confidence)


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm–Bonferroni adjusted p-values, in input order (SciPy has no Holm correction:
    ``scipy.stats.false_discovery_control`` is Benjamini–Hochberg/Yekutieli only).

    With the ``m`` finite p-values sorted ascending, ``p_(1) <= ... <= p_(m)``, the adjusted
    ``p~_(i) = max_{j <= i} min(1, (m - j + 1) p_(j))``; NaN stays NaN and is not counted
    in ``m``.
    """
    p = np.asarray(pvalues, dtype=np.float64)
    out = np.full(p.shape, NAN)
    finite = np.flatnonzero(np.isfinite(p))
    order = finite[np.argsort(p[finite], kind="stable")]
    m = order.size
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return [float(v) for v in out]
