"""Observation kernels: the 18 features of Eq. (2) and the Table 3 state index (SPEC §5)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from stigmarl.sim.maps import OBSTACLE
from stigmarl.sim.params import (
    FP_RISK_THR,
    FP_TAU_MAX,
    FP_VDIR_THR,
    IP_BATT_BINS,
    IP_CONE,
    IP_LOCAL,
    IP_MAX_STEPS,
    IP_OBSERVE,
    OBSERVE_ALL,
)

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
def cone_means(fields: np.ndarray, m: int, r: int, c: int, d: int, depth: int,
               tau_max: float) -> tuple[float, float]:  # fmt: skip
    """Victim and coverage means over the depth-``depth`` cone from ``(r, c)`` towards ``d``.

    The plain form of the cones (one direction at a time); :func:`observe` computes the same
    sums, in the same order, with the faster ``_interior_cones`` / ``_edge_cones`` (tested
    equal in ``tests/test_fast_paths.py``).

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
    ``f[i, 5:13]``.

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
    f[i, 5] = vn / count
    f[i, 6] = vs / count
    f[i, 7] = vw / count
    f[i, 8] = ve / count
    f[i, 9] = cn / count
    f[i, 10] = cs / count
    f[i, 11] = cw / count
    f[i, 12] = ce / count


@njit(cache=True, inline="always")
def _edge_cones(flat, vic, cov, r, c, h, w, depth, tau_max, f, i):
    """The eight cone means of a drone near an edge, into ``f[i, 5:13]``: :func:`cone_means`
    for each direction in turn (same cells, same order, same results), on flat uint64
    indices."""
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
            f[i, 5 + d] = 0.0
            f[i, 9 + d] = tau_max
        else:
            f[i, 5 + d] = sv / count
            f[i, 9 + d] = sc / count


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
def _state_index(f, i, n_neigh, risk_thr, vdir_thr, bins, cov_edges, vic_edges, dens_edges, wt):
    tc = _bin(f[i, 0], cov_edges)
    tv = _bin(f[i, 1], vic_edges)
    risk = 1 if f[i, 2] > risk_thr else 0
    battery = min(bins - 1, int(math.floor(bins * f[i, 4])))
    obstacles = int(f[i, 14]) + 2 * int(f[i, 15]) + 4 * int(f[i, 16]) + 8 * int(f[i, 17])
    # argmax / argmin, first on ties, written as selects (no data-dependent branches)
    best = 0
    top = f[i, 5]
    for d in range(1, 4):
        v = f[i, 5 + d]
        more = v > top
        best = d if more else best
        top = v if more else top
    victim_dir = best if top > vdir_thr else 4
    coverage_dir = 0
    low = f[i, 9]
    for d in range(1, 4):
        v = f[i, 9 + d]
        less = v < low
        coverage_dir = d if less else coverage_dir
        low = v if less else low
    density = 0
    for e in dens_edges:
        density += 1 if n_neigh >= e else 0
    return (tc * wt[0] + tv * wt[1] + risk * wt[2] + battery * wt[3] + obstacles * wt[4]
            + victim_dir * wt[5] + coverage_dir * wt[6] + density * wt[7])  # fmt: skip


@njit(cache=True)
def discretise(
    f: np.ndarray,
    n_neigh: int,
    fp: np.ndarray,
    ip: np.ndarray,
    cov_edges: np.ndarray,
    vic_edges: np.ndarray,
    dens_edges: np.ndarray,
    weights: np.ndarray,
) -> int:
    """Table 3 state index of one drone's 18-feature vector ``f`` (float64).

    Factors: tau_c bin, tau_v bin, risk flag, battery bin, obstacle bits, victim direction
    (argmax of v_*, first on ties; NONE = 4 unless above the threshold), coverage direction
    (argmin of c_*, first on ties), neighbour-density bin of the neighbour count; combined
    with ``weights`` (``Params.weights``: each factor's place value, 0 if absent).
    """
    return _state_index(np.ascontiguousarray(f).reshape((1, f.shape[0])), 0, n_neigh,
                        fp[FP_RISK_THR],
                        fp[FP_VDIR_THR], ip[IP_BATT_BINS], cov_edges, vic_edges, dens_edges,
                        weights)  # fmt: skip


@njit(cache=True, error_model="numpy", inline="always")
def observe(
    fields: np.ndarray,
    kinds: np.ndarray,
    pos: np.ndarray,
    t: int,
    n_neigh: np.ndarray,
    fp: np.ndarray,
    ip: np.ndarray,
    cov_edges: np.ndarray,
    vic_edges: np.ndarray,
    dens_edges: np.ndarray,
    weights: np.ndarray,
    feats: np.ndarray,
    state: np.ndarray,
) -> None:
    """Fill every drone's 18 features (Eq. 2) and Table 3 state index.

    With ``ip[IP_OBSERVE] == OBSERVE_NO_CONES`` the cone means (features 5–12) are not
    computed (left as they were): feature sets without the victim and coverage directions
    (``rl_only``, ``no_gradient``) do not need them for their state.

    Args:
        fields: ``(M, 4, H, W)`` current maps; drone ``i`` reads map ``i`` in local comm.
        kinds: ``(H, W)`` cell kinds.
        pos: ``(N, 2)`` positions.
        t: steps done (battery = max_steps - t).
        n_neigh: ``(N,)`` drones within r_c of each drone (physical positions).
        weights: ``(8,)`` factor place values (``Params.weights``).
        feats: ``(N, 18) float64`` output.
        state: ``(N,) int64`` output.
    """
    n = pos.shape[0]
    n_layers = fields.shape[1]
    h = fields.shape[2]
    w = fields.shape[3]
    flat = fields.reshape(fields.size)
    tau_max = fp[FP_TAU_MAX]
    risk_thr = fp[FP_RISK_THR]
    vdir_thr = fp[FP_VDIR_THR]
    bins = ip[IP_BATT_BINS]
    depth = ip[IP_CONE]
    max_steps = ip[IP_MAX_STEPS]
    local = ip[IP_LOCAL] == 1
    cones = ip[IP_OBSERVE] == OBSERVE_ALL
    b_norm = (max_steps - t) / max_steps
    f = feats  # rows indexed in place: a row view per drone costs more than its use here
    for i in range(n):
        m = i if local else 0
        r = pos[i, 0]
        c = pos[i, 1]
        cell = (m * n_layers * h + r) * w + c  # flat index in layer 0 of the drone's map
        for k in range(4):
            f[i, k] = _clip(flat[np.uint64(cell + k * h * w)], tau_max)
        f[i, 4] = b_norm
        if cones:
            layer0 = cell - r * w - c  # flat index of the map's layer 0, cell (0, 0)
            if depth <= r < h - depth and depth <= c < w - depth:
                _interior_cones(flat, cell + h * w, cell, w, depth, f, i)
            else:
                _edge_cones(flat, layer0 + h * w, layer0, r, c, h, w, depth, tau_max, f, i)
            for q in range(5, 13):
                f[i, q] = _clip(f[i, q], tau_max)
        f[i, 13] = n_neigh[i] / (n - 1) if n > 1 else 0.0
        for d in range(4):
            f[i, 14 + d] = 1.0 if blocked(kinds, r, c, d) else 0.0
        state[i] = _state_index(f, i, n_neigh[i], risk_thr, vdir_thr, bins, cov_edges,
                                vic_edges, dens_edges, weights)  # fmt: skip
