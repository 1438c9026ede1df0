"""The episode state: one NamedTuple of arrays that every compiled kernel reads and updates.

The tuple itself never changes during an episode; the arrays in it are updated in place. The
pheromone fields live in a ring of buffers (a pair; with a delay that can reach two steps or
more, one per step of messages kept), ``bufs[cur[0]]`` being the current one:
:func:`~stigmarl.sim.step.post_move` writes the next fields into the next buffer and moves
``cur`` on itself, so no caller swaps anything (local maps beyond the cache without messages
of earlier steps kept, i.e. without delay, are updated in place instead, ``cur`` staying: the
other buffer is scratch space, or unused under map corruption).

numba passes a NamedTuple by value, field by field: cheap inside compiled code, where calls are
inlined, but each call from Python unboxes every field and each call through a function
pointer copies them all. :class:`StepContext` holds the state and the parameters by reference
(a numba structref) for those two boundaries: the step-at-a-time
:class:`~stigmarl.sim.engine.Engine` calls the compiled step with it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, typeof, types
from numba.experimental import structref

from stigmarl.config import field_buffers, preset
from stigmarl.sim.maps import OBSTACLE, World
from stigmarl.sim.params import (
    LINK_GILBERT_ELLIOTT,
    N_FEATURES,
    N_LAYERS,
    N_REWARD_TERMS,
    KernelParams,
    pack,
)

__all__ = [
    "C_COVERED",
    "C_DETECTED",
    "C_FREE",
    "N_INTS",
    "N_STATS",
    "PARAMS_TYPE",
    "STATE_TYPE",
    "STEP_CONTEXT_TYPE",
    "State",
    "StepContext",
    "current_fields",
    "new_state",
    "step_context",
]

INT_COLUMNS = ("collided", "entered_hazard", "new_cells", "new_victims", "neighbours", "links")
"""Columns of ``State.ints``: per-drone integer results of the last step (``I_*``)."""
I_COLLIDED, I_ENTERED, I_NEW_CELLS, I_NEW_VICTIMS, I_NEIGH, I_LINKS = range(len(INT_COLUMNS))
N_INTS = len(INT_COLUMNS)
# entries of State.counters
C_COVERED, C_DETECTED, C_FREE = range(3)
# entries of State.stats: the running §10 statistics, then those of the fault models
S_COLLISIONS, S_HAZARD, S_RETURN, S_FIRST_VICTIM, S_STEPS_90 = range(5)
S_FALSE_ALARMS, S_LOST, S_FIRST_FAILURE, S_COVERAGE_AT_FAILURE = range(5, 9)
N_STATS = 9
# rows of State.fault_rng (seeding.FAULT_STREAMS order)
F_DETECTION, F_FALSE_ALARMS, F_FAILURES, F_DELAY_JITTER, F_CORRUPTION = range(5)
N_FAULT_STREAMS = 5


class State(NamedTuple):
    """Everything that changes during one episode (N drones, V victims, M maps, T steps)."""

    kinds: np.ndarray  # (H, W) int8 cell kinds (static)
    victim_at: np.ndarray  # (H, W) int64 index of the victim on a cell, -1 none (static)
    pos: np.ndarray  # (N, 2) int64 drone cells (row, col)
    cover_step: np.ndarray  # (H, W) int64 step a cell was first sensed, -1 not yet
    detect_step: np.ndarray  # (V,) int64 step a victim was first detected, -1 not yet
    counters: np.ndarray  # (3,) int64 covered cells, detected victims, free cells (C_*)
    bufs: np.ndarray  # (B, M, 4, H, W) float64 pheromone fields: the current ones, the next
    # ones, and with sent maps kept those of the last steps (B = config.field_buffers)
    cur: np.ndarray  # (1,) int64 which of bufs holds the current fields
    delta: np.ndarray  # (M, 4, H, W) float64 deposits of this step (zero elsewhere)
    link_u: np.ndarray  # (P,) float64 this step's link draws, one per pair i < j
    link_v: np.ndarray  # (P,) float64 Gilbert-Elliott: the second (loss) draw ((0,) else)
    link_bad: np.ndarray  # (P,) bool Gilbert-Elliott: the pair's chain is bad ((0,) else)
    links: np.ndarray  # (N, N) bool links up this step
    lone: np.ndarray  # (N,) bool no other drone deposits on drone i's window this step
    merge_work: np.ndarray  # (4 H W,) float64 the local merge's work map, or the merged
    # values of a merge pass's corrupted cells (merge_messages), and the local update's row
    # copies (diffuse_shared) before either ((0,) in global comm)
    merge_ids: np.ndarray  # (2, N) int64 the local merge's slots and groups (kept: next
    # update); merge_messages lists a drone's messages in row 0
    ints: np.ndarray  # (N, N_INTS) int64 per-drone results of the last step (I_*)
    terms: np.ndarray  # (N, R) float64 reward terms of the last step (REWARD_TERMS)
    rewards: np.ndarray  # (N,) float64 rewards of the last step
    feats: np.ndarray  # (N, F) float64 features (FEATURE_NAMES)
    state_index: np.ndarray  # (N,) int64 Table 3 state of each drone
    stats: np.ndarray  # (N_STATS,) float64 running §10 statistics (S_*)
    curve: np.ndarray  # (T,) float64 coverage % after each step
    comm_rng: np.ndarray  # (4,) uint64 PCG64 state of the link draws (local comm)
    fault_rng: np.ndarray  # (N_FAULT_STREAMS, 4) uint64 PCG64 states of the fault models (F_*)
    working: np.ndarray  # (N,) bool the drone has not failed
    alarm_step: np.ndarray  # (H, W) int64 last step a false alarm was raised, -1 never
    # ((0, 0) when false_alarm_rate is 0)
    sent: np.ndarray  # (K, N, 4, H, W) float64 ring of the maps sent at the last K steps by
    # drones whose fields changed before a read (step t in slot t % K; K =
    # KernelParams.sent_kept; (0, 0, 0, 0, 0) when 0); the others are read in bufs
    sent_in: np.ndarray  # (K, N) int64 where slot t % K's message of drone j is: -1 in sent,
    # else the index of the bufs holding it
    sent_max: np.ndarray  # (K, N, 4) float64 each sent map's layer maxima
    ages: np.ndarray  # (N, N) int64 age (steps) of the message i merged from j at the last
    # step, -1 none ((0, 0) when K is 0)
    corrupt_at: np.ndarray  # (4, 4 H W) int64 the corrupted cells of the (up to) three
    # messages of a merge pass, and the merged cells to write over ((4, 0) without map
    # corruption or in global comm)
    corrupt_values: np.ndarray  # (3, 4 H W) float64 the drawn values of those cells


@njit(cache=True, inline="always")
def current_fields(st: State) -> np.ndarray:
    """``(M, 4, H, W)`` the current pheromone map(s)."""
    return st.bufs[st.cur[0]]


def new_state(
    p: KernelParams, world: World, comm_rng: np.ndarray, fault_rng: np.ndarray | None = None
) -> State:
    """A zeroed state on ``world`` before reset (the caller runs the reset step).

    ``comm_rng`` is the ``(4,) uint64`` PCG64 state of the link draws, ``fault_rng`` the
    ``(N_FAULT_STREAMS, 4) uint64`` states of the fault models (zeros when None: no model
    that draws may then be on); both are held, not copied. The world must fit (see
    :func:`~stigmarl.sim.engine.check_world`).
    """
    kinds = np.ascontiguousarray(world.kinds)
    h, w = kinds.shape
    n = world.starts.shape[0]
    n_maps = n if p.local else 1
    corrupted_cells = N_LAYERS * h * w if p.local and p.map_corruption > 0 else 0
    counters = np.zeros(3, dtype=np.int64)
    counters[C_FREE] = int(np.count_nonzero(kinds != OBSTACLE))
    return State(
        kinds=kinds,
        victim_at=world.victim_index(),
        pos=np.array(world.starts, dtype=np.int64),
        cover_step=np.full((h, w), -1, dtype=np.int64),
        detect_step=np.full(world.victims.shape[0], -1, dtype=np.int64),
        counters=counters,
        bufs=np.zeros((field_buffers(p.sent_kept), n_maps, N_LAYERS, h, w)),
        cur=np.zeros(1, dtype=np.int64),
        delta=np.zeros((n_maps, N_LAYERS, h, w)),
        link_u=np.zeros(n * (n - 1) // 2),
        link_v=np.zeros(n * (n - 1) // 2 if p.link_model == LINK_GILBERT_ELLIOTT else 0),
        link_bad=np.zeros(
            n * (n - 1) // 2 if p.link_model == LINK_GILBERT_ELLIOTT else 0, dtype=np.bool_
        ),
        links=np.zeros((n, n), dtype=np.bool_),
        lone=np.zeros(n, dtype=np.bool_),
        merge_work=np.zeros(N_LAYERS * h * w if p.local else 0),
        merge_ids=np.zeros((2, n), dtype=np.int64),
        ints=np.zeros((n, N_INTS), dtype=np.int64),
        terms=np.zeros((n, N_REWARD_TERMS)),
        rewards=np.zeros(n),
        feats=np.zeros((n, N_FEATURES)),
        state_index=np.zeros(n, dtype=np.int64),
        stats=np.zeros(N_STATS),
        curve=np.zeros(p.max_steps),
        comm_rng=comm_rng,
        fault_rng=np.zeros((N_FAULT_STREAMS, 4), dtype=np.uint64)
        if fault_rng is None
        else fault_rng,
        working=np.ones(n, dtype=np.bool_),
        alarm_step=np.full((h, w) if p.false_alarm_rate > 0 else (0, 0), -1, dtype=np.int64),
        sent=np.zeros((p.sent_kept, n if p.sent_kept else 0, N_LAYERS, h, w)),
        sent_in=np.full((p.sent_kept, n), -1, dtype=np.int64),
        sent_max=np.zeros((p.sent_kept, n, N_LAYERS)),
        ages=np.full((n, n) if p.sent_kept else (0, 0), -1, dtype=np.int64),
        corrupt_at=np.zeros((4, corrupted_cells), dtype=np.int64),
        corrupt_values=np.zeros((3, corrupted_cells)),
    )


def _example_types() -> tuple[types.Type, types.Type]:
    """numba types of a State and a KernelParams (the same for every config and world)."""
    cfg = preset("smoke")
    p = pack(cfg).kernel
    world = World(
        kinds=np.zeros((cfg.height, cfg.width), dtype=np.int8),
        victims=np.zeros((1, 2), dtype=np.int64),
        starts=np.zeros((cfg.n_drones, 2), dtype=np.int64),
    )
    return typeof(new_state(p, world, np.zeros(4, dtype=np.uint64))), typeof(p)


STATE_TYPE, PARAMS_TYPE = _example_types()


@structref.register
class StepContextType(types.StructRef):
    """numba type of :class:`StepContext`."""

    def preprocess_fields(self, fields):  # noqa: ANN001, ANN201 - numba's hook
        return tuple((name, types.unliteral(t)) for name, t in fields)


class StepContext(structref.StructRefProxy):
    """An episode's :class:`State` and :class:`~stigmarl.sim.params.KernelParams` by
    reference, for compiled calls from Python (made by :func:`step_context`)."""


structref.define_proxy(StepContext, StepContextType, ["state", "params"])
STEP_CONTEXT_TYPE = StepContextType([("state", STATE_TYPE), ("params", PARAMS_TYPE)])


@njit(cache=True)
def step_context(st: State, p: KernelParams) -> StepContext:
    """The :class:`StepContext` of ``st`` and ``p`` (the same arrays, not copies)."""
    ctx = structref.new(STEP_CONTEXT_TYPE)
    ctx.state = st
    ctx.params = p
    return ctx
