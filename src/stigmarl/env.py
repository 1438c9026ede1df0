"""PettingZoo ``ParallelEnv`` of the paper's swarm search-and-rescue world.

Orchestration only: the state and the step live in :class:`~stigmarl.sim.engine.Engine`,
which runs the same compiled transition as the whole-episode fast path.

Description:
    ``n_drones`` drones search a grid with obstacles and hazards for hidden victims, and
    coordinate through four virtual pheromone layers (coverage, victim, risk, comm) that
    evaporate and diffuse (paper Eq. 1; SPEC §1–§7).

Action Space:
    ``Discrete(5)`` per drone: ``0 N, 1 S, 2 W, 3 E, 4 HOVER``.

Observation Space:
    ``Box(float32)`` per drone with the features of the chosen feature set (SPEC §5):
    ``hybrid`` 18, ``rl_only`` 9, ``no_gradient`` 10, ``no_density`` 17. Pheromone features
    are in ``[0, tau_max]``, the others in ``[0, 1]``. ``patch`` (for learners that learn
    their own gradients) is ``6 (2r + 1)^2 + 2`` values, ``r = patch_radius`` (3: 296): the
    drone's ``(6, 2r + 1, 2r + 1)`` window of the four layers and the obstacle and hazard
    masks (``PATCH_CHANNELS``; off the grid an obstacle with no pheromone), flattened, then
    ``b_norm`` and ``rho_neigh``; its ``state_index`` is 0 (no Table 3 state).

Rewards:
    Paper Eq. (3) per drone (SPEC §7). ``infos[agent]`` is flat and typed (one value per key,
    the same for every agent and every step, so array-based wrappers such as TorchRL's take it
    as it is): ``state_index`` (``int``, the Table 3 state of the returned observation),
    ``reward_terms`` (``(R,) float64``, the reward's terms in ``REWARD_TERMS`` order, summing
    to it in that order), ``collided`` and ``entered_hazard`` (``bool``, in the step); zeros and
    False after ``reset``. ``infos`` itself is a ``dict`` whose entries are built on its first
    read, from copies taken in the step (``_PendingInfos``; with drone failures on, in the
    step).

Episode End:
    All drones terminate together when the battery runs out (``max_steps`` steps); there
    are no truncations. With drone failures on (``failure_rate``, ``hazard_failure_prob``,
    ``failure_schedule``), a drone that fails terminates in that step and leaves
    ``env.agents``; the episode ends when none is left.

Arguments:
    ``config`` (an :class:`~stigmarl.config.EnvConfig` or a preset name), ``features``,
    ``comm`` (a :class:`~stigmarl.sim.comm.Comm`, or ``global`` / ``local`` with ``dropout``,
    the local link failure probability; ``env.comm`` is the Comm),
    ``render_mode`` (``None``, ``ansi``, ``rgb_array`` or ``human``).

Version History:
    v0: first release.
"""

from __future__ import annotations

import operator
import reprlib
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NoReturn

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from stigmarl._vector_kernels import compiled_global_states, new_world_list
from stigmarl.config import MAX_SEED, EnvConfig, check_fits, preset
from stigmarl.errors import NoLiveEpisode
from stigmarl.seeding import env_streams
from stigmarl.sim.comm import Comm
from stigmarl.sim.engine import Engine
from stigmarl.sim.maps import world_for
from stigmarl.sim.metrics import failures_on
from stigmarl.sim.params import FEATURE_NAMES, PHEROMONE_FEATURES, REWARD_TERMS, feature_columns
from stigmarl.sim.state import State, step_context

_BOOL = (False, True)  # 0/1 flag -> bool, faster than bool() in the per-step infos

__all__ = [
    "REWARD_TERMS",
    "STATE_CHANNELS",
    "MissingAction",
    "StigmergyEnv",
    "observation_high",
    "parallel_env",
]

N_ACTIONS = 5
"""Actions ``0 N, 1 S, 2 W, 3 E, 4 HOVER``."""
HOVER = 4
_ACTIONS = frozenset(range(N_ACTIONS))
_INT_TYPES = frozenset(
    (int, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64)
)
"""Types of an action that need no closer look (the step's fast check)."""

STATE_CHANNELS = (
    "coverage",
    "victim",
    "risk",
    "comm",
    "obstacle",
    "hazard",
    "covered",
    "victim_unfound",
    "victim_found",
    "drones",
    "battery",
)
"""Channels of :meth:`StigmergyEnv.state`, a ``(11, H, W) float32`` array."""


def observation_high(config: EnvConfig, cols: Sequence[int], patch_radius: int) -> np.ndarray:
    """One drone's observation upper bounds, ``(F,) float32`` (the PettingZoo env's and the
    vector env's observation space): the ``patch`` window first when ``patch_radius >= 0``
    (the four layers up to ``tau_max``, then the two masks up to 1, each ``(2r + 1)^2``
    cells), then the feature columns ``cols`` (pheromone features up to ``tau_max``, the
    others up to 1)."""
    high = [config.tau_max if FEATURE_NAMES[c] in PHEROMONE_FEATURES else 1.0 for c in cols]
    if patch_radius >= 0:
        cells = (2 * patch_radius + 1) ** 2
        high = [v for v in [config.tau_max] * 4 + [1.0, 1.0] for _ in range(cells)] + high
    return np.array(high, dtype=np.float32)


class MissingAction(ValueError, KeyError):
    """An ``env.step`` action dict without some live agent: a ``ValueError`` as every bad
    env call is, and a ``KeyError`` as a missing dict key is; its message is one plain line."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class _NotBuilt:
    """The value of every agent in infos not built yet (:class:`_PendingInfos`): what code
    that reads a dict's storage directly, past its methods, sees (e.g. ``dict.get(infos, a)``
    unbound, or orjson); every read through the dict's methods builds the real values."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "<stigmarl infos not built yet: read them through the dict's methods>"


_NOT_BUILT = _NotBuilt()
_BUILD_LOCK = threading.Lock()  # (two threads' first reads: one builds, the other waits)


class _Infos(dict):
    """A step's (or a reset's) ``infos`` once read: a ``dict`` of agent -> info dict, as
    PettingZoo's API has it; its copies and pickles are plain dicts.

    ``_build`` and the ``_rows`` slot are this class's, not only :class:`_PendingInfos`':
    a read that began on the pending infos may end after they became an ``_Infos``."""

    __slots__ = ("_rows",)

    def __reduce_ex__(self, protocol: Any) -> tuple[type, tuple[dict]]:
        return (dict, (dict(self),))

    def _build(self) -> None:
        """Fill in every agent's dict from ``_rows`` (a :class:`_PendingInfos`) and become an
        ``_Infos``; nothing once built. One dict update and only then the class: a read
        through dict's own methods never sees the infos half-built."""
        if type(self) is _Infos:
            return
        _BUILD_LOCK.acquire()  # (not `with`: 0.2 us less)
        try:
            rows = getattr(self, "_rows", None)  # (None: built meanwhile, or made by type())
            if rows is not None:
                agents, states, terms, flags = rows
                collided, entered = flags.T.tolist()
                per_agent = zip(agents, states, terms, collided, entered)  # noqa: B905
                built = {
                    agent: {
                        "state_index": state,
                        "reward_terms": agent_terms,
                        "collided": _BOOL[c],
                        "entered_hazard": _BOOL[e],
                    }
                    for agent, state, agent_terms, c, e in per_agent
                }
                dict.update(self, built)
            self.__class__ = _Infos
            self._rows = None
        finally:
            _BUILD_LOCK.release()


class _PendingInfos(_Infos):
    """``infos`` before their first read: every agent maps to :data:`_NOT_BUILT`, and the
    step keeps only copies of the arrays the info dicts come from (``_rows``: agents, state
    indices, reward terms, 0/1 flags). The first use through a dict method of any kind (an
    item, ``in``, ``len``, iteration, ``==``, ``|``, a copy, ``json.dumps``, which goes through
    ``items()``) builds every agent's dict and turns the object into an :class:`_Infos`,
    which reads as fast as any dict subclass (so ``type(infos)`` changes then).

    Why: building the ten 4-key dicts in the step was a fifth of it, paid every step by
    training loops that never read infos (paper config: 20.00 against 25.08 us a step, and
    29.05 against 26.09 us with every agent's infos read after it; ``benchmarks/ab_trees.py
    --what env,env_infos --fresh-caches``, 3 rounds, 2026-12-25).
    """

    __slots__ = ()


def _built_first(name: str) -> Callable[..., Any]:
    """``dict``'s method ``name`` for a :class:`_PendingInfos`: build it (and any pending
    infos among the arguments: ``a == b``, ``a | b``), then call it."""
    method = getattr(dict, name)

    def built_first(self: _PendingInfos, *args: Any, **kwargs: Any) -> Any:
        self._build()
        for arg in args:
            if type(arg) is _PendingInfos:
                arg._build()
        return method(self, *args, **kwargs)

    built_first.__name__ = built_first.__qualname__ = name
    built_first.__doc__ = method.__doc__
    return built_first


_DICT_METHODS = tuple(
    "__contains__ __delitem__ __eq__ __getitem__ __ior__ __iter__ __len__ __ne__ __or__ "
    "__repr__ __reversed__ __setitem__ clear copy get items keys pop popitem setdefault "
    "update values".split()
)
# Every dict method that reads or writes the entries is wrapped. The rest build through
# these: dict(infos), {**infos}, f(**infos), other | infos and other.update(infos) through
# keys() (as __iter__ is not dict's own), copies and pickles through _Infos.__reduce_ex__
# (dict(self)), json.dumps through items(). Code that reads the storage past the methods sees
# _NOT_BUILT values.
for _name in _DICT_METHODS:
    setattr(_PendingInfos, _name, _built_first(_name))


def _action_picker(agents: Sequence[str]) -> Callable[[Mapping[str, Any]], tuple[Any, ...]]:
    """A function of an action dict giving its actions in ``agents`` order, a tuple (one C
    call, ``operator.itemgetter``: about 0.2 against 0.9 us for a list comprehension over 10
    agents); ``KeyError`` for a missing agent."""
    pick = operator.itemgetter(*agents)
    if len(agents) == 1:
        return lambda actions: (pick(actions),)
    return pick


class StigmergyEnv(ParallelEnv):
    """The swarm-drone search-and-rescue world as a PettingZoo ``ParallelEnv``.

    See the module docstring for the spaces, rewards and episode end.
    """

    metadata = {
        "name": "stigmarl_v0",
        "render_modes": ["ansi", "rgb_array", "human"],
        "is_parallelizable": True,
        "render_fps": 10,
    }

    def __init__(
        self,
        config: EnvConfig | str = "paper",
        features: str = "hybrid",
        comm: Comm | str = "global",
        dropout: float | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.config = preset(config) if isinstance(config, str) else config
        if not isinstance(self.config, EnvConfig):
            raise TypeError(f"config: expected an EnvConfig or a preset name, got {config!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: unknown mode {render_mode!r} "
                "(choose from None, ansi, rgb_array, human)"
            )
        self.render_mode = render_mode
        self._window: Any = None  # render_mode="human": a stigmarl.render.HumanWindow
        comm = Comm.of(comm, dropout)
        check_fits(self.config, local=comm.local)  # before the engine allocates the maps
        self._engine = Engine(self.config, features, comm)
        self.features = features
        self.comm = self._engine.comm
        n = self.config.n_drones
        self.possible_agents = [f"drone_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._all_true = dict.fromkeys(self.possible_agents, True)  # copied for each step
        self._all_false = dict.fromkeys(self.possible_agents, False)
        self._not_built = dict.fromkeys(self.possible_agents, _NOT_BUILT)  # (pending infos)
        self._acts = np.zeros(n, dtype=np.int64)  # the step's actions for the engine
        self._pick = _action_picker(self.possible_agents)
        high = observation_high(
            self.config, feature_columns(features), self._engine.params.patch_radius
        )
        obs_space = spaces.Box(low=np.zeros_like(high), high=high, dtype=np.float32)
        act_space = spaces.Discrete(N_ACTIONS)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        h, w = self.config.height, self.config.width
        state_high = np.ones((len(STATE_CHANNELS), h, w), dtype=np.float32)
        state_high[:4] = self.config.tau_max
        state_high[STATE_CHANNELS.index("drones")] = n
        self.state_space = spaces.Box(
            low=np.zeros_like(state_high), high=state_high, dtype=np.float32
        )
        self._map_rng: np.random.Generator | None = None
        self._comm_rng: np.random.Generator | None = None
        self._fault_rngs: tuple[np.random.Generator, ...] = ()
        self._fails = failures_on(self.config)  # then agents may leave during an episode
        # state(): the compiled read-out's one-world list, made again for each episode's State
        self._state_of: State | None = None
        self._state_ctxs: Any = None
        self._state_fn: Any = None  # the read-out's entry point for that list

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        """The (shared, cached) observation space of ``agent``."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        """The (shared, cached) action space of ``agent``: ``Discrete(5)``."""
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode on a new map.

        ``seed`` re-creates the env's random streams (map, comm links); without it the
        streams continue, so successive resets give new maps (Gymnasium's contract). A seed
        is ``None`` or an integer in ``0..MAX_SEED`` (numpy integers too; not a bool). The
        env reads no ``options``: they are ignored, as PettingZoo's API test expects of an
        env without any (it resets with ``options={"options": 1}``).
        """
        if seed is not None and not (
            isinstance(seed, int | np.integer)
            and not isinstance(seed, bool)
            and 0 <= seed <= MAX_SEED
        ):
            raise ValueError(
                f"seed: expected None or an integer in 0..{MAX_SEED}, got {reprlib.repr(seed)}"
            )
        if seed is not None or self._map_rng is None:
            self._map_rng, self._comm_rng, self._fault_rngs = env_streams(seed)
        world = world_for(self.config, self._map_rng)
        self._engine.reset(world, self._comm_rng, self._fault_rngs)
        self.agents = list(self.possible_agents)
        return self._observations(), self._infos()

    def step(
        self, actions: dict[str, int]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Move every drone at once; ``actions`` maps each live agent to ``0..4``.

        Raises :class:`MissingAction` (a ``ValueError`` and a ``KeyError``) for a missing
        agent, ``ValueError`` naming the agent for an
        unknown one or an action that is not an integer in ``0..4`` (a bool or a float is
        not; numpy integers are), before anything changes.
        """
        if not self.agents:
            raise NoLiveEpisode("step() needs a live episode: call reset() first")
        if type(actions) is not dict and not isinstance(actions, Mapping):  # (dict: fast)
            raise ValueError(f"actions: expected a dict of agent -> action, got {type(actions)}")
        if self._fails:
            return self._step_with_failures(actions)
        try:
            acts: tuple[Any, ...] | None = self._pick(actions)
        except KeyError:
            acts = None
        if acts is None or len(actions) != len(acts):  # (all agents there: the rest are not)
            self._refuse_agents(actions)
        # one pass over the types and one over the values (a bool is an int equal to 0 or 1,
        # so the type pass comes first); anything unusual gets the closer look
        if not (_INT_TYPES.issuperset(map(type, acts)) and _ACTIONS.issuperset(acts)):
            self._check_actions(acts)
        eng = self._engine
        self._acts[:] = acts  # (checked above: the engine's checks are not needed)
        eng._step_unchecked(self._acts)
        done = eng.t >= self.config.max_steps
        agents = self.possible_agents
        # the state's arrays through eng._views, not a property call each; zip without its
        # keyword (`strict`): a keyword costs 0.5 us a call (Python 3.11; the lists have one
        # entry per agent)
        rewards = dict(zip(agents, eng._views.rewards.tolist()))  # noqa: B905
        terminations = (self._all_true if done else self._all_false).copy()
        truncations = self._all_false.copy()
        obs, infos = self._observations(), self._infos()
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def _step_with_failures(self, actions: Mapping[Any, Any]) -> tuple[dict, ...]:
        """:meth:`step` when drones can fail: actions for the live agents only (a failed
        drone hovers, its action ignored); the agents that fail in this step terminate and
        leave ``env.agents``, and the dicts hold the agents live at the start of the step."""
        live = self.agents
        if set(actions) != set(live) or len(actions) != len(live):
            done_agents = [a for a in actions if a in self._index and a not in live]
            if done_agents:
                raise ValueError(
                    f"actions: {done_agents[0]} has failed (terminated); give actions for "
                    "env.agents only"
                )
            self._refuse_agents(actions)
        acts = [actions.get(a, HOVER) for a in self.possible_agents]
        self._check_actions(acts)
        self._engine.step(acts)
        done = self._engine.t >= self.config.max_steps
        working = self._engine.working.tolist()
        rewards_all = self._engine.rewards.tolist()
        obs_all, infos_all = self._observations(), self._infos()
        idx = self._index
        rewards = {a: rewards_all[idx[a]] for a in live}
        terminations = {a: done or not working[idx[a]] for a in live}
        truncations = dict.fromkeys(live, False)
        obs = {a: obs_all[a] for a in live}
        infos = {a: infos_all[a] for a in live}
        self.agents = [a for a in live if not terminations[a]]
        return obs, rewards, terminations, truncations, infos

    def _refuse_agents(self, actions: Mapping[Any, Any]) -> NoReturn:
        """Raise for the first key of ``actions`` that is not an agent, else for a missing one."""
        unknown = [k for k in actions if not (isinstance(k, str) and k in self._index)]
        if unknown:
            raise ValueError(
                f"actions: unknown agent {reprlib.repr(unknown[0])} "
                f"(the agents are {self.possible_agents[0]} .. {self.possible_agents[-1]})"
            )
        missing = [a for a in self.agents if a not in actions]
        raise MissingAction(f"actions: no action for {', '.join(missing)}")

    def _check_actions(self, acts: Sequence[Any]) -> None:
        """Raise for the first action that is not an integer in ``0..4`` (by agent)."""
        for agent, a in zip(self.possible_agents, acts, strict=True):
            if not isinstance(a, int | np.integer) or isinstance(a, bool) or not 0 <= a < N_ACTIONS:
                raise ValueError(
                    f"actions[{agent!r}]: must be an integer in 0..4 (N, S, W, E, HOVER), "
                    f"got {reprlib.repr(a)}"
                )

    def _observations(self) -> dict[str, np.ndarray]:
        """Every agent's observation: row views of a new array (zip without ``strict``, as
        in :meth:`step`)."""
        return dict(zip(self.possible_agents, self._engine.obs))  # noqa: B905

    def _infos(self) -> dict[str, dict[str, Any]]:
        """Every agent's infos, built on their first read (:class:`_PendingInfos`) from
        copies of the engine's state views (``Engine._views``) taken now."""
        v = self._engine._views
        infos = _PendingInfos(self._not_built)  # (every agent: _NOT_BUILT)
        infos._rows = (
            self.possible_agents,
            v.state_index.tolist(),
            v.terms.copy(),
            v.flag_ints.copy(),
        )
        return infos

    def state(self) -> np.ndarray:
        """Global state for centralised training: ``(11, H, W) float32`` (see STATE_CHANNELS).

        Pheromone channels are the shared map in ``global`` comm and the element-wise maximum
        of the drones' maps in ``local`` comm, clipped to ``[0, tau_max]``. One compiled pass
        over the grid (the vector env's read-out, :func:`stigmarl._vector_kernels.global_states`,
        on this one world, writing every entry: the array is not zeroed first); a new array
        each call. Not zeroing it: 27.8 -> 24.3 us per call (paper config, 7 alternating
        rounds of 2,000 calls in one process, medians, host loaded by other jobs; the
        vector env's ``(64, 11, 40, 40)`` one 2.76 -> 2.04 ms).
        """
        eng = self._engine
        if eng.world is None:
            raise NoLiveEpisode("state() before reset()")
        if eng.state is not self._state_of:  # a new episode: a new State
            self._state_ctxs = new_world_list()
            self._state_ctxs.append(step_context(eng.state, eng.kernel_params))
            self._state_fn = compiled_global_states(self._state_ctxs)
            self._state_of = eng.state
        out = np.empty((1, *self.state_space.shape), dtype=np.float32)
        self._state_fn(self._state_ctxs, eng.t, out)
        return out[0]

    # ------------------------------------------------------------------ extras
    @property
    def fields(self) -> np.ndarray:
        """Read-only pheromone map(s): ``(4, H, W)`` in global comm, ``(N, 4, H, W)`` local."""
        f = self._engine.fields
        view = (f[0] if not self.comm.local else f).view()
        view.flags.writeable = False
        return view

    def metrics(self) -> dict[str, Any]:
        """The §10 per-run metrics so far (with ``coverage_curve``)."""
        return self._engine.metrics()

    @property
    def engine(self) -> Engine:
        """The underlying :class:`~stigmarl.sim.engine.Engine` (state arrays, world)."""
        return self._engine

    def render(self) -> str | np.ndarray | None:
        """``ansi``: a text grid; ``rgb_array``: the labelled frame of the world and the four
        layers (:func:`stigmarl.render.engine_frame`); ``human``: that frame in a window
        (returns ``None``; raises :class:`stigmarl.render.DisplayError` without a display)."""
        if self.render_mode is None:
            return None
        from stigmarl.render import HumanWindow, engine_frame, render_ansi

        eng = self._engine
        if eng.world is None:
            raise NoLiveEpisode("render() before reset()")
        world = eng.world
        if self.render_mode == "ansi":
            return render_ansi(world.kinds, world.victims, eng.detected, eng.covered, eng.pos)
        frame = engine_frame(eng)
        if self.render_mode == "rgb_array":
            return frame
        if self._window is None:
            self._window = HumanWindow(self.metadata["name"], self.metadata["render_fps"])
        self._window.show(frame)
        return None

    def close(self) -> None:
        """Close the ``human`` window, if one is open."""
        if self._window is not None:
            self._window.close()
            self._window = None


def parallel_env(
    config: EnvConfig | str = "paper",
    features: str = "hybrid",
    comm: Comm | str = "global",
    dropout: float | None = None,
    render_mode: str | None = None,
) -> StigmergyEnv:
    """Create the PettingZoo ``ParallelEnv`` (see :class:`StigmergyEnv`)."""
    return StigmergyEnv(config, features, comm, dropout, render_mode)
