"""Whole episodes in compiled code: any registered method on the simulator.

:func:`run_episode` is the fast path that training, evaluation, ``run`` and experiments use:
one call simulates ``max_steps`` steps of a method (a :mod:`stigmarl.methods` row) and returns
the §10 metrics and the coverage curve. The loop itself, :func:`_rollout`, is compiled once
(and cached) for every method: it takes the method's decision kernel and hook as numba
first-class functions of fixed signatures (:mod:`stigmarl.policies.memory`), so a method
defined outside the package runs in it like a built-in one, without recompiling the loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit, types

from stigmarl.config import EnvConfig
from stigmarl.methods import Method, check_q_tables, get_method
from stigmarl.policies.memory import (
    MEMORY_TYPE,
    Memory,
    _check_types,
    after_at,
    decide_at,
    kernel_addresses,
    new_context,
)
from stigmarl.sim.comm import Comm
from stigmarl.sim.episode import (
    EpisodeResult,
    check_fault_rngs,
    check_world,
    fault_states,
    metrics,
    reset,
    tracked_step,
)
from stigmarl.sim.maps import World
from stigmarl.sim.metrics import metric_names
from stigmarl.sim.params import KernelParams, Params, pack
from stigmarl.sim.pcg64 import read_state, write_state
from stigmarl.sim.state import PARAMS_TYPE, STATE_TYPE, State, new_state

__all__ = ["EpisodeResult", "Learning", "run_episode"]

_ROLLOUT_SIGNATURE = types.void(
    types.intp[::1],
    types.boolean,
    STATE_TYPE,
    PARAMS_TYPE,
    MEMORY_TYPE,
    types.int64[:, :, ::1],
    types.int64[:, ::1],
)


@njit(cache=True, inline="always")
def _record(dst: np.ndarray, src: np.ndarray) -> None:
    """``dst[...] = src``, element by element (an array assignment needs numba's runtime)."""
    flat = dst.reshape(dst.size)
    for k, x in enumerate(src.reshape(src.size)):
        flat[k] = x


@njit(cache=True, _nrt=False)
def _steps(decide, after, has_after, ctx, st, p, actions, trace_pos, trace_act):
    """The loop of :func:`_rollout`, compiled without reference counting.

    It allocates nothing and every array it reads is held by its caller, so numba's
    reference counting (an update per array of the State and KernelParams tuples, wherever
    the inlined step kernels take them apart) is pure overhead here; without it the step
    kernels may not allocate (``State.lone`` is their one scratch array) nor assign whole
    arrays (:func:`_record`). Measured against the same loop with reference counting
    (c52bdad), 5 interleaved rounds of 100 paper episodes, random actions, busy host,
    median (min): full state 3.89 (3.61) vs 4.20 (3.96) ms, lazy 2.82 (2.62) vs 3.15
    (2.91) ms; 557494d 3.78 (3.59) and 2.69 (2.54) ms.
    """
    tracing = trace_pos.shape[0] > 0
    reset(st, p)
    if has_after:
        after(ctx, actions, 0)
    if tracing:
        _record(trace_pos[0], st.pos)
    for t in range(1, p.max_steps + 1):
        decide(ctx, actions)
        tracked_step(st, p, actions, t)
        if has_after:
            after(ctx, actions, t)
        if tracing:
            _record(trace_pos[t], st.pos)
            _record(trace_act[t - 1], actions)


@njit(_ROLLOUT_SIGNATURE, cache=True)
def _rollout(kernels, has_after, st, p, mem, trace_pos, trace_act):
    """Reset, then ``p.max_steps`` steps: the method's decision kernel, the step, and its hook
    (only when ``has_after``), the kernels reading the episode through one
    :class:`~stigmarl.policies.memory.Context`. Private: it checks nothing (the kernels run
    without bounds checks), :func:`run_episode` makes its inputs and checks them.

    ``kernels`` are the addresses of the method's two kernels
    (:func:`~stigmarl.policies.memory.kernel_addresses`). ``trace_pos (T + 1, N, 2)`` and
    ``trace_act (T, N)`` record the trajectory when their first dimension is non-zero.
    """
    decide = decide_at(kernels[0], kernels[1])
    after = after_at(kernels[2], kernels[3])
    actions = np.zeros(st.pos.shape[0], dtype=np.int64)
    ctx = new_context(st, p, mem)
    _steps(decide, after, has_after, ctx, st, p, actions, trace_pos, trace_act)


@dataclass(frozen=True)
class Learning:
    """What a training episode needs besides the Q-tables (SPEC §8).

    Attributes:
        epsilon: exploration probability of this episode.
        learning_rate, discount: Q-learning step size and discount.
        explore_rng: stream of the exploration draws.
        touched: ``(T, S) bool`` marks of updated rows, updated in place.
    """

    epsilon: float
    learning_rate: float
    discount: float
    explore_rng: np.random.Generator
    touched: np.ndarray


def run_episode(
    config: EnvConfig,
    world: World,
    method: str | Method = "random",
    *,
    policy_rng: np.random.Generator,
    comm_rng: np.random.Generator | None = None,
    comm: Comm | str = "global",
    dropout: float | None = None,
    q: np.ndarray | None = None,
    learning: Learning | None = None,
    explore_rng: np.random.Generator | None = None,
    fault_rngs: Sequence[np.random.Generator] | None = None,
    trace: bool = False,
    params: Params | None = None,
    full_state: bool = False,
) -> EpisodeResult:
    """Simulate one whole episode of ``method`` in compiled code; its metrics and curve.

    Args:
        config: the world's parameters.
        world: the map (see :func:`~stigmarl.sim.maps.generate_world`).
        method: a registered method name or row (:mod:`stigmarl.methods`).
        policy_rng: stream of the policy's draws (actions, tie-breaks, noise).
        comm_rng: stream of the link draws; required in local comm. Both are numpy
            Generators on PCG64 (``np.random.default_rng``, :func:`stigmarl.seeding.stream`);
            they advance by the draws made, as if drawn from directly (also when one
            generator is passed twice).
        comm, dropout: the communication setting (a :class:`~stigmarl.sim.comm.Comm`, or a
            mode name and its dropout), SPEC §6.
        q: ``(T, S, 5) float64`` Q-tables of a learned method (``T`` = drones, or 1 shared).
        learning: train ``q`` in place during the episode (epsilon-greedy, SPEC §8).
        explore_rng: stream of a learned method's exploration draws in evaluation, when the
            config's ``eval_epsilon`` is above 0 (then required; not drawn from otherwise).
        fault_rngs: the streams of the fault models, one generator per
            :data:`~stigmarl.seeding.FAULT_STREAMS` name, distinct from the other streams;
            required when the config switches on a model that draws (not drawn from
            otherwise).
        trace: also return the positions and actions of every step.
        params: pre-packed parameters (saves packing when running many episodes); must have
            been packed from ``config`` for the method's feature set and for ``comm``.
        full_state: compute everything the env would (the comm layer and every observation),
            not only what the method reads; the results are the same either way.
    """
    m = get_method(method)
    if m.deep:
        raise ValueError(
            f"method: {m.name!r} is a deep method, run by its model "
            "(stigmarl.deep.rollout.run_episode)"
        )
    comm_value = Comm.of(comm, dropout)
    features = m.features or "hybrid"
    if params is None:
        params = pack(config, features, comm_value)
    elif params.comm != comm_value or (m.learned and params.features != features):
        raise ValueError(
            f"params: packed for features={params.features!r}, comm={params.comm}, but the "
            f"run has method {m.name!r} (features={features!r}), comm={comm_value}"
        )
    elif params.config is not config and params.config != config:
        theirs, ours = params.config.to_dict(every_key=True), config.to_dict(every_key=True)
        keys = ", ".join(k for k in ours if theirs[k] != ours[k])
        raise ValueError(f"params: packed from another config (keys that differ: {keys})")
    # Compute only what the method reads: no decision (stigmergy: tau_v, tau_c, tau_r; Q:
    # Table 3 states, no tau_m) and no metric reads the comm layer; rule-based methods read no
    # observation; rl_only / no_gradient states need no cone. The results are identical.
    kp: KernelParams = params.kernel if full_state else params.lazy(m.observes)
    if kp.local and comm_rng is None:
        raise ValueError("comm_rng: local comm needs a generator for the link draws")
    check_world(config, world)
    n = world.starts.shape[0]
    if m.learned:
        check_q_tables(m, q, n, params.n_states)
    elif learning is not None:
        raise ValueError(f"learning: only a learned method learns, not {m.name!r}")
    # The generators' PCG64 states go in as plain arrays (a Generator argument costs ~20 us
    # per call) and back into the generators after the episode. One generator passed as two
    # streams gets one state array, so its draws interleave as if drawn from directly.
    states: dict[int, tuple[np.random.Generator, np.ndarray, dict]] = {}

    def state_of(rng: np.random.Generator, name: str) -> np.ndarray:
        if id(rng) not in states:
            states[id(rng)] = (rng, *read_state(rng, name))
        return states[id(rng)][1]

    policy_st = state_of(policy_rng, "policy_rng")
    comm_st = state_of(comm_rng, "comm_rng") if kp.local else np.zeros(4, dtype=np.uint64)
    faults = check_fault_rngs(config, fault_rngs)
    if any(id(f) in states for f in faults) or len({id(f) for f in faults}) < len(faults):
        raise ValueError("fault_rngs: each fault stream must be a generator of its own")
    fault_st, fault_saved = fault_states(faults)
    st = new_state(kp, world, comm_st, fault_st)
    mem = m.memory(kp, world, policy_st)
    if m.learned:
        mem = _with_q(mem, q, learning, state_of)
        if learning is None and kp.eval_epsilon > 0.0:
            if explore_rng is None:
                raise ValueError(
                    "explore_rng: eval_epsilon > 0 needs a generator for the exploration draws"
                )
            mem = mem._replace(
                explore_rng=state_of(explore_rng, "explore_rng"), epsilon=kp.eval_epsilon
            )
    t_max = config.max_steps
    trace_pos = np.zeros((t_max + 1 if trace else 0, n, 2), dtype=np.int64)
    trace_act = np.zeros((t_max if trace else 0, n), dtype=np.int64)
    try:
        _run(m, st, kp, mem, trace_pos, trace_act)
    finally:
        for rng, arr, saved in states.values():
            write_state(rng, arr, saved)
        for rng, row, saved in zip(faults, fault_st, fault_saved, strict=False):
            write_state(rng, row, saved)
    return EpisodeResult(
        metrics=metrics(st, t_max, metric_names(config)),
        coverage_curve=st.curve,
        positions=trace_pos if trace else None,
        actions=trace_act if trace else None,
    )


def _with_q(mem: Memory, q: np.ndarray, learning: Learning | None, state_of) -> Memory:  # noqa: ANN001
    """The memory of a learned method with its tables (and the learning settings)."""
    if not (q.dtype == np.float64 and q.flags.c_contiguous and q.flags.writeable):
        raise ValueError("q: Q-tables must be a writable C-contiguous float64 array")
    if learning is None:
        return mem._replace(q=q)
    touched = learning.touched
    if touched.dtype != np.bool_ or touched.shape != q.shape[:2]:
        raise ValueError(
            f"learning.touched: expected a bool array of shape {q.shape[:2]}, "
            f"got {touched.dtype} {touched.shape}"
        )
    return mem._replace(
        q=q,
        touched=touched,
        learning=True,
        epsilon=float(learning.epsilon),
        learning_rate=float(learning.learning_rate),
        discount=float(learning.discount),
        explore_rng=state_of(learning.explore_rng, "learning.explore_rng"),
    )


def _run(
    m: Method,
    st: State,
    kp: KernelParams,
    mem: Memory,
    trace_pos: np.ndarray,
    trace_act: np.ndarray,
) -> None:
    try:
        kernels = kernel_addresses(*m.kernels)
        _rollout(kernels, m.after is not None, st, kp, mem, trace_pos, trace_act)
    except TypeError:
        _check_types(st, kp, mem)  # names the offending field, else re-raise
        raise
