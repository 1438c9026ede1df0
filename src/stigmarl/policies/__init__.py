"""The methods of SPEC §8: compiled decision kernels and Python policy objects.

The decision rules live in :mod:`stigmarl.policies.kernels`, compiled, and the whole-episode
fast path (:func:`~stigmarl.sim.episode.run_episode`) calls them directly. The classes here
call the *same* kernels with the same arrays, read off a
:class:`~stigmarl.env.StigmergyEnv`, so that for the same world and streams::

    obs, infos = env.reset(seed=s)
    policy = make_policy(name, env, np.random.default_rng(k))
    while env.agents:
        obs, rewards, terminations, truncations, infos = env.step(policy.act(obs, infos))

gives exactly the trajectory of ``run_episode(..., policy=name,
policy_rng=np.random.default_rng(k), comm_rng=env_streams(s)[1])``.

This module must stay importable while :mod:`stigmarl.env` is still being imported
(``env -> sim.engine -> sim.episode -> policies.kernels`` runs this file first), so it never
imports the env, the engine or the episode loop at import time.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import numpy as np

from stigmarl.policies.kernels import (
    frontier_actions,
    greedy_actions,
    label_components,
    random_actions,
    stigmergy_actions,
    update_known,
)
from stigmarl.sim.params import n_states
from stigmarl.sim.pcg64 import read_state, write_state

if TYPE_CHECKING:
    from stigmarl.env import StigmergyEnv
    from stigmarl.sim.engine import Engine

__all__ = [
    "POLICY_NAMES",
    "FrontierPolicy",
    "Policy",
    "QPolicy",
    "RandomPolicy",
    "StigmergyPolicy",
    "make_policy",
]

POLICY_NAMES = ("random", "frontier", "stigmergy", "q")
"""Names :func:`make_policy` accepts; the same as the compiled loop's policies."""


class Policy:
    """A decision rule driving every drone of one :class:`~stigmarl.env.StigmergyEnv`.

    Call :meth:`act` exactly once per env step: once after ``reset()`` and once after each
    ``step()`` that leaves the episode running. The random draws a policy makes are those of
    one compiled step, so skipping or repeating a call shifts its stream away from
    :func:`~stigmarl.sim.episode.run_episode`; the local-comm frontier also keeps per-drone
    records that are updated once per step, and raises ``RuntimeError`` when the calls are
    out of step with the env.

    Attributes:
        name: the method name (SPEC §8), one of :data:`POLICY_NAMES`.
        env: the env the policy reads (positions, maps, coverage through ``env.engine``).
        rng: the policy stream (actions, tie-breaks, noise); drawn from in drone order. A
            numpy Generator on PCG64 (``np.random.default_rng``, :func:`stigmarl.seeding.stream`).
    """

    name: str = ""

    def __init__(self, env: StigmergyEnv, rng: np.random.Generator) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        read_state(rng, "rng")  # the kernels draw PCG64 (raises ValueError for another one)
        self.env = env
        self.rng = rng
        self._agents = list(env.possible_agents)
        self._index = {a: i for i, a in enumerate(self._agents)}
        self._actions = np.zeros(len(self._agents), dtype=np.int64)

    def act(self, observations: dict[str, Any], infos: dict[str, dict[str, Any]]) -> dict[str, int]:
        """The actions ``0..4`` (N, S, W, E, HOVER) of every live agent, keyed like ``env.agents``.

        Args:
            observations: the env's latest observations (per agent).
            infos: the env's latest infos (per agent); :class:`QPolicy` reads
                ``infos[agent]["state_index"]``.

        Returns an empty dict, without drawing, once the episode is over.
        """
        engine = self.env.engine
        if engine.world is None:
            raise RuntimeError(f"{type(self).__name__}.act() before env.reset()")
        if not self.env.agents:
            return {}
        self._decide(engine, observations, infos, self._actions)
        acts = self._actions.tolist()
        return {a: acts[self._index[a]] for a in self.env.agents}

    def _decide(self, engine: Engine, observations: dict[str, Any],
                infos: dict[str, dict[str, Any]], actions: np.ndarray) -> None:  # fmt: skip
        """Fill ``actions (N,) int64`` for all drones (one compiled step's draws)."""
        raise NotImplementedError

    @contextmanager
    def _stream(self) -> Iterator[np.ndarray]:
        """``self.rng``'s PCG64 state for a kernel, written back into ``self.rng`` after."""
        st, saved = read_state(self.rng, "rng")
        try:
            yield st
        finally:
            write_state(self.rng, st, saved)


class RandomPolicy(Policy):
    """``random`` (SPEC §8): uniform over the 5 actions, ``floor(5 u)`` with one draw per drone."""

    name = "random"

    def _decide(self, engine: Engine, observations: dict[str, Any],
                infos: dict[str, dict[str, Any]], actions: np.ndarray) -> None:  # fmt: skip
        with self._stream() as st:
            random_actions(actions.shape[0], st, actions)


class FrontierPolicy(Policy):
    """``frontier`` (SPEC §8): one BFS step towards the nearest uncovered reachable cell.

    In ``global`` comm "uncovered" is the env's ground truth ``engine.covered``. In ``local``
    comm every drone keeps its own ``(H, W)`` record of the cells it has seen, OR-merged over
    the links that are up; the records start at the first :meth:`act` of an episode (step 0)
    and take one :func:`~stigmarl.policies.kernels.update_known` per call, exactly as the
    compiled loop updates them once after reset and once after every step. So in ``local``
    comm :meth:`act` raises ``RuntimeError`` when it is called twice in one step, when a step
    was skipped, or when the first call of an episode comes after step 0. (A repeated call
    at step 0 cannot be told from a new reset on the same map: it restarts the records, which
    is harmless to them, but it draws from the policy stream again.)
    """

    name = "frontier"

    def __init__(self, env: StigmergyEnv, rng: np.random.Generator) -> None:
        super().__init__(env, rng)
        cfg = env.config
        n, h, w = cfg.n_drones, cfg.height, cfg.width
        self._local = env.comm == "local"
        self._radius = cfg.sensing_radius
        # BFS work space: the marks only need to be unique per search, so both live as long
        # as the policy and are never reset (the compiled loop makes them fresh per episode)
        self._bfs = np.zeros((3, h * w), dtype=np.int64)
        self._marks = np.zeros(1, dtype=np.int64)
        self._known = np.zeros((n if self._local else 0, h, w), dtype=np.bool_)
        self._known_prev = np.zeros_like(self._known)
        self._world: Any = None
        self._kinds = np.zeros((h, w), dtype=np.int8)
        self._labels = np.zeros((h, w), dtype=np.int64)
        self._t = -1

    @property
    def known(self) -> np.ndarray:
        """``(M, H, W) bool`` the covered cells as the drones know them (a copy).

        ``M = 1`` (ground truth) in ``global`` comm, one record per drone in ``local`` comm.
        """
        engine = self.env.engine
        if not self._local:
            return engine.covered[None].copy()
        return self._known.copy()

    def _new_episode(self, engine: Engine) -> bool:
        # a reset puts the engine back at step 0 (a map-file config reuses its World object,
        # so the world alone does not tell); a new world is a new episode whatever the step
        return engine.t == 0 or engine.world is not self._world

    def _sync(self, engine: Engine) -> None:
        """Start a new episode's labels (and local records), or advance the records a step."""
        t = engine.t
        if self._new_episode(engine):
            if self._local and t != 0:
                raise RuntimeError(
                    f"FrontierPolicy.act(): first call of an episode at step {t}; in local comm "
                    "it must be called right after env.reset() (step 0) and after every step"
                )
            self._world = engine.world
            self._kinds = np.ascontiguousarray(engine.world.kinds)
            self._labels = label_components(self._kinds)
            if self._local:
                self._known.fill(False)
        elif self._local and t != self._t + 1:
            if t == self._t:
                raise RuntimeError(
                    f"FrontierPolicy.act(): called twice in step {t}; in local comm it must be "
                    "called exactly once per env step (its per-drone records advance per call)"
                )
            raise RuntimeError(
                f"FrontierPolicy.act(): last called at step {self._t}, now at step {t}; in local "
                "comm it must be called after every env step (a skipped step loses records)"
            )
        self._t = t
        if self._local:
            update_known(self._known, engine.pos, self._radius, engine.links, self._known_prev)

    def _decide(self, engine: Engine, observations: dict[str, Any],
                infos: dict[str, dict[str, Any]], actions: np.ndarray) -> None:  # fmt: skip
        self._sync(engine)
        known = self._known if self._local else engine.covered[None]
        with self._stream() as st:
            frontier_actions(self._kinds, self._labels, known, engine.pos, st, self._bfs,
                             self._marks, actions)  # fmt: skip


class StigmergyPolicy(Policy):
    """``stigmergy`` (SPEC §8): the best-scoring valid move on each drone's pheromone map.

    Score ``3 tau_v - 2 tau_c - 1.5 tau_r - 2 crowd + U(-0.05, 0.05)``; four noise draws per
    drone; hover when no move is valid. Reads ``engine.fields`` (the shared map in ``global``
    comm, drone ``i``'s own map in ``local`` comm).
    """

    name = "stigmergy"

    def __init__(self, env: StigmergyEnv, rng: np.random.Generator) -> None:
        super().__init__(env, rng)
        self._world: Any = None
        self._kinds = np.zeros((env.config.height, env.config.width), dtype=np.int8)

    def _decide(self, engine: Engine, observations: dict[str, Any],
                infos: dict[str, dict[str, Any]], actions: np.ndarray) -> None:  # fmt: skip
        if engine.world is not self._world:
            self._world = engine.world
            self._kinds = np.ascontiguousarray(engine.world.kinds)
        with self._stream() as st:
            stigmergy_actions(self._kinds, engine.fields, engine.pos, st, actions)


class QPolicy(Policy):
    """Greedy tabular Q (SPEC §8, evaluation): argmax of the drone's row, uniform tie-break.

    Drone ``i`` acts on its own state ``infos[agent]["state_index"]`` (its own observation
    only) with table ``i``, or table 0 when the tables are shared; one draw per drone.

    Args:
        env: the env; its feature set fixes the number of states ``S``.
        q: ``(T, S, 5) float64`` Q-tables, ``T = n_drones`` or 1 (shared), ``S =
            n_states(env.config, env.features)``. Held by reference when already a
            C-contiguous float64 array, so in-place updates are seen.
        rng: the policy stream (tie-breaks).
    """

    name = "q"

    def __init__(self, env: StigmergyEnv, q: np.ndarray, rng: np.random.Generator) -> None:
        super().__init__(env, rng)
        n = len(self._agents)
        s = n_states(env.config, env.features)
        arr = np.asarray(q)
        if arr.ndim != 3 or arr.shape[0] not in (1, n) or arr.shape[1:] != (s, 5):
            raise ValueError(
                f"q: policy 'q' with feature set {env.features!r} needs Q-tables of shape "
                f"(1 or {n}, {s}, 5), got {arr.shape}"
            )
        if not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"q: Q-tables must hold floats, got dtype {arr.dtype}")
        self.q = np.ascontiguousarray(arr, dtype=np.float64)
        self._n_states = s
        self._state = np.zeros(n, dtype=np.int64)

    def _decide(self, engine: Engine, observations: dict[str, Any],
                infos: dict[str, dict[str, Any]], actions: np.ndarray) -> None:  # fmt: skip
        state = self._state
        try:
            for i, agent in enumerate(self._agents):
                state[i] = infos[agent]["state_index"]
        except KeyError:
            raise KeyError(
                f"infos: QPolicy needs infos[{agent!r}]['state_index'] (pass the env's infos)"
            ) from None
        if state.min() < 0 or state.max() >= self._n_states:
            raise ValueError(f"infos: state_index outside 0..{self._n_states - 1}: {state}")
        with self._stream() as st:
            greedy_actions(self.q, state, st, actions)


def make_policy(name: str, env: StigmergyEnv, rng: np.random.Generator,
                q: np.ndarray | None = None) -> Policy:  # fmt: skip
    """The policy ``name`` (``random``, ``frontier``, ``stigmergy`` or ``q``) for ``env``.

    Args:
        name: the method (SPEC §8).
        env: the env the policy drives.
        rng: the policy stream; the same generator as ``run_episode``'s ``policy_rng`` gives
            the same trajectory.
        q: ``(T, S, 5)`` Q-tables, required by ``q`` (see :class:`QPolicy`); ignored by the
            rule-based methods, as in ``run_episode``.
    """
    if name == "q":
        if q is None:
            raise ValueError("q: policy 'q' needs Q-tables (pass q=...)")
        return QPolicy(env, q, rng)
    classes: dict[str, type[Policy]] = {
        "random": RandomPolicy,
        "frontier": FrontierPolicy,
        "stigmergy": StigmergyPolicy,
    }
    if name not in classes:
        raise ValueError(f"policy: unknown policy {name!r} (choose from {', '.join(POLICY_NAMES)})")
    return classes[name](env, rng)
