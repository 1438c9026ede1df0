"""Pheromone field kernels: the Eq. (1) update and the local-comm max-merge (SPEC §4, §6).

Fields are ``(M, 4, H, W) float64`` arrays: M = 1 map in ``global`` comm, one per drone in
``local`` comm. Deposits are collected in a ``delta`` array of the same shape that is zero
outside the cells touched this step; the update adds and clears only those cells.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from stigmarl.sim._simd import (
    vadd,
    vload,
    vmul,
    vshift_left,
    vshift_right,
    vsplat,
    vstore,
    vsub,
    vzero,
)

__all__ = ["by_rows", "diffuse", "diffuse_shared", "max_into", "merge_local", "merge_max"]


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
    in ``benchmarks/ab_fast_paths.py`` (6 interleaved rounds, busy host, medians): 3.0 vs
    15.6 us per 4-layer update of the paper grid (-81 %; 33 vs 156 us for 10 local maps),
    3.8 vs 9.1 ms per paper ``stigmergy`` episode with global comm (-58 %). Their four-lane
    vectors against the two-lane ones they replaced (commit 1f2a131; one paper map, 4 layers,
    20,000 calls in a compiled loop, same process, 7 alternating rounds, min): 2.7 vs 4.3 us
    per update; whole trees (``benchmarks/ab_trees.py``, two runs of 3 rounds, medians of the
    rounds' 10th percentiles): a full-state paper episode 1.17-1.23x faster, a lazy one
    1.16-1.24x, a Q-learning episode 1.11-1.18x, the B = 64 vector env step 1.02-1.14x.

    Args:
        src: ``(M, 4, H, W)`` fields before the step.
        dst: ``(M, 4, H, W)`` output, must not alias ``src``.
        keep: ``(4,)`` ``1 - rho_k``.
        diff: ``(4,)`` ``D_k``.
        live: update layers ``0 .. live - 1`` only (the others are left as they are).
    """
    for m in range(src.shape[0]):  # (one map, or few: in cache, whole-height strips)
        _diffuse_map(src, dst, m, keep, diff, live)


@njit(cache=True)
def diffuse_shared(src, dst, keep, diff, live, same, rows) -> None:  # noqa: ANN001
    """:func:`diffuse` of local maps, each distinct map once: map ``m`` with
    ``0 <= same[m] < m`` is known to equal map ``same[m]`` (a merge group of the last step,
    :func:`merge_max`), so its update is a copy of that map's update (the same cells, the
    same operations: the same bits). Each copy is made right after its map's update, while
    that update is still in cache.

    Measured against :func:`diffuse` of every map at commit c3c77ff (``large`` preset, 50
    random maps, 3 layers, the groups of 101 link patterns of a local ``stigmergy`` episode,
    same process, 5 interleaved rounds, median, busy host): 1.09 vs 2.19 ms per step at
    dropout 0 (17.8 of the 50 maps copied per step), 1.40 vs 2.49 ms at dropout 0.25 (9.7
    copied); bands of rows in :func:`_strips` (since dropped) were part of both gains. Beyond
    ``IN_CACHE_CELLS`` the maps are now updated row by row (:func:`_diffuse_rows`), which beat
    those bands out of cache (50 random ``large`` maps, 3 layers, same process, 40
    interleaved rounds, min, busy host): 0.94 vs 1.36 ms per update without copies, 0.79 vs
    0.99 ms with a third of the maps copied.

    Row by row, ``dst`` may be ``src`` itself (:func:`by_rows`): each row is copied before
    it is overwritten, and its update reads the copies of itself and of the row above and
    the row below as it still is, the very values of the two-buffer form. In place the maps
    are read and written once a step instead of read from one buffer and written to
    another, halving the update's memory (50 ``large`` maps' 3 layers: 12 MB instead of 24 MB,
    against a 32 MB cache shared by both cores). Against the two buffers of commit 696d607
    (``benchmarks/ab_trees.py --what large``, 4 interleaved rounds, quiet host, medians of
    the rounds' 10th percentiles): a ``large`` local ``stigmergy`` episode in 524 against 595
    ms (1.13x; 1.08x in a run beside the test suite).

    Args:
        src, dst, keep, diff, live: as :func:`diffuse` (``dst`` may be ``src`` when
            :func:`by_rows`).
        same: ``(M,) int64`` the first map equal to each map (itself: no known copy).
        rows: ``(>= 2 W,) float64`` work space (the row copies).
    """
    n = src.shape[0]
    live_size = live * src.shape[2] * src.shape[3]
    rows_first = by_rows(src.shape, live)
    flat = dst.reshape(n, dst[0].size)
    for m in range(n):
        if 0 <= same[m] < m:
            continue  # copied from its first map's update
        if rows_first:
            _diffuse_rows(src, dst, m, keep, diff, live, rows)
        else:
            _diffuse_map(src, dst, m, keep, diff, live)
        theirs = flat[m]
        for k in range(m + 1, n):  # copied while the update is in cache
            if same[k] == m:
                mine = flat[k]
                for q in range(live_size):
                    mine[q] = theirs[q]


@njit(cache=True, inline="always")
def _diffuse_map(src, dst, m, keep, diff, live):
    """:func:`diffuse` of map ``m`` (layers ``0 .. live - 1``)."""
    n_layers, h, w = src.shape[1:]
    hw = h * w
    flat_src = src.reshape(src.size)  # layers addressed by offset (a row view costs more)
    flat_dst = dst.reshape(dst.size)
    for k in range(live):
        q = m * n_layers + k
        if h >= 2 and w >= 5:
            _strips(flat_src, flat_dst, np.uint64(q * hw), h, w, keep[k], diff[k])
        else:
            s = flat_src[q * hw : (q + 1) * hw]
            o = flat_dst[q * hw : (q + 1) * hw]
            for r in range(h):
                for c in range(w):
                    _edge_cell(s, o, r, c, h, w, keep[k], diff[k])


@njit(cache=True, inline="always")
def by_rows(shape, live):
    """Whether :func:`diffuse_shared` updates maps of ``shape`` ``(M, 4, H, W)`` row by row
    (beyond ``IN_CACHE_CELLS`` live cells, ``W >= 2``), where it may update them in place."""
    return shape[0] * live * shape[2] * shape[3] > IN_CACHE_CELLS and shape[3] >= 2


@njit(cache=True, inline="always")
def _diffuse_rows(src, dst, m, keep, diff, live, rows):
    """:func:`diffuse` of map ``m`` (layers ``0 .. live - 1``, ``w >= 2``) row by row, each
    row's inner cells in one loop over the literal expression that LLVM vectorises (four
    lanes with AVX2; the same operations in the same order per cell, hence the same bits).
    An edge row is its own out-of-grid neighbour row, an edge cell its own neighbour cell:
    the difference is then exactly 0.0, as in :func:`_edge_cell`.

    Each row of ``src`` is first copied into ``rows`` (two rows: it and the one above), so
    ``dst`` may be ``src``: a row is overwritten only after its copy is made, and the row
    below it is read before its own turn."""
    n_layers, h, w = src.shape[1:]
    flat_src = src.reshape(src.size)
    flat_dst = dst.reshape(dst.size)
    above = rows[:w]
    here = rows[w : 2 * w]
    for k in range(live):
        base = (m * n_layers + k) * h * w
        a = keep[k]
        d = diff[k]
        for r in range(h):
            i = base + r * w
            row = flat_src[i : i + w]
            for c in range(w):
                here[c] = row[c]
            down = i + w if r < h - 1 else i  # (an edge row is its own out-of-grid neighbour)
            south = flat_src[down : down + w] if r < h - 1 else here
            _row(here, above if r > 0 else here, south, flat_dst[i : i + w], a, d)
            above, here = here, above


@njit(cache=True, inline="always")
def _row(x, north, south, o, a, d):
    """One row ``o`` of Eq. (1) from its cells ``x`` and the rows above and below."""
    w = x.shape[0]
    v = x[0]
    o[0] = a * v + d * ((((north[0] - v) + (south[0] - v)) + (v - v)) + (x[1] - v))
    for c in range(1, w - 1):
        v = x[c]
        o[c] = a * v + d * ((((north[c] - v) + (south[c] - v)) + (x[c - 1] - v)) + (x[c + 1] - v))
    v = x[w - 1]
    o[w - 1] = a * v + d * ((((north[w - 1] - v) + (south[w - 1] - v)) + (x[w - 2] - v)) + (v - v))


IN_CACHE_CELLS = 1 << 16
"""Live cells of all maps (512 KiB a buffer) up to which :func:`diffuse_shared` updates in
whole-height strips (:func:`_strips`), beyond which row by row (:func:`_diffuse_rows`). In
cache the strips are faster (one paper map, 4 layers, same process, 11 rounds, median: 5.2
vs 7.4 us per update; 10 paper maps 53 vs 69 us); out of cache their column-wise walk waits
on memory where the rows stream."""


@njit(cache=True, inline="always")
def _strips(s, o, base, h, w, a, d):
    """The layer at flat offset ``base`` (``h >= 2``, ``w >= 5``) in vertical strips four
    columns wide (one four-lane vector, :mod:`._simd`).

    Each strip runs down the layer's rows, keeping the current row and its south differences
    in registers. The north difference of a cell is minus the south difference of the cell
    above, and its west difference minus the east difference of the cell to its west:
    IEEE subtraction is sign-symmetric (``y - x == -(x - y)``), so ``((N + S) + W) + E`` is
    formed from the same values in the same order with 6 additions per cell instead of 8.
    The one possible difference, ``-0.0`` where the literal form has ``+0.0`` (``y == x``),
    changes at most the sign of a zero sum, and ``a * x + d * sum`` is then the same:
    ``a * x`` is never ``-0.0`` (fields hold no negative zero). Out-of-grid neighbours enter
    as a ``+0.0`` difference (``x - x``), as in :func:`_edge_cell`. The last strip ends at the
    last column, overlapping the one before when ``w`` is not a multiple of four (it rewrites
    those cells with the same values).

    The strips walk down a layer column-wise, so they are for layers in cache; beyond
    ``IN_CACHE_CELLS`` the maps are updated row by row (:func:`_diffuse_rows`).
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
    i = c
    x = vload(s, i)
    south = vzero()  # (the south differences of the row above)
    for r in range(h):
        x, south = _strip_row(s, o, i, uw, x, south, (first, last, r == h - 1), (va, vd))
        i += uw


@njit(cache=True, inline="always")
def _strip_row(s, o, i, uw, x, south, sides, coef):
    """Cells ``i .. i + 3``: ``x`` their values, ``south`` the south differences of the row
    above, ``sides`` ``(first, last, bottom)`` (column 0 is cell ``i``; the last column is
    cell ``i + 3``; this is the last row, whose south difference is ``x - x``), ``coef`` the
    splatted ``(1 - rho, D)``. Returns the row below and this row's south differences, as
    the next call's ``x`` and ``south``."""
    first, last, bottom = sides
    va, vd = coef
    one = np.uint64(1)
    # east differences (the last column's is x - x) and minus the west ones (column 0's too)
    east = vsub(vshift_left(x), x) if last else vsub(vload(s, i + one), x)
    west = vsub(x, vshift_right(x)) if first else vsub(x, vload(s, i - one))
    below = x if bottom else vload(s, i + uw)
    d = vsub(below, x)
    vstore(o, i, vadd(vmul(va, x), vmul(vd, vadd(vsub(vsub(d, south), west), east))))
    return below, d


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


MERGE_CHUNK = 1024
"""Cells of each map merged at a time by :func:`merge_max` (the chunks of every linked map
and every group's result stay in cache)."""


@njit(cache=True)
def merge_max(maps: np.ndarray, spare: np.ndarray, links: np.ndarray, live, work, ids) -> None:
    """Synchronous one-hop max-merge of local maps, in place (SPEC §6).

    ``maps[i] = max(maps[i], maps[j] for j linked to i)``, every map taken from before the
    merge; drones without a link are left alone. The maximum is exact, and each drone's
    maximum is taken in the same order as the plain loop (its own map, then the linked maps
    in drone order, ``y if y > x else x``), so every bit is that of the plain loop.

    Drones with the same closed neighbourhood (themselves and their links, as a bit mask; up
    to 63 drones) get the same merged map: it is computed once (by the group's first drone,
    its leader) and copied to the others. The maps are merged chunk by chunk
    (``MERGE_CHUNK`` cells of every map at a time): each group's result for a chunk goes to
    its slot in ``work`` (each pass takes the maximum of the running one and three linked
    maps, :func:`max_into`), and only when every group has its result is the chunk written
    back into the maps. Each linked map is so read from memory once and written once, and no copy of
    the pre-merge maps is made. The previous form (commit c3c77ff) copied every linked map to
    ``spare`` and merged whole maps pass by pass: on the links of 101 steps of a ``large``
    local ``stigmergy`` episode (50 maps, 3 layers, same process, 5 interleaved rounds,
    median, busy host) this form takes 0.53 vs 1.17 ms per call at dropout 0, 0.54 vs 1.07
    ms at dropout 0.25.

    Args:
        maps: ``(N, 4, H, W)`` maps after the field update; merged in place.
        spare: ``(N, 4, H, W)`` unused (kept for the callers of the previous form).
        links: ``(N, N) bool`` links up this step.
        live: merge layers ``0 .. live - 1`` only.
        work: ``(>= live * H * W,) float64`` work space (``State.merge_work``; at least
            ``N`` cells).
        ids: ``(2, N) int64`` work space (``State.merge_ids``). Row 0: each drone's
            neighbourhood mask while grouping, then its group's slot in ``work`` (-1: no
            link). Row 1, kept after the call: the first drone with the same neighbourhood
            (-1: none), i.e. a drone whose merged map equals this one's
            (:func:`diffuse_shared` reads it at the next step).
    """
    n_slots = _group(links, ids)
    if n_slots > 0:
        span = (n_slots, 0, live * maps.shape[2] * maps.shape[3])
        _merge_cells(maps, links, ids, work, span, False)
    _ungroup(ids)


@njit(cache=True)
def merge_local(maps, spare, links, windows, work, ids) -> None:  # noqa: ANN001
    """:func:`merge_max` of a local-comm step (the same bits), skipping what the classes of
    :func:`diffuse_shared` make known.

    Maps of one class (``ids[1]`` on entry: the ``same`` the update read) were updated once,
    so they differ only where their drones deposited since, in the drones' windows. Outside
    the windows of a group's neighbourhood (the drones a leader's maximum reads) the merged
    map is then the maximum over one map of each class in it (the maximum of equal values is
    that value, bit for bit; fields hold no ``-0.0`` nor NaN), and a group whose
    neighbourhood is all of one class already holds it: only its windows need merging. Each
    group's maximum over every linked map is first taken on the cells of those windows
    (stored in the leader's map of ``spare``), then the groups of more than one class are
    merged by slots as in :func:`merge_max` over their classes' maps, then the windows'
    values are written to every member. A group whose maximum by class reads every linked
    map (one map per class) merges as in :func:`merge_max`, without the windows.

    Measured against :func:`merge_max` on the maps (after the update and the deposits) of 20
    steps of a ``large`` local ``stigmergy`` episode (50 maps, 3 layers, same process, 7
    interleaved rounds, min, busy host): 0.57 vs 1.21 ms per call at dropout 0 (16.3 maps a
    step copied by the update), 1.645 vs 1.647 ms at dropout 0.25 (8.2 copied: few groups of
    one class).

    Args:
        maps: ``(N, 4, H, W)`` maps after the field update and the deposits; merged in place.
        spare: ``(N, 4, H, W)`` scratch (the old fields, or with the update in place the
            other buffer: either way nothing reads it before it is written); its live layers
            are written in the windows and read there only.
        links: ``(N, N) bool`` links up this step.
        windows: ``(pos, rs, live)``: ``(N, 2)`` positions, the sensing radius (each drone's
            deposits lie in its window) and the live layers (as :func:`merge_max`).
        work, ids: as :func:`merge_max`; ``ids[1]`` on entry: the ``same`` the update read.
    """
    pos, rs, live = windows
    n, _, h, w = maps.shape
    _group(links, ids)
    code = ids[0]
    same = ids[1]
    n_slots = 0
    for g in range(n):  # slots only for the groups of more than one class
        if code[g] >= 0:
            single = True
            for j in range(n):
                if _adds(g, j, links, same, True):
                    single = False
            code[g] = -2 - g if single else n_slots
            n_slots += 0 if single else 1
    for g in range(n):  # each group's maximum in its neighbourhood's windows
        if _skips_maps(g, code, links, same):
            for j in range(n):
                if j == g or links[g, j]:
                    r0, r1, c0, c1 = _box(pos[j], rs, (h, w))
                    for k in range(live):
                        for row in range(r0, r1):
                            for col in range(c0, c1):
                                x = maps[g, k, row, col]
                                for i in range(n):
                                    if i != g and links[g, i]:
                                        y = maps[i, k, row, col]
                                        x = y if y > x else x
                                spare[g, k, row, col] = x
    if n_slots > 0:
        _merge_cells(maps, links, ids, work, (n_slots, 0, live * h * w), True)
    for g in range(n):  # the windows' maxima to every member
        if _skips_maps(g, code, links, same):
            for m in range(g, n):
                if m == g or code[m] == -2 - g:
                    for j in range(n):
                        if j == g or links[g, j]:
                            r0, r1, c0, c1 = _box(pos[j], rs, (h, w))
                            for k in range(live):
                                for row in range(r0, r1):
                                    for col in range(c0, c1):
                                        maps[m, k, row, col] = spare[g, k, row, col]
    _ungroup(ids)


@njit(cache=True, inline="always")
def _skips_maps(g, code, links, same):
    """Whether drone ``g`` leads a group whose maximum by class skips a linked map (then its
    windows are merged apart; a group of one class per map merges as :func:`merge_max`)."""
    if code[g] < 0 and code[g] != -2 - g:
        return False
    for j in range(links.shape[0]):
        if links[g, j] and not _adds(g, j, links, same, True):
            return True
    return False


@njit(cache=True, inline="always")
def _group(links, ids):
    """This step's merge groups into ``ids[0]`` (``ids[1]`` is left alone), their count
    returned: ``-1`` no link, ``s >= 0`` the first drone (leader) of a group, its slot ``s``
    in the work space, ``-2 - g`` a later drone of the group led by ``g``."""
    n = links.shape[0]
    code = ids[0]
    for i in range(n):  # closed neighbourhoods as bit masks (0: no link)
        m = np.int64(0)
        for j in range(n):
            if links[i, j]:
                m |= np.int64(1) << (j % 63)  # (beyond 63 drones: only used as a flag)
        if m != 0:
            m |= np.int64(1) << (i % 63)
        code[i] = m
    if n <= 63:
        for i in range(n - 1, -1, -1):  # (backwards: the masks before i are still masks)
            if code[i] != 0:
                for k in range(i):
                    if code[k] == code[i]:
                        code[i] = -2 - k
                        break
    n_slots = 0
    for i in range(n):  # masks -> slots (a leader comes before the rest of its group)
        if code[i] == 0:
            code[i] = -1
        elif code[i] > 0:
            code[i] = n_slots
            n_slots += 1
    return n_slots


@njit(cache=True, inline="always")
def _ungroup(ids):
    """``ids[1]`` as :func:`merge_max` leaves it (the first drone of each drone's group, -1
    for none), from the codes in ``ids[0]``; ``ids[0]`` then holds each group's slot."""
    code = ids[0]
    for i in range(code.shape[0]):
        g = -2 - code[i] if code[i] <= -2 else -1
        g = g if g != i else -1  # (a leader whose group was merged without slots)
        ids[1, i] = g
        code[i] = code[g] if g >= 0 else code[i]


@njit(cache=True, inline="always")
def _merge_cells(maps, links, ids, work, span, by_class):
    """:func:`merge_max` of the flat cells ``q0 .. q0 + length - 1`` of every map, ``span``
    ``(n_slots, q0, length)``, the groups coded in ``ids[0]`` by :func:`_group` (a leader
    ``g`` coded ``-2 - g``: its group is not merged here). ``by_class``: a leader's maximum
    takes only the maps :func:`_adds` names (:func:`merge_local`)."""
    n_slots, q_start, size = span
    n = maps.shape[0]
    flat = maps.reshape(n, maps[0].size)
    code = ids[0]
    chunk = min(MERGE_CHUNK, work.size // n_slots)
    for q0 in range(q_start, q_start + size, chunk):
        length = min(chunk, q_start + size - q0)
        for i in range(n):
            if code[i] < 0:
                continue  # no link, or not a merging group's leader
            out = work[code[i] * chunk : (1 + code[i]) * chunk]
            own = flat[i][q0:]
            k = 0
            taken = 0
            j0 = j1 = i
            for j in range(n):  # the linked maps three at a time, in drone order
                if _adds(i, j, links, ids[1], by_class):
                    taken += 1
                    if k == 0:
                        j0 = j1 = j
                    elif k == 1:
                        j1 = j
                    else:
                        maps3 = (flat[j0][q0:], flat[j1][q0:], flat[j][q0:])
                        max_into(out, own, maps3, length, taken > 3)
                    k = (k + 1) % 3
            if k > 0 or taken == 0:  # the last one or two (repeated: the same maximum)
                maps3 = (flat[j0][q0:], flat[j1][q0:], flat[j1][q0:])
                max_into(out, own, maps3, length, taken > 3)
        for i in range(n):
            s = _slot(code, i)
            if s >= 0:
                res = work[s * chunk :]
                mine = flat[i][q0:]
                for q in range(length):
                    mine[q] = res[q]


@njit(cache=True, inline="always")
def _slot(code, i):
    """The work slot of drone ``i``'s group (-1: none, or a group not merged by slots)."""
    c = code[i]
    if c >= 0:
        return c
    if c == -1 or c == -2 - i:
        return -1
    return max(-1, code[-2 - c])


@njit(cache=True, inline="always")
def _cls(j, same):
    """The first map of drone ``j``'s class (``same``: :func:`diffuse_shared`)."""
    return same[j] if 0 <= same[j] < j else j


@njit(cache=True, inline="always")
def _adds(i, j, links, same, by_class):
    """Whether leader ``i``'s maximum takes map ``j`` after its own: ``j`` is linked to
    ``i`` and, ``by_class``, of another class than ``i`` and the first of its class linked to
    ``i`` or its class's first map is not (then two maps of one class may both be taken:
    an equal maximum, one pass too many)."""
    if j == i or not links[i, j]:
        return False
    if not by_class:
        return True
    cj = _cls(j, same)
    if cj == _cls(i, same):
        return False
    return cj == j or not links[i, cj]


@njit(cache=True, inline="always")
def max_into(dst, a, maps, size, running):
    """``dst[:size] = max(x, b, c, d)`` element-wise, taken in that order, ``x`` the running
    maximum ``dst`` if ``running`` else ``a`` (``maps``: ``(b, c, d)``; a map repeated
    changes no value). The running maximum is read from ``dst`` itself, not passed as ``a``:
    LLVM's overlap check between two arguments that are the same array would fail and leave
    the loop unvectorised.

    Three maps a pass read and write the running maximum a third as often as one map a pass
    (commit 9302cb4, whose passes alternated between the slot and a scratch chunk). A/B in
    alternating processes (``merge_max`` of 50 random ``large`` maps, 3 layers, random
    links, best of 7, 2 rounds, busy host), ms per call against 9302cb4: 1.44-1.67 vs
    1.97-2.13 at 1.2 links a drone, 2.13-2.20 vs 2.94-4.13 at 2.3, 3.68 vs 5.10-7.07 at
    9.6, 5.36-5.40 vs 7.33-10.26 at 19.9, 8.61-8.64 vs 12.83-13.34 at 39.4 (the merged
    maps' checksums equal)."""
    b, c, d = maps
    if running:
        for q in range(size):
            x = dst[q]
            y = b[q]
            x = y if y > x else x
            y = c[q]
            x = y if y > x else x
            y = d[q]
            dst[q] = y if y > x else x
    else:
        for q in range(size):
            x = a[q]
            y = b[q]
            x = y if y > x else x
            y = c[q]
            x = y if y > x else x
            y = d[q]
            dst[q] = y if y > x else x


@njit(cache=True, inline="always")
def _box(cell, rs, shape):
    """Rows ``r0 .. r1 - 1`` and columns ``c0 .. c1 - 1`` of the window of radius ``rs``
    around ``cell`` on a grid of ``shape``, clipped to the grid: ``(r0, r1, c0, c1)``."""
    h, w = shape
    return (
        max(0, cell[0] - rs),
        min(h, cell[0] + rs + 1),
        max(0, cell[1] - rs),
        min(w, cell[1] + rs + 1),
    )
