"""Observation kernels: the features of Eq. (2) and the Table 3 state index (SPEC §5).

Columns are named by :data:`~stigmarl.sim.params.FEATURE_NAMES` (the ``F_*`` constants) and
factors by :data:`~stigmarl.sim.params.FACTOR_NAMES` (the ``K_*`` constants).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from stigmarl.sim.maps import OBSTACLE
from stigmarl.sim.params import (
    F_BATTERY,
    F_BLOCKED,
    F_COVER_DIR,
    F_DENSITY,
    F_TAU,
    F_VICTIM_DIR,
    K_BATTERY,
    K_COVER_DIR,
    K_DENSITY,
    K_OBSTACLES,
    K_RISK,
    K_TAU_C,
    K_TAU_V,
    K_VICTIM_DIR,
    N_LAYERS,
    OBSERVE_ALL,
    RISK,
    VICTIM,
    KernelParams,
)
from stigmarl.sim.state import I_NEIGH, State

__all__ = ["blocked", "cone_means", "discretise", "observe"]


@njit(cache=True, inline="always")
def _clip(v: float, hi: float) -> float:
    if v < 0.0:
        return 0.0
    if v > hi:
        return hi
    return v


@njit(cache=True, inline="always")
def _ring_row(fields, m, rr, c, k, w, sv, sc):
    """Add row ``rr``, cols ``c-k+1..c+k-1`` (ascending) to the running sums ``sv``, ``sc``."""
    lo = max(0, c - k + 1)
    hi = min(w - 1, c + k - 1)
    for cc in range(lo, hi + 1):
        sv += fields[m, 1, rr, cc]
        sc += fields[m, 0, rr, cc]
    return sv, sc, hi - lo + 1


@njit(cache=True, inline="always")
def _ring_col(fields, m, r, cc, k, h, sv, sc):
    """Add col ``cc``, rows ``r-k+1..r+k-1`` (ascending) to the running sums ``sv``, ``sc``."""
    lo = max(0, r - k + 1)
    hi = min(h - 1, r + k - 1)
    for rr in range(lo, hi + 1):
        sv += fields[m, 1, rr, cc]
        sc += fields[m, 0, rr, cc]
    return sv, sc, hi - lo + 1


@njit(cache=True, error_model="numpy")
def cone_means(
    fields: np.ndarray, m: int, r: int, c: int, d: int, depth: int, tau_max: float
) -> tuple[float, float]:
    """Victim and coverage means over the depth-``depth`` cone from ``(r, c)`` towards ``d``.

    The plain form of the cones (one direction at a time); :func:`observe` computes the same
    sums, in the same order, with the faster ``_interior_cones`` / ``_edge_cones`` (tested
    equal in ``tests/sim/test_fast_paths.py``). A/B in ``benchmarks/ab_fast_paths.py``
    (12 interleaved rounds, busy host): 1.00 vs 1.77 us per observe call of 10 drones
    (-43 %), 4.09 vs 4.44 ms per paper ``hybrid`` episode (-10 %), so the fast path stays.

    ``d`` is 0 N, 1 S, 2 W, 3 E. Ring ``k`` (1..depth) holds the ``2k - 1`` cells at distance
    ``k`` along ``d``, centred on the drone's row/column; the cells are added one by one into
    one running sum, ring by ring, each ring in ascending order of the perpendicular offset
    (the reference's order, so sums and hence direction ties agree bit for bit). Out-of-grid
    cells are skipped; a cone with no in-grid cell has victim mean 0 and coverage mean
    ``tau_max`` (SPEC §5).

    Returns:
        ``(victim_mean, coverage_mean)`` read from map ``m`` of ``fields (M, 4, H, W)``.
    """
    h = fields.shape[2]
    w = fields.shape[3]
    sv = 0.0
    sc = 0.0
    count = 0
    for k in range(1, depth + 1):
        if d < 2:
            rr = r - k if d == 0 else r + k
            if rr < 0 or rr >= h:
                break  # further rings are further out of the grid
            sv, sc, n = _ring_row(fields, m, rr, c, k, w, sv, sc)
        else:
            cc = c - k if d == 2 else c + k
            if cc < 0 or cc >= w:
                break
            sv, sc, n = _ring_col(fields, m, r, cc, k, h, sv, sc)
        count += n
    if count == 0:
        return 0.0, tau_max
    return sv / count, sc / count


@njit(cache=True, inline="always")
def _interior_cones(flat, vic, cov, w, depth, f, i):
    """The eight cone means of a drone at least ``depth`` cells from every edge, into
    its victim and coverage direction columns of ``f``.

    ``flat`` is the fields array flattened; ``vic`` / ``cov`` are the flat indices of the
    drone's cell in its map's victim / coverage layer. All four cones are then whole
    (``depth**2`` cells each), so one pass over the rings fills eight running sums side by
    side; each sum takes its cells in the same order as :func:`cone_means` (ring by ring,
    ascending perpendicular offset), so the means are bit-identical to it, only faster.
    """
    # (indices as uint64: they are never negative here, and numba then skips its
    # negative-index wrap-around on every load)
    vn = vs = vw = ve = 0.0
    cn = cs = cw = ce = 0.0
    for k in range(1, depth + 1):
        for j in range(1 - k, k):
            o = j - k * w
            vn += flat[np.uint64(vic + o)]
            cn += flat[np.uint64(cov + o)]
            o = j + k * w
            vs += flat[np.uint64(vic + o)]
            cs += flat[np.uint64(cov + o)]
            o = j * w - k
            vw += flat[np.uint64(vic + o)]
            cw += flat[np.uint64(cov + o)]
            o = j * w + k
            ve += flat[np.uint64(vic + o)]
            ce += flat[np.uint64(cov + o)]
    count = depth * depth
    f[i, F_VICTIM_DIR] = vn / count
    f[i, F_VICTIM_DIR + 1] = vs / count
    f[i, F_VICTIM_DIR + 2] = vw / count
    f[i, F_VICTIM_DIR + 3] = ve / count
    f[i, F_COVER_DIR] = cn / count
    f[i, F_COVER_DIR + 1] = cs / count
    f[i, F_COVER_DIR + 2] = cw / count
    f[i, F_COVER_DIR + 3] = ce / count


@njit(cache=True, inline="always")
def _edge_cones(flat, vic, cov, cell, shape, depth, tau_max, f, i):
    """The eight cone means of a drone at ``cell`` ``(r, c)`` near an edge of a grid of
    ``shape`` ``(h, w)``, into ``f`` (as :func:`_interior_cones`): :func:`cone_means` for each
    direction in turn (same cells, same order, same results), on flat uint64 indices."""
    r, c = cell
    h, w = shape
    for d in range(4):
        sv = 0.0
        sc = 0.0
        count = 0
        for k in range(1, depth + 1):
            if d < 2:
                rr = r - k if d == 0 else r + k
                if rr < 0 or rr >= h:
                    break
                lo = max(0, c - k + 1)
                hi = min(w - 1, c + k - 1)
                base = rr * w
                step = 1
            else:
                cc = c - k if d == 2 else c + k
                if cc < 0 or cc >= w:
                    break
                lo = max(0, r - k + 1)
                hi = min(h - 1, r + k - 1)
                base = cc
                step = w
            for j in range(lo, hi + 1):
                o = np.uint64(base + j * step)
                sv += flat[np.uint64(vic) + o]
                sc += flat[np.uint64(cov) + o]
            count += hi - lo + 1
        if count == 0:
            f[i, F_VICTIM_DIR + d] = 0.0
            f[i, F_COVER_DIR + d] = tau_max
        else:
            f[i, F_VICTIM_DIR + d] = sv / count
            f[i, F_COVER_DIR + d] = sc / count


@njit(cache=True, inline="always")
def blocked(kinds: np.ndarray, r: int, c: int, d: int) -> bool:
    """Whether a move from ``(r, c)`` in direction ``d`` (0 N, 1 S, 2 W, 3 E) is blocked
    by the grid edge or an obstacle."""
    h, w = kinds.shape
    # (uint64 indices: in the grid here, and numba then skips its negative-index wrap-around)
    if d == 0:
        return r == 0 or kinds[np.uint64(r - 1), np.uint64(c)] == OBSTACLE
    if d == 1:
        return r == h - 1 or kinds[np.uint64(r + 1), np.uint64(c)] == OBSTACLE
    if d == 2:
        return c == 0 or kinds[np.uint64(r), np.uint64(c - 1)] == OBSTACLE
    return c == w - 1 or kinds[np.uint64(r), np.uint64(c + 1)] == OBSTACLE


@njit(cache=True, inline="always")
def _bin(value: float, edges: np.ndarray) -> int:
    """Number of edges ``<= value`` (a value equal to an edge goes into the higher bin)."""
    b = 0
    for e in edges:
        b += 1 if value >= e else 0  # branch-free: these compares are unpredictable
    return b


@njit(cache=True, inline="always")
def _state_index(f, i, n_neigh, limits, wt, cov_edges, vic_edges, dens_edges):  # noqa: ANN001, ANN202
    """Table 3 state of row ``i`` of ``f``: each factor times its place value.

    ``limits`` is ``(risk_threshold, victim_dir_threshold, battery_bins)``, ``wt`` the place
    values and the edges those of ``KernelParams``, passed as plain values: this runs for
    every drone at every step, and handing it the whole ``KernelParams`` measured slower
    here (every array in a tuple is reference-counted where the tuple is passed).
    """
    risk_threshold, victim_dir_threshold, bins = limits
    tc = _bin(f[i, F_TAU], cov_edges)
    tv = _bin(f[i, F_TAU + VICTIM], vic_edges)
    risk = 1 if f[i, F_TAU + RISK] > risk_threshold else 0
    battery = min(bins - 1, int(math.floor(bins * f[i, F_BATTERY])))
    obstacles = 0
    for d in range(4):
        obstacles += int(f[i, F_BLOCKED + d]) << d
    # argmax / argmin, first on ties, written as selects (no data-dependent branches)
    best = 0
    top = f[i, F_VICTIM_DIR]
    for d in range(1, 4):
        v = f[i, F_VICTIM_DIR + d]
        more = v > top
        best = d if more else best
        top = v if more else top
    victim_dir = best if top > victim_dir_threshold else 4
    coverage_dir = 0
    low = f[i, F_COVER_DIR]
    for d in range(1, 4):
        v = f[i, F_COVER_DIR + d]
        less = v < low
        coverage_dir = d if less else coverage_dir
        low = v if less else low
    density = 0
    for e in dens_edges:
        density += 1 if n_neigh >= e else 0
    return (
        tc * wt[K_TAU_C]
        + tv * wt[K_TAU_V]
        + risk * wt[K_RISK]
        + battery * wt[K_BATTERY]
        + obstacles * wt[K_OBSTACLES]
        + victim_dir * wt[K_VICTIM_DIR]
        + coverage_dir * wt[K_COVER_DIR]
        + density * wt[K_DENSITY]
    )


@njit(cache=True)
def discretise(f: np.ndarray, n_neigh: int, p: KernelParams) -> int:
    """Table 3 state index of one drone's feature vector ``f`` (float64, FEATURE_NAMES).

    Factors: tau_c bin, tau_v bin, risk flag, battery bin, obstacle bits, victim direction
    (argmax of v_*, first on ties; NONE = 4 unless above the threshold), coverage direction
    (argmin of c_*, first on ties), neighbour-density bin of the neighbour count; combined
    with ``p.weights`` (each factor's place value, 0 if absent from the feature set).
    """
    row = np.ascontiguousarray(f).reshape((1, f.shape[0]))
    limits = (p.risk_threshold, p.victim_dir_threshold, p.battery_bins)
    return _state_index(row, 0, n_neigh, limits, p.weights, p.cov_edges, p.vic_edges, p.dens_edges)


@njit(cache=True, error_model="numpy", inline="always")
def observe(st: State, p: KernelParams, t: int) -> None:
    """Fill every drone's features (Eq. 2) ``st.feats`` and Table 3 state ``st.state_index``
    from the current fields, after ``t`` steps (battery = max_steps - t).

    With ``p.observe == OBSERVE_NO_CONES`` the cone means (the victim and coverage direction
    columns) are not computed (left as they were): feature sets without the victim and
    coverage directions (``rl_only``, ``no_gradient``) do not need them for their state.
    Drone ``i`` reads map ``i`` in local comm; the density feature counts the drones within
    r_c of it (physical positions, ``st.ints[:, I_NEIGH]``).
    """
    fields = st.bufs[st.cur[0]]
    kinds = st.kinds
    pos = st.pos
    n = pos.shape[0]
    h = fields.shape[2]
    w = fields.shape[3]
    flat = fields.reshape(fields.size)
    tau_max = p.tau_max
    depth = p.cone_depth
    cones = p.observe == OBSERVE_ALL
    b_norm = (p.max_steps - t) / p.max_steps
    f = st.feats  # rows indexed in place: a row view per drone costs more than its use here
    limits = (p.risk_threshold, p.victim_dir_threshold, p.battery_bins)
    weights, cov_edges, vic_edges, dens_edges = p.weights, p.cov_edges, p.vic_edges, p.dens_edges
    for i in range(n):
        m = i if p.local else 0
        r = pos[i, 0]
        c = pos[i, 1]
        cell = (m * N_LAYERS * h + r) * w + c  # flat index in layer 0 of the drone's map
        for k in range(N_LAYERS):
            f[i, F_TAU + k] = _clip(flat[np.uint64(cell + k * h * w)], tau_max)
        f[i, F_BATTERY] = b_norm
        if cones:
            layer0 = cell - r * w - c  # flat index of the map's layer 0, cell (0, 0)
            if depth <= r < h - depth and depth <= c < w - depth:
                _interior_cones(flat, cell + h * w, cell, w, depth, f, i)
            else:
                _edge_cones(flat, layer0 + h * w, layer0, (r, c), (h, w), depth, tau_max, f, i)
            for d in range(4):
                f[i, F_VICTIM_DIR + d] = _clip(f[i, F_VICTIM_DIR + d], tau_max)
                f[i, F_COVER_DIR + d] = _clip(f[i, F_COVER_DIR + d], tau_max)
        n_neigh = st.ints[i, I_NEIGH]
        f[i, F_DENSITY] = n_neigh / (n - 1) if n > 1 else 0.0
        for d in range(4):
            f[i, F_BLOCKED + d] = 1.0 if blocked(kinds, r, c, d) else 0.0
        st.state_index[i] = _state_index(
            f, i, n_neigh, limits, weights, cov_edges, vic_edges, dens_edges
        )
