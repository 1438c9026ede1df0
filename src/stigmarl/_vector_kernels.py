"""Compiled kernels of :mod:`stigmarl.vector`: reset, step and read out ``B`` worlds in one call.

Each world is one :class:`~stigmarl.sim.state.StepContext` (its
:class:`~stigmarl.sim.state.State` and :class:`~stigmarl.sim.params.KernelParams` by
reference) in a ``numba.typed.List``; a kernel loops over the worlds and runs on each the very
:func:`~stigmarl.sim.episode.reset` / :func:`~stigmarl.sim.episode.tracked_step` that the
PettingZoo env's :class:`~stigmarl.sim.engine.Engine` runs, then copies what a learner reads
into batched arrays. (A separate module from :mod:`stigmarl.vector` so that editing the Python
class does not change the numba cache key, :mod:`stigmarl._jitcache`.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numba
import numpy as np
from numba import njit, prange, typed

from stigmarl.sim.episode import reset, tracked_step
from stigmarl.sim.maps import HAZARD, OBSTACLE
from stigmarl.sim.patch import write_obs
from stigmarl.sim.state import I_COLLIDED, I_ENTERED, STEP_CONTEXT_TYPE, current_fields

__all__ = [
    "BatchOut",
    "all_actions_valid",
    "compiled_global_states",
    "global_states",
    "global_states_threads",
    "new_world_list",
    "reset_all",
    "step_all",
    "step_all_threads",
]


class BatchOut(NamedTuple):
    """The arrays a batched reset or step fills (``B`` worlds, ``N`` drones, ``F`` observed
    features, ``R`` reward terms). A reset fills ``obs`` and ``state_index`` only."""

    cols: np.ndarray  # (F',) int64 observed columns of State.feats (the feature set)
    patch_radius: np.ndarray  # (1,) int64 the observed window's radius (-1: none)
    obs: np.ndarray  # (B, N, F) float32 observations (the window, then the columns)
    state_index: np.ndarray  # (B, N) int64 Table 3 states
    rewards: np.ndarray  # (B, N) float64 rewards of the step
    terms: np.ndarray  # (B, N, R) float64 reward terms of the step (REWARD_TERMS)
    flags: np.ndarray  # (B, N, 2) bool collided, entered_hazard in the step
    working: np.ndarray  # (B, N) bool the drone has not failed (a step's)


@njit(cache=True)
def all_actions_valid(actions: np.ndarray) -> bool:
    """Whether every entry of the C-contiguous int64 ``actions`` is in ``0..4``: the vector
    env's check in one pass (its numpy form took 2.4 us a B = 64 step)."""
    flat = actions.reshape(actions.size)
    for q in range(flat.size):
        if flat[q] < 0 or flat[q] > 4:
            return False
    return True


def new_world_list() -> typed.List:
    """An empty ``numba.typed.List`` of :class:`~stigmarl.sim.state.StepContext` (one per
    world, appended by the caller), as the kernels below take it."""
    return typed.List.empty_list(STEP_CONTEXT_TYPE)


@njit(cache=True, inline="always")
def _read_obs(st, p, b, out) -> None:
    """World ``b``'s observations (:func:`~stigmarl.sim.patch.write_obs`: the window of the
    ``patch`` feature set, then ``State.feats`` columns ``out.cols`` cast to float32, as
    :attr:`Engine.obs <stigmarl.sim.engine.Engine.obs>` casts) and Table 3 states."""
    fields = current_fields(st)
    write_obs(
        fields,
        st.kinds,
        st.pos,
        p.local,
        out.patch_radius[0],
        p.tau_max,
        st.feats,
        out.cols,
        out.obs[b],
    )
    for i in range(st.feats.shape[0]):
        out.state_index[b, i] = st.state_index[i]


@njit(cache=True)
def reset_all(ctxs, out) -> None:
    """The reset step (:func:`~stigmarl.sim.episode.reset`) of every world on its fresh state;
    fills ``out.obs`` and ``out.state_index``."""
    for b in range(len(ctxs)):
        ctx = ctxs[b]
        _reset_world(ctx.state, ctx.params, b, out)


@njit(cache=True, _nrt=False)
def _reset_world(st, p, b, out) -> None:  # noqa: ANN001
    """:func:`reset_all` of world ``b`` (no reference counting, as :func:`_step_world`)."""
    reset(st, p)
    _read_obs(st, p, b, out)


@njit(cache=True)
def step_all(ctxs, actions, t, out) -> None:
    """Step ``t`` of every world: ``actions (B, N) int64`` in ``0..4`` (checked by the
    caller), :func:`~stigmarl.sim.episode.tracked_step` on world ``b`` with row ``b``; fills
    every array of ``out``."""
    for b in range(len(ctxs)):
        ctx = ctxs[b]
        _step_world(ctx.state, ctx.params, actions, t, b, out)


@njit(cache=True, parallel=True)
def step_all_threads(ctxs, actions, t, out) -> None:
    """:func:`step_all` with the worlds shared among numba's threads (:mod:`stigmarl.threads`;
    each world's step is the same call, so the same bits). Paper config, 64 worlds, random
    actions, same host and hour: 174 us a step on 2 threads against 340 us on one (and 323
    us for :func:`step_all`)."""
    for b in prange(len(ctxs)):
        ctx = ctxs[np.int64(b)]  # (prange's index is unsigned, the list's signed)
        _step_world(ctx.state, ctx.params, actions, t, b, out)


@njit(cache=True, _nrt=False)
def _step_world(st, p, actions, t, b, out) -> None:  # noqa: ANN001
    """:func:`step_all` of world ``b``, compiled without reference counting.

    The typed list and the context's fields need numba's runtime, so :func:`step_all` keeps
    them and calls this (not inlined) per world: as in :func:`stigmarl.rollout._steps`, the
    inlined step kernels then make no reference count updates for the State's and
    KernelParams' arrays, and allocate nothing. Measured against b7e0c20's loop with
    reference counting (``benchmarks/ab_trees.py --what vector``, paper config, 64 worlds,
    random actions, 3 interleaved rounds, busy host, medians of the rounds' 10th
    percentiles): 798 -> 712 us per vector env step (1.12x, 0.80 -> 0.90 M agent-steps/s).
    """
    tracked_step(st, p, actions[b], t)
    _read_obs(st, p, b, out)
    for i in range(st.rewards.shape[0]):
        out.rewards[b, i] = st.rewards[i]
        for k in range(st.terms.shape[1]):
            out.terms[b, i, k] = st.terms[i, k]
        out.flags[b, i, 0] = st.ints[i, I_COLLIDED] != 0
        out.flags[b, i, 1] = st.ints[i, I_ENTERED] != 0
        out.working[b, i] = st.working[i]


@njit(cache=True)
def global_states(ctxs, t, out) -> None:
    """Every world's global state after ``t`` steps into ``out (B, 11, H, W) float32``
    (every entry written: it may come uninitialised), channel for channel as
    :meth:`stigmarl.env.StigmergyEnv.state`: the four layers (maximum over the drones' maps,
    clipped to ``[0, tau_max]``), obstacle, hazard, covered, victim unfound, victim found,
    drone count, battery left."""
    for b in range(len(ctxs)):
        _global_state(ctxs[b], t, b, out)


def compiled_global_states(ctxs: Any) -> Callable[[Any, int, np.ndarray], None]:
    """:func:`global_states` compiled for the world list ``ctxs``'s type, to be called
    without numba's dispatcher (the PettingZoo env's ``state()``, a call per step: the
    dispatcher's typing of the arguments is a tenth of a paper world's read-out). The caller
    passes exactly the compiled types: ``ctxs``, an ``int`` step and a C-contiguous writable
    ``(B, 11, H, W) float32`` ``out`` (the entry point does not check an array's type)."""
    return global_states.compile((numba.typeof(ctxs), numba.int64, numba.float32[:, :, :, ::1]))


@njit(cache=True, parallel=True)
def global_states_threads(ctxs, t, out) -> None:
    """:func:`global_states` with the worlds shared among numba's threads."""
    for b in prange(len(ctxs)):
        _global_state(ctxs[np.int64(b)], t, b, out)


@njit(cache=True, inline="always")
def _global_state(ctx, t, b, out) -> None:  # noqa: ANN001
    """World ``b``'s part of :func:`global_states`."""
    st = ctx.state
    p = ctx.params
    fields = current_fields(st)
    n_maps, n_layers, h, w = fields.shape
    for layer in range(n_layers):
        for r in range(h):
            for c in range(w):
                v = fields[0, layer, r, c]
                for m in range(1, n_maps):
                    v = max(v, fields[m, layer, r, c])
                out[b, layer, r, c] = np.float32(min(max(v, 0.0), p.tau_max))
    battery = np.float32((p.max_steps - t) / p.max_steps)
    for r in range(h):
        for c in range(w):
            kind = st.kinds[r, c]
            out[b, 4, r, c] = kind == OBSTACLE
            out[b, 5, r, c] = kind == HAZARD
            out[b, 6, r, c] = st.cover_step[r, c] >= 0
            v = st.victim_at[r, c]
            found = v >= 0 and st.detect_step[v] >= 0
            out[b, 7, r, c] = v >= 0 and not found
            out[b, 8, r, c] = found
            out[b, 9, r, c] = 0.0
            out[b, 10, r, c] = battery
    for i in range(st.pos.shape[0]):
        out[b, 9, st.pos[i, 0], st.pos[i, 1]] += 1.0
