"""Whole episodes inside compiled code, and the per-run metrics of SPEC §10.

:func:`run_episode` is the fast path that training, evaluation and experiments use: one call
simulates ``max_steps`` steps with a built-in policy and returns the metrics and the coverage
curve. :class:`~stigmarl.sim.engine.Engine` steps the same compiled functions one step at a
time for the PettingZoo environment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from stigmarl.config import EnvConfig
from stigmarl.policies.kernels import (
    epsilon_greedy_actions,
    frontier_actions,
    greedy_actions,
    label_components,
    q_update,
    random_actions,
    stigmergy_actions,
    update_known,
)
from stigmarl.sim.maps import OBSTACLE, World
from stigmarl.sim.params import (
    IP_LOCAL,
    IP_MAX_STEPS,
    IP_RS,
    Params,
    pack,
)
from stigmarl.sim.pcg64 import next_double, read_state, write_state
from stigmarl.sim.step import (
    C_COVERED,
    C_DETECTED,
    I_COLLIDED,
    I_ENTERED,
    N_INTS,
    post_move,
    transition,
)

__all__ = [
    "POLICY_CODES",
    "EpisodeResult",
    "Learning",
    "check_world",
    "metrics_from_stats",
    "run_episode",
]

RANDOM, FRONTIER, STIGMERGY, Q_TABLE = 0, 1, 2, 3
POLICY_CODES = {"random": RANDOM, "frontier": FRONTIER, "stigmergy": STIGMERGY, "q": Q_TABLE}
"""Decision rules the compiled episode loop runs (SPEC §8); ``q`` needs Q-tables."""

# columns of the running ``stats`` array
S_COLLISIONS, S_HAZARD, S_RETURN, S_FIRST_VICTIM, S_STEPS_90 = 0, 1, 2, 3, 4
N_STATS = 5


@njit(cache=True)
def track_reset(counters, n_free, stats):
    """Start the §10 statistics after reset (first victim / 90 % coverage at step 0)."""
    stats[:] = 0.0
    stats[S_FIRST_VICTIM] = 0.0 if counters[C_DETECTED] > 0 else -1.0
    stats[S_STEPS_90] = 0.0 if counters[C_COVERED] / n_free * 100.0 >= 90.0 else -1.0


@njit(cache=True)
def track_step(t, ints, rewards, counters, n_free, stats, curve):
    """Add step ``t``'s collisions, hazard entries and rewards; record its coverage %."""
    step_return = 0.0
    for i in range(ints.shape[0]):
        stats[S_COLLISIONS] += ints[i, I_COLLIDED]
        stats[S_HAZARD] += ints[i, I_ENTERED]
        step_return += rewards[i]
    stats[S_RETURN] += step_return
    cov = counters[C_COVERED] / n_free * 100.0
    curve[t - 1] = cov
    if stats[S_FIRST_VICTIM] < 0 and counters[C_DETECTED] > 0:
        stats[S_FIRST_VICTIM] = t
    if stats[S_STEPS_90] < 0 and cov >= 90.0:
        stats[S_STEPS_90] = t


@njit(cache=True)
def tracked_step(kinds, victim_at, pos, actions, t, cover_step, detect_step, counters, fields,
                 scratch, delta, link_u, links, ints, terms, rewards, feats, state, fp, ip, keep,
                 diff, cov_edges, vic_edges, dens_edges, weights, n_free, stats,
                 curve) -> bool:  # fmt: skip
    """:func:`~stigmarl.sim.step.transition` then :func:`track_step`, in one compiled call
    (the step-at-a-time env pays the call overhead once)."""
    swapped = transition(kinds, victim_at, pos, actions, t, cover_step, detect_step, counters,
                         fields, scratch, delta, link_u, links, ints, terms, rewards, feats,
                         state, fp, ip, keep, diff, cov_edges, vic_edges, dens_edges,
                         weights)  # fmt: skip
    track_step(t, ints, rewards, counters, n_free, stats, curve)
    return swapped


@njit(cache=True)
def _episode(kinds, victims, starts, policy, policy_rng, explore_rng, comm_rng, fp, ip,
             keep, diff, cov_edges, vic_edges, dens_edges, weights, q, touched, learn, epsilon,
             learning_rate, discount, curve, stats, counters, trace_pos,
             trace_act):  # fmt: skip
    """Reset, then ``max_steps`` steps of ``policy``; fills ``curve``, ``stats``, ``counters``.

    ``policy`` is a :data:`POLICY_CODES` value; ``policy_rng``, ``explore_rng`` and
    ``comm_rng`` are ``(4,) uint64`` PCG64 states (:mod:`stigmarl.sim.pcg64`). With ``policy
    = Q_TABLE``, ``q (T, S, 5)`` holds the tables (drone ``i`` uses table ``i``, or 0 when ``T
    == 1``); with ``learn`` the drones act epsilon-greedily and ``q`` / ``touched (T, S)`` are
    updated in place after every step (training), else they act greedily (evaluation).
    ``trace_pos (T + 1, N, 2)`` and ``trace_act (T, N)`` record the trajectory when their
    first dimension is non-zero.
    Returns the number of free cells, or -1 / -2 (and does nothing) when a victim / a drone
    start is off the grid.
    """
    h, w = kinds.shape
    n = starts.shape[0]
    # off-grid cells (run_episode leaves this check to the kernel): -1 victims, -2 starts
    for k in range(victims.shape[0]):
        if victims[k, 0] < 0 or victims[k, 0] >= h or victims[k, 1] < 0 or victims[k, 1] >= w:
            return -1
    for k in range(n):
        if starts[k, 0] < 0 or starts[k, 0] >= h or starts[k, 1] < 0 or starts[k, 1] >= w:
            return -2
    victim_at = np.full((h, w), -1, dtype=np.int64)  # as World.victim_index()
    for k in range(victims.shape[0]):
        victim_at[victims[k, 0], victims[k, 1]] = k
    n_free = 0
    for r in range(h):
        for c in range(w):
            n_free += 1 if kinds[r, c] != OBSTACLE else 0
    local = ip[IP_LOCAL] == 1
    n_maps = n if local else 1
    max_steps = ip[IP_MAX_STEPS]
    rs = ip[IP_RS]
    fields = np.zeros((n_maps, 4, h, w))
    scratch = np.zeros((n_maps, 4, h, w))
    delta = np.zeros((n_maps, 4, h, w))
    pos = starts.copy()
    cover_step = np.full((h, w), -1, dtype=np.int64)
    detect_step = np.full(victims.shape[0], -1, dtype=np.int64)
    n_pairs = n * (n - 1) // 2
    link_u = np.zeros(n_pairs)
    links = np.zeros((n, n), dtype=np.bool_)
    ints = np.zeros((n, N_INTS), dtype=np.int64)
    terms = np.zeros((n, 6))
    rewards = np.zeros(n)
    feats = np.zeros((n, 18))
    state = np.zeros(n, dtype=np.int64)
    prev_state = np.zeros(n, dtype=np.int64)
    actions = np.zeros(n, dtype=np.int64)
    # frontier: what each drone knows is covered (global: the ground truth itself)
    frontier = policy == FRONTIER
    known = np.zeros((n if local else 1, h, w) if frontier else (0, h, w), dtype=np.bool_)
    known_prev = np.zeros_like(known)
    bfs = np.zeros((3, h * w if frontier else 0), dtype=np.int64)
    labels = label_components(kinds) if frontier else np.zeros((0, 0), dtype=np.int64)
    marks = np.zeros(1, dtype=np.int64)
    tracing = trace_pos.shape[0] > 0
    counters[:] = 0
    if local:
        for p in range(n_pairs):
            link_u[p] = next_double(comm_rng)
    if post_move(kinds, victim_at, pos, 0, cover_step, detect_step, counters, fields, scratch,
                 delta,
                 link_u, links, ints, feats, state, fp, ip, keep, diff, cov_edges, vic_edges,
                 dens_edges, weights):  # fmt: skip
        fields, scratch = scratch, fields
    if frontier and local:
        update_known(known, pos, rs, links, known_prev)
    track_reset(counters, n_free, stats)
    if tracing:
        trace_pos[0] = pos
    for t in range(1, max_steps + 1):
        if policy == RANDOM:
            random_actions(n, policy_rng, actions)
        elif policy == FRONTIER:
            if not local:  # global comm: a perfect shared coverage map (the ground truth)
                for r in range(h):
                    for c in range(w):
                        known[0, r, c] = cover_step[r, c] >= 0
            frontier_actions(kinds, labels, known, pos, policy_rng, bfs, marks, actions)
        elif policy == STIGMERGY:
            stigmergy_actions(kinds, fields, pos, policy_rng, actions)
        elif learn:
            epsilon_greedy_actions(q, state, epsilon, explore_rng, policy_rng, actions)
        else:
            greedy_actions(q, state, policy_rng, actions)
        prev_state[:] = state
        if local:
            for p in range(n_pairs):
                link_u[p] = next_double(comm_rng)
        if transition(kinds, victim_at, pos, actions, t, cover_step, detect_step, counters,
                      fields, scratch, delta, link_u, links, ints, terms, rewards, feats, state,
                      fp, ip, keep, diff, cov_edges, vic_edges, dens_edges, weights):  # fmt: skip
            fields, scratch = scratch, fields
        if frontier and local:
            update_known(known, pos, rs, links, known_prev)
        if learn:
            q_update(q, touched, prev_state, actions, rewards, state, t == max_steps,
                     learning_rate, discount)  # fmt: skip
        track_step(t, ints, rewards, counters, n_free, stats, curve)
        if tracing:
            trace_pos[t] = pos
            trace_act[t - 1] = actions
    return n_free


def metrics_from_stats(stats: np.ndarray, counters: np.ndarray, n_free: int, n_victims: int,
                       max_steps: int) -> dict[str, float | int | bool]:  # fmt: skip
    """The §10 per-run record from the running statistics."""
    first = int(stats[S_FIRST_VICTIM])
    s90 = int(stats[S_STEPS_90])
    return {
        "coverage_pct": int(counters[C_COVERED]) / n_free * 100.0,
        "victims_pct": int(counters[C_DETECTED]) / n_victims * 100.0 if n_victims else 0.0,
        "first_victim_step": first if first >= 0 else max_steps,
        "first_victim_found": first >= 0,
        "steps_to_90_coverage": s90 if s90 >= 0 else max_steps,
        "collisions": int(stats[S_COLLISIONS]),
        "hazard_entries": int(stats[S_HAZARD]),
        "team_return": float(stats[S_RETURN]),
    }


@dataclass(frozen=True)
class EpisodeResult:
    """Outcome of one compiled episode.

    Attributes:
        metrics: the §10 per-run record (``coverage_pct``, ``victims_pct``, ...).
        coverage_curve: ``(max_steps,) float64`` coverage % after every step.
        positions: ``(max_steps + 1, N, 2) int64`` trajectory (reset first), if traced.
        actions: ``(max_steps, N) int64`` actions taken, if traced.
    """

    metrics: dict[str, float | int | bool]
    coverage_curve: np.ndarray
    positions: np.ndarray | None = None
    actions: np.ndarray | None = None


def run_episode(
    config: EnvConfig,
    world: World,
    policy: str = "random",
    *,
    policy_rng: np.random.Generator,
    comm_rng: np.random.Generator | None = None,
    features: str = "hybrid",
    comm: str = "global",
    dropout: float = 0.0,
    q: np.ndarray | None = None,
    learning: Learning | None = None,
    trace: bool = False,
    params: Params | None = None,
    full_state: bool = False,
) -> EpisodeResult:
    """Simulate one whole episode in compiled code and return its metrics and curve.

    Args:
        config: the world's parameters.
        world: the map (see :func:`~stigmarl.sim.maps.generate_world`).
        policy: ``random``, ``frontier``, ``stigmergy`` or ``q`` (SPEC §8).
        policy_rng: stream of the policy's draws (actions, tie-breaks, noise).
        comm_rng: stream of the link draws; required in local comm (``comm="local"``, or
            ``params`` packed for it). Both are numpy Generators on PCG64
            (``np.random.default_rng``, :func:`stigmarl.seeding.stream`); they advance by the
            draws made, as if drawn from directly (also when one generator is passed twice).
        features, comm, dropout: observation feature set and comm mode (SPEC §5, §6).
        q: ``(T, S, 5) float64`` Q-tables for ``policy="q"`` (``T`` = drones, or 1 shared).
        learning: train ``q`` in place during the episode (epsilon-greedy, SPEC §8).
        trace: also return the positions and actions of every step.
        params: pre-packed parameters (saves packing when running many episodes).
        full_state: compute everything the env would (the comm layer and every observation),
            not only what the method reads; the results are the same either way.
    """
    code = POLICY_CODES.get(policy)
    if code is None:
        names = ", ".join(POLICY_CODES)
        raise ValueError(f"policy: unknown policy {policy!r} (choose from {names})")
    if params is None:
        params = pack(config, features, comm, dropout)
    args = list(params.kernel_args())
    # Compute only what the method reads: no decision (stigmergy: tau_v, tau_c, tau_r; Q:
    # Table 3 states, no tau_m) and no metric reads the comm layer; rule-based methods read no
    # observation; rl_only / no_gradient states need no cone. The results are identical.
    if not full_state:
        args[1] = params.lazy_ip(code == Q_TABLE)
    local = params.ip[IP_LOCAL] == 1  # (what the kernel does, whatever ``comm`` says)
    if local and comm_rng is None:
        raise ValueError("comm_rng: local comm needs a generator for the link draws")
    check_world(config, world, cell_ranges=False)  # the kernel checks the ranges
    n = world.starts.shape[0]
    if code == Q_TABLE:
        n_states = params.n_states
        if q is None or q.ndim != 3 or q.shape[0] not in (1, n) or q.shape[1:] != (n_states, 5):
            got = None if q is None else q.shape
            raise ValueError(f"q: policy 'q' needs Q-tables of shape (1 or {n}, {n_states}, 5), "
                             f"got {got}")  # fmt: skip
    elif learning is not None:
        raise ValueError("learning: only policy 'q' learns")
    if q is None:
        q = _NO_Q
    if learning is None:
        learning = _NOT_LEARNING
    t_max = config.max_steps
    curve = np.zeros(t_max)
    stats = np.zeros(N_STATS)
    counters = np.zeros(2, dtype=np.int64)
    trace_pos = np.zeros((t_max + 1 if trace else 0, n, 2), dtype=np.int64)
    trace_act = np.zeros((t_max if trace else 0, n), dtype=np.int64)
    # The generators' PCG64 states go in as plain arrays (a Generator argument costs ~20 us
    # per call) and back into the generators after the episode. One generator passed as two
    # streams gets one state array, so its draws interleave as if drawn from directly.
    states: dict[int, tuple[np.random.Generator, np.ndarray, dict]] = {}

    def state_of(rng: np.random.Generator, name: str) -> np.ndarray:
        if id(rng) not in states:
            states[id(rng)] = (rng, *read_state(rng, name))
        return states[id(rng)][1]

    unused = np.zeros(4, dtype=np.uint64)  # (never drawn from)
    policy_st = state_of(policy_rng, "policy_rng")
    explore_st = comm_st = unused
    if learning.active:
        explore_st = state_of(learning.explore_rng, "learning.explore_rng")
    if local:
        comm_st = state_of(comm_rng, "comm_rng")
    try:
        n_free = _episode(np.ascontiguousarray(world.kinds),
                          np.ascontiguousarray(world.victims, dtype=np.int64),
                          np.ascontiguousarray(world.starts, dtype=np.int64), code, policy_st,
                          explore_st, comm_st, *args, q, learning.touched, learning.active,
                          learning.epsilon, learning.learning_rate, learning.discount, curve,
                          stats, counters, trace_pos, trace_act)  # fmt: skip
    finally:
        for rng, st, saved in states.values():
            write_state(rng, st, saved)
    if n_free < 0:
        raise _off_grid("victims" if n_free == -1 else "starts", *world.shape)
    return EpisodeResult(
        metrics=metrics_from_stats(stats, counters, n_free, len(world.victims), t_max),
        coverage_curve=curve,
        positions=trace_pos if trace else None,
        actions=trace_act if trace else None,
    )


@dataclass(frozen=True)
class Learning:
    """What a training episode needs besides the Q-tables (SPEC §8).

    Attributes:
        epsilon: exploration probability of this episode.
        learning_rate, discount: Q-learning step size and discount.
        explore_rng: stream of the exploration draws.
        touched: ``(T, S) bool`` marks of updated rows, updated in place.
        active: False only for the inert stand-in used when not learning.
    """

    epsilon: float
    learning_rate: float
    discount: float
    explore_rng: np.random.Generator
    touched: np.ndarray
    active: bool = True


# Stand-ins for what a mode never reads or draws from (the kernel's arguments are typed).
_NO_Q = np.zeros((1, 1, 5))
_NOT_LEARNING = Learning(0.0, 0.0, 0.0, np.random.default_rng(0),
                         np.zeros((1, 1), dtype=np.bool_), False)  # fmt: skip


def check_world(config: EnvConfig, world: World, *, cell_ranges: bool = True) -> None:
    """Raise ``ValueError`` when ``world`` does not fit ``config`` (size, drone count) or
    places a victim or a drone start off the grid (the kernels index without bounds checks).

    ``cell_ranges=False`` skips the off-grid test, for a caller whose kernel makes it.
    """
    h, w = world.shape
    if (h, w) != (config.height, config.width):
        raise ValueError(f"world: {h} x {w} map does not match the {config.height} x "
                         f"{config.width} config")  # fmt: skip
    if world.starts.shape[0] != config.n_drones:
        raise ValueError(f"world: {world.starts.shape[0]} drone starts, config has "
                         f"{config.n_drones} drones")  # fmt: skip
    for name, cells in (("victims", world.victims), ("starts", world.starts)):
        if cells.ndim != 2 or cells.shape[1] != 2:
            raise ValueError(f"world: {name} must be an (n, 2) array of (row, col), got shape "
                             f"{cells.shape}")  # fmt: skip
        if not cell_ranges or not cells.size:
            continue
        if cells.min() < 0 or cells[:, 0].max() >= h or cells[:, 1].max() >= w:
            raise _off_grid(name, h, w)


def _off_grid(name: str, h: int, w: int) -> ValueError:
    return ValueError(f"world: {name} has a cell off the {h} x {w} grid")
