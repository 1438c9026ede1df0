"""The methods of SPEC §8 as Python policy objects over a :class:`~stigmarl.env.StigmergyEnv`.

Every method's decision rule lives in compiled kernels (:mod:`stigmarl.policies.kernels`) named
by its registry row (:mod:`stigmarl.methods`); the whole-episode loop
(:func:`stigmarl.rollout.run_episode`) calls them, and :class:`Policy` calls the *same* kernels
on the env's state, so that for the same world and streams::

    obs, infos = env.reset(seed=s)
    policy = make_policy(name, env, np.random.default_rng(k))
    while env.agents:
        obs, rewards, terminations, truncations, infos = env.step(policy.act(obs, infos))

gives exactly the trajectory of ``run_episode(..., name,
policy_rng=np.random.default_rng(k), comm_rng=env_streams(s)[1])``.

This module never imports the env, the engine or the episode loop at import time.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from stigmarl.policies.memory import (
    AFTER_SIGNATURE,
    DECIDE_SIGNATURE,
    Context,
    Memory,
    compiled,
    new_context,
)
from stigmarl.sim.params import n_states
from stigmarl.sim.pcg64 import read_state, write_state

if TYPE_CHECKING:
    from stigmarl.env import StigmergyEnv
    from stigmarl.methods import Method
    from stigmarl.sim.engine import Engine

__all__ = ["Policy", "make_policy"]


class Policy:
    """A method driving every drone of one :class:`~stigmarl.env.StigmergyEnv`.

    Call :meth:`act` exactly once per env step: once after ``reset()`` and once after each
    ``step()`` that leaves the episode running. The random draws a policy makes are those of
    one compiled step, so skipping or repeating a call shifts its stream away from
    :func:`~stigmarl.rollout.run_episode`. A method whose memory advances every step
    (``tracks_steps`` in its registry row, e.g. ``frontier``'s per-drone records in local
    comm) raises ``RuntimeError`` when the calls are out of step with the env.

    Attributes:
        method: the registry row (:class:`~stigmarl.methods.Method`); ``name``: its name.
        env: the env the policy reads (its engine's state and parameters).
        rng: the policy stream (actions, tie-breaks, noise); drawn from in drone order. A
            numpy Generator on PCG64 (``np.random.default_rng``, :func:`stigmarl.seeding.stream`).
        q: the Q-tables of a learned method (else None).
        explore_rng: the exploration stream of a learned method when the env's config has
            ``eval_epsilon > 0`` (as ``run_episode``'s ``explore_rng``; else None).
    """

    def __init__(
        self,
        method: Method,
        env: StigmergyEnv,
        rng: np.random.Generator,
        q: np.ndarray | None = None,
        explore_rng: np.random.Generator | None = None,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        read_state(rng, "rng")  # the kernels draw PCG64 (raises ValueError for another one)
        explores = method.learned and env.config.eval_epsilon > 0.0
        if explores:
            if explore_rng is None:
                raise ValueError(
                    "explore_rng: eval_epsilon > 0 needs a generator for the exploration draws"
                )
            read_state(explore_rng, "explore_rng")
        self.explore_rng = explore_rng if explores else None
        self.method = method
        self.name = method.name
        compiled(method.decide, DECIDE_SIGNATURE)  # (a kernel is compiled at its first use)
        if method.after is not None:
            compiled(method.after, AFTER_SIGNATURE)
        self.env = env
        self.rng = rng
        self.q = None if q is None else _check_q(method, env, q)
        self._agents = list(env.possible_agents)
        self._index = {a: i for i, a in enumerate(self._agents)}
        self._actions = np.zeros(len(self._agents), dtype=np.int64)
        self._mem: Memory | None = None
        self._ctx: Context | None = None
        self._state: Any = None  # the engine's State of this memory's episode
        self._t = -1

    def act(self, observations: dict[str, Any], infos: dict[str, dict[str, Any]]) -> dict[str, int]:
        """The actions ``0..4`` (N, S, W, E, HOVER) of every live agent, keyed like ``env.agents``.

        Args:
            observations: the env's latest observations (per agent; the kernels read the
                same values off the env's state).
            infos: the env's latest infos (per agent).

        Returns an empty dict, without drawing, once the episode is over.
        """
        engine = self.env.engine
        if engine.world is None:
            raise RuntimeError(f"{type(self).__name__}.act() before env.reset()")
        if not self.env.agents:
            return {}
        self._sync(engine)
        st, saved = read_state(self.rng, "rng")
        self._mem.rng[:] = st  # the context holds this array: draw from the generator's state
        if self.explore_rng is not None:
            est, esaved = read_state(self.explore_rng, "explore_rng")
            self._mem.explore_rng[:] = est
        try:
            self.method.decide(self._ctx, self._actions)
        finally:
            write_state(self.rng, self._mem.rng, saved)
            if self.explore_rng is not None:
                write_state(self.explore_rng, self._mem.explore_rng, esaved)
        acts = self._actions.tolist()
        return {a: acts[self._index[a]] for a in self.env.agents}

    @property
    def memory(self) -> Memory | None:
        """The method's memory in this episode (None before the first :meth:`act`)."""
        return self._mem

    def _new_episode(self, engine: Engine) -> bool:
        # every reset makes a new State (neither the step, back at 0, nor the World, which a
        # map-file config reuses, tells once the env has stepped before the first act)
        return engine.state is not self._state

    def _sync(self, engine: Engine) -> None:
        """Start a new episode's memory, or run the method's after-step hook for this step.

        The compiled loop runs the hook after the reset and after every step; the policy runs
        it at the first call that sees that step, so the two stay in lock-step.
        """
        t = engine.t
        strict = self.method.tracks_steps
        if self._new_episode(engine):
            if strict and t != 0:
                raise RuntimeError(
                    f"Policy({self.name!r}).act(): first call of an episode at step {t}; it "
                    "must be called right after env.reset() (step 0) and after every step"
                )
            self._state = engine.state
            mem = self.method.memory(engine.kernel_params, engine.world, np.zeros(4, np.uint64))
            if self.q is not None:
                mem = mem._replace(q=self.q)
            if self.explore_rng is not None:  # an evaluation with eval_epsilon > 0
                mem = mem._replace(epsilon=engine.kernel_params.eval_epsilon)
            self._mem = mem
            self._ctx = new_context(engine.state, engine.kernel_params, mem)
        elif strict and t != self._t + 1:
            if t == self._t:
                raise RuntimeError(
                    f"Policy({self.name!r}).act(): called twice in step {t}; it must be called "
                    "exactly once per env step (its memory advances per call)"
                )
            raise RuntimeError(
                f"Policy({self.name!r}).act(): last called at step {self._t}, now at step {t}; "
                "it must be called after every env step (a skipped step loses its memory)"
            )
        self._t = t
        if self.method.after is not None:
            self.method.after(self._ctx, self._actions, t)


def _check_q(method: Method, env: StigmergyEnv, q: np.ndarray) -> np.ndarray:
    from stigmarl.methods import check_q_tables

    check_q_tables(method, q, len(env.possible_agents), n_states(env.config, env.features))
    return np.ascontiguousarray(q, dtype=np.float64)


def make_policy(
    name: str | Method,
    env: StigmergyEnv,
    rng: np.random.Generator,
    q: np.ndarray | None = None,
    explore_rng: np.random.Generator | None = None,
) -> Policy:
    """The policy of method ``name`` (a registered name or row) for ``env``.

    Args:
        name: the method (:func:`stigmarl.methods.method_names`).
        env: the env the policy drives; a learned method needs the env built with its
            feature set.
        rng: the policy stream; the same generator as ``run_episode``'s ``policy_rng`` gives
            the same trajectory.
        q: ``(T, S, 5)`` Q-tables, required by a learned method (held by reference when
            already a C-contiguous float64 array, so in-place updates are seen); ignored by
            the rule-based methods, as in ``run_episode``.
        explore_rng: a learned method's exploration stream, required when the env's config
            has ``eval_epsilon > 0`` (``run_episode``'s ``explore_rng``).
    """
    from stigmarl.methods import get_method

    method = get_method(name)
    if method.deep:
        raise ValueError(
            f"method: {method.name!r} is a deep method: its policy object is "
            "stigmarl.deep.rollout.DeepPolicy(model, env, rng)"
        )
    if method.learned:
        if q is None:
            raise ValueError(f"q: method {method.name!r} needs Q-tables (pass q=...)")
        if env.features != method.features:
            raise ValueError(
                f"features: method {method.name!r} observes "
                f"{method.features!r}, the env {env.features!r}"
            )
        return Policy(method, env, rng, q, explore_rng)
    return Policy(method, env, rng)
