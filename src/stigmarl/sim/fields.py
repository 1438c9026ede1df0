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
def diffuse(src: np.ndarray, dst: np.ndarray, keep: np.ndarray, diff: np.ndarray,
            live: int = 4) -> None:  # fmt: skip
    """``dst = (1 - rho) * src + D * lap(src)`` per map and layer (Eq. 1 without deposits).

    ``lap`` sums ``src[n] - src[cell]`` over the in-grid 4-neighbours in the order N, S, W, E
    (closed, no-flux edge). An out-of-grid neighbour is replaced by the cell itself: its
    difference is exactly 0.0, so the sum is bit-identical to skipping it, and the whole
    update rounds exactly like the literal per-cell expression (as the reference does). Exact
    agreement matters beyond 1e-16: the Table 3 directions break ties by "first of N, S, W,
    E", so a last-bit difference in a symmetric scene would change a state.

    Args:
        src: ``(M, 4, H, W)`` fields before the step.
        dst: ``(M, 4, H, W)`` output, must not alias ``src``.
        keep: ``(4,)`` ``1 - rho_k``.
        diff: ``(4,)`` ``D_k``.
        live: update layers ``0 .. live - 1`` only (the others are left as they are).
    """
    n_maps, n_layers, h, w = src.shape
    hw = h * w
    flat_src = src.reshape(n_maps * n_layers, hw)
    flat_dst = dst.reshape(n_maps * n_layers, hw)
    for q in range(n_maps * n_layers):
        if q % n_layers >= live:
            continue
        d = diff[q % n_layers]
        a = keep[q % n_layers]
        s = flat_src[q]
        o = flat_dst[q]
        if h >= 3 and w >= 2:
            # Bulk: rows 1 .. h-2 as one long loop over shifted views (no per-row overhead,
            # vectorised); their first and last cells wrap across rows and are redone below.
            n_mid = hw - 2 * w
            mid = s[w : hw - w]
            up = s[0:n_mid]
            down = s[2 * w : hw]
            left = s[w - 1 : hw - w - 1]
            right = s[w + 1 : hw - w + 1]
            out = o[w : hw - w]
            for i in range(n_mid):
                x = mid[i]
                out[i] = a * x + d * ((((up[i] - x) + (down[i] - x)) + (left[i] - x))
                                      + (right[i] - x))  # fmt: skip
            _edges(s, o, h, w, a, d)
        else:
            for r in range(h):
                for c in range(w):
                    _edge_cell(s, o, r, c, h, w, a, d)


@njit(cache=True, inline="always")
def _edges(s, o, h, w, a, d):
    """The edge cells of one layer (``h >= 3``, ``w >= 2``), each with its out-of-grid
    neighbour replaced by the cell itself, as in :func:`_edge_cell` but branch-free: the top
    and bottom rows as vectorisable loops, then the side columns, then the corners."""
    hw = h * w
    last = hw - w  # first cell of the bottom row
    n_in = w - 2
    x0 = s[1 : w - 1]
    dn0 = s[w + 1 : 2 * w - 1]
    lf0 = s[0 : w - 2]
    rt0 = s[2:w]
    o0 = o[1 : w - 1]
    for c in range(n_in):
        x = x0[c]
        o0[c] = a * x + d * ((((x - x) + (dn0[c] - x)) + (lf0[c] - x)) + (rt0[c] - x))
    x1 = s[last + 1 : hw - 1]
    up1 = s[last - w + 1 : last - 1]
    lf1 = s[last : hw - 2]
    rt1 = s[last + 2 : hw]
    o1 = o[last + 1 : hw - 1]
    for c in range(n_in):
        x = x1[c]
        o1[c] = a * x + d * ((((up1[c] - x) + (x - x)) + (lf1[c] - x)) + (rt1[c] - x))
    # side columns: scalar, indices as uint64 (never negative; numba then skips the
    # negative-index wrap-around, which otherwise costs more than the arithmetic)
    uw = np.uint64(w)
    one = np.uint64(1)
    for r in range(1, h - 1):
        i = np.uint64(r) * uw
        x = s[i]
        o[i] = a * x + d * ((((s[i - uw] - x) + (s[i + uw] - x)) + (x - x)) + (s[i + one] - x))
        i += uw - one
        x = s[i]
        o[i] = a * x + d * ((((s[i - uw] - x) + (s[i + uw] - x)) + (s[i - one] - x)) + (x - x))
    for r in (0, h - 1):
        for c in (0, w - 1):
            _edge_cell(s, o, r, c, h, w, a, d)


@njit(cache=True, inline="always")
def _edge_cell(s, o, r, c, h, w, a, d):
    """One cell of :func:`diffuse` with out-of-grid neighbours replaced by the cell."""
    i = r * w + c
    x = s[i]
    north = s[i - w] if r > 0 else x
    south = s[i + w] if r < h - 1 else x
    west = s[i - 1] if c > 0 else x
    east = s[i + 1] if c < w - 1 else x
    o[i] = a * x + d * ((((north - x) + (south - x)) + (west - x)) + (east - x))


@njit(cache=True)
def merge_max(maps: np.ndarray, spare: np.ndarray, links: np.ndarray, live: int = 4) -> None:
    """Synchronous one-hop max-merge of local maps, in place (SPEC §6).

    ``maps[i] = max(maps[i], maps[j] for j linked to i)``, every map taken from before the
    merge: the pre-merge maps of drones with a link are first copied to ``spare``; drones
    without a link are left alone (no copy at all when every link is down).

    Args:
        maps: ``(N, 4, H, W)`` maps after the field update; merged in place.
        spare: ``(N, 4, H, W)`` work space, must not alias ``maps``.
        links: ``(N, N) bool`` links up this step.
        live: merge layers ``0 .. live - 1`` only.
    """
    n = maps.shape[0]
    flat = maps.reshape(n, maps[0].size)
    before = spare.reshape(n, maps[0].size)
    size = live * maps.shape[2] * maps.shape[3]  # layers are contiguous within a map
    linked = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for j in range(n):
            if links[i, j]:
                linked[i] = True
    for i in range(n):
        if linked[i]:
            before[i, :size] = flat[i, :size]
    # Drones with the same closed neighbourhood (themselves and their links, as a bit mask;
    # up to 63 drones) get the same merged map: computed once, copied to the others.
    group = np.full(n, -1, dtype=np.int64)
    if n <= 63:
        masks = np.zeros(n, dtype=np.int64)
        for i in range(n):
            if linked[i]:
                m = np.int64(1) << i
                for j in range(n):
                    if links[i, j]:
                        m |= np.int64(1) << j
                masks[i] = m
                for p in range(i):
                    if linked[p] and masks[p] == m:
                        group[i] = p
                        break
    tmp = np.empty(size)
    for i in range(n):
        if not linked[i]:
            continue
        if group[i] >= 0:
            flat[i, :size] = flat[group[i], :size]
            continue
        # Each pass writes max(a, b) into an array that is neither a nor b, alternating
        # between the map and ``tmp`` so that the last pass lands in the map: an in-place
        # ``out = max(out, b)`` compiles to masked stores, several times slower here. (max is
        # exact, so the order of the passes does not change any bit.)
        k = 0
        for j in range(n):
            if j != i and links[i, j]:
                k += 1
        into_map = k % 2 == 1
        a = before[i]
        for j in range(n):
            if j != i and links[i, j]:
                dst = flat[i] if into_map else tmp
                _max_into(dst, a, before[j], size)
                a = dst
                into_map = not into_map


@njit(cache=True, inline="always")
def _max_into(dst, a, b, size):
    """``dst[:size] = max(a, b)`` element-wise (no aliasing between ``dst`` and a source)."""
    for q in range(size):
        x = a[q]
        y = b[q]
        dst[q] = y if y > x else x
