"""Exact re-simulation of one evaluation run: what to replay (:class:`ReplaySpec`), the recorded
:class:`Episode` and :func:`simulate`, which steps the env with the run's world and streams."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stigmarl.config import ConfigError, EnvConfig
from stigmarl.env import HOVER, StigmergyEnv
from stigmarl.policies import make_policy
from stigmarl.sim.comm import Comm
from stigmarl.sim.maps import OBSTACLE, World
from stigmarl.sim.metrics import failures_on
from stigmarl.training import ModelError, QModel

__all__ = [
    "FORMATS",
    "GIF_MAX_FRAMES",
    "HTML_FIELD_BUDGET",
    "Episode",
    "ReplaySpec",
    "auto_every",
    "make_spec",
    "simulate",
]

FORMATS = {".gif": "gif", ".mp4": "mp4", ".html": "html"}
"""Output formats, chosen by the extension of the output file."""

HTML_FIELD_BUDGET = 48_000_000
"""Most field cells (kept steps x 4 x H x W, one byte each before compression) of an HTML replay
when ``every`` is chosen automatically; the paper config and the ``large`` preset fit at
``every = 1`` (3.2 MB and 40 MB before zlib, about 0.2 MB and 4 MB after)."""

GIF_MAX_FRAMES = 250
"""An automatic GIF stride keeps at most about this many frames (plus the first)."""


@dataclass(frozen=True)
class ReplaySpec:
    """One evaluation run, as :func:`stigmarl.evaluation.evaluate` runs it.

    Attributes:
        method: a method of SPEC §8.
        config: the env config (a learned method's must match its model).
        model: the trained model of a learned method, ``None`` for a rule-based one.
        map_index: evaluation map index ``k`` (``0 <= k < maps``).
        eval_seed: root seed of the evaluation (maps and run streams).
        run_seed: the run's seed ``s``: the model's training seed, or the policy seed of a
            rule-based method.
        comm: the comm setting (SPEC §6).
        maps: number of evaluation maps of the protocol the run belongs to.
    """

    method: str
    config: EnvConfig
    model: QModel | None = None
    map_index: int = 0
    eval_seed: int = 0
    run_seed: int = 0
    comm: Comm = Comm()
    maps: int = 30

    def __post_init__(self) -> None:
        if not isinstance(self.comm, Comm):  # (a mode name would fail only in simulate())
            raise ValueError(
                f"comm: expected a Comm, got {self.comm!r} (make_spec takes a mode name and "
                "a dropout)"
            )


def make_spec(
    method: str,
    config: EnvConfig,
    *,
    model: QModel | None = None,
    map_index: int = 0,
    eval_seed: int = 0,
    run_seed: int | None = None,
    comm: Comm | str = "global",
    dropout: float | None = None,
    maps: int = 30,
) -> ReplaySpec:
    """Validate a replay request and return its :class:`ReplaySpec`.

    Rules: ``method`` is known; a learned method has a model trained for that method whose
    config matches ``config`` (:meth:`QModel.check_env`), and its training seed is the run's
    seed (``run_seed``, if given, must equal it); a rule-based method takes no model and its
    ``run_seed`` (default 0) is a non-negative policy seed; ``map_index`` is in
    ``0 .. maps - 1``, the protocol's evaluation maps (``maps`` defaults to 30, the paper's);
    seeds are non-negative; ``comm`` is a :class:`~stigmarl.sim.comm.Comm` or a mode name with
    ``dropout`` (default 0). Raises :class:`~stigmarl.config.ConfigError` or
    :class:`~stigmarl.training.ModelError` (both ``ValueError``) with a one-line reason.
    """
    from stigmarl.methods import get_method, method_names

    if method not in method_names():
        raise ConfigError(
            f"method: unknown method {method!r} (choose from {', '.join(method_names())})"
        )
    try:
        comm_value = Comm.of(comm, dropout)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if int(maps) < 1:
        raise ConfigError(f"maps: must be >= 1, got {maps}")
    if not 0 <= int(map_index) < int(maps):
        raise ConfigError(
            f"map_index: {map_index} is out of range: the evaluation maps are "
            f"0 .. {int(maps) - 1} (--maps {int(maps)})"
        )
    if int(eval_seed) < 0:
        raise ConfigError(f"seed: must be non-negative, got {eval_seed}")
    if get_method(method).trained:
        if model is None:
            raise ModelError(f"model: method {method!r} needs a trained model (--model DIR)")
        model.check_for(method, config)
        if run_seed is not None and int(run_seed) != model.run_seed:
            raise ModelError(
                f"run_seed: the model was trained with seed {model.run_seed}, not {run_seed}"
            )
        seed = model.run_seed
    else:
        if model is not None:
            raise ModelError(f"model: method {method!r} is rule-based and takes no model")
        seed = 0 if run_seed is None else int(run_seed)
        if seed < 0:
            raise ConfigError(f"run_seed: must be non-negative, got {seed}")
    return ReplaySpec(
        method=method,
        config=config,
        model=model,
        map_index=int(map_index),
        eval_seed=int(eval_seed),
        run_seed=seed,
        comm=comm_value,
        maps=int(maps),
    )


@dataclass
class Episode:
    """A recorded episode (``T = max_steps`` steps, state 0 is after reset).

    Attributes:
        spec: what was replayed.
        world: the map.
        positions: ``(T + 1, N, 2) int64`` drone cells after reset and after every step.
        actions: ``(T, N) int64`` action of every drone in step ``t + 1``.
        rewards: ``(T, N) float64`` Eq. (3) reward of every drone in step ``t + 1``.
        coverage: ``(T + 1,) float64`` coverage % (index ``t >= 1`` equals the run's coverage
            curve at ``t - 1``, the last value its ``coverage_pct``).
        victim_step: ``(V,) int64`` step at which each victim was detected, -1 if never.
        covered_step: ``(H, W) int64`` step at which each cell was first covered, -1 if never.
        link_pairs: ``(P, 2) int64`` drone pairs ``(i, j)``, ``i < j``, in row-major order.
        links: ``(T + 1, P) bool`` link of each pair after reset and every step (in local comm
            only the links that were up).
        field_steps: ``(S,) int64`` the kept steps: ``0, every, 2 every, ...`` and ``T``.
        fields: ``(S, 4, H, W) float32`` pheromone layers at those steps.
        field_max: ``(4,) float64`` maximum of each layer over every step (the colour scale).
        metrics: the run's ``episodes.csv`` row (:data:`~stigmarl.evaluation.RECORD_COLUMNS`).
        every: the field stride.
        seconds: wall time of the simulation.
    """

    spec: ReplaySpec
    world: World
    positions: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    coverage: np.ndarray
    victim_step: np.ndarray
    covered_step: np.ndarray
    link_pairs: np.ndarray
    links: np.ndarray
    field_steps: np.ndarray
    fields: np.ndarray
    field_max: np.ndarray
    metrics: dict[str, Any]
    every: int
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    failed_step: np.ndarray | None = None
    """``(N,) int64`` step at which each drone failed, -1 never (None: drones cannot fail)."""
    alarms: np.ndarray | None = None
    """``(K, 3) int64`` ``(step, row, col)`` of every false alarm, in step order (None: no
    false alarms can be raised)."""
    links_down: np.ndarray | None = None
    """``(T + 1, P) bool`` pairs in range whose link is down, where links can fail: local comm
    with a dropout or a link model other than ``iid`` (None otherwise)."""
    links_delayed: np.ndarray | None = None
    """``(T + 1, P) bool`` pairs whose link is up and carried a map older than the step (in
    either direction), with message delay on (None otherwise)."""

    def link_down_matrix(self, t: int) -> np.ndarray | None:
        """``(N, N) bool`` links in range but down at step ``t`` (upper triangle), or None."""
        if self.links_down is None:
            return None
        n = self.positions.shape[1]
        out = np.zeros((n, n), dtype=bool)
        if len(self.link_pairs):
            out[self.link_pairs[:, 0], self.link_pairs[:, 1]] = self.links_down[t]
        return out

    def link_delayed_matrix(self, t: int) -> np.ndarray | None:
        """``(N, N) bool`` links up whose map was delayed at step ``t`` (upper triangle), or
        None."""
        if self.links_delayed is None:
            return None
        n = self.positions.shape[1]
        out = np.zeros((n, n), dtype=bool)
        if len(self.link_pairs):
            out[self.link_pairs[:, 0], self.link_pairs[:, 1]] = self.links_delayed[t]
        return out

    def failed(self, t: int) -> np.ndarray | None:
        """``(N,) bool`` drones failed by step ``t`` (None when drones cannot fail)."""
        if self.failed_step is None:
            return None
        return (self.failed_step >= 0) & (self.failed_step <= t)

    def alarms_at(self, t: int, since: int | None = None) -> np.ndarray | None:
        """``(K, 2)`` cells of the false alarms raised in step ``t``, or with ``since`` in
        the steps after ``since`` up to ``t`` (a video frame's, when frames skip steps);
        None: none can be raised."""
        if self.alarms is None:
            return None
        step = self.alarms[:, 0]
        first = t if since is None else since + 1
        return self.alarms[(step >= first) & (step <= t), 1:]

    @property
    def steps(self) -> int:
        """``T``, the number of steps."""
        return int(self.actions.shape[0])

    def detected(self, t: int) -> np.ndarray:
        """``(V,) bool`` victims detected by step ``t``."""
        return (self.victim_step >= 0) & (self.victim_step <= t)

    def covered(self, t: int) -> np.ndarray:
        """``(H, W) bool`` cells covered by step ``t``."""
        return (self.covered_step >= 0) & (self.covered_step <= t)

    def victims_found(self) -> np.ndarray:
        """``(T + 1,) int64`` victims detected by each step."""
        found = self.victim_step[self.victim_step >= 0]
        counts = np.bincount(found, minlength=self.steps + 1)
        return np.cumsum(counts)[: self.steps + 1]

    def link_matrix(self, t: int) -> np.ndarray:
        """``(N, N) bool`` links at step ``t`` (upper triangle)."""
        n = self.positions.shape[1]
        out = np.zeros((n, n), dtype=bool)
        if len(self.link_pairs):
            out[self.link_pairs[:, 0], self.link_pairs[:, 1]] = self.links[t]
        return out


class _ReplayEnv(StigmergyEnv):
    """The env, reset onto a given world and streams (an evaluation run's)."""

    def reset_to(self, world: World, comm_rng: np.random.Generator, fault_rngs):  # noqa: ANN001
        self._engine.reset(world, comm_rng, fault_rngs)
        self.agents = list(self.possible_agents)
        return self._observations(), self._infos()


def auto_every(config: EnvConfig, fmt: str) -> int:
    """The default stride of kept steps for an output format.

    ``mp4``: 1 (every step is a frame). ``gif``: ``ceil(T / 250)``, at most about 250 frames.
    ``html``: the smallest stride whose fields fit :data:`HTML_FIELD_BUDGET` cells (1 for the
    paper config and the ``large`` preset).
    """
    steps = config.max_steps
    if fmt == "mp4":
        return 1
    if fmt == "gif":
        return max(1, math.ceil(steps / GIF_MAX_FRAMES))
    if fmt == "html":
        cells = 4 * config.height * config.width
        k = 1
        while _n_kept(steps, k) * cells > HTML_FIELD_BUDGET and k < steps:
            k += 1
        return k
    raise ValueError(f"format: unknown format {fmt!r} (choose from gif, mp4, html)")


def _n_kept(steps: int, every: int) -> int:
    return steps // every + 1 + (1 if steps % every else 0)


def simulate(
    spec: ReplaySpec, every: int = 1, on_step: Callable[[int], None] | None = None
) -> Episode:
    """Re-simulate the run of ``spec`` and record it (fields every ``every`` steps and the last).

    ``on_step(t)`` is called after each step (progress bars).
    """
    import time

    every = int(every)
    if every < 1:
        raise ConfigError(f"every: must be >= 1, got {every}")
    cfg = spec.config
    from stigmarl.evaluation import eval_world, run_streams
    from stigmarl.methods import get_method

    meth = get_method(spec.method)
    features = meth.features or "hybrid"
    start = time.perf_counter()
    env = _ReplayEnv(cfg, features, spec.comm)
    world = eval_world(cfg, spec.eval_seed, spec.map_index)
    streams = run_streams(spec.eval_seed, spec.run_seed, spec.map_index)
    obs, infos = env.reset_to(world, streams.comm, streams.faults)
    if meth.deep:  # (its policy object draws as its evaluation run does)
        from stigmarl.deep.rollout import DeepPolicy

        policy = DeepPolicy(spec.model, env, streams.policy)
    else:
        policy = make_policy(
            meth,
            env,
            streams.policy,
            q=spec.model.q if meth.learned else None,
            explore_rng=streams.exploration,
        )
    eng = env.engine
    T, n = cfg.max_steps, cfg.n_drones
    h, w = world.shape
    iu = np.triu_indices(n, 1)
    positions = np.zeros((T + 1, n, 2), dtype=np.int64)
    actions = np.zeros((T, n), dtype=np.int64)
    rewards = np.zeros((T, n), dtype=np.float64)
    links = np.zeros((T + 1, len(iu[0])), dtype=bool)
    covered_step = np.full((h, w), -1, dtype=np.int64)
    victim_step = np.full(len(world.victims), -1, dtype=np.int64)
    kept = [t for t in range(0, T + 1, every)]
    if kept[-1] != T:
        kept.append(T)
    kept_index = {t: i for i, t in enumerate(kept)}
    fields = np.zeros((len(kept), 4, h, w), dtype=np.float32)
    field_max = np.zeros(4, dtype=np.float64)
    n_free = int((world.kinds != OBSTACLE).sum())
    cov0 = eng.n_covered / n_free * 100.0
    agents = env.possible_agents

    failed_step = np.full(n, -1, dtype=np.int64) if failures_on(cfg) else None
    alarms: list[np.ndarray] = []
    # when links can fail (local comm with dropout or another link model), the links in
    # range that are down are recorded too
    links_down = (
        np.zeros((T + 1, len(iu[0])), dtype=bool)
        if spec.comm.local and (cfg.link_model != "iid" or spec.comm.dropout > 0)
        else None
    )
    # with message delay on, the links up that carried an older map
    delayed = spec.comm.local and cfg.comm_delay + cfg.comm_delay_jitter > 0
    links_delayed = np.zeros((T + 1, len(iu[0])), dtype=bool) if delayed else None

    def record(t: int) -> None:
        positions[t] = eng.pos
        lk = eng.links
        links[t] = (lk | lk.T)[iu]
        if links_down is not None:
            d = eng.pos[iu[0]] - eng.pos[iu[1]]
            ok = eng.working[iu[0]] & eng.working[iu[1]]
            in_range = ok & (np.sqrt((d * d).sum(axis=1)) <= cfg.comm_radius)
            links_down[t] = in_range & ~links[t]
        if links_delayed is not None:
            old = eng.ages > 0
            links_delayed[t] = links[t] & (old | old.T)[iu]
        if failed_step is not None:
            failed_step[(failed_step < 0) & ~eng.working] = t
        if cfg.false_alarm_rate > 0:
            cells = eng.alarms
            alarms.append(np.column_stack([np.full(len(cells), t), cells]))
        covered_step[(covered_step < 0) & eng.covered] = t
        victim_step[(victim_step < 0) & eng.detected] = t
        f = eng.fields.max(axis=0)
        np.maximum(field_max, f.reshape(4, -1).max(axis=1), out=field_max)
        i = kept_index.get(t)
        if i is not None:
            fields[i] = f

    record(0)
    t = 0
    while t < T:
        if env.agents:
            acts = policy.act(obs, infos)
            actions[t] = [acts.get(a, HOVER) for a in agents]  # (a failed drone: HOVER)
            obs, rew, _, _, infos = env.step(acts)
            rewards[t] = [rew.get(a, 0.0) for a in agents]
        else:  # every drone has failed: the world runs on (the fields evaporate) to the end
            actions[t] = HOVER
            eng.step(actions[t])
        t += 1
        record(t)
        if on_step is not None:
            on_step(t)
    metrics = env.metrics()
    curve = metrics.pop("coverage_curve")
    coverage = np.concatenate([[cov0], curve])
    row = {
        "method": spec.method,
        "run_seed": spec.run_seed,
        "map_index": spec.map_index,
        **spec.comm.as_dict(),
        **metrics,
    }
    return Episode(
        spec=spec,
        world=world,
        positions=positions,
        actions=actions,
        rewards=rewards,
        coverage=coverage,
        victim_step=victim_step,
        covered_step=covered_step,
        link_pairs=np.stack(iu, axis=1).astype(np.int64).reshape(-1, 2),
        links=links,
        field_steps=np.array(kept, dtype=np.int64),
        failed_step=failed_step,
        links_down=links_down,
        links_delayed=links_delayed,
        alarms=np.concatenate(alarms).astype(np.int64).reshape(-1, 3) if alarms else None,
        fields=fields,
        field_max=field_max,
        metrics=row,
        every=every,
        seconds=time.perf_counter() - start,
    )
