"""One transition of the world, compiled (SPEC §2–§7 in the order of §11).

Kernels read the episode :class:`~stigmarl.sim.state.State` and the named
:class:`~stigmarl.sim.params.KernelParams`, and update the state's arrays in place. Per-drone
integer results of a step live in ``State.ints (N, N_INTS)`` with the ``I_*`` columns.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from stigmarl.sim.features import observe
from stigmarl.sim.fields import diffuse, diffuse_shared, merge_max
from stigmarl.sim.maps import HAZARD, OBSTACLE
from stigmarl.sim.params import (
    COMM,
    COVERAGE,
    OBSERVE_NONE,
    R_CELLS,
    R_COLLISION,
    R_ENERGY,
    R_HAZARD,
    R_NEIGHBOUR,
    R_VICTIM,
    RISK,
    VICTIM,
    KernelParams,
)
from stigmarl.sim.pcg64 import next_double
from stigmarl.sim.state import (
    C_COVERED,
    C_DETECTED,
    I_COLLIDED,
    I_ENTERED,
    I_LINKS,
    I_NEIGH,
    I_NEW_CELLS,
    I_NEW_VICTIMS,
    N_INTS,
    State,
)

__all__ = [
    "I_COLLIDED",
    "I_ENTERED",
    "I_NEW_CELLS",
    "I_NEW_VICTIMS",
    "I_NEIGH",
    "I_LINKS",
    "N_INTS",
    "draw_links",
    "move",
    "post_move",
    "transition",
]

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
def _sense(st: State, p: KernelParams, t: int, dst: np.ndarray, direct: np.ndarray) -> None:
    """Sense, credit and mark in one pass over the drones' windows (§3, §11 step 3).

    ``cover_step`` / ``detect_step`` hold the step at which a cell / victim was first seen
    (-1: not yet). A drone is credited with a cell or victim that was unseen at the start of
    the step: unseen now, or first seen by an earlier drone in this same step (``== t``).
    Its coverage, victim and risk deposits are collected into ``st.delta``, or, for a drone
    with ``direct[i]`` (no other drone deposits on its window's cells this step), added
    straight into the updated fields ``dst``: that cell's deposit total is then this one
    deposit, so ``dst + deposit`` is bit-identical to adding the collected total.
    """
    kinds = st.kinds
    victim_at = st.victim_at
    pos = st.pos
    cover_step = st.cover_step
    detect_step = st.detect_step
    counters = st.counters
    ints = st.ints
    h, w = kinds.shape
    rs = p.sensing_radius
    dep_cov = p.deposit_coverage
    dep_vic = p.deposit_victim
    dep_risk = p.deposit_risk
    for i in range(pos.shape[0]):
        m = np.uint64(i if p.local else 0)
        r = pos[i, 0]
        c = pos[i, 1]
        n_cells = 0
        n_vic = 0
        tgt = dst if direct[i] else st.delta
        for row in range(max(0, r - rs), min(h, r + rs + 1)):
            rr = np.uint64(row)  # (uint64 indices: no negative-index wrap-around)
            for col in range(max(0, c - rs), min(w, c + rs + 1)):
                cc = np.uint64(col)
                kind = kinds[rr, cc]
                tgt[m, COVERAGE, rr, cc] += dep_cov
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
                        tgt[m, VICTIM, rr, cc] += dep_vic
                if kind == HAZARD:
                    tgt[m, RISK, rr, cc] += dep_risk
        ints[i, I_NEW_CELLS] = n_cells
        ints[i, I_NEW_VICTIMS] = n_vic


@njit(cache=True, inline="always")
def draw_links(st: State, p: KernelParams) -> None:
    """Local comm: one ``U[0, 1)`` draw per drone pair ``(i, j)``, ``i < j``, in pair order,
    from ``st.comm_rng``, every step (at reset too) whether or not the pair is in range, so
    the comm stream's use does not depend on the positions (§6, §11). Global comm: none."""
    if p.local:
        for q in range(st.link_u.shape[0]):
            st.link_u[q] = next_double(st.comm_rng)


@njit(cache=True, inline="always")
def _links(st: State, p: KernelParams) -> None:
    """Neighbours within r_c (physical) and links up (local: from this step's draws, §6)."""
    pos = st.pos
    links = st.links
    ints = st.ints
    link_u = st.link_u
    n = pos.shape[0]
    for i in range(n):
        ints[i, I_NEIGH] = 0
        ints[i, I_LINKS] = 0
        links[i, i] = False
    q = 0
    for i in range(n):
        for j in range(i + 1, n):
            dr = pos[i, 0] - pos[j, 0]
            dc = pos[i, 1] - pos[j, 1]
            within = math.sqrt(dr * dr + dc * dc) <= p.comm_radius
            up = within and (not p.local or link_u[q] < p.link_up)
            q += 1
            links[i, j] = up
            links[j, i] = up
            if within:
                ints[i, I_NEIGH] += 1
                ints[j, I_NEIGH] += 1
            if up:
                ints[i, I_LINKS] += 1
                ints[j, I_LINKS] += 1


@njit(cache=True, inline="always")
def _apply_deposits(st: State, p: KernelParams, dst: np.ndarray, direct: np.ndarray) -> None:
    """Add the collected deposits into the updated fields and clear them from ``st.delta``.

    Only cells a drone touched can hold a deposit; each is added once (a second visit finds
    zero) so a cell's deposits are summed first, then added: ``(Eq. 1 part) + delta``.
    """
    kinds = st.kinds
    victim_at = st.victim_at
    pos = st.pos
    delta = st.delta
    rs = p.sensing_radius
    h, w = kinds.shape
    for i in range(pos.shape[0]):
        if direct[i]:
            continue  # its deposits are in dst already
        m = np.uint64(i if p.local else 0)
        r = pos[i, 0]
        c = pos[i, 1]
        for row in range(max(0, r - rs), min(h, r + rs + 1)):
            rr = np.uint64(row)  # (uint64 indices: no negative-index wrap-around)
            for col in range(max(0, c - rs), min(w, c + rs + 1)):
                cc = np.uint64(col)
                dst[m, COVERAGE, rr, cc] += delta[m, COVERAGE, rr, cc]
                delta[m, COVERAGE, rr, cc] = 0.0
                if victim_at[rr, cc] >= 0:
                    dst[m, VICTIM, rr, cc] += delta[m, VICTIM, rr, cc]
                    delta[m, VICTIM, rr, cc] = 0.0
                if kinds[rr, cc] == HAZARD:
                    dst[m, RISK, rr, cc] += delta[m, RISK, rr, cc]
                    delta[m, RISK, rr, cc] = 0.0
        dst[m, COMM, r, c] += delta[m, COMM, r, c]
        delta[m, COMM, r, c] = 0.0


@njit(cache=True, inline="always")
def _mark_lone_windows(pos: np.ndarray, rs: int, local: bool, out: np.ndarray) -> None:
    """``out (N,) bool``: no other drone deposits on any cell of drone ``i``'s window this
    step (local comm: always, each drone writes only its own map; global comm: when no other
    drone's window overlaps it, since every deposit lands inside its drone's window)."""
    n = pos.shape[0]
    for i in range(n):
        out[i] = True
    if not local:
        span = 2 * rs
        for i in range(n):
            for j in range(i + 1, n):
                if abs(pos[i, 0] - pos[j, 0]) <= span and abs(pos[i, 1] - pos[j, 1]) <= span:
                    out[i] = False
                    out[j] = False


@njit(cache=True)
def _lone_windows(pos: np.ndarray, rs: int, local: bool) -> np.ndarray:
    """:func:`_mark_lone_windows` into a new ``(N,) bool`` array."""
    out = np.empty(pos.shape[0], dtype=np.bool_)
    _mark_lone_windows(pos, rs, local, out)
    return out


@njit(cache=True, inline="always")
def post_move(st: State, p: KernelParams, t: int) -> None:
    """§11 steps 3–5 and 7–9 at the current positions (reset runs exactly this).

    ``p.live_layers == 3`` skips the comm layer (its deposits, update and merge) and
    ``p.observe`` limits the observations: the whole-episode path computes only what the
    running method reads (no decision and no metric reads the comm layer; rule-based methods
    read no observation); the env computes everything.

    The next fields are written into the spare buffer, which then becomes the current one
    (``st.cur`` flips; the old buffer is scratch space for the next step).
    """
    n = st.pos.shape[0]
    c = st.cur[0]
    fields = st.bufs[c]
    nxt = st.bufs[1 - c]
    live = p.live_layers
    # Eq. (1) first (it reads only the old fields), then the deposits: straight into the new
    # fields for a drone that alone deposits on its window's cells (always in local comm:
    # each drone writes its own map), through ``delta`` for overlapping windows.
    if p.local:
        # maps merged into one group at the last step are equal: each is updated once
        same = st.merge_ids[1]
        if t == 0:  # (a fresh state: no merge yet)
            for i in range(n):
                same[i] = -1
        diffuse_shared(fields, nxt, p.keep, p.diffusion, live, same)
    else:
        diffuse(fields, nxt, p.keep, p.diffusion, live)
    direct = st.lone
    _mark_lone_windows(st.pos, p.sensing_radius, p.local, direct)
    _sense(st, p, t, nxt, direct)
    _links(st, p)
    if live > COMM:
        for i in range(n):
            m = i if p.local else 0
            share = st.ints[i, I_LINKS] / (n - 1) if n > 1 else 0.0
            tgt = nxt if direct[i] else st.delta
            tgt[m, COMM, st.pos[i, 0], st.pos[i, 1]] += share
    _apply_deposits(st, p, nxt, direct)
    if p.local:
        merge_max(nxt, fields, st.links, live, st.merge_work, st.merge_ids)
    st.cur[0] = 1 - c
    if p.observe != OBSERVE_NONE:
        observe(st, p, t)


@njit(cache=True, inline="always")
def _rewards(st: State, p: KernelParams, actions: np.ndarray) -> None:
    """Eq. (3) per drone: the weighted terms (REWARD_TERMS) and their sum, in that order."""
    ints = st.ints
    terms = st.terms
    rs = p.sensing_radius
    for i in range(actions.shape[0]):
        energy = p.energy_hover if actions[i] == HOVER else p.energy_move
        terms[i, R_VICTIM] = p.reward_victim * ints[i, I_NEW_VICTIMS]
        terms[i, R_CELLS] = p.reward_new_cells * ints[i, I_NEW_CELLS] / (2 * rs + 1)
        terms[i, R_NEIGHBOUR] = p.reward_neighbour * (1.0 if ints[i, I_NEIGH] > 0 else 0.0)
        terms[i, R_ENERGY] = -(p.reward_energy * energy)
        terms[i, R_COLLISION] = -(p.reward_collision * ints[i, I_COLLIDED])
        terms[i, R_HAZARD] = -(p.reward_hazard * ints[i, I_ENTERED])
        total = terms[i, 0]
        for k in range(1, terms.shape[1]):  # summed in REWARD_TERMS order
            total += terms[i, k]
        st.rewards[i] = total


@njit(cache=True, inline="always")
def transition(st: State, p: KernelParams, actions: np.ndarray, t: int) -> None:
    """One full step (§11) from the state after ``t - 1`` steps to the state after ``t``.

    Draws this step's links (local comm), moves, then runs :func:`post_move` and the
    rewards: updates ``st`` in place.
    """
    draw_links(st, p)
    move(st.kinds, st.pos, actions, st.ints)
    post_move(st, p, t)
    _rewards(st, p, actions)
