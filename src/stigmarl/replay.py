"""Replays: re-simulate one evaluation run exactly and write it as a GIF, an MP4 or an HTML viewer.

A replay names an evaluation run of :func:`stigmarl.evaluation.evaluate` by (config, method,
model, evaluation seed, training seed, map seed, comm, dropout) and re-simulates it step by step
through :class:`~stigmarl.env.StigmergyEnv` and :func:`~stigmarl.policies.make_policy`, with the
streams evaluation uses: map ``eval_world(config, eval_seed, k)``, policy ``stream(eval_seed,
"policy", s, k)``, comm ``stream(eval_seed, "comm", s, k)``, where ``s`` is the model's training
seed for a learned method and the policy seed for a rule-based one. The Python policies make the
same draws as the compiled loop, so the replay *is* that run: its final metrics equal the run's
row of ``episodes.csv``.

Every step records positions, actions, rewards, detections, coverage and the comm links; the
pheromone fields (the shared map, or in local comm the element-wise maximum of the drones'
maps, as the renderer shows) are kept every ``every`` steps and at the last step. From this
:class:`Episode`:

- :func:`write_gif` and :func:`write_mp4` draw one labelled :func:`~stigmarl.render.render_frame`
  per kept step, each layer on the episode's own colour scale (its maximum over all steps);
- :func:`write_html` writes one self-contained page (inline JS, CSS and data; no network): a
  canvas viewer with play / pause / step / scrub, a layer choice, sensing-window and link
  toggles and a live readout, the data as zlib-compressed base64 typed arrays (fields quantised
  to uint8 on the per-layer scale) decoded by the browser's ``DecompressionStream``;
- :func:`save_record` writes the compact ``.npz`` record (:data:`RECORD_KEYS`).
"""

from __future__ import annotations

import base64
import html
import itertools
import json
import math
import os
import tempfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from stigmarl import __version__
from stigmarl.config import ConfigError, EnvConfig
from stigmarl.env import StigmergyEnv
from stigmarl.io import atomic_write_text, load_npz, save_npz
from stigmarl.policies import make_policy
from stigmarl.render import COLORS, HEAT_STOPS, LAYER_NAMES, colormap, render_frame
from stigmarl.seeding import stream
from stigmarl.sim.maps import OBSTACLE, World
from stigmarl.sim.params import COMM_MODES
from stigmarl.training import LEARNED_METHODS, ModelError, QModel

__all__ = [
    "ACTION_NAMES",
    "FORMATS",
    "GIF_HEAT_LEVELS",
    "HTML_FIELD_BUDGET",
    "RECORD_KEYS",
    "Episode",
    "ReplaySpec",
    "auto_every",
    "load_record",
    "make_spec",
    "record_path",
    "replay_frames",
    "save_record",
    "simulate",
    "write_gif",
    "write_html",
    "write_mp4",
]

FORMATS = {".gif": "gif", ".mp4": "mp4", ".html": "html"}
"""Output formats, chosen by the extension of the output file."""

ACTION_NAMES = ("N", "S", "W", "E", "HOVER")
"""Action names (SPEC §2), as the viewer shows them."""

HTML_FIELD_BUDGET = 48_000_000
"""Most field cells (kept steps x 4 x H x W, one byte each before compression) of an HTML replay
when ``every`` is chosen automatically; the paper config and the ``large`` preset fit at
``every = 1`` (3.2 MB and 40 MB before zlib, about 0.2 MB and 4 MB after)."""

GIF_MAX_FRAMES = 250
"""An automatic GIF stride keeps at most about this many frames (plus the first)."""

GIF_HEAT_LEVELS = 32
"""Distinct heat colours in a GIF (one fixed 256-colour palette for every frame)."""

RECORD_KEYS = (
    "positions", "actions", "rewards", "coverage_pct", "victims_found", "detected",
    "victim_step", "covered_step", "links", "link_pairs", "field_steps", "fields",
    "field_scale", "kinds", "victims", "starts", "method", "comm", "dropout", "eval_seed",
    "train_seed", "map_seed", "every", "config_json", "meta_json",
)  # fmt: skip
"""Arrays of the ``.npz`` episode record (see :func:`save_record`)."""

_SCALAR_KEYS = ("method", "comm", "dropout", "eval_seed", "train_seed", "map_seed", "every",
                "config_json", "meta_json")  # fmt: skip


# ---------------------------------------------------------------------- what to replay
@dataclass(frozen=True)
class ReplaySpec:
    """One evaluation run, as :func:`stigmarl.evaluation.evaluate` runs it.

    Attributes:
        method: a method of SPEC §8.
        config: the env config (a learned method's must match its model).
        model: the trained model of a learned method, ``None`` for a rule-based one.
        map_seed: evaluation map index ``k`` (``0 <= k < maps``).
        eval_seed: root seed of the evaluation (maps and run streams).
        train_seed: the run's seed ``s``: the model's training seed, or the policy seed of a
            rule-based method.
        comm, dropout: comm mode and link dropout (SPEC §6).
        maps: number of evaluation maps of the protocol the run belongs to.
    """

    method: str
    config: EnvConfig
    model: QModel | None = None
    map_seed: int = 0
    eval_seed: int = 0
    train_seed: int = 0
    comm: str = "global"
    dropout: float = 0.0
    maps: int = 30


def make_spec(
    method: str,
    config: EnvConfig,
    *,
    model: QModel | None = None,
    map_seed: int = 0,
    eval_seed: int = 0,
    train_seed: int | None = None,
    comm: str = "global",
    dropout: float = 0.0,
    maps: int = 30,
) -> ReplaySpec:
    """Validate a replay request and return its :class:`ReplaySpec`.

    Rules: ``method`` is known; a learned method has a model trained for that method whose
    config matches ``config`` (:meth:`QModel.check_env`), and its training seed is the run's
    seed (``train_seed``, if given, must equal it); a rule-based method takes no model and its
    ``train_seed`` (default 0) is a non-negative policy seed; the map seed is in
    ``0 .. maps - 1``, the protocol's evaluation maps (``maps`` defaults to 30, the paper's);
    seeds are non-negative; ``comm`` is ``global`` or ``local`` and ``dropout`` in ``[0, 1]``,
    0 in global comm. Raises :class:`~stigmarl.config.ConfigError` or
    :class:`~stigmarl.training.ModelError` (both ``ValueError``) with a one-line reason.
    """
    from stigmarl.evaluation import METHODS

    if method not in METHODS:
        raise ConfigError(f"method: unknown method {method!r} (choose from {', '.join(METHODS)})")
    if comm not in COMM_MODES:
        raise ConfigError(f"comm: unknown comm mode {comm!r} (choose from global, local)")
    dropout = float(dropout)
    if not 0.0 <= dropout <= 1.0:
        raise ConfigError(f"dropout: must be in [0, 1], got {dropout}")
    if comm == "global" and dropout != 0.0:
        raise ConfigError("dropout: link dropout needs comm 'local'")
    if int(maps) < 1:
        raise ConfigError(f"maps: must be >= 1, got {maps}")
    if not 0 <= int(map_seed) < int(maps):
        raise ConfigError(f"map seed: {map_seed} is out of range: the evaluation maps are "
                          f"0 .. {int(maps) - 1} (--maps {int(maps)})")  # fmt: skip
    if int(eval_seed) < 0:
        raise ConfigError(f"seed: must be non-negative, got {eval_seed}")
    if method in LEARNED_METHODS:
        if model is None:
            raise ModelError(f"model: method {method!r} needs a trained model (--model DIR)")
        model.check_for(method, config)
        if train_seed is not None and int(train_seed) != model.train_seed:
            raise ModelError(f"train seed: the model was trained with seed {model.train_seed}, "
                             f"not {train_seed}")  # fmt: skip
        seed = model.train_seed
    else:
        if model is not None:
            raise ModelError(f"model: method {method!r} is rule-based and takes no model")
        seed = 0 if train_seed is None else int(train_seed)
        if seed < 0:
            raise ConfigError(f"train seed: must be non-negative, got {seed}")
    return ReplaySpec(method=method, config=config, model=model, map_seed=int(map_seed),
                      eval_seed=int(eval_seed), train_seed=seed, comm=comm, dropout=dropout,
                      maps=int(maps))  # fmt: skip


# ---------------------------------------------------------------------- the record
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
    """The env, reset onto a given world and comm stream (an evaluation run's)."""

    def reset_to(self, world: World, comm_rng: np.random.Generator):
        self._engine.reset(world, comm_rng)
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
    learned = spec.method in LEARNED_METHODS
    features = spec.method if learned else "hybrid"
    from stigmarl.evaluation import eval_world

    start = time.perf_counter()
    env = _ReplayEnv(cfg, features, spec.comm, spec.dropout)
    world = eval_world(cfg, spec.eval_seed, spec.map_seed)
    s, k = spec.train_seed, spec.map_seed
    obs, infos = env.reset_to(world, stream(spec.eval_seed, "comm", s, k))
    policy = make_policy("q" if learned else spec.method, env,
                         stream(spec.eval_seed, "policy", s, k),
                         q=spec.model.q if learned else None)  # fmt: skip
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

    def record(t: int) -> None:
        positions[t] = eng.pos
        lk = eng.links
        links[t] = (lk | lk.T)[iu]
        covered_step[(covered_step < 0) & eng.covered] = t
        victim_step[(victim_step < 0) & eng.detected] = t
        f = eng.fields.max(axis=0)
        np.maximum(field_max, f.reshape(4, -1).max(axis=1), out=field_max)
        i = kept_index.get(t)
        if i is not None:
            fields[i] = f

    record(0)
    t = 0
    while env.agents:
        acts = policy.act(obs, infos)
        actions[t] = [acts[a] for a in agents]
        obs, rew, _, _, infos = env.step(acts)
        rewards[t] = [rew[a] for a in agents]
        t += 1
        record(t)
        if on_step is not None:
            on_step(t)
    metrics = env.metrics()
    curve = metrics.pop("coverage_curve")
    coverage = np.concatenate([[cov0], curve])
    row = {"method": spec.method, "train_seed": s, "map_seed": k, "comm": spec.comm,
           "dropout": float(spec.dropout), **metrics}  # fmt: skip
    return Episode(spec=spec, world=world, positions=positions, actions=actions,
                   rewards=rewards, coverage=coverage, victim_step=victim_step,
                   covered_step=covered_step,
                   link_pairs=np.stack(iu, axis=1).astype(np.int64).reshape(-1, 2),
                   links=links, field_steps=np.array(kept, dtype=np.int64), fields=fields,
                   field_max=field_max, metrics=row, every=every,
                   seconds=time.perf_counter() - start)  # fmt: skip


def record_path(out: str | Path) -> Path:
    """The ``.npz`` record beside an output file: ``run.gif`` -> ``run.npz``."""
    return Path(out).with_suffix(".npz")


def _meta(ep: Episode) -> dict[str, Any]:
    spec, cfg = ep.spec, ep.spec.config
    return {
        "format": "stigmarl-replay",
        "format_version": 1,
        "stigmarl_version": __version__,
        "method": spec.method,
        "eval_seed": spec.eval_seed,
        "train_seed": spec.train_seed,
        "map_seed": spec.map_seed,
        "maps": spec.maps,
        "comm": spec.comm,
        "dropout": spec.dropout,
        "every": ep.every,
        "max_steps": cfg.max_steps,
        "height": cfg.height,
        "width": cfg.width,
        "n_drones": cfg.n_drones,
        "n_victims": int(len(ep.world.victims)),
        "sensing_radius": cfg.sensing_radius,
        "comm_radius": cfg.comm_radius,
        "model_config_hash": None if spec.model is None else spec.model.manifest["config_hash"],
        "model_episodes": None if spec.model is None else spec.model.manifest["episodes_done"],
        "streams": {
            "map": f"stream({spec.eval_seed}, 'eval_maps', {spec.map_seed})",
            "policy": f"stream({spec.eval_seed}, 'policy', {spec.train_seed}, {spec.map_seed})",
            "comm": f"stream({spec.eval_seed}, 'comm', {spec.train_seed}, {spec.map_seed})",
        },
        "layers": list(LAYER_NAMES),
        "field_scale": [float(v) for v in ep.field_max],
        "metrics": ep.metrics,
    }


def quantise_fields(fields: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``uint8`` fields on a per-layer scale: ``round(255 * clip(f / scale, 0, 1))``."""
    top = np.where(scale > 0, scale, 1.0).astype(np.float64)[None, :, None, None]
    return np.rint(np.clip(fields / top, 0.0, 1.0) * 255.0).astype(np.uint8)


def _record_arrays(ep: Episode, fields_dtype: str = "uint8") -> dict[str, np.ndarray]:
    if fields_dtype == "uint8":
        fields = quantise_fields(ep.fields, ep.field_max)
    elif fields_dtype == "float32":
        fields = ep.fields.astype(np.float32)
    else:
        raise ConfigError(f"fields dtype: must be uint8 or float32, got {fields_dtype!r}")
    spec = ep.spec
    meta = _meta(ep)
    meta["fields_dtype"] = fields_dtype
    pos_dtype = np.int16 if max(ep.world.shape) < 2**15 else np.int32
    return {
        "positions": ep.positions.astype(pos_dtype),
        "actions": ep.actions.astype(np.int8),
        "rewards": ep.rewards.astype(np.float64),
        "coverage_pct": ep.coverage.astype(np.float64),
        "victims_found": ep.victims_found().astype(np.int32),
        "detected": np.stack([ep.detected(t) for t in range(ep.steps + 1)])
        if len(ep.victim_step)
        else np.zeros((ep.steps + 1, 0), dtype=bool),
        "victim_step": ep.victim_step.astype(np.int32),
        "covered_step": ep.covered_step.astype(np.int32),
        "links": ep.links,
        "link_pairs": ep.link_pairs.astype(np.int32),
        "field_steps": ep.field_steps.astype(np.int32),
        "fields": fields,
        "field_scale": ep.field_max.astype(np.float64),
        "kinds": ep.world.kinds.astype(np.int8),
        "victims": ep.world.victims.astype(np.int32).reshape(-1, 2),
        "starts": ep.world.starts.astype(np.int32),
        "method": np.array(spec.method),
        "comm": np.array(spec.comm),
        "dropout": np.array(float(spec.dropout)),
        "eval_seed": np.array(spec.eval_seed, dtype=np.int64),
        "train_seed": np.array(spec.train_seed, dtype=np.int64),
        "map_seed": np.array(spec.map_seed, dtype=np.int64),
        "every": np.array(ep.every, dtype=np.int64),
        "config_json": np.array(spec.config.to_json()),
        "meta_json": np.array(json.dumps(meta, sort_keys=True)),
    }


def save_record(ep: Episode, path: str | Path, fields_dtype: str = "uint8") -> Path:
    """Write the compact ``.npz`` episode record (deterministic bytes, atomic).

    Arrays (:data:`RECORD_KEYS`; ``T`` steps, ``N`` drones, ``V`` victims, ``P`` drone pairs,
    ``S`` kept steps): ``positions (T+1, N, 2) int16`` (row, col), ``actions (T, N) int8``
    (0 N, 1 S, 2 W, 3 E, 4 HOVER, action of step ``t + 1``), ``rewards (T, N)``,
    ``coverage_pct (T+1,)``, ``victims_found (T+1,)``, ``detected (T+1, V) bool``,
    ``victim_step (V,)`` and ``covered_step (H, W)`` (first step, -1 never), ``links (T+1, P)
    bool`` over ``link_pairs (P, 2)``, ``field_steps (S,)``, ``fields (S, 4, H, W)`` (layers
    coverage, victim, risk, comm; ``uint8`` on the per-layer scale ``field_scale (4,)``, value
    ``fields / 255 * field_scale``, or ``float32`` values with ``fields_dtype="float32"``),
    the world (``kinds``, ``victims``, ``starts``), the run's identity (``method``, ``comm``,
    ``dropout``, ``eval_seed``, ``train_seed``, ``map_seed``, ``every``) and two JSON strings,
    ``config_json`` (the resolved config) and ``meta_json`` (all of the above and the run's
    ``episodes.csv`` metrics). Read it with :func:`load_record` or ``numpy.load``.
    """
    return save_npz(Path(path), _record_arrays(ep, fields_dtype))


def load_record(path: str | Path) -> dict[str, Any]:
    """Read a record written by :func:`save_record`: its arrays (the run's identity and the
    JSON strings, stored as 1-element arrays, as Python values), plus ``meta`` and ``config``
    (parsed JSON) and ``fields_float`` (the fields as ``float32`` values)."""
    arrays: dict[str, Any] = load_npz(Path(path))
    missing = [k for k in RECORD_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"{path}: not a stigmarl replay record (lacks {', '.join(missing)})")
    for key in _SCALAR_KEYS:  # saved as 1-element arrays
        arrays[key] = arrays[key].reshape(-1)[0].item()
    arrays["meta"] = json.loads(arrays["meta_json"])
    arrays["config"] = json.loads(arrays["config_json"])
    f = arrays["fields"]
    if f.dtype == np.uint8:
        scale = arrays["field_scale"].astype(np.float32)[None, :, None, None]
        arrays["fields_float"] = f.astype(np.float32) / np.float32(255.0) * scale
    else:
        arrays["fields_float"] = f.astype(np.float32)
    return arrays


# ---------------------------------------------------------------------- frames and video
def _default_video_cell_px(grid_shape: tuple[int, int], fmt: str) -> int:
    panel = 200 if fmt == "gif" else 240
    return int(np.clip(panel // max(grid_shape), 1, 12))


def replay_frames(
    ep: Episode,
    cell_px: int,
    heat_levels: int | None = None,
    on_frame: Callable[[int], None] | None = None,
):
    """Yield the labelled frame of every kept step (shared per-layer scale: the episode max)."""
    spec, world = ep.spec, ep.world
    radius = spec.config.sensing_radius
    found = ep.victims_found()
    n_v = len(world.victims)
    for i, t in enumerate(ep.field_steps.tolist()):
        caption = (f"{spec.method}  map {spec.map_seed}  step {t}/{ep.steps}  "
                   f"coverage {ep.coverage[t]:.1f}%  victims {int(found[t])}/{n_v}")  # fmt: skip
        yield render_frame(world.kinds, world.victims, ep.detected(t), ep.covered(t),
                           ep.positions[t], ep.fields[i], cell_px=cell_px,
                           sensing_radius=radius, comm_links=ep.link_matrix(t),
                           scales=ep.field_max, caption=caption,
                           heat_levels=heat_levels)  # fmt: skip
        if on_frame is not None:
            on_frame(i + 1)


def _temp_beside(path: Path) -> Path:
    """A new empty file next to ``path`` (same suffix, so ffmpeg picks the container), with the
    usual permissions (``mkstemp`` makes 0600)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    try:
        mask = os.umask(0)
        os.umask(mask)
        os.fchmod(fd, 0o666 & ~mask)
    finally:
        os.close(fd)
    return Path(tmp)


def _gif_palette(levels: int) -> np.ndarray:
    """The fixed GIF palette: every :data:`COLORS` entry and the ``levels`` heat colours."""
    heat = colormap(np.arange(levels) / (levels - 1))
    pal = np.concatenate([np.array(list(COLORS.values()), dtype=np.uint8), heat])
    _, first = np.unique(pal, axis=0, return_index=True)
    pal = pal[np.sort(first)]
    if len(pal) > 256:  # pragma: no cover - levels are bounded by the caller
        raise ValueError("GIF palette has more than 256 colours")
    return pal


def write_gif(ep: Episode, path: str | Path, *, cell_px: int | None = None, fps: float = 10.0,
              on_frame: Callable[[int], None] | None = None) -> Path:  # fmt: skip
    """One frame per kept step, looping; one fixed palette (:data:`GIF_HEAT_LEVELS` heat
    colours), so frames are not re-quantised and the heat colours mean the same in every
    frame. ``fps`` is frames per second (GIF delays are whole centiseconds)."""
    from PIL import Image

    path = Path(path)
    if cell_px is None:
        cell_px = _default_video_cell_px(ep.world.shape, "gif")
    pal = _gif_palette(GIF_HEAT_LEVELS)
    pal_img = Image.new("P", (1, 1))
    pal_img.putpalette(pal.ravel().tolist() + [0] * (768 - pal.size))
    images = [
        Image.fromarray(f).quantize(palette=pal_img, dither=Image.Dither.NONE)
        for f in replay_frames(ep, cell_px, GIF_HEAT_LEVELS, on_frame)
    ]
    tmp = _temp_beside(path)
    try:
        duration = max(20, int(round(1000.0 / fps / 10.0)) * 10)
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=duration, loop=0, optimize=False)  # fmt: skip
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_mp4(ep: Episode, path: str | Path, *, cell_px: int | None = None, fps: float = 20.0,
              on_frame: Callable[[int], None] | None = None) -> Path:  # fmt: skip
    """H.264 (``yuv420p``) video, one frame per kept step, through the ffmpeg binary of
    ``imageio-ffmpeg``; frames are padded with background to even width and height."""
    import imageio_ffmpeg

    path = Path(path)
    if cell_px is None:
        cell_px = _default_video_cell_px(ep.world.shape, "mp4")
    frames = replay_frames(ep, cell_px, None, on_frame)
    first = next(frames)
    h, w = first.shape[:2]
    ph, pw = h + h % 2, w + w % 2
    bg = np.array(COLORS["background"], dtype=np.uint8)
    canvas = np.empty((ph, pw, 3), dtype=np.uint8)
    canvas[...] = bg
    tmp = _temp_beside(path)
    try:
        writer = imageio_ffmpeg.write_frames(
            str(tmp), (pw, ph), fps=fps, codec="libx264", quality=7, macro_block_size=1,
            pix_fmt_out="yuv420p", output_params=["-movflags", "+faststart"],
            ffmpeg_log_level="error",
        )  # fmt: skip
        writer.send(None)
        try:
            for frame in itertools.chain([first], frames):
                canvas[:h, :w] = frame
                writer.send(canvas.tobytes())
        finally:
            writer.close()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


# ---------------------------------------------------------------------- HTML viewer
def _b64(arr: np.ndarray) -> dict[str, Any]:
    arr = np.ascontiguousarray(arr)
    raw = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
    return {
        "dtype": {"u1": "uint8", "i1": "int8", "u2": "uint16", "i2": "int16", "i4": "int32",
                  "u4": "uint32", "f4": "float32", "f8": "float64"}[arr.dtype.str[1:]],
        "shape": list(arr.shape),
        "zlib": base64.b64encode(zlib.compress(raw, 6)).decode("ascii"),
    }  # fmt: skip


def html_data(ep: Episode) -> dict[str, Any]:
    """The viewer's data: metadata, per-step coverage (exact floats) and compressed arrays."""
    world = ep.world
    h, w = world.shape
    pos_dtype = np.uint8 if max(h, w) <= 256 else np.uint16
    packed = np.packbits(ep.links, axis=1, bitorder="little") if ep.links.shape[1] \
        else np.zeros((ep.steps + 1, 0), dtype=np.uint8)  # fmt: skip
    meta = _meta(ep)
    meta["actions"] = list(ACTION_NAMES)
    meta["colors"] = {k: list(v) for k, v in COLORS.items()}
    meta["heat_stops"] = HEAT_STOPS.astype(int).tolist()
    meta["link_bytes"] = int(packed.shape[1])
    return {
        "meta": meta,
        "coverage": [float(v) for v in ep.coverage],
        "arrays": {
            "kinds": _b64(world.kinds.astype(np.uint8)),
            "victims": _b64(world.victims.astype(np.int32).reshape(-1, 2)),
            "victim_step": _b64(ep.victim_step.astype(np.int32)),
            "covered_step": _b64(ep.covered_step.astype(np.int32)),
            "positions": _b64(ep.positions.astype(pos_dtype)),
            "actions": _b64(ep.actions.astype(np.uint8)),
            "links": _b64(packed),
            "link_pairs": _b64(ep.link_pairs.astype(np.int32).reshape(-1, 2)),
            "field_steps": _b64(ep.field_steps.astype(np.int32)),
            "fields": _b64(quantise_fields(ep.fields, ep.field_max)),
        },
    }


def _template() -> str:
    return resources.files("stigmarl").joinpath("viewer/viewer.html").read_text("utf-8")


def html_text(ep: Episode) -> str:
    """The self-contained viewer page of ``ep``."""
    data = json.dumps(html_data(ep), separators=(",", ":"), allow_nan=False)
    # inside <script type="application/json">: keep "</script>" and "<!--" out of the text
    data = data.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
    spec = ep.spec
    title = (f"stigmarl replay: {spec.method}, map {spec.map_seed}, seed {spec.train_seed}, "
             f"{spec.comm} comm")  # fmt: skip
    page = _template()
    for key, value in (("__TITLE__", html.escape(title)), ("__DATA__", data)):
        if key not in page:  # pragma: no cover - the template ships with the package
            raise RuntimeError(f"viewer template lacks {key}")
        page = page.replace(key, value, 1)
    return page


def write_html(ep: Episode, path: str | Path) -> Path:
    """Write the self-contained HTML viewer (atomic)."""
    return atomic_write_text(Path(path), html_text(ep))
