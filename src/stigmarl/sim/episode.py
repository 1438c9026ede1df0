"""An episode's reset, its tracked steps and the per-run metrics of SPEC §10.

:func:`reset` and :func:`tracked_step` are the two compiled calls every driver makes: the
whole-episode loop of :mod:`stigmarl.rollout` and the step-at-a-time
:class:`~stigmarl.sim.engine.Engine`. Each keeps the §10 running statistics in the state.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit

from stigmarl.config import EnvConfig
from stigmarl.seeding import FAULT_STREAMS
from stigmarl.sim.maps import OBSTACLE, World
from stigmarl.sim.metrics import METRIC_NAMES, draws_faults
from stigmarl.sim.params import KernelParams
from stigmarl.sim.pcg64 import read_state
from stigmarl.sim.state import (
    C_COVERED,
    C_DETECTED,
    C_FREE,
    I_COLLIDED,
    I_ENTERED,
    N_FAULT_STREAMS,
    S_COLLISIONS,
    S_COVERAGE_AT_FAILURE,
    S_FALSE_ALARMS,
    S_FIRST_FAILURE,
    S_FIRST_VICTIM,
    S_HAZARD,
    S_LOST,
    S_RETURN,
    S_STEPS_90,
    State,
    StepContext,
)
from stigmarl.sim.step import draw_links, post_move, transition

__all__ = [
    "METRIC_NAMES",
    "EpisodeResult",
    "check_world",
    "compiled_step",
    "context_step",
    "metrics",
    "reset",
    "tracked_step",
]


@njit(cache=True, inline="always")
def _coverage_pct(st: State) -> float:
    return st.counters[C_COVERED] / st.counters[C_FREE] * 100.0


@njit(cache=True, inline="always")
def reset(st: State, p: KernelParams) -> None:
    """The reset step on a fresh state (§3, §11): the link draws, the post-move part at
    step 0, and the start of the §10 statistics (a victim or 90 % coverage at step 0)."""
    st.counters[C_COVERED] = 0
    st.counters[C_DETECTED] = 0
    stats = st.stats
    stats[:] = 0.0  # (the reset step's false alarms count)
    stats[S_FIRST_FAILURE] = -1.0
    draw_links(st, p, True)
    post_move(st, p, 0)
    stats[S_FIRST_VICTIM] = 0.0 if st.counters[C_DETECTED] > 0 else -1.0
    stats[S_STEPS_90] = 0.0 if _coverage_pct(st) >= 90.0 else -1.0


@njit(cache=True, inline="always")
def tracked_step(st: State, p: KernelParams, actions: np.ndarray, t: int) -> None:
    """Step ``t`` (:func:`~stigmarl.sim.step.transition`), then add its collisions, hazard
    entries and rewards to the statistics and record its coverage %."""
    transition(st, p, actions, t)
    stats = st.stats
    step_return = 0.0
    for i in range(st.ints.shape[0]):
        stats[S_COLLISIONS] += st.ints[i, I_COLLIDED]
        stats[S_HAZARD] += st.ints[i, I_ENTERED]
        step_return += st.rewards[i]
    stats[S_RETURN] += step_return
    cov = _coverage_pct(st)
    st.curve[t - 1] = cov
    if stats[S_FIRST_VICTIM] < 0 and st.counters[C_DETECTED] > 0:
        stats[S_FIRST_VICTIM] = t
    if stats[S_STEPS_90] < 0 and cov >= 90.0:
        stats[S_STEPS_90] = t
    if stats[S_FIRST_FAILURE] < 0 and stats[S_LOST] > 0:
        stats[S_FIRST_FAILURE] = t
        stats[S_COVERAGE_AT_FAILURE] = cov


@njit(cache=True)
def context_step(ctx: StepContext, actions: np.ndarray, t: int) -> None:
    """:func:`tracked_step` on a :class:`~stigmarl.sim.state.StepContext` (the Engine's
    per-step call from Python: one reference to unbox instead of every array)."""
    _tracked_step_nrt_free(ctx.state, ctx.params, actions, t)


@njit(cache=True, _nrt=False)
def _tracked_step_nrt_free(st: State, p: KernelParams, actions: np.ndarray, t: int) -> None:
    """:func:`tracked_step` compiled without reference counting (the context's fields need
    numba's runtime, so :func:`context_step` reads them and calls this): as in
    :func:`stigmarl.rollout._steps`, the inlined step kernels then make no reference count
    updates for the State's and KernelParams' arrays, and allocate nothing. The Engine's
    step call from Python took 11.1 against 10.1 us with it (paper config, random actions,
    medians of two separate runs); the PettingZoo env step with it and the env's own
    trims (``Engine._step_unchecked``), against b7e0c20 (``benchmarks/ab_trees.py --what
    env``, 3 interleaved rounds, busy host, medians of the rounds' 10th percentiles): 29.6 ->
    25.2 us (1.18x)."""
    tracked_step(st, p, actions, t)


_ACTIONS_TYPE = numba.typeof(np.zeros(1, dtype=np.int64))
"""numba's type of the step's actions: ``(N,) int64``, C-contiguous and writable."""


def compiled_step(ctx: StepContext) -> Callable[[StepContext, np.ndarray, int], None]:
    """:func:`context_step` compiled for ``ctx``'s type, to be called without numba's
    dispatcher (the Engine's step): the dispatcher types every argument of every call (0.46
    against 1.72 us for a call of an empty kernel with these arguments, this host,
    2026-12-25), this entry point only converts them to the compiled types. So the caller
    must pass exactly those types: this context, ``(N,) int64`` C-contiguous writable
    actions and an ``int`` step (the entry point does not check an array's type or layout:
    it would read an ``int32`` or strided array as if it were one)."""
    return context_step.compile((numba.typeof(ctx), _ACTIONS_TYPE, numba.int64))


def metrics(
    st: State, max_steps: int, names: tuple[str, ...] = METRIC_NAMES
) -> dict[str, float | int | bool | None]:
    """The §10 per-run record from the state's running statistics: the metrics ``names``
    (:func:`~stigmarl.sim.metrics.metric_names` of the run's config), in that order."""
    stats, counters = st.stats, st.counters
    n_victims = st.detect_step.shape[0]
    first = int(stats[S_FIRST_VICTIM])
    s90 = int(stats[S_STEPS_90])
    values = {
        "coverage_pct": int(counters[C_COVERED]) / int(counters[C_FREE]) * 100.0,
        "victims_pct": int(counters[C_DETECTED]) / n_victims * 100.0 if n_victims else 0.0,
        "first_victim_step": first if first >= 0 else max_steps,
        "first_victim_found": first >= 0,
        "steps_to_90_coverage": s90 if s90 >= 0 else max_steps,
        "collisions": int(stats[S_COLLISIONS]),
        "hazard_entries": int(stats[S_HAZARD]),
        "team_return": float(stats[S_RETURN]),
        "false_alarms": int(stats[S_FALSE_ALARMS]),
        "drones_lost": int(stats[S_LOST]),
        "coverage_at_first_failure": (
            float(stats[S_COVERAGE_AT_FAILURE]) if stats[S_FIRST_FAILURE] >= 0 else None
        ),
    }
    return {k: values[k] for k in names}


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


def check_fault_rngs(
    config: EnvConfig, fault_rngs: Sequence[np.random.Generator] | None
) -> tuple[np.random.Generator, ...]:
    """The fault streams of a run of ``config``: ``()`` when no model that draws is on (the
    streams are then not drawn from), else ``fault_rngs`` as a tuple, which must hold one
    generator per :data:`~stigmarl.seeding.FAULT_STREAMS` name (``ValueError`` otherwise)."""
    if not draws_faults(config):
        return ()
    if fault_rngs is None:
        raise ValueError("fault_rngs: the config's fault models need their streams")
    faults = tuple(fault_rngs)
    if len(faults) != len(FAULT_STREAMS):
        raise ValueError(
            f"fault_rngs: expected {len(FAULT_STREAMS)} generators ({', '.join(FAULT_STREAMS)})"
            f", got {len(faults)}"
        )
    return faults


def fault_states(faults: Sequence[np.random.Generator]) -> tuple[np.ndarray, list[dict]]:
    """``(N_FAULT_STREAMS, 4) uint64`` PCG64 states of ``faults`` (zeros for none) and what
    :func:`~stigmarl.sim.pcg64.write_state` needs to write each back."""
    out = np.zeros((N_FAULT_STREAMS, 4), dtype=np.uint64)
    saved = []
    for k, (rng, name) in enumerate(zip(faults, FAULT_STREAMS, strict=False)):
        out[k], keep = read_state(rng, f"fault_rngs[{name}]")
        saved.append(keep)
    return out, saved


def check_world(config: EnvConfig, world: World) -> None:
    """Raise ``ValueError`` when ``world`` does not fit ``config`` (size, drone count), its
    ``kinds`` are not an ``(H, W) int8`` array, or it places a victim or a drone start off the
    grid or a start on an obstacle (the kernels index without bounds checks).
    """
    kinds = world.kinds
    if not (isinstance(kinds, np.ndarray) and kinds.dtype == np.int8 and kinds.ndim == 2):
        got = f"{kinds.dtype} {kinds.shape}" if isinstance(kinds, np.ndarray) else type(kinds)
        raise ValueError(f"world: kinds must be an (H, W) int8 array of cell kinds, got {got}")
    h, w = world.shape
    if (h, w) != (config.height, config.width):
        raise ValueError(
            f"world: {h} x {w} map does not match the {config.height} x {config.width} config"
        )
    if world.starts.shape[0] != config.n_drones:
        raise ValueError(
            f"world: {world.starts.shape[0]} drone starts, config has {config.n_drones} drones"
        )
    for name, cells in (("victims", world.victims), ("starts", world.starts)):
        if cells.ndim != 2 or cells.shape[1] != 2:
            raise ValueError(
                f"world: {name} must be an (n, 2) array of (row, col), got shape {cells.shape}"
            )
        # (a loop over the few cells as Python numbers: about 1 us, against about 10 us for
        # the numpy reductions, a per-episode cost)
        if not all(0 <= r < h and 0 <= c < w for r, c in cells.tolist()):
            raise ValueError(f"world: {name} has a cell off the {h} x {w} grid")
    on_obstacle = [(r, c) for r, c in world.starts.tolist() if kinds[int(r), int(c)] == OBSTACLE]
    if on_obstacle:
        raise ValueError(f"world: a drone starts on an obstacle at {on_obstacle[0]}")
