"""Pheromone field kernels: the Eq. (1) update and the local-comm max-merge (SPEC §4, §6).

Fields are ``(M, 4, H, W) float64`` arrays: M = 1 map in ``global`` comm, one per drone in
``local`` comm. Deposits are collected in a ``delta`` array of the same shape that is zero
outside the cells touched this step; the update adds and clears only those cells.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["diffuse", "merge_max"]


@njit(cache=True)
def diffuse(src: np.ndarray, dst: np.ndarray, keep: np.ndarray, diff: np.ndarray) -> None:
    """``dst = (1 - rho) * src + D * lap(src)`` per map and layer (Eq. 1 without deposits).

    ``lap`` sums ``src[n] - src[cell]`` over the in-grid 4-neighbours (closed, no-flux edge).
    It is evaluated as ``(1 - rho - 4 D) * x + D * (n + s + w + e)`` with an out-of-grid
    neighbour replaced by the cell itself (its difference is 0): the same value, with 7
    floating-point operations per cell instead of 10. It differs from the literal form by
    rounding only (about 1e-16 relative per step; the reference tests allow 1e-12). Both
    coefficients are non-negative (the config requires ``rho + 4 D <= 1``), so the update
    never makes a value negative, and with ``rho = 0`` it conserves each layer's total.

    Args:
        src: ``(M, 4, H, W)`` fields before the step.
        dst: ``(M, 4, H, W)`` output, must not alias ``src``.
        keep: ``(4,)`` ``1 - rho_k``.
        diff: ``(4,)`` ``D_k``.
    """
    n_maps, n_layers, h, w = src.shape
    for m in range(n_maps):
        for k in range(n_layers):
            d = diff[k]
            a = keep[k] - 4.0 * d
            for r in range(h):
                rn = r - 1 if r > 0 else r
                rs = r + 1 if r < h - 1 else r
                if w == 1:
                    x = src[m, k, r, 0]
                    dst[m, k, r, 0] = a * x + d * ((src[m, k, rn, 0] + src[m, k, rs, 0]) + (x + x))
                    continue
                x = src[m, k, r, 0]
                dst[m, k, r, 0] = a * x + d * (
                    (src[m, k, rn, 0] + src[m, k, rs, 0]) + (x + src[m, k, r, 1])
                )
                for c in range(1, w - 1):
                    dst[m, k, r, c] = a * src[m, k, r, c] + d * (
                        (src[m, k, rn, c] + src[m, k, rs, c])
                        + (src[m, k, r, c - 1] + src[m, k, r, c + 1])
                    )
                x = src[m, k, r, w - 1]
                dst[m, k, r, w - 1] = a * x + d * (
                    (src[m, k, rn, w - 1] + src[m, k, rs, w - 1]) + (src[m, k, r, w - 2] + x)
                )


@njit(cache=True)
def merge_max(src: np.ndarray, dst: np.ndarray, links: np.ndarray) -> None:
    """Synchronous one-hop max-merge of local maps (SPEC §6).

    ``dst[i] = max(src[i], src[j] for j linked to i)``, every map taken from ``src`` (before
    the merge).

    Args:
        src: ``(N, 4, H, W)`` maps after the field update.
        dst: ``(N, 4, H, W)`` output, must not alias ``src``.
        links: ``(N, N) bool`` links up this step.
    """
    n = src.shape[0]
    size = src[0].size
    flat_src = src.reshape(n, size)
    flat_dst = dst.reshape(n, size)
    for i in range(n):
        out = flat_dst[i]
        out[:] = flat_src[i]
        for j in range(n):
            if j != i and links[i, j]:
                other = flat_src[j]
                for q in range(size):
                    a = out[q]
                    b = other[q]
                    out[q] = b if b > a else a
