"""Compiled per-step decision rules of every method of SPEC §8.

The ``*_decide`` and ``*_after`` kernels at the end are each method's pair in the fixed
signatures of :mod:`stigmarl.policies.memory`, as the registry (:mod:`stigmarl.methods`) names
them; they call the array-level rules above. Each rule fills ``actions (N,) int64`` for all
drones and draws from the stream it is given, in a fixed order, so the compiled episode loop
and the Python policy objects (:mod:`stigmarl.policies`) give the same actions for the same
streams. A stream is the
``(4,) uint64`` PCG64 state of a generator (:func:`stigmarl.sim.pcg64.read_state`; a draw is
``Generator.random()``, bit for bit):

- ``random``: one draw per drone, ``floor(5 u)`` (``floor(4 u)``, a move, when
  ``random_hover`` is false).
- ``frontier``: one draw per drone (the tie-break among equally near targets).
- ``stigmergy``: four draws per drone (the noise of N, S, W, E, valid or not).
- Q-table, greedy: one draw per drone (the tie-break among equal values).
- Q-table, epsilon-greedy: one exploration draw per drone and, when it explores, a second one
  for the action; otherwise the greedy tie-break draw from the policy stream. Training draws
  the exploration from its ``exploration`` stream; an evaluation with ``eval_epsilon > 0``
  from ``stream(eval_seed, "eval_exploration", run_seed, map_index)`` (greedy evaluation,
  ``eval_epsilon = 0``, makes no exploration draw).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from stigmarl.policies.memory import decision_kernel, hook_kernel
from stigmarl.sim.maps import OBSTACLE
from stigmarl.sim.params import KNOW_OWN_SENSED, KNOW_OWN_VISITED, KNOW_SHARED
from stigmarl.sim.pcg64 import next_double
from stigmarl.sim.state import current_fields

__all__ = [
    "STIGMERGY_WEIGHTS",
    "frontier_after",
    "frontier_decide",
    "no_after",
    "q_after",
    "q_decide",
    "random_decide",
    "stigmergy_decide",
    "epsilon_greedy_actions",
    "add_windows",
    "frontier_actions",
    "greedy_actions",
    "label_components",
    "q_update",
    "random_actions",
    "stigmergy_actions",
    "update_known",
]

HOVER = 4
_DR = (-1, 1, 0, 0)
_DC = (0, 0, -1, 1)

STIGMERGY_WEIGHTS = (3.0, -2.0, -1.5, -2.0, 0.05)
"""SPEC §8 stigmergy score: weights of tau_v, tau_c, tau_r, crowd, and the noise half-width."""


@njit(cache=True)
def random_actions(n: int, rng: np.ndarray, actions: np.ndarray, k: int = 5) -> None:
    """Uniform actions: ``floor(k u)`` with one ``u ~ U[0, 1)`` per drone, among the first
    ``k`` actions (5: with HOVER; 4: the moves N, S, W, E)."""
    for i in range(n):
        actions[i] = min(int(next_double(rng) * k), k - 1)


@njit(cache=True, inline="always")
def _pick(u: float, k: int) -> int:
    """Index ``floor(u k)`` of one of ``k`` tied options."""
    return min(int(u * k), k - 1)


@njit(cache=True, inline="always")
def _direction(src: int, dst: int, w: int) -> int:
    """Action moving from flat cell ``src`` to the adjacent flat cell ``dst``."""
    dr = dst // w - src // w
    if dr == -1:
        return 0
    if dr == 1:
        return 1
    return 2 if dst % w < src % w else 3


@njit(cache=True)
def label_components(kinds: np.ndarray) -> np.ndarray:
    """``(H, W) int64`` connected-component label of every non-obstacle cell (4-neighbour),
    ``-1`` on obstacles. The map is static, so two cells are mutually reachable iff their
    labels are equal."""
    h, w = kinds.shape
    labels = np.full((h, w), -1, dtype=np.int64)
    queue = np.empty(h * w, dtype=np.int64)
    n_labels = 0
    for r0 in range(h):
        for c0 in range(w):
            if kinds[r0, c0] == OBSTACLE or labels[r0, c0] >= 0:
                continue
            labels[r0, c0] = n_labels
            queue[0] = r0 * w + c0
            head = 0
            tail = 1
            while head < tail:
                cell = queue[head]
                head += 1
                r = cell // w
                c = cell - r * w
                for k in range(4):
                    rr = r + _DR[k]
                    cc = c + _DC[k]
                    if (
                        0 <= rr < h
                        and 0 <= cc < w
                        and labels[rr, cc] < 0
                        and kinds[rr, cc] != OBSTACLE
                    ):
                        labels[rr, cc] = n_labels
                        queue[tail] = rr * w + cc
                        tail += 1
            n_labels += 1
    return labels


@njit(cache=True)
def _first_step(
    kinds: np.ndarray, start: int, target: int, scratch: np.ndarray, marks: np.ndarray
) -> int:
    """First move of the breadth-first (N, S, W, E order) shortest path start -> target."""
    h, w = kinds.shape
    queue = scratch[0]
    seen = scratch[1]
    parent = scratch[2]
    marks[0] += 1
    mark = marks[0]
    queue[0] = start
    seen[start] = mark
    head = 0
    tail = 1
    while head < tail and seen[target] != mark:
        cell = queue[head]
        head += 1
        r = cell // w
        c = cell - r * w
        for k in range(4):
            rr = r + _DR[k]
            cc = c + _DC[k]
            if 0 <= rr < h and 0 <= cc < w:
                nxt = rr * w + cc
                if seen[nxt] != mark and kinds[rr, cc] != OBSTACLE:
                    seen[nxt] = mark
                    parent[nxt] = cell
                    queue[tail] = nxt
                    tail += 1
    cell = target
    while parent[cell] != start:
        cell = parent[cell]
    return _direction(start, cell, w)


@njit(cache=True)
def frontier_actions(
    kinds: np.ndarray,
    labels: np.ndarray,
    known: np.ndarray,
    pos: np.ndarray,
    rng: np.ndarray,
    scratch: np.ndarray,
    marks: np.ndarray,
    actions: np.ndarray,
) -> None:
    """Frontier exploration (SPEC §8): one step towards the nearest uncovered reachable cell.

    For each drone, the target is the nearest cell by Manhattan distance among the cells it
    can reach (same component) and does not know as covered; ties are broken by one draw per
    drone: the ``floor(u k)``-th of the ``k`` candidates in row-major order. The drone takes
    the first step of the breadth-first shortest path to it (neighbours in N, S, W, E
    order), re-planned every step; it hovers when no uncovered reachable cell is left.

    Args:
        kinds: ``(H, W)`` cell kinds; ``labels``: ``(H, W)`` from :func:`label_components`.
        known: ``(M, H, W) bool`` covered cells as the drones know them: ``M = 1`` (global
            ground truth, shared) or one record per drone (``local`` comm).
        pos: ``(N, 2)`` positions.
        scratch: ``(3, H * W) int64`` work space (queue, visit marks, parents); its marks row
            starts at zero and is never reset: each search uses a new mark.
        marks: ``(1,) int64`` the last mark used (starts at 0).
        actions: ``(N,)`` output.
    """
    h, w = kinds.shape
    per_drone = known.shape[0] > 1
    # One shared record (global comm): count its unknown cells per component once, so a
    # drone whose component is all known hovers without scanning the grid (late in an
    # episode that scan is most of the cost). Per-drone records are scanned as they are.
    left = np.zeros(0 if per_drone else h * w, dtype=np.int64)
    if not per_drone:
        for r in range(h):
            for c in range(w):
                lab = labels[r, c]
                if lab >= 0 and not known[0, r, c]:
                    left[lab] += 1
    for i in range(pos.shape[0]):
        m = i if per_drone else 0
        r0 = pos[i, 0]
        c0 = pos[i, 1]
        comp = labels[r0, c0]
        u = next_double(rng)
        target = -1
        for d in range(1, h + w - 1 if per_drone or left[comp] > 0 else 1):
            k = 0
            for phase in range(2):  # count the ring's candidates, then pick one
                j = _pick(u, k) if phase == 1 else 0
                for dr in range(max(-d, -r0), min(d, h - 1 - r0) + 1):
                    rest = d - abs(dr)
                    rr = r0 + dr
                    for side in range(2 if rest > 0 else 1):  # cols ascending: c0 - rest first
                        cc = c0 - rest if side == 0 else c0 + rest
                        if cc < 0 or cc >= w or labels[rr, cc] != comp or known[m, rr, cc]:
                            continue
                        if phase == 0:
                            k += 1
                        else:
                            if j == 0:
                                target = rr * w + cc
                            j -= 1
                if k == 0:
                    break
            if k > 0:
                break
        if target < 0:
            actions[i] = HOVER
        else:
            actions[i] = _first_step(kinds, r0 * w + c0, target, scratch, marks)


@njit(cache=True)
def add_windows(known: np.ndarray, pos: np.ndarray, rs: int) -> None:
    """Mark each drone's sensing window (radius ``rs``) in its own record
    ``known (N, H, W) bool`` (``rs = 0``: the cell it stands on)."""
    n, h, w = known.shape
    for i in range(n):
        r = pos[i, 0]
        c = pos[i, 1]
        for rr in range(max(0, r - rs), min(h, r + rs + 1)):
            for cc in range(max(0, c - rs), min(w, c + rs + 1)):
                known[i, rr, cc] = True


@njit(cache=True)
def update_known(
    known: np.ndarray, pos: np.ndarray, rs: int, links: np.ndarray, previous: np.ndarray
) -> None:
    """Local-comm frontier records (SPEC §8): add each drone's window, then OR-merge one hop.

    ``known (N, H, W) bool``: drone ``i``'s record becomes its own record (with its current
    window) OR the records of the drones linked to it, all taken from before the merge
    (like the pheromone maps). ``previous`` is ``(N, H, W) bool`` work space.
    """
    n, h, w = known.shape
    add_windows(known, pos, rs)
    previous[:] = known
    flat_known = known.reshape(n, h * w)
    flat_prev = previous.reshape(n, h * w)
    for i in range(n):
        mine = flat_known[i]
        for j in range(n):
            if j != i and links[i, j]:
                theirs = flat_prev[j]
                for q in range(h * w):
                    mine[q] = mine[q] | theirs[q]


@njit(cache=True)
def stigmergy_actions(
    kinds: np.ndarray, fields: np.ndarray, pos: np.ndarray, rng: np.ndarray, actions: np.ndarray
) -> None:
    """Stigmergy-only rule (SPEC §8) on each drone's map.

    Score of each valid move (in grid, not an obstacle) on its target cell:
    ``3 tau_v - 2 tau_c - 1.5 tau_r - 2 crowd + U(-0.05, 0.05)``, ``crowd`` = other drones on
    that cell at the start of the step; the best move wins; HOVER if no move is valid.
    Four noise draws per drone (N, S, W, E), whether or not the move is valid.

    Args:
        fields: ``(M, 4, H, W)``; drone ``i`` reads map ``i`` when ``M > 1``.
    """
    h, w = kinds.shape
    n = pos.shape[0]
    per_drone = fields.shape[0] > 1
    wv, wc, wr, wcrowd, half = STIGMERGY_WEIGHTS
    for i in range(n):
        m = i if per_drone else 0
        best = HOVER
        best_score = 0.0
        for d in range(4):
            noise = -half + 2.0 * half * next_double(rng)
            rr = pos[i, 0] + _DR[d]
            cc = pos[i, 1] + _DC[d]
            if rr < 0 or rr >= h or cc < 0 or cc >= w or kinds[rr, cc] == OBSTACLE:
                continue
            crowd = 0
            for j in range(n):
                if j != i and pos[j, 0] == rr and pos[j, 1] == cc:
                    crowd += 1
            score = (
                wv * fields[m, 1, rr, cc]
                + wc * fields[m, 0, rr, cc]
                + wr * fields[m, 2, rr, cc]
                + wcrowd * crowd
                + noise
            )
            if best == HOVER or score > best_score:
                best = d
                best_score = score
        actions[i] = best


@njit(cache=True, inline="always")
def _greedy(q: np.ndarray, t: int, s: int, u: float) -> int:
    """Argmax of row ``q[t, s] (5,)`` with a uniform tie-break ``floor(u k)`` among the k best.

    (Indexed in place, no row view, with uint64 indices: this runs for every drone at every
    step of training and evaluation.)
    """
    tt = np.uint64(t)
    ss = np.uint64(s)
    top = q[tt, ss, 0]
    for a in range(1, 5):
        v = q[tt, ss, a]
        top = v if v > top else top
    k = 0
    for a in range(5):
        k += 1 if q[tt, ss, a] == top else 0
    j = _pick(u, k)
    for a in range(5):
        if q[tt, ss, a] == top:
            if j == 0:
                return a
            j -= 1
    return HOVER  # unreachable


@njit(cache=True)
def greedy_actions(q: np.ndarray, state: np.ndarray, rng: np.ndarray, actions: np.ndarray) -> None:
    """Greedy Q actions; ``q (T, S, 5)``, drone ``i`` uses table ``i`` (or 0 when shared)."""
    shared = q.shape[0] == 1
    for i in range(state.shape[0]):
        actions[i] = _greedy(q, 0 if shared else i, state[i], next_double(rng))


@njit(cache=True)
def epsilon_greedy_actions(
    q: np.ndarray,
    state: np.ndarray,
    epsilon: float,
    explore_rng: np.ndarray,
    policy_rng: np.ndarray,
    actions: np.ndarray,
) -> None:
    """Epsilon-greedy Q actions for training (see the module docstring for the draws)."""
    shared = q.shape[0] == 1
    for i in range(state.shape[0]):
        if next_double(explore_rng) < epsilon:
            actions[i] = min(int(next_double(explore_rng) * 5.0), HOVER)
        else:
            actions[i] = _greedy(q, 0 if shared else i, state[i], next_double(policy_rng))


@njit(cache=True)
def q_update(
    q: np.ndarray,
    touched: np.ndarray,
    prev_state: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    state: np.ndarray,
    working: np.ndarray,
    last: bool,
    learning_rate: float,
    discount: float,
) -> None:
    """One tabular Q-learning update per drone, in drone order (SPEC §8).

    ``target = r + discount * max_a Q(s', a)``, or ``r`` alone at the last step and for a
    drone that failed in this step (``working (N,) bool`` after the step: its episode ends
    there, as in the deep learners); ``Q(s, a) += learning_rate * (target - Q(s, a))``. A
    drone that had failed before the step (``prev_state`` -1) is not updated: it took no
    part. ``touched (T, S) bool`` marks the updated rows (checkpoints store only those).
    """
    shared = q.shape[0] == 1
    for i in range(state.shape[0]):
        if prev_state[i] < 0:
            continue
        tb = np.uint64(0 if shared else i)  # (uint64 indices: no wrap-around checks)
        s = np.uint64(prev_state[i])
        a = np.uint64(actions[i])
        target = rewards[i]
        if not last and working[i]:
            nxt = np.uint64(state[i])
            best = q[tb, nxt, 0]
            for b in range(1, 5):
                v = q[tb, nxt, b]
                best = v if v > best else best
            target += discount * best
        q[tb, s, a] += learning_rate * (target - q[tb, s, a])
        touched[tb, s] = True


# ---------------------------------------------------------------- the methods' kernel pairs
@hook_kernel
def no_after(ctx, actions, t):
    """The hook of a method that keeps nothing across steps (never called by the loop)."""


@decision_kernel
def random_decide(ctx, actions):
    """``random``: :func:`random_actions` on the policy stream, among ``mem.moves`` actions
    (``random_hover``)."""
    random_actions(actions.shape[0], ctx.memory.rng, actions, ctx.memory.moves)


@decision_kernel
def frontier_decide(ctx, actions):
    """``frontier``: :func:`frontier_actions` on what the drones know (``frontier_knowledge``
    ``shared`` in global comm: the ground truth, copied from ``st.cover_step`` each step;
    otherwise their own records, kept by :func:`frontier_after`)."""
    st = ctx.state
    mem = ctx.memory
    if ctx.params.frontier_knowledge == KNOW_SHARED and not ctx.params.local:
        h, w = st.kinds.shape
        for r in range(h):
            for c in range(w):
                mem.known[0, r, c] = st.cover_step[r, c] >= 0
    frontier_actions(st.kinds, mem.labels, mem.known, st.pos, mem.rng, mem.work, mem.marks, actions)


@hook_kernel
def frontier_after(ctx, actions, t):
    """``frontier``'s own records, after the reset and every step, by ``frontier_knowledge``:
    ``shared`` in local comm: each drone's record takes its window and is OR-merged over the
    links that are up (:func:`update_known`); ``own_sensed``: its window alone;
    ``own_visited``: the cell it stands on alone (:func:`add_windows`)."""
    p = ctx.params
    st = ctx.state
    mem = ctx.memory
    if p.frontier_knowledge == KNOW_SHARED:
        if p.local:
            update_known(mem.known, st.pos, p.sensing_radius, st.links, mem.known_prev)
    elif p.frontier_knowledge == KNOW_OWN_SENSED:
        add_windows(mem.known, st.pos, p.sensing_radius)
    elif p.frontier_knowledge == KNOW_OWN_VISITED:
        add_windows(mem.known, st.pos, 0)


@decision_kernel
def stigmergy_decide(ctx, actions):
    """``stigmergy``: :func:`stigmergy_actions` on each drone's map."""
    st = ctx.state
    stigmergy_actions(st.kinds, current_fields(st), st.pos, ctx.memory.rng, actions)


@decision_kernel
def q_decide(ctx, actions):
    """Tabular Q: epsilon-greedy on ``mem.q`` with ``mem.epsilon`` while learning and in an
    evaluation with ``eval_epsilon > 0`` (then ``mem.epsilon``), greedy otherwise; keeps the
    states the actions were taken in for :func:`q_after` (-1 for a drone that has failed)."""
    mem = ctx.memory
    if mem.learning or mem.epsilon > 0.0:
        epsilon_greedy_actions(
            mem.q,
            ctx.state.state_index,
            mem.epsilon,
            mem.explore_rng,
            mem.rng,
            actions,
        )
    else:
        greedy_actions(ctx.memory.q, ctx.state.state_index, ctx.memory.rng, actions)
    ctx.memory.prev_state[:] = ctx.state.state_index
    if ctx.params.failures:  # a drone that has failed learns nothing (q_update)
        for i in range(ctx.state.working.shape[0]):
            if not ctx.state.working[i]:
                ctx.memory.prev_state[i] = -1


@hook_kernel
def q_after(ctx, actions, t):
    """Tabular Q while learning: :func:`q_update` after every step (none at reset)."""
    if t > 0 and ctx.memory.learning:
        q_update(
            ctx.memory.q,
            ctx.memory.touched,
            ctx.memory.prev_state,
            actions,
            ctx.state.rewards,
            ctx.state.state_index,
            ctx.state.working,
            t == ctx.params.max_steps,
            ctx.memory.learning_rate,
            ctx.memory.discount,
        )
