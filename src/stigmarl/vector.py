"""A batched vector env: ``B`` worlds of the PettingZoo env, all stepped by one compiled call.

:func:`vector_env` makes a :class:`VectorEnv`. It runs ``B`` independent worlds of the same
config, feature set and comm setting in lockstep and speaks numpy arrays only (``B`` worlds,
``N`` drones, ``F`` observed features, ``R = len(REWARD_TERMS)`` reward terms):

- ``reset(seed=None) -> (obs, info)``: ``obs (B, N, F) float32``;
  ``info["state_index"] (B, N) int64`` (Table 3 states).
- ``step(actions) -> VectorStep(obs, rewards, terminated, truncated, info)`` with
  ``actions (B, N)`` integers in ``0..4`` (N, S, W, E, HOVER): ``rewards (B, N) float64``,
  ``terminated (B,) bool`` (``(B, N)`` with drone failures on: a drone that has failed is
  terminated, and stays so until its world's episode ends), ``truncated`` of the same shape
  (always False), and ``info`` with
  ``reward_terms (B, N, R) float64``, ``state_index (B, N) int64`` (the states of the returned
  ``obs``), ``collided`` and ``entered_hazard`` ``(B, N) bool``.
- ``state() -> (B, 11, H, W) float32``: the global state of every world (the channels of
  :data:`stigmarl.env.STATE_CHANNELS`), computed only when called.

Every returned array is new: a later step never overwrites it.

Episodes and auto-reset (Gymnasium's "same-step" mode): every episode lasts ``max_steps``
steps, so all worlds end together. The step that ends them returns ``terminated`` all True,
the rewards and reward terms of that last transition, and the *first* observations of the
worlds' next episodes in ``obs`` (with their ``state_index``); the final observations of the
finished episodes are in ``info["final_obs"] (B, N, F)`` and ``info["final_state_index"]
(B, N)``, keys present only on that step. ``state()`` after it is the new episodes' state.

Seeding: world ``b`` runs on its own streams, so its ``k``-th episode does not depend on ``B``:
its seed ``world_seeds[b]`` is drawn from stream ``vector_env`` key ``b`` of the root seed
(:func:`stigmarl.seeding.stream`), and world ``b`` is exactly the PettingZoo env
``parallel_env(config, features, comm, dropout)`` after ``reset(seed=world_seeds[b])``, with a
``reset()`` (no seed: the map and link streams continue) at each episode end.

Where the time goes: one compiled call per ``reset`` / ``step`` runs every world's
transition (the :class:`~stigmarl.sim.engine.Engine`'s, :mod:`stigmarl._vector_kernels`) and
fills the batched arrays; only an episode start works per world in Python (drawing the map,
allocating the state). With ``threads=1`` (the default) the worlds run one after another on
one core; with more, ``step`` and ``state`` share them among that many threads
(:mod:`stigmarl.threads`), with bit-identical results.
"""

from __future__ import annotations

import json
import reprlib
from typing import Any, NamedTuple

import numpy as np
from gymnasium import spaces

from stigmarl._vector_kernels import (
    BatchOut,
    all_actions_valid,
    global_states,
    global_states_threads,
    new_world_list,
    reset_all,
    step_all,
    step_all_threads,
)
from stigmarl.config import MAX_SEED, MEMORY_LIMIT, EnvConfig, check_fits, memory_estimate, preset
from stigmarl.env import N_ACTIONS, STATE_CHANNELS, observation_high
from stigmarl.errors import NoLiveEpisode
from stigmarl.seeding import env_streams, stream
from stigmarl.sim.comm import Comm
from stigmarl.sim.episode import check_world, fault_states
from stigmarl.sim.maps import world_for
from stigmarl.sim.metrics import failures_on
from stigmarl.sim.params import REWARD_TERMS, pack
from stigmarl.sim.pcg64 import read_state
from stigmarl.sim.state import new_state, step_context
from stigmarl.threads import check_threads, running_on

__all__ = ["VectorEnv", "VectorStep", "compile_kernels", "vector_env", "world_seeds"]


class VectorStep(NamedTuple):
    """What :meth:`VectorEnv.step` returns (unpacks like a Gymnasium vector env's step).

    Attributes:
        obs: ``(B, N, F) float32`` observations (after an episode end: the next episode's
            first ones, see the module docstring).
        rewards: ``(B, N) float64`` rewards of the step (paper Eq. 3).
        terminated: ``(B,) bool``, True on the last step of an episode.
        truncated: ``(B,) bool``, always False (episodes end by battery only).
        info: ``reward_terms (B, N, R)``, ``state_index (B, N)``, ``collided (B, N)``,
            ``entered_hazard (B, N)``; on the last step also ``final_obs (B, N, F)`` and
            ``final_state_index (B, N)``.
    """

    obs: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, np.ndarray]


def _check_int(name: str, value: Any, lo: int, hi: int) -> int:
    """``value`` as an int when it is an integer (not a bool) in ``lo..hi``; else ValueError."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= value <= hi:
        raise ValueError(f"{name}: expected an integer in {lo}..{hi}, got {reprlib.repr(value)}")
    return int(value)


def world_seeds(seed: int, num_envs: int) -> np.ndarray:
    """``(num_envs,) int64`` the PettingZoo ``reset`` seed of each world under root ``seed``:
    world ``b``'s is drawn from ``stream(seed, "vector_env", b)``, whatever ``num_envs``."""
    return np.array(
        [
            stream(seed, "vector_env", b).integers(0, MAX_SEED, endpoint=True)
            for b in range(num_envs)
        ],
        dtype=np.int64,
    )


class VectorEnv:
    """``B`` worlds in lockstep, reset and stepped by one compiled call each (module docstring).

    Attributes:
        config, features, comm: as for :func:`stigmarl.parallel_env` (``comm`` a Comm).
        num_envs (``B``), n_drones (``N``), n_features (``F``).
        seed: the root seed of the last seeding; ``world_seeds (B,) int64`` its worlds' seeds.
        threads: the threads ``step`` and ``state`` share the worlds among (1: one after
            another; results are the same bits for any count).
        t: steps done in the current episodes (0 after a reset or an auto-reset).
        episode: index of the current episode of every world (0 for the first).
        single_observation_space / single_action_space: one drone's (as the PettingZoo env).
        observation_space ``(B, N, F)``, action_space ``(B, N)``, state_space ``(B, 11, H, W)``.
    """

    def __init__(
        self,
        config: EnvConfig | str = "paper",
        num_envs: int = 1,
        features: str = "hybrid",
        comm: Comm | str = "global",
        dropout: float | None = None,
        seed: int = 0,
        threads: int = 1,
    ) -> None:
        self.config = preset(config) if isinstance(config, str) else config
        if not isinstance(self.config, EnvConfig):
            raise ValueError(f"config: expected an EnvConfig or a preset name, got {config!r}")
        self.num_envs = _check_int("num_envs", num_envs, 1, 2**31 - 1)
        self.seed = _check_int("seed", seed, 0, MAX_SEED)
        self.threads = check_threads(threads)
        self.comm = Comm.of(comm, dropout)
        self.params = pack(self.config, features, self.comm)  # (refuses unknown features)
        self._fails = failures_on(self.config)
        self.features = features
        check_fits(self.config, local=self.comm.local)  # one world
        one = sum(memory_estimate(self.config, local=self.comm.local).values())
        if one * self.num_envs > MEMORY_LIMIT:
            raise ValueError(
                f"num_envs: {self.num_envs:,} worlds of about {one / 1e3:,.0f} kB each need "
                f"more than the {MEMORY_LIMIT / 1e9:g} GB limit (config.MEMORY_LIMIT)"
            )
        self.n_drones = self.config.n_drones
        self.n_features = self.params.obs_size
        self._patch_radius = np.array([self.params.patch_radius], dtype=np.int64)  # (read only)
        self.t = 0
        self.episode = -1
        self._ctxs: Any = None  # typed List of StepContext, one per world, after reset()
        self._map_rngs: list[np.random.Generator] = []
        self._comm_states: list[np.ndarray] = []  # (4,) uint64 link-draw stream of each world
        self._seed_streams(self.seed)
        self._make_spaces()

    def _make_spaces(self) -> None:
        cfg, b, n = self.config, self.num_envs, self.n_drones
        high = observation_high(cfg, self.params.cols, self.params.patch_radius)
        self.single_observation_space = spaces.Box(np.zeros_like(high), high, dtype=np.float32)
        self.single_action_space = spaces.Discrete(N_ACTIONS)
        batch_high = np.broadcast_to(high, (b, n, len(high)))
        self.observation_space = spaces.Box(
            np.zeros_like(batch_high), batch_high.copy(), dtype=np.float32
        )
        self.action_space = spaces.MultiDiscrete(np.full((b, n), N_ACTIONS))
        state_high = np.ones((b, len(STATE_CHANNELS), cfg.height, cfg.width), dtype=np.float32)
        state_high[:, :4] = cfg.tau_max
        state_high[:, STATE_CHANNELS.index("drones")] = n
        self.state_space = spaces.Box(np.zeros_like(state_high), state_high, dtype=np.float32)

    def _seed_streams(self, seed: int) -> None:
        """Each world's map and link-draw streams, as the PettingZoo env's ``reset(seed=s)``
        makes them for ``s = world_seeds[b]``."""
        self.seed = seed
        self.world_seeds = world_seeds(seed, self.num_envs)
        self._map_rngs, self._comm_states, self._fault_states = [], [], []
        for s in self.world_seeds.tolist():
            map_rng, comm_rng, faults = env_streams(s)
            self._map_rngs.append(map_rng)
            self._comm_states.append(read_state(comm_rng, "comm_rng")[0])
            self._fault_states.append(fault_states(faults)[0])

    def _out(self, step: bool) -> BatchOut:
        """New output arrays (a reset fills only ``obs`` and ``state_index``)."""
        b, n, f = self.num_envs, self.n_drones, self.n_features
        shape = (b, n) if step else (0, 0)
        return BatchOut(
            cols=self.params.cols,
            patch_radius=self._patch_radius,
            obs=np.empty((b, n, f), dtype=np.float32),
            state_index=np.empty((b, n), dtype=np.int64),
            rewards=np.empty(shape),
            terms=np.empty((*shape, len(REWARD_TERMS))),
            flags=np.empty((*shape, 2), dtype=np.bool_),
            working=np.empty(shape, dtype=np.bool_),
        )

    def _new_episodes(self) -> BatchOut:
        """Every world's next map (from its map stream), a fresh state on it (continuing its
        link-draw stream) and the compiled reset step of all; their first observations."""
        kp = self.params.kernel
        ctxs = new_world_list()
        for map_rng, comm_state, fault_state in zip(
            self._map_rngs, self._comm_states, self._fault_states, strict=True
        ):
            world = world_for(self.config, map_rng)
            check_world(self.config, world)
            ctxs.append(step_context(new_state(kp, world, comm_state, fault_state), kp))
        self._ctxs = ctxs
        self.t = 0
        self.episode += 1
        out = self._out(step=False)
        reset_all(ctxs, out)
        return out

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Start a new episode in every world: ``(obs (B, N, F), {"state_index": (B, N)})``.

        ``seed`` (an integer in ``0..MAX_SEED``) re-seeds every world's streams, so the next
        episodes are episode 0 of ``vector_env(..., seed=seed)``. Without it the streams
        continue: the first call gives episode 0 of the constructor's seed, a later one
        abandons the current episodes and starts the next ones (as an auto-reset would).
        """
        if seed is not None:
            self._seed_streams(_check_int("seed", seed, 0, MAX_SEED))
            self.episode = -1
        out = self._new_episodes()
        return out.obs, {"state_index": out.state_index}

    def step(self, actions: np.ndarray) -> VectorStep:
        """Move every drone of every world at once with ``actions (B, N)`` (integers in
        ``0..4``: N, S, W, E, HOVER; not bools). Auto-resets at an episode end (module
        docstring). Raises ``ValueError`` naming what is wrong (shape, dtype, the first
        ``[b, i]`` out of range) before anything changes; before ``reset()``,
        :class:`~stigmarl.errors.NoLiveEpisode` (a ``RuntimeError`` and a ``ValueError``).
        """
        if self._ctxs is None:
            raise NoLiveEpisode("step() needs a live episode: call reset() first")
        acts = self._check_actions(actions)
        t = self.t + 1
        out = self._out(step=True)
        if self.threads == 1:
            step_all(self._ctxs, acts, t, out)
        else:
            with running_on(self.threads):
                step_all_threads(self._ctxs, acts, t, out)
        self.t = t
        last = self.t >= self.config.max_steps
        info = {
            "reward_terms": out.terms,
            "state_index": out.state_index,
            "collided": out.flags[:, :, 0],
            "entered_hazard": out.flags[:, :, 1],
        }
        obs = out.obs
        if last:
            info["final_obs"] = obs
            info["final_state_index"] = out.state_index
            first = self._new_episodes()
            obs = first.obs
            info["state_index"] = first.state_index
        if self._fails:  # per drone: failed (in this step or before), or the episode's end
            terminated = ~out.working | last
        else:
            terminated = np.full(self.num_envs, last)
        truncated = np.zeros(terminated.shape, dtype=np.bool_)
        return VectorStep(obs, out.rewards, terminated, truncated, info)

    def _check_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as a C-contiguous ``(B, N) int64`` array, or ValueError."""
        acts = np.asarray(actions)
        want = (self.num_envs, self.n_drones)
        if acts.shape != want:
            raise ValueError(
                f"actions: expected shape {want} (num_envs, n_drones), got {acts.shape}"
            )
        if acts.dtype.kind not in "iu":
            raise ValueError(
                f"actions: expected integers in 0..4 (N, S, W, E, HOVER), got dtype {acts.dtype}"
            )
        if acts.dtype == np.int64:  # (the usual case: one compiled pass)
            acts = np.ascontiguousarray(acts)
            if all_actions_valid(acts):
                return acts
        bad = (acts < 0) | (acts >= N_ACTIONS)
        if bad.any():
            b, i = np.argwhere(bad)[0].tolist()
            raise ValueError(
                f"actions[{b}, {i}]: must be an integer in 0..4 (N, S, W, E, HOVER), "
                f"got {acts[b, i]}"
            )
        return np.ascontiguousarray(acts, dtype=np.int64)

    def compile_apart(self, state: bool = False) -> bool:
        """Compile the kernels this env's ``reset`` and ``step`` run (and ``state``'s, when
        ``state``) in a child process, when this kernel cache has not had them compiled so
        before; True when a child did. Call it before the first ``reset``: a long run then
        loads them from the cache and does not keep the compiler's memory (MAPPO on ``patch``
        peaked at 1.47 GB compiling them itself, 0.91 GB with them compiled apart:
        :func:`stigmarl._jitcache.compile_apart`). The deep learners' training loops do."""
        from stigmarl._jitcache import compile_apart

        comm, dropout = self.comm.mode, self.comm.dropout
        name = f"vector-{self.features}-{comm}-threads{self.threads}-state{int(state)}"
        args = {
            "config": json.loads(self.config.to_json(every_key=True)),
            "features": self.features,
            "comm": comm,
            "dropout": dropout,
            "threads": self.threads,
            "state": state,
        }
        return compile_apart(name, "stigmarl.vector:compile_kernels", args)

    def state(self) -> np.ndarray:
        """``(B, 11, H, W) float32`` every world's global state now (after an auto-reset: the
        new episodes'), channel for channel :meth:`stigmarl.env.StigmergyEnv.state`."""
        if self._ctxs is None:
            raise NoLiveEpisode("state() before reset()")
        out = np.empty(self.state_space.shape, dtype=np.float32)
        if self.threads == 1:
            global_states(self._ctxs, self.t, out)
        else:
            with running_on(self.threads):
                global_states_threads(self._ctxs, self.t, out)
        return out


def compile_kernels(
    config: dict[str, Any], features: str, comm: str, dropout: float, threads: int, state: bool
) -> None:
    """Compile (or load from the cache) the kernels a :class:`VectorEnv` of these settings
    runs: one world's reset, a step of HOVER and, when ``state``, its global state (the
    target of :meth:`VectorEnv.compile_apart`'s child; ``config`` as
    :meth:`~stigmarl.config.EnvConfig.to_json` gives it). numba compiles for argument types,
    not sizes, so one world stands for any number."""
    env = VectorEnv(EnvConfig.from_dict(config), 1, features, comm, dropout, 0, threads)
    env.reset()
    env.step(np.full((1, env.n_drones), N_ACTIONS - 1, dtype=np.int64))
    if state:
        env.state()


def vector_env(
    config: EnvConfig | str = "paper",
    num_envs: int = 1,
    features: str = "hybrid",
    comm: Comm | str = "global",
    dropout: float | None = None,
    seed: int = 0,
    threads: int = 1,
) -> VectorEnv:
    """Create the batched vector env of ``num_envs`` worlds (see :mod:`stigmarl.vector`).

    ``comm`` is ``global``, ``local`` (with ``dropout``, the link failure probability) or a
    :class:`~stigmarl.sim.comm.Comm`, as for :func:`stigmarl.parallel_env`. ``threads``
    (``1..NUMBA_NUM_THREADS``, by default the cores) steps the worlds on that many threads:
    the same results, faster when the cores are free (not inside workers that already use
    every core).
    """
    return VectorEnv(config, num_envs, features, comm, dropout, seed, threads)
