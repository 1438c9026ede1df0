"""One transition of the world, compiled (SPEC §2–§7 in the order of §11).

All functions take and fill plain arrays. Per-drone integer results of a step live in one
``ints (N, N_INTS) int64`` array with the ``I_*`` columns below.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from stigmarl.sim.features import observe
from stigmarl.sim.fields import diffuse, merge_max
from stigmarl.sim.maps import HAZARD, OBSTACLE
from stigmarl.sim.params import (
    FP_COMM_RADIUS,
    FP_DEP_COV,
    FP_DEP_RISK,
    FP_DEP_VIC,
    FP_DROPOUT,
    FP_E_HOVER,
    FP_E_MOVE,
    FP_W_CELLS,
    FP_W_COLL,
    FP_W_ENERGY,
    FP_W_HAZ,
    FP_W_NEIGH,
    FP_W_VICTIM,
    IP_LIVE_LAYERS,
    IP_LOCAL,
    IP_OBSERVE,
    IP_RS,
    OBSERVE_NONE,
)

__all__ = ["I_COLLIDED", "I_ENTERED", "I_NEW_CELLS", "I_NEW_VICTIMS", "I_NEIGH", "I_LINKS",
           "N_INTS", "move", "post_move", "transition"]  # fmt: skip

I_COLLIDED, I_ENTERED, I_NEW_CELLS, I_NEW_VICTIMS, I_NEIGH, I_LINKS = 0, 1, 2, 3, 4, 5
N_INTS = 6
C_COVERED, C_DETECTED = 0, 1  # columns of the ``counters`` array

_MOVE_DR = np.array([-1, 1, 0, 0, 0], dtype=np.int64)
_MOVE_DC = np.array([0, 0, -1, 1, 0], dtype=np.int64)
HOVER = 4


@njit(cache=True, inline="always")
def move(kinds: np.ndarray, pos: np.ndarray, actions: np.ndarray, ints: np.ndarray) -> None:
    """Simultaneous moves (§2) and collisions (§11 steps 1–2), updating ``pos`` in place.

    A move off the grid or into an obstacle fails (the drone stays, a collision); a drone that
    shares its cell after the move also collides; moving onto a hazard cell is an entry.
    """
    h, w = kinds.shape
    n = pos.shape[0]
    for i in range(n):
        if actions[i] < 0 or actions[i] > HOVER:
            raise ValueError("actions: every action must be in 0..4 (N, S, W, E, HOVER)")
    for i in range(n):
        a = actions[i]
        ints[i, I_COLLIDED] = 0
        ints[i, I_ENTERED] = 0
        if a == HOVER:
            continue
        r = pos[i, 0] + _MOVE_DR[a]
        c = pos[i, 1] + _MOVE_DC[a]
        if r < 0 or r >= h or c < 0 or c >= w or kinds[r, c] == OBSTACLE:
            ints[i, I_COLLIDED] = 1
        else:
            pos[i, 0] = r
            pos[i, 1] = c
            if kinds[r, c] == HAZARD:
                ints[i, I_ENTERED] = 1
    for i in range(n):
        for j in range(n):
            if j != i and pos[i, 0] == pos[j, 0] and pos[i, 1] == pos[j, 1]:
                ints[i, I_COLLIDED] = 1
                break


@njit(cache=True, inline="always")
def _sense(kinds, victim_at, pos, t, cover_step, detect_step, counters, delta, dst, direct, fp,
           rs, local, ints):  # fmt: skip
    """Sense, credit and mark in one pass over the drones' windows (§3, §11 step 3).

    ``cover_step`` / ``detect_step`` hold the step at which a cell / victim was first seen
    (-1: not yet). A drone is credited with a cell or victim that was unseen at the start of
    the step: unseen now, or first seen by an earlier drone in this same step (``== t``).
    Its coverage, victim and risk deposits are collected into ``delta``, or, for a drone
    with ``direct[i]`` (no other drone deposits on its window's cells this step), added
    straight into the updated fields ``dst``: that cell's deposit total is then this one
    deposit, so ``dst + deposit`` is bit-identical to adding the collected total.
    """
    h, w = kinds.shape
    dep_cov = fp[FP_DEP_COV]
    dep_vic = fp[FP_DEP_VIC]
    dep_risk = fp[FP_DEP_RISK]
    for i in range(pos.shape[0]):
        m = np.uint64(i if local else 0)
        r = pos[i, 0]
        c = pos[i, 1]
        n_cells = 0
        n_vic = 0
        tgt = dst if direct[i] else delta
        for row in range(max(0, r - rs), min(h, r + rs + 1)):
            rr = np.uint64(row)  # (uint64 indices: no negative-index wrap-around)
            for col in range(max(0, c - rs), min(w, c + rs + 1)):
                cc = np.uint64(col)
                kind = kinds[rr, cc]
                tgt[m, 0, rr, cc] += dep_cov
                if kind != OBSTACLE:
                    seen = cover_step[rr, cc]
                    if seen < 0:
                        cover_step[rr, cc] = t
                        counters[C_COVERED] += 1
                        n_cells += 1
                    elif seen == t:
                        n_cells += 1
                v = victim_at[rr, cc]
                if v >= 0:
                    found = detect_step[v]
                    if found < 0 or found == t:
                        if found < 0:
                            detect_step[v] = t
                            counters[C_DETECTED] += 1
                        n_vic += 1
                        tgt[m, 1, rr, cc] += dep_vic
                if kind == HAZARD:
                    tgt[m, 2, rr, cc] += dep_risk
        ints[i, I_NEW_CELLS] = n_cells
        ints[i, I_NEW_VICTIMS] = n_vic


@njit(cache=True, inline="always")
def _links(pos, link_u, fp, local, links, ints):
    """Neighbours within r_c (physical) and links up (local: one draw per pair, §6)."""
    n = pos.shape[0]
    radius = fp[FP_COMM_RADIUS]
    up_prob = 1.0 - fp[FP_DROPOUT]
    for i in range(n):
        ints[i, I_NEIGH] = 0
        ints[i, I_LINKS] = 0
        links[i, i] = False
    p = 0
    for i in range(n):
        for j in range(i + 1, n):
            dr = pos[i, 0] - pos[j, 0]
            dc = pos[i, 1] - pos[j, 1]
            within = math.sqrt(dr * dr + dc * dc) <= radius
            up = within and (not local or link_u[p] < up_prob)
            p += 1
            links[i, j] = up
            links[j, i] = up
            if within:
                ints[i, I_NEIGH] += 1
                ints[j, I_NEIGH] += 1
            if up:
                ints[i, I_LINKS] += 1
                ints[j, I_LINKS] += 1


@njit(cache=True, inline="always")
def _apply_deposits(kinds, victim_at, pos, delta, dst, direct, rs, local):
    """Add the collected deposits into the updated fields and clear them from ``delta``.

    Only cells a drone touched can hold a deposit; each is added once (a second visit finds
    zero) so a cell's deposits are summed first, then added: ``(Eq. 1 part) + delta``.
    """
    h, w = kinds.shape
    for i in range(pos.shape[0]):
        if direct[i]:
            continue  # its deposits are in dst already
        m = np.uint64(i if local else 0)
        r = pos[i, 0]
        c = pos[i, 1]
        for row in range(max(0, r - rs), min(h, r + rs + 1)):
            rr = np.uint64(row)  # (uint64 indices: no negative-index wrap-around)
            for col in range(max(0, c - rs), min(w, c + rs + 1)):
                cc = np.uint64(col)
                dst[m, 0, rr, cc] += delta[m, 0, rr, cc]
                delta[m, 0, rr, cc] = 0.0
                if victim_at[rr, cc] >= 0:
                    dst[m, 1, rr, cc] += delta[m, 1, rr, cc]
                    delta[m, 1, rr, cc] = 0.0
                if kinds[rr, cc] == HAZARD:
                    dst[m, 2, rr, cc] += delta[m, 2, rr, cc]
                    delta[m, 2, rr, cc] = 0.0
        dst[m, 3, r, c] += delta[m, 3, r, c]
        delta[m, 3, r, c] = 0.0


@njit(cache=True, inline="always")
def _lone_windows(pos, rs, local):
    """``(N,) bool``: no other drone deposits on any cell of drone ``i``'s window this step
    (local comm: always, each drone writes only its own map; global comm: when no other
    drone's window overlaps it, since every deposit lands inside its drone's window)."""
    n = pos.shape[0]
    out = np.ones(n, dtype=np.bool_)
    if not local:
        span = 2 * rs
        for i in range(n):
            for j in range(i + 1, n):
                if abs(pos[i, 0] - pos[j, 0]) <= span and abs(pos[i, 1] - pos[j, 1]) <= span:
                    out[i] = False
                    out[j] = False
    return out


@njit(cache=True, inline="always")
def post_move(kinds, victim_at, pos, t, cover_step, detect_step, counters, fields, scratch, delta,
              link_u, links, ints, feats, state, fp, ip, keep, diff, cov_edges, vic_edges,
              dens_edges, weights) -> bool:  # fmt: skip
    """§11 steps 3–5 and 7–9 at the current positions (reset runs exactly this).

    ``ip[IP_LIVE_LAYERS] == 3`` skips the comm layer (its deposits, update and merge) and
    ``ip[IP_OBSERVE]`` limits the observations: the whole-episode path computes only what the
    running method reads (no decision and no metric reads the comm layer; rule-based methods
    read no observation); the env computes everything.

    The new fields are left in ``scratch`` (``fields`` then holds scratch data): the caller
    swaps the two. Returns True (kept as a flag so callers need not assume it).
    """
    n = pos.shape[0]
    rs = ip[IP_RS]
    local = ip[IP_LOCAL] == 1
    live = ip[IP_LIVE_LAYERS]
    # Eq. (1) first (it reads only the old fields), then the deposits: straight into the new
    # fields for a drone that alone deposits on its window's cells (always in local comm:
    # each drone writes its own map), through ``delta`` for overlapping windows.
    diffuse(fields, scratch, keep, diff, live)
    direct = _lone_windows(pos, rs, local)
    _sense(kinds, victim_at, pos, t, cover_step, detect_step, counters, delta, scratch, direct,
           fp, rs, local, ints)  # fmt: skip
    _links(pos, link_u, fp, local, links, ints)
    if live > 3:
        for i in range(n):
            m = i if local else 0
            share = ints[i, I_LINKS] / (n - 1) if n > 1 else 0.0
            tgt = scratch if direct[i] else delta
            tgt[m, 3, pos[i, 0], pos[i, 1]] += share
    _apply_deposits(kinds, victim_at, pos, delta, scratch, direct, rs, local)
    if local:
        merge_max(scratch, fields, links, live)
    if ip[IP_OBSERVE] != OBSERVE_NONE:
        observe(scratch, kinds, pos, t, ints[:, I_NEIGH], fp, ip, cov_edges, vic_edges,
                dens_edges, weights, feats, state)  # fmt: skip
    return True


@njit(cache=True, inline="always")
def _rewards(actions, ints, fp, rs, terms, rewards):
    """Eq. (3) per drone: the six weighted terms and their sum."""
    for i in range(actions.shape[0]):
        energy = fp[FP_E_HOVER] if actions[i] == HOVER else fp[FP_E_MOVE]
        terms[i, 0] = fp[FP_W_VICTIM] * ints[i, I_NEW_VICTIMS]
        terms[i, 1] = fp[FP_W_CELLS] * ints[i, I_NEW_CELLS] / (2 * rs + 1)
        terms[i, 2] = fp[FP_W_NEIGH] * (1.0 if ints[i, I_NEIGH] > 0 else 0.0)
        terms[i, 3] = -(fp[FP_W_ENERGY] * energy)
        terms[i, 4] = -(fp[FP_W_COLL] * ints[i, I_COLLIDED])
        terms[i, 5] = -(fp[FP_W_HAZ] * ints[i, I_ENTERED])
        total = terms[i, 0] + terms[i, 1] + terms[i, 2]
        rewards[i] = total + terms[i, 3] + terms[i, 4] + terms[i, 5]


@njit(cache=True, inline="always")
def transition(kinds, victim_at, pos, actions, t, cover_step, detect_step, counters, fields,
               scratch, delta, link_u, links, ints, terms, rewards, feats, state, fp, ip, keep,
               diff, cov_edges, vic_edges, dens_edges, weights) -> bool:  # fmt: skip
    """One full step (§11) from the state after ``t - 1`` steps to the state after ``t``.

    Updates ``pos``, ``cover_step``, ``detect_step``, ``counters`` and the fields in place;
    fills ``ints``, ``terms``, ``rewards``, ``feats`` and ``state``. Returns like
    :func:`post_move`.
    """
    move(kinds, pos, actions, ints)
    swapped = post_move(kinds, victim_at, pos, t, cover_step, detect_step, counters, fields,
                        scratch, delta, link_u, links, ints, feats, state, fp, ip, keep, diff,
                        cov_edges, vic_edges, dens_edges, weights)  # fmt: skip
    _rewards(actions, ints, fp, ip[IP_RS], terms, rewards)
    return swapped
