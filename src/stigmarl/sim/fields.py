"""Pheromone field kernels: the Eq. (1) update and the local-comm max-merge (SPEC §4, §6).

Fields are ``(M, 4, H, W) float64`` arrays: M = 1 map in ``global`` comm, one per drone in
``local`` comm. Deposits are collected in a ``delta`` array of the same shape that is zero
outside the cells touched this step; the update adds and clears only those cells.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from stigmarl.sim._simd import vadd, vdup_hi, vload, vmid, vmul, vsplat, vstore, vsub, vzero

__all__ = ["diffuse", "merge_max"]


@njit(cache=True)
def diffuse(
    src: np.ndarray, dst: np.ndarray, keep: np.ndarray, diff: np.ndarray, live: int = 4
) -> None:
    """``dst = (1 - rho) * src + D * lap(src)`` per map and layer (Eq. 1 without deposits).

    ``lap`` sums ``src[n] - src[cell]`` over the in-grid 4-neighbours in the order N, S, W, E
    (closed, no-flux edge). An out-of-grid neighbour is replaced by the cell itself: its
    difference is exactly 0.0, so the sum is bit-identical to skipping it, and the whole
    update rounds exactly like the literal per-cell expression (as the reference does). Exact
    agreement matters beyond 1e-16: the Table 3 directions break ties by "first of N, S, W,
    E", so a last-bit difference in a symmetric scene would change a state.

    The ``_simd.py`` strips pay: A/B against the per-cell ``_edge_cell`` form on every cell
    in ``benchmarks/ab_fast_paths.py`` (12 interleaved rounds, busy host): 3.8 vs 8.6 us per
    4-layer update of the paper grid (-57 %; 52 vs 89 us for 10 local maps), 3.6 vs 5.5 ms per
    paper ``stigmergy`` episode (-35 %; local comm, dropout 0.25, 28 vs 53 ms).

    Args:
        src: ``(M, 4, H, W)`` fields before the step.
        dst: ``(M, 4, H, W)`` output, must not alias ``src``.
        keep: ``(4,)`` ``1 - rho_k``.
        diff: ``(4,)`` ``D_k``.
        live: update layers ``0 .. live - 1`` only (the others are left as they are).
    """
    n_maps, n_layers, h, w = src.shape
    hw = h * w
    flat_src = src.reshape(src.size)  # layers addressed by offset (a row view costs more)
    flat_dst = dst.reshape(dst.size)
    for q in range(n_maps * n_layers):
        if q % n_layers >= live:
            continue
        d = diff[q % n_layers]
        a = keep[q % n_layers]
        if h >= 2 and w >= 5:
            _strips(flat_src, flat_dst, np.uint64(q * hw), h, w, a, d)
        else:
            s = flat_src[q * hw : (q + 1) * hw]
            o = flat_dst[q * hw : (q + 1) * hw]
            for r in range(h):
                for c in range(w):
                    _edge_cell(s, o, r, c, h, w, a, d)


@njit(cache=True, inline="always")
def _strips(s, o, base, h, w, a, d):
    """The layer at flat offset ``base`` (``h >= 2``, ``w >= 5``) in vertical strips four
    columns wide.

    Each strip runs down the rows with two-lane vectors, keeping the current row and its
    south differences in registers. The north difference of a cell is minus the south
    difference of the cell above, and its west difference minus the east difference of the
    cell to its west: IEEE subtraction is sign-symmetric (``y - x == -(x - y)``), so
    ``((N + S) + W) + E`` is formed from the same values in the same order with 6 additions
    per cell instead of 8. The one possible difference, ``-0.0`` where the literal form has
    ``+0.0`` (``y == x``), changes at most the sign of a zero sum, and ``a * x + d * sum`` is
    then the same: ``a * x`` is never ``-0.0`` (fields hold no negative zero). Out-of-grid
    neighbours enter as a ``+0.0`` difference, as in :func:`_edge_cell`. The last strip ends at
    the last column, overlapping the one before when ``w`` is not a multiple of four (it
    rewrites those cells with the same values).
    """
    va = vsplat(a)
    vd = vsplat(d)
    uw = np.uint64(w)
    _strip(s, o, h, uw, base, True, False, va, vd)
    c = 4
    while c + 4 < w:
        _strip(s, o, h, uw, base + np.uint64(c), False, False, va, vd)
        c += 4
    _strip(s, o, h, uw, base + np.uint64(w - 4), False, True, va, vd)


@njit(cache=True, inline="always")
def _strip(s, o, h, uw, c, first, last, va, vd):
    """Columns ``c .. c + 3`` of every row, ``c`` the flat index of the first one in row 0
    (``first``: it is column 0; ``last``: column ``c + 3`` is the last one). Row 0 has no
    north neighbour (difference +0.0)."""
    row = (vload(s, c), vload(s, c + np.uint64(2)))
    south = (vzero(), vzero())
    coef = (va, vd)
    i = c
    for _ in range(h - 1):
        row, south = _strip_row(s, o, i, uw, row, south, (first, last, False), coef)
        i += uw
    _strip_row(s, o, i, uw, row, south, (first, last, True), coef)


@njit(cache=True, inline="always")
def _strip_row(s, o, i, uw, row, south, sides, coef):
    """Cells ``i .. i + 3``: ``row`` their values ``(x0, x1)``, ``south`` the south
    differences ``(p0, p1)`` of the row above, ``sides`` ``(first, last, bottom)`` (column 0
    is cell ``i``; the last column is cell ``i + 3``; this is the last row, whose south
    difference is ``x - x``), ``coef`` the splatted ``(1 - rho, D)``. Returns the row below
    and this row's south differences, as the next call's ``row`` and ``south``."""
    x0, x1 = row
    p0, p1 = south
    first, last, bottom = sides
    va, vd = coef
    one = np.uint64(1)
    two = np.uint64(2)
    e0 = vsub(vload(s, i + one), x0)  # east differences of cells i, i + 1
    # minus the west differences: [x[i] - x[i - 1], x[i + 1] - x[i]] (column 0: no west)
    wn = vmid(vzero(), e0) if first else vsub(x0, vload(s, i - one))
    n0 = x0 if bottom else vload(s, i + uw)
    d0 = vsub(n0, x0)
    vstore(o, i, vadd(vmul(va, x0), vmul(vd, vadd(vsub(vsub(d0, p0), wn), e0))))
    i1 = i + two
    # the last column's east difference is x - x
    e1 = vsub(vdup_hi(x1), x1) if last else vsub(vload(s, i1 + one), x1)
    n1 = x1 if bottom else vload(s, i1 + uw)
    d1 = vsub(n1, x1)
    vstore(o, i1, vadd(vmul(va, x1), vmul(vd, vadd(vsub(vsub(d1, p1), vmid(e0, e1)), e1))))
    return (n0, n1), (d0, d1)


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
def merge_max(maps: np.ndarray, spare: np.ndarray, links: np.ndarray, live, work, ids) -> None:
    """Synchronous one-hop max-merge of local maps, in place (SPEC §6).

    ``maps[i] = max(maps[i], maps[j] for j linked to i)``, every map taken from before the
    merge: the pre-merge maps of drones with a link are first copied to ``spare``; drones
    without a link are left alone (no copy at all when every link is down). The maximum is
    exact, so the order of the linked maps does not change any bit.

    Drones with the same closed neighbourhood (themselves and their links, as a bit mask; up
    to 63 drones) get the same merged map: it is computed once and copied to the others. Each
    pass writes ``max(a, b)`` into an array that is neither ``a`` nor ``b``, alternating
    between the map and ``work`` so that the last pass lands in the map (an in-place
    ``out = max(out, b)`` compiles to masked stores). Both work spaces live in the state, so
    the step loop allocates nothing. Measured (``benchmarks/ab_trees.py``, paper config, a
    full-state local-comm episode at dropout 0.25, 10th percentile, median of 4 interleaved
    rounds, quiet host), in two runs each against commit 557494d: this form 36.9 ms against
    39.4 ms; the plain per-pair loop it replaced (now B of ``benchmarks/ab_fast_paths.py``)
    44.5 ms against 39.7 ms.

    Args:
        maps: ``(N, 4, H, W)`` maps after the field update; merged in place.
        spare: ``(N, 4, H, W)`` work space, must not alias ``maps``.
        links: ``(N, N) bool`` links up this step.
        live: merge layers ``0 .. live - 1`` only.
        work: ``(>= live * H * W,) float64`` work space (``State.merge_work``).
        ids: ``(2, N) int64`` work space (``State.merge_ids``): each drone's neighbourhood
            mask (0: no link) and the first drone with the same one (-1: none).
    """
    n = maps.shape[0]
    flat = maps.reshape(n, maps[0].size)
    before = spare.reshape(n, maps[0].size)
    size = live * maps.shape[2] * maps.shape[3]  # layers are contiguous within a map
    masks = ids[0]
    group = ids[1]
    for i in range(n):
        m = np.int64(0)
        for j in range(n):
            if links[i, j]:
                m |= np.int64(1) << (j % 63)  # (beyond 63 drones: only used as a flag)
        if m != 0:
            m |= np.int64(1) << (i % 63)
            for q in range(size):
                before[i, q] = flat[i, q]
        masks[i] = m
        group[i] = -1
        if n <= 63 and m != 0:
            for k in range(i):
                if masks[k] == m:
                    group[i] = k
                    break
    for i in range(n):
        if masks[i] == 0:
            continue
        if group[i] >= 0:
            src = flat[group[i]]
            mine = flat[i]
            for q in range(size):
                mine[q] = src[q]
            continue
        k = 0
        for j in range(n):
            if j != i and links[i, j]:
                k += 1
        into_map = k % 2 == 1
        a = before[i]
        for j in range(n):
            if j != i and links[i, j]:
                dst = flat[i] if into_map else work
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
