"""Step-at-a-time driver of the compiled transition, for the PettingZoo env and for tests.

:class:`Engine` owns the episode state arrays and calls the same compiled
:func:`~stigmarl.sim.step.transition` that the whole-episode path uses, so the same world, seeds
and actions give the same trajectory through either. Its attributes follow the interface of
:class:`~stigmarl.sim.reference.ReferenceEngine`, which tests compare it against.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from stigmarl.config import EnvConfig
from stigmarl.errors import NoLiveEpisode
from stigmarl.sim.comm import Comm
from stigmarl.sim.episode import (
    check_fault_rngs,
    check_world,
    compiled_step,
    fault_states,
    metrics,
    reset,
)
from stigmarl.sim.maps import World
from stigmarl.sim.metrics import metric_names
from stigmarl.sim.params import N_FEATURES, pack
from stigmarl.sim.patch import write_obs
from stigmarl.sim.pcg64 import read_state, write_state
from stigmarl.sim.state import (
    C_COVERED,
    C_DETECTED,
    I_COLLIDED,
    I_ENTERED,
    I_NEW_CELLS,
    I_NEW_VICTIMS,
    State,
    current_fields,
    new_state,
    step_context,
)

__all__ = ["Engine"]


class _Views(NamedTuple):
    """Read-only views of an episode's :class:`~stigmarl.sim.state.State` arrays, made once
    at reset: the compiled step updates the arrays in place and the views show it, and a
    write through one (a drone moved by hand off the grid, which the kernels, without bounds
    checks, would follow out of the arrays) is numpy's ``ValueError``. ``Engine.state`` is
    the writable state itself."""

    pos: np.ndarray
    feats: np.ndarray
    state_index: np.ndarray
    rewards: np.ndarray
    terms: np.ndarray
    links: np.ndarray
    flag_ints: np.ndarray
    working: np.ndarray
    ages: np.ndarray


def _views(st: State) -> _Views:
    def read_only(a: np.ndarray) -> np.ndarray:
        view = a.view()
        view.flags.writeable = False
        return view

    flag_ints = st.ints[:, I_COLLIDED : I_ENTERED + 1]
    arrays = (st.pos, st.feats, st.state_index, st.rewards, st.terms, st.links, flag_ints)
    return _Views(*map(read_only, (*arrays, st.working, st.ages)))


class Engine:
    """Episode state and the compiled step (SPEC §2–§7, §11).

    Attributes after :meth:`reset` and each :meth:`step` (read-only views, copy to keep;
    ``covered``, ``detected`` and ``obs`` are new arrays):
        t: steps done; ``state``: the :class:`~stigmarl.sim.state.State`; ``pos (N, 2)``;
        ``covered (H, W) bool``; ``detected (V,) bool``; ``fields (M, 4, H, W)``;
        ``feature_values (N, F) float64``; ``obs (N, F') float32``; ``state_index (N,)``;
        ``rewards (N,)``; ``reward_terms (N, R)``; ``links (N, N)``.
    """

    def __init__(
        self,
        config: EnvConfig,
        features: str = "hybrid",
        comm: Comm | str = "global",
        dropout: float | None = None,
    ) -> None:
        self.config = config
        self.features = features
        self.comm = Comm.of(comm, dropout)
        self.params = pack(config, features, self.comm)
        self.kernel_params = self.params.kernel
        self._cols = self.params.cols
        self._all_cols = len(self._cols) == N_FEATURES
        self.t = 0
        self.world: World | None = None
        self.state: State | None = None
        self._views: _Views | None = None
        self._comm_rng: np.random.Generator | None = None
        self._comm_saved: dict | None = None
        self._actions = np.zeros(config.n_drones, dtype=np.int64)
        self._metric_names = metric_names(config)
        self._fault_rngs: tuple[np.random.Generator, ...] = ()
        self._fault_saved: list[dict] = []
        self._draws = False  # a step draws from the comm or fault generators (reset sets it)

    # ------------------------------------------------------------------ episode
    def reset(
        self,
        world: World,
        comm_rng: np.random.Generator,
        fault_rngs: Sequence[np.random.Generator] | None = None,
    ) -> None:
        """Place the drones on ``world.starts`` and run the post-move part of a step (§3).

        ``comm_rng`` is the stream of the link draws (local comm), ``fault_rngs`` the streams
        of the fault models (:data:`~stigmarl.seeding.FAULT_STREAMS` order; needed when one
        that draws is on), numpy Generators on PCG64; the compiled step draws from copies of
        their states, written back into them after every step that draws.
        """
        # every check and the new state first: a refused reset leaves the engine as it was
        check_world(self.config, world)
        faults = check_fault_rngs(self.config, fault_rngs)
        st_rng, saved = read_state(comm_rng, "comm_rng")
        fault_st = fault_states(faults)
        state = new_state(self.kernel_params, world, st_rng, fault_st[0])
        self.world = world
        self._comm_rng = comm_rng
        self._comm_saved = saved
        self._fault_rngs = faults
        self.state = state
        self._views = _views(state)
        self._fault_saved = fault_st[1]
        self._draws = self.comm.local or bool(faults)  # a step draws from a generator
        self._ctx = step_context(self.state, self.kernel_params)
        self._step_fn = compiled_step(self._ctx)
        self.t = 0
        reset(self.state, self.kernel_params)
        self._sync_comm_rng()

    def step(self, actions: np.ndarray) -> None:
        """Advance one step with ``actions`` ``(N,)`` in ``0..4`` (N, S, W, E, HOVER)."""
        if self.state is None:
            raise NoLiveEpisode("step() before reset()")
        if self.t >= self.config.max_steps:
            raise NoLiveEpisode(f"episode is over: all {self.config.max_steps} steps are done")
        acts = np.asarray(actions)
        if acts.shape != self._actions.shape or acts.dtype.kind not in "iub":
            raise ValueError(
                f"actions: expected {self.config.n_drones} integers in 0..4, got {actions!r}"
            )
        if self.comm.local and (acts.min() < 0 or acts.max() > 4):
            # checked before the link draws so a refused step leaves the comm stream alone
            raise ValueError("actions: every action must be in 0..4 (N, S, W, E, HOVER)")
        self._actions[:] = acts  # the compiled step's argument type (compiled_step)
        # the kernel checks the action range before it changes anything else
        self._step_unchecked(self._actions)

    def _step_unchecked(self, actions: np.ndarray) -> None:
        """:meth:`step` without its checks, for a caller in this package that has made them
        (the PettingZoo env's step): an episode under way and not over, ``actions (N,) int64``
        C-contiguous and writable with every action in ``0..4``. Private because nothing is
        checked: a step past the episode's end or a short ``actions`` reads and writes outside
        the state's arrays (the compiled step does no bounds checks, and is called through its
        entry point, :func:`~stigmarl.sim.episode.compiled_step`, which reads any array as
        that type). With it and the env's
        one-call action picker, the PettingZoo env step took 24.5 against 27.2 us
        (``benchmarks/ab_trees.py --what env``, 3 interleaved rounds, busy host, medians of
        the rounds' 10th percentiles; b7e0c20: 29.4 us)."""
        if self._draws:
            if self.comm.local:  # the generator may have been drawn from since (one
                st_rng, self._comm_saved = read_state(self._comm_rng, "comm_rng")  # stream)
                self.state.comm_rng[:] = st_rng
            if self._fault_rngs:
                states, self._fault_saved = fault_states(self._fault_rngs)
                self.state.fault_rng[:] = states
        self._step_fn(self._ctx, actions, self.t + 1)
        self.t += 1
        if self._draws:
            self._sync_comm_rng()

    def _sync_comm_rng(self) -> None:
        # local comm and the fault models draw from the state's copies; keep the generators
        # in step with them
        if self.comm.local:
            write_state(self._comm_rng, self.state.comm_rng, self._comm_saved)
        if self._fault_rngs:
            for rng, row, saved in zip(
                self._fault_rngs, self.state.fault_rng, self._fault_saved, strict=False
            ):
                write_state(rng, row, saved)

    # ------------------------------------------------------------------ views
    @property
    def fields(self) -> np.ndarray:
        """``(M, 4, H, W)`` current pheromone map(s)."""
        view = current_fields(self.state)
        view.flags.writeable = False
        return view

    @property
    def pos(self) -> np.ndarray:
        """``(N, 2) int64`` drone cells."""
        return self._views.pos

    @property
    def feature_values(self) -> np.ndarray:
        """``(N, F) float64`` every feature of FEATURE_NAMES."""
        return self._views.feats

    @property
    def state_index(self) -> np.ndarray:
        """``(N,) int64`` Table 3 states."""
        return self._views.state_index

    @property
    def rewards(self) -> np.ndarray:
        """``(N,) float64`` rewards of the last step."""
        return self._views.rewards

    @property
    def reward_terms(self) -> np.ndarray:
        """``(N, R) float64`` reward terms (REWARD_TERMS) of the last step."""
        return self._views.terms

    @property
    def links(self) -> np.ndarray:
        """``(N, N) bool`` links up in the last step."""
        return self._views.links

    @property
    def obs(self) -> np.ndarray:
        """``(N, F') float32`` observations of the feature set (a new array; with the
        ``patch`` feature set its window first, :func:`~stigmarl.sim.patch.write_obs`)."""
        radius = self.params.patch_radius
        if radius >= 0:
            st = self.state
            out = np.empty((st.pos.shape[0], self.params.obs_size), dtype=np.float32)
            fields = st.bufs[st.cur[0]]
            write_obs(
                fields,
                st.kinds,
                st.pos,
                self.comm.local,
                radius,
                self.config.tau_max,
                st.feats,
                self._cols,
                out,
            )
            return out
        if self._all_cols:
            return self.feature_values.astype(np.float32)
        return self.feature_values.take(self._cols, axis=1).astype(np.float32)

    @property
    def covered(self) -> np.ndarray:
        """``(H, W) bool`` cells covered so far (a new array)."""
        return self.state.cover_step >= 0

    @property
    def detected(self) -> np.ndarray:
        """``(V,) bool`` victims detected so far (a new array)."""
        return self.state.detect_step >= 0

    @property
    def step_flags(self) -> np.ndarray:
        """``(N, 2) bool`` (collided, entered_hazard) of the last step."""
        return self._views.flag_ints.astype(bool)

    @property
    def step_flag_ints(self) -> np.ndarray:
        """``(N, 2) int64`` the same flags as 0/1 (a view: read it before the next step)."""
        return self._views.flag_ints

    @property
    def collided(self) -> np.ndarray:
        """``(N,) bool`` collisions of the last step."""
        return self.state.ints[:, I_COLLIDED].astype(bool)

    @property
    def entered_hazard(self) -> np.ndarray:
        """``(N,) bool`` hazard entries of the last step."""
        return self.state.ints[:, I_ENTERED].astype(bool)

    @property
    def new_cells(self) -> np.ndarray:
        """``(N,)`` cells credited to each drone in the last step (or at reset)."""
        return self.state.ints[:, I_NEW_CELLS].copy()

    @property
    def new_victims(self) -> np.ndarray:
        """``(N,)`` victims credited to each drone in the last step (or at reset)."""
        return self.state.ints[:, I_NEW_VICTIMS].copy()

    @property
    def working(self) -> np.ndarray:
        """``(N,) bool`` drones that have not failed (a view)."""
        return self._views.working

    @property
    def alarms(self) -> np.ndarray:
        """``(K, 2) int64`` cells where a false alarm was raised in the last step (or at
        reset), row-major."""
        if self.state.alarm_step.size == 0:
            return np.zeros((0, 2), dtype=np.int64)
        return np.argwhere(self.state.alarm_step == self.t)

    @property
    def ages(self) -> np.ndarray:
        """``(N, N) int64`` age in steps of the map drone ``i`` merged from drone ``j`` in
        the last step, -1 none (a view; all -1 without message delay and map corruption)."""
        if self.state.ages.size == 0:
            return np.full(self.state.links.shape, -1, dtype=np.int64)
        return self._views.ages

    @property
    def n_covered(self) -> int:
        """Covered non-obstacle cells."""
        return int(self.state.counters[C_COVERED])

    @property
    def n_detected(self) -> int:
        """Detected victims."""
        return int(self.state.counters[C_DETECTED])

    def metrics(self) -> dict:
        """The §10 per-run record so far, with ``coverage_curve`` up to step ``t`` (every
        step, once every drone has failed: the episode is over)."""
        if self.state is None:
            raise NoLiveEpisode("metrics() before reset()")
        out = metrics(self.state, self.config.max_steps, self._metric_names)
        curve = self.state.curve[: self.t].copy()
        if not self.state.working.any():
            # every drone has failed: nothing changes any more, so the rest of the curve is
            # its last value (what the whole-episode loop records)
            last = curve[-1] if self.t else self.n_covered / self.state.counters[2] * 100.0
            curve = np.concatenate([curve, np.full(self.config.max_steps - self.t, last)])
        out["coverage_curve"] = curve
        return out
