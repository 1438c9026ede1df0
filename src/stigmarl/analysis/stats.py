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
    "bootstrap_ci",
    "cohens_d",
    "moving_average",
    "pooled_values",
    "sample_std",
    "seed_means",
    "select",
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
