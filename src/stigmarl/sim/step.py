"""One transition of the world, compiled (SPEC §2–§7 in the order of §11).

Kernels read the episode :class:`~stigmarl.sim.state.State` and the named
:class:`~stigmarl.sim.params.KernelParams`, and update the state's arrays in place. Per-drone
integer results of a step live in ``State.ints (N, N_INTS)`` with the ``I_*`` columns.

The fault and sensing models (drone failures, exponential detection, false alarms) draw from
``State.fault_rng`` in the order the reference engine's module docstring
(:mod:`stigmarl.sim.reference`) writes out; with every fault key at its default they draw
nothing and change nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from stigmarl.sim.features import observe
from stigmarl.sim.fields import by_rows, diffuse, diffuse_shared, max_into, merge_local
from stigmarl.sim.maps import FREE, HAZARD, OBSTACLE
from stigmarl.sim.params import (
    COMM,
    COVERAGE,
    DETECT_EXPONENTIAL,
    LINK_DISTANCE,
    LINK_GILBERT_ELLIOTT,
    LINK_IID,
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
    F_CORRUPTION,
    F_DELAY_JITTER,
    F_DETECTION,
    F_FAILURES,
    F_FALSE_ALARMS,
    I_COLLIDED,
    I_ENTERED,
    I_LINKS,
    I_NEIGH,
    I_NEW_CELLS,
    I_NEW_VICTIMS,
    N_INTS,
    S_FALSE_ALARMS,
    S_LOST,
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
    "fail_drones",
    "merge_messages",
    "move",
    "post_move",
    "transition",
]

_MOVE_DR = np.array([-1, 1, 0, 0, 0], dtype=np.int64)
_MOVE_DC = np.array([0, 0, -1, 1, 0], dtype=np.int64)
HOVER = 4


@njit(cache=True, inline="always")
def move(
    kinds: np.ndarray, pos: np.ndarray, actions: np.ndarray, ints: np.ndarray, working: np.ndarray
) -> None:
    """Simultaneous moves (§2) and collisions (§11 steps 1–2), updating ``pos`` in place.

    A move off the grid or into an obstacle fails (the drone stays, a collision); a drone that
    shares its cell after the move with another working drone also collides; moving onto a
    hazard cell is an entry. A failed drone (``working[i]`` false) stays and takes no part.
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
        if a == HOVER or not working[i]:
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
        if not working[i]:
            continue
        for j in range(n):
            if j != i and pos[i, 0] == pos[j, 0] and pos[i, 1] == pos[j, 1] and working[j]:
                ints[i, I_COLLIDED] = 1
                break


@njit(cache=True, inline="always")
def fail_drones(st: State, p: KernelParams, t: int) -> None:
    """Drone failures after the moves of step ``t`` (the reference's module docstring gives
    the draws): each drone working at the start of the step draws from the failures stream
    once if ``failure_rate > 0`` and once more if it entered a hazard and
    ``hazard_failure_prob > 0``; a ``failure_schedule`` entry ``(t, i)`` fails it too."""
    if not p.failures:
        return
    working = st.working
    rng = st.fault_rng[F_FAILURES]
    for i in range(working.shape[0]):
        if not working[i]:
            continue
        fails = False
        if p.failure_rate > 0.0 and next_double(rng) < p.failure_rate:
            fails = True
        if (
            st.ints[i, I_ENTERED] == 1
            and p.hazard_failure_prob > 0.0
            and next_double(rng) < p.hazard_failure_prob
        ):
            fails = True
        for k in range(p.failure_schedule.shape[0]):
            if p.failure_schedule[k, 0] == t and p.failure_schedule[k, 1] == i:
                fails = True
        if fails:
            working[i] = False
            st.stats[S_LOST] += 1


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

    A failed drone senses nothing. With exponential detection a victim unseen at the start
    of the step is seen only after a successful detection draw; with false alarms each free
    cell without a victim of the drone's window may raise one (a victim deposit there,
    ``alarm_step`` and the ``false_alarms`` statistic), one draw per such cell and drone.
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
    exponential = p.detection == DETECT_EXPONENTIAL
    alarms = p.false_alarm_rate > 0.0
    detect_rng = st.fault_rng[F_DETECTION]
    for i in range(pos.shape[0]):
        ints[i, I_NEW_CELLS] = 0
        ints[i, I_NEW_VICTIMS] = 0
        if not st.working[i]:
            continue  # a failed drone senses nothing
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
                    seen_now = found < 0 or found == t
                    if seen_now and exponential:  # one detection draw
                        d = max(abs(row - r), abs(col - c))
                        pod = p.pod_at_zero * math.exp(-d / p.pod_range)
                        seen_now = next_double(detect_rng) < pod
                    if seen_now:
                        if found < 0:
                            detect_step[v] = t
                            counters[C_DETECTED] += 1
                        n_vic += 1
                        tgt[m, VICTIM, rr, cc] += dep_vic
                if kind == HAZARD:
                    tgt[m, RISK, rr, cc] += dep_risk
        ints[i, I_NEW_CELLS] = n_cells
        ints[i, I_NEW_VICTIMS] = n_vic
        if alarms:  # (a pass of its own: the main loop stays as it is without them)
            _false_alarms(st, p, t, tgt, m, r, c)


@njit(cache=True, inline="always")
def _false_alarms(st: State, p: KernelParams, t: int, tgt: np.ndarray, m, r: int, c: int) -> None:  # noqa: ANN001
    """False alarms of the drone at ``(r, c)`` writing map ``m``: one draw per free cell
    without a victim of its window (not an obstacle or a hazard), row-major; an alarm
    deposits the victim pheromone."""
    kinds = st.kinds
    h, w = kinds.shape
    rs = p.sensing_radius
    rng = st.fault_rng[F_FALSE_ALARMS]
    for row in range(max(0, r - rs), min(h, r + rs + 1)):
        rr = np.uint64(row)
        for col in range(max(0, c - rs), min(w, c + rs + 1)):
            cc = np.uint64(col)
            if st.victim_at[rr, cc] < 0 and kinds[rr, cc] == FREE:
                if next_double(rng) < p.false_alarm_rate:
                    tgt[m, VICTIM, rr, cc] += p.deposit_victim
                    st.alarm_step[rr, cc] = t
                    st.stats[S_FALSE_ALARMS] += 1


@njit(cache=True, inline="always")
def draw_links(st: State, p: KernelParams, start: bool) -> None:
    """Local comm: one ``U[0, 1)`` draw per drone pair ``(i, j)``, ``i < j``, in pair order,
    from ``st.comm_rng``, every step (at reset too) whether or not the pair is in range, so
    the comm stream's use does not depend on the positions (§6, §11). Global comm: none.

    Gilbert-Elliott links draw two per pair, pair by pair: the chain's draw, then the loss
    draw (``st.link_v``). The chain starts (``start``, the reset) bad when its draw is below
    the stationary bad fraction ``ge_p_bad / (ge_p_bad + ge_p_good)``; at a step a good
    chain turns bad when its draw is below ``ge_p_bad``, a bad one good below ``ge_p_good``.
    """
    if not p.local:
        return
    if p.link_model != LINK_GILBERT_ELLIOTT:
        for q in range(st.link_u.shape[0]):
            st.link_u[q] = next_double(st.comm_rng)
        return
    stationary = p.ge_p_bad / (p.ge_p_bad + p.ge_p_good)
    for q in range(st.link_u.shape[0]):
        u = next_double(st.comm_rng)
        st.link_u[q] = u
        st.link_v[q] = next_double(st.comm_rng)
        if start:
            st.link_bad[q] = u < stationary
        elif st.link_bad[q]:
            st.link_bad[q] = not u < p.ge_p_good
        else:
            st.link_bad[q] = u < p.ge_p_bad


@njit(cache=True, inline="always")
def _link_up(st: State, p: KernelParams, q: int, d: float) -> bool:
    """Local comm: whether pair ``q``'s link, in range at distance ``d``, is up this step
    (its link model; :func:`draw_links` made the draws)."""
    if p.link_model == LINK_IID:
        return st.link_u[q] < p.link_up
    if p.link_model == LINK_DISTANCE:
        ratio = d / p.comm_radius if p.comm_radius > 0.0 else 0.0
        return st.link_u[q] < 1.0 / (1.0 + math.exp(p.link_steepness * (ratio - p.link_midpoint)))
    loss = p.ge_loss_bad if st.link_bad[q] else p.ge_loss_good
    return st.link_v[q] < 1.0 - loss


@njit(cache=True, inline="always")
def _links(st: State, p: KernelParams) -> None:
    """Neighbours within r_c (physical) and links up (local: from this step's draws, §6)."""
    pos = st.pos
    links = st.links
    ints = st.ints
    n = pos.shape[0]
    for i in range(n):
        ints[i, I_NEIGH] = 0
        ints[i, I_LINKS] = 0
        links[i, i] = False
    working = st.working
    q = 0
    for i in range(n):
        for j in range(i + 1, n):
            dr = pos[i, 0] - pos[j, 0]
            dc = pos[i, 1] - pos[j, 1]
            d = math.sqrt(dr * dr + dc * dc)
            within = d <= p.comm_radius and working[i] and working[j]
            up = within
            if within and p.local:
                up = _link_up(st, p, q, d)
            q += 1
            links[i, j] = up
            links[j, i] = up
            if within:
                ints[i, I_NEIGH] += 1
                ints[j, I_NEIGH] += 1
            if up:
                ints[i, I_LINKS] += 1
                ints[j, I_LINKS] += 1


@njit(cache=True)
def merge_messages(st: State, p: KernelParams, t: int, slot_now: int) -> None:
    """The local max-merge with message delay or map corruption on (``p.sent_kept > 0``),
    in place on the fields ``st.bufs[slot_now]``; the reference's module docstring gives the
    draws.

    Each drone's map as it is sent this step (after the update, before the merge) is kept
    for ring slot ``t % K``, with its layer maxima under corruption. A drone without links
    merges nothing, so its fields are its sent map, read where they are (``st.bufs`` keeps
    the fields of the last ``K`` steps, :func:`~stigmarl.config.field_buffers`); a drone
    whose fields change before a read of its message is first copied into ``st.sent``: with
    ``K > 1`` every drone with links (a later step may read its message), with ``K = 1``
    (corruption alone) a drone linked to a drone after it (the drones merge in drone order,
    so one before it reads its fields unmerged). ``st.sent_in`` says where each message is.

    Then each drone ``i`` merges, for each drone ``j`` linked to it in drone order, the
    message ``j`` sent ``age = comm_delay + U{0..comm_delay_jitter}`` steps ago (one
    ``delay_jitter`` draw when the jitter is on; a message from before the start is the
    empty map), with each cell corrupted with probability ``map_corruption``
    (:func:`_corrupted_cells` draws which, and their values). The maximum over the messages
    is exact, so neither their order nor how many a pass merges changes a bit. No two maps
    are known equal after this merge
    (``merge_ids[1]`` is -1: :func:`diffuse_shared` updates every map).

    Three things pay, against copying every sent map into ``st.sent`` and merging a
    corrupted message segment by segment between its draws (``359f357``'s form), on one
    state at the end of a ``large`` local ``stigmergy`` episode (dropout 0.25, same process,
    4 alternating rounds of 20 calls, busy host): leaving the maps of drones that need no
    copy where they are; under corruption, drawing a message's corrupted cells first,
    merging it in one loop and then writing those cells' values over; and the copy and the
    layer maxima in one pass. Delay 5 (15 drones linked, 16 links): 1.02-1.16 -> 0.40-0.42
    ms a call; corruption 0.01 (28 linked, 42 links): 3.25-3.34 -> 1.62-1.71 ms.

    A drone's messages are merged three a pass (:func:`_merge_pass`: each pass reads and
    writes its map once, where one message a pass did so for every message; the corrupted
    cells of a pass's messages are merged apart first and written over after it). Against
    one a pass (``8c708fa``), each tree's kernels compiled afresh, interleaved:
    ``Engine.step`` on ``large`` (4 layers, dropout 0.25, random actions: 134 links a step;
    the mean of steps 200-400; 2 rounds) delay 5 9.29 and 10.46 -> 6.38 and 7.13 ms a step,
    corruption 0.01 14.68 and 12.59 -> 11.08 and 10.55 ms; whole ``large`` ``stigmergy``
    episodes (``benchmarks/bench_faults.py --episodes 1 --rounds 2``, 2 rounds, medians;
    few links there) delay 5 3.82-3.85 -> 3.26-3.37 s, delay 2 + jitter 3 3.78-3.84 ->
    3.16-3.27 s, corruption 0.01 3.50-3.69 -> 3.30-3.37 s, the iid baseline 1.64-1.79 s.
    """
    maps = st.bufs[slot_now]
    n, n_layers, h, w = maps.shape
    hw = h * w
    live = p.live_layers * hw
    size = n_layers * hw
    kept = p.sent_kept
    flat = maps.reshape(n, size)
    sent = st.sent.reshape(kept, n, size)
    slot = t % kept
    corrupt = p.map_corruption
    for j in range(n):  # this step's messages (and their layer maxima, read by corruption)
        linked = False
        later = False  # linked to a drone after it (which reads j's message after j merged)
        for i in range(n):
            if i != j and st.links[j, i]:
                linked = True
                later = later or i > j
        # a copy when j's fields change before some read of its message: with K = 1 the
        # reads are this step's, in drone order; with K > 1 later steps may read it too
        copy = later if kept == 1 else linked
        st.sent_in[slot, j] = -1 if copy else slot_now
        mine = flat[j]
        ring = sent[slot, j]
        if corrupt > 0.0 and (linked or kept > 1):  # (its message may be read)
            for k in range(p.live_layers):
                top = 0.0
                if copy:  # (one pass: the copy and the maximum)
                    for q in range(k * hw, (k + 1) * hw):
                        v = mine[q]
                        ring[q] = v
                        top = v if v > top else top
                else:
                    for q in range(k * hw, (k + 1) * hw):
                        top = mine[q] if mine[q] > top else top
                st.sent_max[slot, j, k] = top
        elif copy:
            for q in range(live):
                ring[q] = mine[q]
    all_bufs = st.bufs.reshape(st.bufs.shape[0], n, size)
    jitter_rng = st.fault_rng[F_DELAY_JITTER]
    msgs = st.merge_ids[0]  # drone i's messages, merged three a pass
    for i in range(n):
        st.merge_ids[1, i] = -1
        mine = flat[i]
        n_msgs = 0
        c0 = c1 = c2 = 0  # the corrupted cells of the pass's messages
        for j in range(n):
            st.ages[i, j] = -1
            if j == i or not st.links[i, j]:
                continue
            age = p.comm_delay
            if p.delay_jitter > 0:
                age += int(next_double(jitter_rng) * (p.delay_jitter + 1))
            st.ages[i, j] = age
            empty = age > t  # (sent before the start: the empty map, its draws still made)
            old = (t - age) % kept
            where = st.sent_in[old, j]
            g = n_msgs % 3  # (its place in the pass)
            n_bad = 0
            if corrupt > 0.0:
                n_bad = _corrupted_cells(st, p, st.sent_max[old, j], empty, hw, live, g)
            if empty:
                continue  # (nothing to merge: the next message takes its place)
            if g == 0:
                c0 = n_bad
            elif g == 1:
                c1 = n_bad
            else:
                c2 = n_bad
            msgs[n_msgs] = where * n + j if where >= 0 else -1 - (old * n + j)  # (where it is)
            n_msgs += 1
            if g == 2:
                _merge_pass(st, mine, msgs[n_msgs - 3 : n_msgs], (c0, c1, c2), sent, all_bufs, live)
        rest = n_msgs % 3
        if rest:
            counts = (c0, c1 if rest > 1 else 0, 0)
            _merge_pass(st, mine, msgs[n_msgs - rest : n_msgs], counts, sent, all_bufs, live)


@njit(cache=True, inline="always")
def _corrupted_cells(st: State, p: KernelParams, tops, empty, hw, live, g) -> int:  # noqa: ANN001
    """Draw one message's corrupted cells (the reference's order): geometric gap draws over
    the message's ``4 H W`` cells (``hw = H W``; layer-major, all four layers whatever
    ``p.live_layers`` is, so the draws do not depend on it), one gap draw and then one value
    draw per corrupted cell, its value ``v * tops[layer]`` (the sent map's layer maximum; 0
    for the empty map). The corrupted cells below ``live`` and their values go to row ``g``
    of ``st.corrupt_at`` and ``st.corrupt_values``, in increasing order; their count is
    returned."""
    corrupt = p.map_corruption
    log_keep = math.log1p(-corrupt) if corrupt < 1.0 else 0.0
    rng = st.fault_rng[F_CORRUPTION]
    size = st.bufs.shape[2] * hw
    n_bad = 0
    q = 0
    while True:  # one gap draw, then one value draw per corrupted cell
        u = next_double(rng)
        gap = math.log(1.0 - u) / log_keep if corrupt < 1.0 else 0.0  # >= 0
        if gap >= size - q:
            break
        q += int(gap)
        y = next_double(rng) * (0.0 if empty else tops[q // hw])
        if q < live:
            st.corrupt_at[g, n_bad] = q
            st.corrupt_values[g, n_bad] = y
            n_bad += 1
        q += 1
    return n_bad


@njit(cache=True, inline="always")
def _merge_pass(st: State, mine, codes, counts, sent, all_bufs, live) -> None:  # noqa: ANN001
    """Merge up to three messages (``codes``, :func:`_message`) into ``mine`` in one pass
    over its live cells ``0 .. live - 1`` (:func:`~stigmarl.sim.fields.max_into`). Their
    corrupted cells (``st.corrupt_at`` / ``st.corrupt_values`` rows 0-2, as many as
    ``counts``) are merged first from the map before the pass, each message giving its
    drawn value there instead of its own (a missing message there is ``mine`` itself, which
    changes no maximum), into ``st.corrupt_at`` row 3 and ``st.merge_work``, and written over
    after it. The maximum is exact, so this is the merge of one message after the other, bit
    for bit."""
    k = codes.shape[0]
    m1 = _message(codes[0], sent, all_bufs)
    m2 = _message(codes[1], sent, all_bufs) if k > 1 else mine
    m3 = _message(codes[2], sent, all_bufs) if k > 2 else mine
    cells = st.corrupt_at
    values = st.corrupt_values
    c1, c2, c3 = counts
    fixed = st.merge_work
    n_fix = 0
    a = b = c = 0
    while a < c1 or b < c2 or c < c3:  # the corrupted cells in increasing order, each once
        q = min(
            cells[0, a] if a < c1 else live,
            cells[1, b] if b < c2 else live,
            cells[2, c] if c < c3 else live,
        )
        x = mine[q]
        y, a = _value_at(q, m1, 0, a, c1, cells, values)
        x = y if y > x else x
        y, b = _value_at(q, m2, 1, b, c2, cells, values)
        x = y if y > x else x
        y, c = _value_at(q, m3, 2, c, c3, cells, values)
        cells[3, n_fix] = q
        fixed[n_fix] = y if y > x else x
        n_fix += 1
    # (a missing message repeats the first: mine itself would alias the map written and
    # keep the loop from vectorising)
    max_into(mine, mine, (m1, m2 if k > 1 else m1, m3 if k > 2 else m1), live, True)
    for f in range(n_fix):  # (a corrupted cell: its drawn value, not the sent one)
        mine[cells[3, f]] = fixed[f]


@njit(cache=True, inline="always")
def _value_at(q, msg, row, at, count, cells, values):  # noqa: ANN001, ANN202
    """What message ``row`` of a pass gives cell ``q``, and its corrupted-cell cursor after:
    the drawn value where its next corrupted cell (``cells[row, at]``, ``at < count``) is
    ``q`` (the cursor moves on), else its sent value ``msg[q]``."""
    if at < count and cells[row, at] == q:
        return values[row, at], at + 1
    return msg[q], at


@njit(cache=True, inline="always")
def _message(code, sent, all_bufs):  # noqa: ANN001, ANN202
    """The message :func:`merge_messages` coded as ``b * N + j`` (drone ``j``'s map in field
    buffer ``b``) or ``-1 - (s * N + j)`` (its copy in ring slot ``s`` of ``sent``)."""
    n = all_bufs.shape[1]
    if code >= 0:
        return all_bufs[code // n, code % n]
    return sent[(-1 - code) // n, (-1 - code) % n]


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
    alarms = p.false_alarm_rate > 0.0  # (then victim deposits may lie on any cell)
    for i in range(pos.shape[0]):
        if direct[i] or not st.working[i]:
            continue  # its deposits are in dst already, or it made none
        m = np.uint64(i if p.local else 0)
        r = pos[i, 0]
        c = pos[i, 1]
        for row in range(max(0, r - rs), min(h, r + rs + 1)):
            rr = np.uint64(row)  # (uint64 indices: no negative-index wrap-around)
            for col in range(max(0, c - rs), min(w, c + rs + 1)):
                cc = np.uint64(col)
                dst[m, COVERAGE, rr, cc] += delta[m, COVERAGE, rr, cc]
                delta[m, COVERAGE, rr, cc] = 0.0
                if victim_at[rr, cc] >= 0 or alarms:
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

    The next fields are written into the next buffer of the ring ``st.bufs`` (``(cur + 1) %
    B``), which then becomes the current one (``st.cur`` moves on). With a pair (no sent
    maps kept) the old buffer is scratch space for the next step; with more, the others keep
    the fields of the last steps, which the delayed merge reads (:func:`merge_messages`).
    Local maps beyond the cache (:func:`~stigmarl.sim.fields.by_rows`) with no sent maps
    kept, or only this step's (map corruption without delay), are updated in place instead:
    ``st.cur`` stays; the other buffer is the merge's scratch space without sent maps kept,
    and unused with corruption alone (:func:`merge_messages` keeps its copies in ``st.sent``).
    """
    n = st.pos.shape[0]
    live = p.live_layers
    c = st.cur[0]
    c_other = (c + 1) % st.bufs.shape[0]
    # maps beyond the cache with at most this step's sent maps kept (no delay): updated in
    # place (diffuse_shared); the other buffer is merge_local's scratch space (corruption's
    # merge reads this step's messages only, from the current buffer or st.sent)
    in_place = p.local and p.sent_kept <= 1 and by_rows(st.bufs[c].shape, live)
    c_next = c if in_place else c_other
    fields = st.bufs[c]  # before the step
    nxt = st.bufs[c_next]  # after it (in place: the same array)
    spare = st.bufs[c_other] if in_place else fields
    # Eq. (1) first (it reads only the old fields), then the deposits: straight into the new
    # fields for a drone that alone deposits on its window's cells (always in local comm:
    # each drone writes its own map), through ``delta`` for overlapping windows.
    if p.local:
        # maps merged into one group at the last step are equal: each is updated once
        same = st.merge_ids[1]
        if t == 0:  # (a fresh state: no merge yet)
            for i in range(n):
                same[i] = -1
        diffuse_shared(fields, nxt, p.keep, p.diffusion, live, same, st.merge_work)
    else:
        diffuse(fields, nxt, p.keep, p.diffusion, live)
    direct = st.lone
    _mark_lone_windows(st.pos, p.sensing_radius, p.local, direct)
    _sense(st, p, t, nxt, direct)
    _links(st, p)
    if live > COMM:
        for i in range(n):
            if not st.working[i]:
                continue
            m = i if p.local else 0
            share = st.ints[i, I_LINKS] / (n - 1) if n > 1 else 0.0
            tgt = nxt if direct[i] else st.delta
            tgt[m, COMM, st.pos[i, 0], st.pos[i, 1]] += share
    _apply_deposits(st, p, nxt, direct)
    if p.local and p.sent_kept > 0:
        merge_messages(st, p, t, c_next)
    elif p.local:
        windows = (st.pos, p.sensing_radius, live)
        merge_local(nxt, spare, st.links, windows, st.merge_work, st.merge_ids)
    st.cur[0] = c_next
    if p.observe != OBSERVE_NONE:
        observe(st, p, t)


@njit(cache=True, inline="always")
def _rewards(st: State, p: KernelParams, actions: np.ndarray) -> None:
    """Eq. (3) per drone: the weighted terms (REWARD_TERMS) and their sum, in that order."""
    ints = st.ints
    terms = st.terms
    rs = p.sensing_radius
    for i in range(actions.shape[0]):
        if not st.working[i]:  # a failed drone earns nothing
            for k in range(terms.shape[1]):
                terms[i, k] = 0.0
            st.rewards[i] = 0.0
            continue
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

    Draws this step's links (local comm), moves, fails drones (:func:`fail_drones`), then
    runs :func:`post_move` and the rewards: updates ``st`` in place.
    """
    draw_links(st, p, False)
    move(st.kinds, st.pos, actions, st.ints, st.working)
    fail_drones(st, p, t)
    post_move(st, p, t)
    _rewards(st, p, actions)
