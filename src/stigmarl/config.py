"""Typed, frozen configuration of the world (SPEC §1–§7), presets, TOML loading and overrides.

Every parameter of the simulator lives in :class:`EnvConfig`, with the paper's values as
defaults. A config is validated when it is built: an unknown key, a wrong type or an impossible
value raises one :class:`ConfigError` naming the key and the reason. Every integer key has
an upper bound (the ``MAX_*`` constants below, with :data:`INT_RANGES`), and a config is
refused when one run of it would need more than :data:`MEMORY_LIMIT` bytes
(:func:`memory_estimate`, :func:`check_fits`).

Building an :class:`EnvConfig` never touches a file. A config with a text map holds the map
itself (the parsed world and the sha256 of the file's bytes), with ``map_file`` as the
absolute path it was read from; the map is read by :meth:`EnvConfig.from_map_file` (and
through it by :func:`resolve_config` and :meth:`EnvConfig.from_dict`), using
:mod:`stigmarl.maploader`. This module imports :mod:`stigmarl.sim` only inside functions:
the map loader, and :func:`stigmarl.sim.params.n_states` for the size of a Q-table.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import reprlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from stigmarl.errors import ConfigError
from stigmarl.io import parse_toml

if TYPE_CHECKING:
    from stigmarl.maploader import MapFile

__all__ = [
    "CHOICES",
    "FAULT_KEYS",
    "LINK_KEYS",
    "LINK_MODEL_KEYS",
    "LOCAL_COMM_KEYS",
    "INT_RANGES",
    "MAX_BATTERY_BINS",
    "MAX_BIN_EDGES",
    "MAX_CELLS",
    "MAX_CONFIG_BYTES",
    "MAX_DRONES",
    "MAX_EPISODES",
    "MAX_EVAL_MAPS",
    "MAX_RADIUS",
    "MAX_RUN_SEEDS",
    "MAX_SEED",
    "MAX_STEPS",
    "MEMORY_LIMIT",
    "METHOD_OPTIONS",
    "OBSERVATION_OPTIONS",
    "OPTIONAL_KEYS",
    "PRESETS",
    "ConfigError",
    "EnvConfig",
    "check_fits",
    "field_buffers",
    "load_config",
    "local_comm_keys_set",
    "without_faults",
    "memory_estimate",
    "parse_overrides",
    "preset",
    "resolve_config",
    "sent_maps_kept",
]


Quad = tuple[float, float, float, float]


@dataclass(frozen=True)
class EnvConfig:
    """Every parameter of the world, the pheromone fields, the observation and the reward.

    Defaults are the paper's values. Build a variant with :meth:`replace` or
    :func:`resolve_config`; the object is immutable and validated on construction, and
    building it does no file I/O. A config with a text map comes from
    :meth:`from_map_file` (or :func:`resolve_config` with a ``map_file`` key, or
    :meth:`from_dict`): it holds the parsed map, and ``map_file`` records where it was read.
    """

    # §1 World
    height: int = 40
    """Grid rows."""
    width: int = 40
    """Grid columns."""
    n_drones: int = 10
    """Number of drones."""
    n_victims: int = 20
    """Number of victims (on free, non-hazard cells)."""
    n_obstacles: int = 180
    """Number of impassable obstacle cells."""
    n_hazards: int = 50
    """Number of hazard cells (traversable, penalised on entry)."""
    exclusion_size: int = 9
    """Side of the central square kept free of obstacles, hazards and victims (odd)."""
    start_size: int = 7
    """Side of the central square the drones start in (odd, at most ``exclusion_size``)."""
    map_file: str | None = None
    """Text map (SPEC §1), read by ``from_map_file``: size, objects and starts come from it."""

    # §2 Drones
    max_steps: int = 500
    """Episode length; the battery starts here and drops by one per step."""

    # §3 Sensing
    sensing_radius: int = 2
    """Chebyshev radius r_s of the sensing window (2 gives 5 x 5)."""

    # §4 Pheromones, Eq. (1), Table 2; order (coverage, victim, risk, comm)
    deposit_coverage: float = 0.8
    """Coverage pheromone put on every cell of a drone's window each step."""
    deposit_victim: float = 1.5
    """Victim pheromone put on the cell of each newly detected victim."""
    deposit_risk: float = 1.0
    """Risk pheromone put on every hazard cell inside a drone's window each step."""
    evaporation: Quad = (0.05, 0.02, 0.03, 0.04)
    """rho_k per layer, 0 <= rho_k < 1."""
    diffusion: Quad = (0.08, 0.05, 0.06, 0.07)
    """D_k per layer, 0 <= 4 D_k < 1 and rho_k + 4 D_k <= 1."""

    # §5 Observation and Table 3 discretiser
    comm_radius: float = 6.0
    """Euclidean comm / neighbour radius r_c between cell centres."""
    cone_depth: int = 3
    """Depth of the directional cones (3 gives 1 + 3 + 5 cells)."""
    tau_max: float = 100.0
    """Pheromone features are clipped to [0, tau_max]."""
    coverage_bin_edges: tuple[float, ...] = (0.01, 0.1, 0.5, 1.5, 4.0)
    """Bin edges of tau_c at the drone's cell (a value equal to an edge goes up)."""
    victim_bin_edges: tuple[float, ...] = (0.01, 0.1, 0.5, 1.5, 4.0)
    """Bin edges of tau_v at the drone's cell."""
    risk_threshold: float = 0.1
    """Risk flag is 1 when tau_r at the drone's cell is strictly above this."""
    battery_bins: int = 4
    """Battery bins: min(bins - 1, floor(bins * b_norm))."""
    victim_dir_threshold: float = 0.05
    """Victim direction is NONE unless the largest cone mean is strictly above this."""
    density_bin_edges: tuple[int, ...] = (1, 3)
    """Neighbour-count bin edges: 0 -> 0, 1-2 -> 1, >= 3 -> 2."""

    # §7 Reward, Eq. (3)
    reward_victim: float = 5.0
    """Per newly detected victim."""
    reward_new_cells: float = 1.0
    """Per newly covered cell, divided by (2 r_s + 1)."""
    reward_neighbour: float = 0.3
    """When at least one other drone is within r_c."""
    reward_energy: float = 0.1
    """Weight of the energy cost (subtracted)."""
    energy_move: float = 1.0
    """Energy of a move attempt."""
    energy_hover: float = 0.5
    """Energy of HOVER."""
    reward_collision: float = 2.0
    """Penalty for a failed move or a shared cell."""
    reward_hazard: float = 1.5
    """Penalty for entering a hazard cell."""

    # §8 Method options (METHOD_OPTIONS): each read only by the methods whose registry rows
    # name it (``Method.options``); the defaults are SPEC's readings
    eval_epsilon: float = 0.0
    """Learned methods act epsilon-greedily in evaluation with this epsilon (0: greedy)."""
    frontier_knowledge: str = "shared"
    """What ``frontier`` knows as covered: ``shared`` (every cell sensed by any drone; in
    local comm, OR-merged over the links), ``own_sensed`` (the cells this drone has sensed) or
    ``own_visited`` (the cells this drone has stood on)."""
    random_hover: bool = True
    """The random walk draws from the five actions (true) or from the four moves (false)."""

    # Observation options beyond SPEC (OBSERVATION_OPTIONS)
    patch_radius: int = 3
    """The ``patch`` feature set: the radius r of the (2r + 1) x (2r + 1) window it observes
    around each drone (the four layers, obstacle and hazard masks)."""

    # §12 Fault and sensing models (FAULT_KEYS): each off at its default, SPEC's world
    link_model: str = "iid"
    """Local comm: ``iid`` (each link within comm_radius is up with probability 1 - dropout,
    SPEC §6), ``gilbert_elliott`` (a two-state good / bad Markov chain per drone pair) or
    ``distance`` (up with a probability falling with the distance)."""
    ge_p_bad: float = 0.05
    """Gilbert-Elliott: probability per step that a pair's link goes from good to bad."""
    ge_p_good: float = 0.25
    """Gilbert-Elliott: probability per step that it goes from bad to good (mean burst
    length 1 / ge_p_good steps; stationary bad fraction ge_p_bad / (ge_p_bad + ge_p_good))."""
    ge_loss_good: float = 0.0
    """Gilbert-Elliott: probability that a link in the good state is down in a step."""
    ge_loss_bad: float = 1.0
    """Gilbert-Elliott: probability that a link in the bad state is down in a step."""
    link_steepness: float = 10.0
    """Distance links: a link at distance d <= comm_radius is up with probability
    1 / (1 + exp(link_steepness * (d / comm_radius - link_midpoint)))."""
    link_midpoint: float = 0.8
    """Distance links: the fraction of comm_radius at which a link is up half the time."""
    comm_delay: int = 0
    """Local comm: a drone merges the map its neighbour held this many steps ago (plus the
    jitter); a message from before the episode's start is the empty map."""
    comm_delay_jitter: int = 0
    """Local comm: each link's message is older by a further U{0 .. comm_delay_jitter} steps,
    drawn per receiving drone, link and step."""
    map_corruption: float = 0.0
    """Local comm: each cell of each received map, independently per link and step, arrives
    with a value drawn uniformly in [0, that layer's maximum in the sent map) instead."""
    detection_model: str = "perfect"
    """``perfect`` (every victim in the sensing window is detected) or ``exponential`` (a
    victim at Chebyshev distance d in the window is detected in a step with probability
    ``pod_at_zero * exp(-d / pod_range)``, independently every step it is in view)."""
    pod_at_zero: float = 1.0
    """Exponential detection: the probability of detecting a victim on the drone's cell."""
    pod_range: float = 2.0
    """Exponential detection: the distance (cells) over which that probability falls by e."""
    false_alarm_rate: float = 0.0
    """Per step and drone, each free cell without a victim in the drone's window raises a
    false detection with this probability: victim pheromone is deposited there, no reward is
    given (a cell in ``k`` windows can raise up to ``k``, each counted in ``false_alarms``)."""
    failure_rate: float = 0.0
    """Per step, each working drone fails with this probability (after its move)."""
    hazard_failure_prob: float = 0.0
    """A drone that enters a hazard cell fails with this probability."""
    failure_schedule: tuple[tuple[int, int], ...] = ()
    """``[step, drone]`` pairs: the drone fails at that step (1 .. max_steps), after its
    move. A failed drone stops for good: it no longer moves, senses, deposits, communicates
    or counts as a neighbour, and earns no reward."""

    _map: MapFile | None = field(default=None, repr=False, compare=False)
    """The read map of ``map_file`` (set by :meth:`from_map_file`, kept by :meth:`replace`)."""

    def __post_init__(self) -> None:
        _check_types(self)
        if self._map is not None or self.map_file is not None:
            _use_map(self)
        _check_values(self)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_map_file(cls, path: str | Path, **keys: Any) -> EnvConfig:
        """A config whose world is the text map at ``path`` (SPEC §1), with ``keys`` set.

        Reads and parses the file (the one constructor that does I/O). The grid size, the
        object counts and the drone starts come from the map; values given for them are
        ignored (:func:`resolve_config` refuses ones that disagree instead). Raises
        :class:`ConfigError` (key ``map_file``) when the file cannot be read or is not a
        valid map.
        """
        if "map_file" in keys:
            raise ConfigError("map_file: give the map as from_map_file's path argument")
        unknown = [k for k in keys if k not in _FIELD_TYPES]
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown key")
        if not isinstance(path, str | Path):
            raise ConfigError(f"map_file: expected a file path, got {path!r}")
        from stigmarl.maploader import read_map_file  # local: it imports stigmarl.sim.maps

        loaded = read_map_file(str(path))
        # the absolute path, so the config means the same from any folder or worker; the
        # hash covers the content (read once, with the world it describes), not the path
        return cls(**keys, map_file=loaded.path, _map=loaded)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> EnvConfig:
        """The config of a dict of keys, as :meth:`to_dict` or the JSON of :meth:`to_json`
        give (a saved ``config.json``, a model manifest's config).

        A ``map_file`` is read again (:meth:`from_map_file`); a ``map_sha256``, which
        :meth:`to_json` adds, must then match the file's content.
        """
        if not isinstance(values, Mapping):
            raise ConfigError(f"config: expected a dict of keys, got {reprlib.repr(values)}")
        values = dict(values)
        sha = values.pop("map_sha256", None)
        cfg = _build(values)
        if sha is not None and sha != cfg.map_sha256:
            if cfg.map_file is None:
                raise ConfigError("map_sha256: given without a map_file")
            raise ConfigError(
                f"map_file: {cfg.map_file} has changed since the config was "
                f"saved (sha256 {cfg.map_sha256}, saved {sha})"
            )
        return cfg

    # ------------------------------------------------------------------ helpers
    def replace(self, **changes: Any) -> EnvConfig:
        """A validated copy with some keys changed (no file is read).

        A config with a map keeps it; ``map_file=None`` drops it. A map is loaded with
        :meth:`from_map_file` or :func:`resolve_config`, not here.
        """
        unknown = [k for k in changes if k not in _FIELD_TYPES]
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown key")
        if "map_file" in changes and changes["map_file"] is None:
            changes["_map"] = None
        return dataclasses.replace(self, **changes)

    def to_dict(self, every_key: bool = False) -> dict[str, Any]:
        """Plain JSON-ready dict of every key (tuples become lists); a key of
        :data:`OPTIONAL_KEYS` only when it differs from its default (so a config of SPEC's
        world saves as it always has), unless ``every_key``."""
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name.startswith("_"):
                continue
            v = getattr(self, f.name)
            if f.name in OPTIONAL_KEYS and v == f.default and not every_key:
                continue
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    def to_json(self, every_key: bool = False) -> str:
        """Canonical JSON text of the resolved config (sorted keys; ``every_key``: as
        :meth:`to_dict`)."""
        d = self.to_dict(every_key)
        if self._map is not None:
            d["map_sha256"] = self._map.sha256
        return json.dumps(d, indent=2, sort_keys=True) + "\n"

    def config_hash(self) -> str:
        """sha256 of the canonical JSON, with a map file counted by its content (not its
        path), so a model trained on a map is recognised wherever the file lies, and without
        the :data:`METHOD_OPTIONS` and :data:`FAULT_KEYS` (they change how a method acts and
        the conditions it is evaluated under, not the world it learns in: a model is
        evaluated under any of them)."""
        return hashlib.sha256(json.dumps(self._hashed(), sort_keys=True).encode()).hexdigest()

    def _hashed(self) -> dict[str, Any]:
        """The keys and values :meth:`config_hash` hashes."""
        d = json.loads(self.to_json())
        d.pop("map_file", None)
        for key in (*METHOD_OPTIONS, *FAULT_KEYS):
            d.pop(key, None)
        return d

    def hash_differences(self, other: EnvConfig) -> tuple[str, ...]:
        """The keys that make ``other``'s :meth:`config_hash` differ from this one's, sorted."""
        a, b = self._hashed(), other._hashed()
        return tuple(k for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k))

    def save_json(self, path: str | Path) -> Path:
        """Write the resolved config as JSON (atomically) and return the path."""
        from stigmarl.io import atomic_write_text

        return atomic_write_text(Path(path), self.to_json())

    @property
    def map_world(self) -> Any:
        """The :class:`~stigmarl.sim.maps.World` of ``map_file``, or ``None``."""
        return None if self._map is None else self._map.world

    @property
    def map_sha256(self) -> str | None:
        """Hex sha256 of the map file's bytes (what the config hash counts), or ``None``."""
        return None if self._map is None else self._map.sha256


def _use_map(cfg: EnvConfig) -> None:
    """Check that ``cfg`` holds the map of its ``map_file`` and take the size, counts and
    drone starts from it (no I/O: the map was read by :meth:`EnvConfig.from_map_file`)."""
    loaded = cfg._map
    if loaded is None:
        raise ConfigError(
            f"map_file: EnvConfig does not read files; load {cfg.map_file} with "
            "EnvConfig.from_map_file(path, ...) or resolve_config(overrides={'map_file': ...})"
        )
    if cfg.map_file != loaded.path:
        raise ConfigError(
            f"map_file: {cfg.map_file} is not the map this config holds ({loaded.path}); "
            "load another map with EnvConfig.from_map_file(path, ...)"
        )
    world = loaded.world
    h, w = world.kinds.shape
    object.__setattr__(cfg, "height", h)
    object.__setattr__(cfg, "width", w)
    object.__setattr__(cfg, "n_drones", int(world.starts.shape[0]))
    object.__setattr__(cfg, "n_victims", int(world.victims.shape[0]))
    object.__setattr__(cfg, "n_obstacles", int((world.kinds == 1).sum()))
    object.__setattr__(cfg, "n_hazards", int((world.kinds == 2).sum()))


# ---------------------------------------------------------------------- validation
_FIELD_TYPES: dict[str, str] = {
    f.name: str(f.type) for f in fields(EnvConfig) if not f.name.startswith("_")
}
_DEFAULTS: dict[str, Any] = {f.name: f.default for f in fields(EnvConfig)}

METHOD_OPTIONS = ("eval_epsilon", "frontier_knowledge", "random_hover")
"""Keys that change how some methods act, not the world: each is read only by the methods
whose registry rows list it (:attr:`stigmarl.methods.Method.options`), in evaluation. A job
key hashes only the options its method reads (a training job none), and
:meth:`EnvConfig.config_hash`, which a model is checked against, none."""

LINK_KEYS: dict[str, tuple[str, ...]] = {
    "gilbert_elliott": ("ge_p_bad", "ge_p_good", "ge_loss_good", "ge_loss_bad"),
    "distance": ("link_steepness", "link_midpoint"),
}
"""The keys of each link model but ``iid`` (whose one parameter is the comm's ``dropout``)."""

LINK_MODEL_KEYS = ("link_model", *(k for keys in LINK_KEYS.values() for k in keys))
"""``link_model`` and every link model's keys."""

LOCAL_COMM_KEYS = (*LINK_MODEL_KEYS, "comm_delay", "comm_delay_jitter", "map_corruption")
"""The fault keys of the links (the link model, message delay, map corruption): read by
local comm only, so what a global-comm run leaves out."""


def local_comm_keys_set(cfg: EnvConfig) -> tuple[str, ...]:
    """The :data:`LOCAL_COMM_KEYS` that ``cfg`` sets to something other than the default."""
    return keys_set(cfg, LOCAL_COMM_KEYS)


def keys_set(cfg: EnvConfig, keys: Sequence[str]) -> tuple[str, ...]:
    """The ``keys`` that ``cfg`` sets to something other than the default, in that order."""
    return tuple(k for k in keys if getattr(cfg, k) != _DEFAULTS[k])


FAULT_KEYS = (
    *LOCAL_COMM_KEYS,
    "detection_model",
    "pod_at_zero",
    "pod_range",
    "false_alarm_rate",
    "failure_rate",
    "hazard_failure_prob",
    "failure_schedule",
)
"""Keys of the fault and sensing models (README, "Fault and sensing models"): each is off at
its default. They set the conditions a method is evaluated under, not what it learns from:
:meth:`EnvConfig.config_hash` leaves them out (a model trained in SPEC's world is evaluated
under any of them), and the training jobs of ``reproduce`` and of studies train without them
(``stigmarl train --set ...`` trains under them)."""


def without_faults(cfg: EnvConfig, keys: Sequence[str] = FAULT_KEYS) -> EnvConfig:
    """``cfg`` with each of ``keys`` at its default: with every :data:`FAULT_KEYS` key, the
    world the training jobs of ``reproduce`` and of studies train in; with
    :data:`LOCAL_COMM_KEYS`, that of a global-comm evaluation under a study's condition."""
    return cfg.replace(**{k: _DEFAULTS[k] for k in keys})


OBSERVATION_OPTIONS = ("patch_radius",)
"""Keys of observations beyond SPEC's features, read only by the feature sets that name them
(``patch``)."""

OPTIONAL_KEYS = frozenset(METHOD_OPTIONS) | frozenset(FAULT_KEYS) | frozenset(OBSERVATION_OPTIONS)
"""Keys added beyond SPEC's model, each giving SPEC's behaviour at its default:
:meth:`EnvConfig.to_dict` writes one only when it is set to something else, so a config of
SPEC's model keeps its JSON text, its hash and its job keys as they were before the key
existed (and a model saved before still loads)."""

CHOICES: dict[str, tuple[str, ...]] = {
    "frontier_knowledge": ("shared", "own_sensed", "own_visited"),
    "detection_model": ("perfect", "exponential"),
    "link_model": ("iid", "gilbert_elliott", "distance"),
}
"""The allowed values of every string key (the first is the default)."""


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_finite(v: Any) -> bool:
    """A number (not a bool) that is a finite float (an int too large for one is not)."""
    if not isinstance(v, int | float) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _shown(v: Any) -> str:
    """``repr(v)``, shortened (a message stays one short line whatever the value)."""
    return reprlib.repr(v)


def _check_types(cfg: EnvConfig) -> None:
    for name, typ in _FIELD_TYPES.items():
        v = getattr(cfg, name)
        if typ == "int":
            if not _is_int(v):
                raise ConfigError(f"{name}: expected an integer, got {_shown(v)}")
        elif typ == "float":
            if not _is_finite(v):
                raise ConfigError(f"{name}: expected a finite number, got {_shown(v)}")
            object.__setattr__(cfg, name, float(v))
        elif typ == "bool":
            if not isinstance(v, bool):
                raise ConfigError(f"{name}: expected true or false, got {_shown(v)}")
        elif typ == "str":
            if v not in CHOICES[name]:
                raise ConfigError(
                    f"{name}: expected one of {', '.join(CHOICES[name])}, got {_shown(v)}"
                )
        elif typ == "str | None":
            if v is not None and not isinstance(v, str | Path):
                raise ConfigError(f"{name}: expected a file path, got {_shown(v)}")
            if isinstance(v, Path):
                object.__setattr__(cfg, name, str(v))
        elif typ in ("Quad", "tuple[float, ...]", "tuple[int, ...]"):
            if not isinstance(v, list | tuple):
                raise ConfigError(f"{name}: expected a list of numbers, got {_shown(v)}")
            items = list(v)
            check = _is_int if typ == "tuple[int, ...]" else _is_finite
            if not all(check(x) for x in items):
                kind = "integers" if typ == "tuple[int, ...]" else "finite numbers"
                raise ConfigError(f"{name}: expected a list of {kind}, got {_shown(v)}")
            if typ == "Quad" and len(items) != 4:
                raise ConfigError(
                    f"{name}: expected 4 values (coverage, victim, risk, comm), got {len(items)}"
                )
            conv = int if typ == "tuple[int, ...]" else float
            object.__setattr__(cfg, name, tuple(conv(x) for x in items))
        elif typ == "tuple[tuple[int, int], ...]":
            ok = isinstance(v, list | tuple) and all(
                isinstance(x, list | tuple) and len(x) == 2 and all(_is_int(y) for y in x)
                for x in v
            )
            if not ok:
                raise ConfigError(
                    f"{name}: expected a list of [step, drone] pairs, got {_shown(v)}"
                )
            object.__setattr__(cfg, name, tuple((int(a), int(b)) for a, b in v))
        else:  # pragma: no cover - guards new fields with unhandled types
            raise AssertionError(f"unhandled config type {typ} for {name}")


# ---------------------------------------------------------------------- bounds
# Every integer key has a range (INT_RANGES); the upper bounds come from memory and sense, and
# keep every count well inside int64, the integers of the compiled kernels.
MAX_CELLS = 4_000_000
"""Largest grid (2,000 x 2,000, or any shape of that area); also bounds a side and a count."""
MAX_DRONES = 4096
"""Most drones: local comm keeps an N x N link matrix and one pheromone map per drone."""
MAX_STEPS = 10_000_000
"""Longest episode: the coverage curve keeps one float64 per step (80 MB at the bound)."""
MAX_RADIUS = 2_000
"""Largest sensing radius and cone depth: the side of the largest square grid (a window of
that radius already spans 16 million cells, for each drone at each step)."""
MAX_BATTERY_BINS = 1_000
"""Most battery bins: each bin adds a copy of the rest of the Table 3 state space to every
Q-table (69,120 states per bin with the default edges, about 2.8 MB per table)."""
MAX_BIN_EDGES = 100
"""Most edges in a bin-edge list (each edge adds a value to a Table 3 factor)."""
MAX_SEED = 2**63 - 1
"""Largest root seed (it fits an int64 in every file and array that records it)."""
MAX_RUN_SEEDS = 1_000
"""Most training / policy seeds per method in a protocol (``seeds``)."""
MAX_EVAL_MAPS = 100_000
"""Most evaluation maps in a protocol (``maps``)."""
MAX_EPISODES = 10_000_000
"""Most training episodes in a protocol (``episodes``)."""
MAX_CONFIG_BYTES = 1_000_000
"""Largest TOML config file read (a config is a few dozen lines)."""

INT_RANGES: dict[str, tuple[int, int]] = {
    "height": (1, MAX_CELLS),
    "width": (1, MAX_CELLS),
    "n_drones": (1, MAX_DRONES),
    "n_victims": (0, MAX_CELLS),
    "n_obstacles": (0, MAX_CELLS),
    "n_hazards": (0, MAX_CELLS),
    "exclusion_size": (1, MAX_CELLS),
    "start_size": (1, MAX_CELLS),
    "max_steps": (1, MAX_STEPS),
    "sensing_radius": (0, MAX_RADIUS),
    "cone_depth": (1, MAX_RADIUS),
    "battery_bins": (1, MAX_BATTERY_BINS),
    "patch_radius": (0, MAX_RADIUS),
    "comm_delay": (0, MAX_STEPS),
    "comm_delay_jitter": (0, MAX_STEPS),
}
"""Inclusive ``(lowest, highest)`` value of every integer key of :class:`EnvConfig`."""

MEMORY_LIMIT = 8 * 10**9
"""Bytes one run may need (:func:`memory_estimate`): 8 GB. A fixed figure, not a share of
this machine's memory, so a config accepted on one machine is accepted on every one; a
protocol running several jobs at once needs it once per worker."""

_F64 = 8  # bytes of a float64 / int64


def sent_maps_kept(cfg: EnvConfig, local: bool = True) -> int:
    """How many steps of each drone's sent maps are kept (in ``State.sent`` or where they
    were written in ``State.bufs``, :func:`field_buffers`): with message delay or map
    corruption on (local comm), those of the last ``comm_delay + comm_delay_jitter + 1``
    steps, the oldest a message can carry; otherwise none."""
    if not local or (cfg.comm_delay, cfg.comm_delay_jitter, cfg.map_corruption) == (0, 0, 0):
        return 0
    return cfg.comm_delay + cfg.comm_delay_jitter + 1


def field_buffers(kept: int) -> int:
    """Pheromone field buffers of an episode's state (``State.bufs``) with ``kept`` steps of
    sent maps (:func:`sent_maps_kept`): the current and the next fields, and at least
    ``kept``, so that the fields of each of the last ``kept`` steps stay where they were
    written (the fields of step ``s`` are overwritten at step ``s + buffers``): a drone whose
    fields did not change before a read of its message (no links at that step; with
    ``kept == 1``, no link to a later drone) is read there, not copied. So a drone holds
    about ``2 * kept`` maps with a long delay (``State.sent`` holds the copies)."""
    return max(2, kept)


def memory_estimate(
    cfg: EnvConfig, *, local: bool = False, q_tables: int = 0, trace: bool = False
) -> dict[str, int]:
    """Bytes one run of ``cfg`` allocates, by part, before it allocates any of it.

    The parts are the arrays of an episode's state (:func:`stigmarl.sim.state.new_state`)
    and the Q-tables of a learned method. ``local`` is local comm (one pheromone map per
    drone, :class:`~stigmarl.sim.comm.Comm`); ``q_tables`` is the number of Q-tables (0 for a
    rule-based method, one per drone or one shared for a learned method), each counted over
    the full Table 3 state space (the ``hybrid`` features, the largest); ``trace`` counts
    the positions and actions of every step that a replay records
    (:func:`stigmarl.rollout.run_episode` with ``trace=True``). A new array of a run is one
    more entry here.
    """
    from stigmarl.sim.params import ACTION_NAMES, N_LAYERS

    cells = cfg.height * cfg.width
    n = cfg.n_drones
    maps = n if local else 1
    kept = sent_maps_kept(cfg, local)
    return {
        # State.bufs (field_buffers: the current and next fields, more with sent maps kept)
        # and State.delta: maps of 4 float64 layers; in local comm one more, the merge's work
        # map (State.merge_work)
        "pheromone maps": ((field_buffers(kept) + 1) * maps + local) * N_LAYERS * cells * _F64,
        # kinds (int8), victim_at and cover_step (int64); with false alarms their steps
        "grid arrays": cells * (1 + (3 if cfg.false_alarm_rate > 0 else 2) * _F64),
        # links (bool) and link draws (float64) per pair, with Gilbert-Elliott links a second
        # draw and the chain's state (bool) per pair; the per-drone rows (features, reward
        # terms, results: fewer than 64 numbers each)
        "drone arrays": n * n
        + n * (n - 1) // 2 * (_F64 + (_F64 + 1 if cfg.link_model == "gilbert_elliott" else 0))
        + n * 64 * _F64,
        # the maps the drones sent at the last steps (State.sent), where each is
        # (State.sent_in), their layer maxima, the ages of the messages merged (State.ages)
        # and with map corruption the corrupted cells of a merge pass's three messages, their
        # values and the merged cells (State.corrupt_at, corrupt_values)
        "sent maps": (
            kept * n * (N_LAYERS * (cells + 1) + 1)
            + (n * n if kept else 0)
            + (7 * N_LAYERS * cells if local and cfg.map_corruption > 0 else 0)
        )
        * _F64,
        "coverage curve": cfg.max_steps * _F64,
        # Q values (float64 per action) and the touched flag of every state
        "Q-tables": q_tables * _q_states(cfg) * (len(ACTION_NAMES) * _F64 + 1),
        # int64 (row, col) of every drone after each step and the start, and its actions
        "replay trace": ((cfg.max_steps + 1) * 2 + cfg.max_steps) * n * _F64 if trace else 0,
    }


def _q_states(cfg: EnvConfig) -> int:
    """States of a Q-table over the full Table 3 state space (the ``hybrid`` features)."""
    from stigmarl.sim.params import n_states

    return n_states(cfg, "hybrid")


def check_fits(
    cfg: EnvConfig,
    *,
    local: bool = False,
    q_tables: int = 0,
    trace: bool = False,
    limit: int = MEMORY_LIMIT,
) -> None:
    """Raise :class:`ConfigError` when one run of ``cfg`` would need more than ``limit``
    bytes (:func:`memory_estimate`, same arguments), naming the key of its largest part.

    Every :class:`EnvConfig` fits global comm with one Q-table (checked when it is built);
    call this before a run in local comm or with one Q-table per drone.
    """
    parts = memory_estimate(cfg, local=local, q_tables=q_tables, trace=trace)
    total = sum(parts.values())
    if total <= limit:
        return
    part = max(parts, key=lambda k: parts[k])
    key, who = _memory_culprit(cfg, part, local, q_tables, limit)
    need = f"about {_size(parts[part])} of {part}"
    if parts[part] <= limit:  # the largest part alone fits: the sum does not
        need += f", {_size(total)} in all"
    raise ConfigError(f"{key}: {who} {need} (limit {_size(limit)})")


def _memory_culprit(
    cfg: EnvConfig, part: str, local: bool, q_tables: int, limit: int
) -> tuple[str, str]:
    """The key to name and the words for what needs the memory of ``part`` (with the verb)."""
    grid = f"a {cfg.height} x {cfg.width} grid"
    kept = sent_maps_kept(cfg, local)
    if part in ("pheromone maps", "sent maps") and kept > 2:  # (both grow with the delay)
        return "comm_delay", (
            f"keeping {kept} steps of messages (comm_delay + comm_delay_jitter + 1) on {grid} "
            f"with {cfg.n_drones} drones needs"
        )
    if part == "pheromone maps" and local:
        return "n_drones", f"local comm on {grid} with {cfg.n_drones} drones needs"
    if part in ("pheromone maps", "grid arrays"):
        return _longer_side(cfg), f"{grid} needs"
    if part == "drone arrays":
        return "n_drones", f"{cfg.n_drones} drones need"
    if part == "coverage curve":
        return "max_steps", f"an episode of {cfg.max_steps:,} steps needs"
    if part == "replay trace":
        return "max_steps", f"a replay of {cfg.max_steps:,} steps with {cfg.n_drones} drones needs"
    # one table too large: its state space (battery_bins the likeliest cause); else too many
    one_table = memory_estimate(cfg, q_tables=1)["Q-tables"]
    key = "battery_bins" if one_table > limit or q_tables == 1 else "n_drones"
    tables = "a Q-table" if q_tables == 1 else f"{q_tables} Q-tables"
    verb = "needs" if q_tables == 1 else "need"
    return key, f"{tables} of {_q_states(cfg):,} states {verb}"


def _size(n_bytes: int) -> str:
    """``n_bytes`` in GB, MB or kB (powers of ten), one decimal."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.1f} {unit}"
    return f"{n_bytes / 1e3:.1f} kB"


def _longer_side(c: EnvConfig) -> str:
    """The key of the grid's longer side (``height`` on a tie), named for its size."""
    return "width" if c.width > c.height else "height"


def _require(ok: bool, key: str, reason: str) -> None:
    if not ok:
        raise ConfigError(f"{key}: {reason}")


def _check_values(c: EnvConfig) -> None:
    for key, (low, high) in INT_RANGES.items():
        v = getattr(c, key)
        _require(v >= low, key, f"must be >= {low}, got {v}")
        _require(v <= high, key, f"must be <= {high:,}, got {v}")
    _require(
        c.height * c.width <= MAX_CELLS,
        _longer_side(c),
        f"a {c.height} x {c.width} grid exceeds {MAX_CELLS:,} cells (the memory of one run)",
    )
    _require(c.comm_radius >= 0, "comm_radius", f"must be >= 0, got {c.comm_radius}")
    _require(c.tau_max > 0, "tau_max", f"must be > 0, got {c.tau_max}")
    for key in ("deposit_coverage", "deposit_victim", "deposit_risk"):
        _require(getattr(c, key) >= 0, key, f"must be >= 0, got {getattr(c, key)}")
    for key in ("energy_move", "energy_hover"):
        _require(getattr(c, key) >= 0, key, f"must be >= 0, got {getattr(c, key)}")
    for key in ("eval_epsilon", "pod_at_zero", "false_alarm_rate", "failure_rate"):
        _require(0.0 <= getattr(c, key) <= 1.0, key, f"must be in [0, 1], got {getattr(c, key)}")
    _require(
        0.0 <= c.hazard_failure_prob <= 1.0,
        "hazard_failure_prob",
        f"must be in [0, 1], got {c.hazard_failure_prob}",
    )
    _check_fault_keys(c)
    for k, rho in enumerate(c.evaporation):
        _require(0.0 <= rho < 1.0, "evaporation", f"layer {k}: need 0 <= rho < 1, got {rho}")
    for k, d in enumerate(c.diffusion):
        _require(0.0 <= 4.0 * d < 1.0, "diffusion", f"layer {k}: need 0 <= 4*D < 1, got D={d}")
        rho = c.evaporation[k]
        _require(
            rho + 4.0 * d <= 1.0,
            "diffusion",
            f"layer {k}: rho + 4*D = {rho + 4.0 * d:g} > 1 would make pheromone negative",
        )
    for key in ("coverage_bin_edges", "victim_bin_edges", "density_bin_edges"):
        edges = getattr(c, key)
        _require(len(edges) >= 1, key, "needs at least one edge")
        _require(
            len(edges) <= MAX_BIN_EDGES, key, f"at most {MAX_BIN_EDGES} edges, got {len(edges)}"
        )
        _require(
            all(a < b for a, b in zip(edges, edges[1:], strict=False)),
            key,
            f"edges must be strictly increasing, got {_shown(list(edges))}",
        )
    _require(
        all(0 <= e <= MAX_DRONES for e in c.density_bin_edges),
        "density_bin_edges",
        f"edges are neighbour counts in 0..{MAX_DRONES}, got {_shown(list(c.density_bin_edges))}",
    )
    if c.map_file is None:
        _check_generation_fits(c)
    check_fits(c, q_tables=1)


def _check_fault_keys(c: EnvConfig) -> None:
    """The fault keys with each other: a model's keys only with that model, a schedule of
    drones and steps that exist."""
    _require(c.pod_range > 0, "pod_range", f"must be > 0, got {c.pod_range}")
    for key in ("ge_p_bad", "ge_p_good", "ge_loss_good", "ge_loss_bad"):
        _require(0.0 <= getattr(c, key) <= 1.0, key, f"must be in [0, 1], got {getattr(c, key)}")
    _require(
        c.ge_p_bad + c.ge_p_good > 0,
        "ge_p_good",
        "ge_p_bad and ge_p_good cannot both be 0 (the chain would have no stationary state)",
    )
    _require(c.link_steepness >= 0, "link_steepness", f"must be >= 0, got {c.link_steepness}")
    _require(
        c.comm_delay + c.comm_delay_jitter < c.max_steps,
        "comm_delay",
        f"comm_delay + comm_delay_jitter = {c.comm_delay + c.comm_delay_jitter} must be below "
        f"max_steps = {c.max_steps} (no message would ever arrive)",
    )
    _require(
        0.0 <= c.map_corruption <= 1.0,
        "map_corruption",
        f"must be in [0, 1], got {c.map_corruption}",
    )
    for model, keys in LINK_KEYS.items():
        if c.link_model != model:
            for key in keys:
                _require(
                    getattr(c, key) == _DEFAULTS[key],
                    key,
                    f"read by link_model = {model!r} only (link_model is {c.link_model!r})",
                )
    if c.detection_model != "exponential":
        for key in ("pod_at_zero", "pod_range"):
            _require(
                getattr(c, key) == _DEFAULTS[key],
                key,
                f"read by detection_model = 'exponential' only (detection_model is "
                f"{c.detection_model!r})",
            )
    seen: set[int] = set()
    for step, drone in c.failure_schedule:
        _require(
            1 <= step <= c.max_steps,
            "failure_schedule",
            f"step {step} of [{step}, {drone}] is not one of the steps 1..{c.max_steps}",
        )
        _require(
            0 <= drone < c.n_drones,
            "failure_schedule",
            f"drone {drone} of [{step}, {drone}] is not one of the drones 0..{c.n_drones - 1}",
        )
        _require(drone not in seen, "failure_schedule", f"drone {drone} is listed twice")
        seen.add(drone)


def _check_generation_fits(c: EnvConfig) -> None:
    for key in ("exclusion_size", "start_size"):
        v = getattr(c, key)
        _require(v >= 1 and v % 2 == 1, key, f"must be a positive odd number, got {v}")
    _require(
        c.exclusion_size <= min(c.height, c.width),
        "exclusion_size",
        f"{c.exclusion_size} x {c.exclusion_size} zone does not fit a {c.height} x {c.width} grid",
    )
    _require(
        c.start_size <= c.exclusion_size,
        "start_size",
        f"start square {c.start_size} must not exceed the exclusion zone {c.exclusion_size}",
    )
    n_objects = c.n_obstacles + c.n_hazards + c.n_victims
    available = c.height * c.width - c.exclusion_size**2
    _require(
        n_objects <= available,
        "n_obstacles",
        f"{c.n_obstacles} obstacles + {c.n_hazards} hazards + {c.n_victims} victims = "
        f"{n_objects} do not fit the {available} cells outside the exclusion zone",
    )
    _require(
        c.n_drones <= c.start_size**2,
        "n_drones",
        f"{c.n_drones} drones do not fit the {c.start_size**2} start cells "
        f"(start_size={c.start_size})",
    )


# ---------------------------------------------------------------------- presets
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "smoke": {
        "height": 12,
        "width": 12,
        "n_drones": 3,
        "n_victims": 4,
        "n_obstacles": 10,
        "n_hazards": 4,
        "max_steps": 60,
    },
    # The paper's future-work scale: 100 x 100, 50 drones; objects scale with the area
    # (x 6.25); 50 drones need more than the 49 cells of a 7 x 7 start square, so the start
    # square is 9 x 9 and the exclusion zone 11 x 11.
    "large": {
        "height": 100,
        "width": 100,
        "n_drones": 50,
        "n_victims": 125,
        "n_obstacles": 1125,
        "n_hazards": 312,
        "exclusion_size": 11,
        "start_size": 9,
        "max_steps": 1000,
    },
}


def preset(name: str) -> EnvConfig:
    """The named preset (``paper``, ``smoke`` or ``large``)."""
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    return EnvConfig(**PRESETS[name])


def _build(values: Mapping[str, Any], base_map: MapFile | None = None) -> EnvConfig:
    """The config of ``values``; a ``map_file`` is read, unless it is the file ``base_map``
    was read from (then that map is kept)."""
    for key in values:
        if key not in _FIELD_TYPES:
            raise ConfigError(f"{key}: unknown key")
    rest = dict(values)
    map_file = rest.pop("map_file", None)
    if map_file is None:
        return EnvConfig(**values)
    if base_map is not None and map_file == base_map.path:
        return EnvConfig(**rest, map_file=map_file, _map=base_map)
    return EnvConfig.from_map_file(map_file, **rest)


def load_config(path: str | Path) -> dict[str, Any]:
    """Read a TOML config file into a dict of keys.

    The file holds top-level ``key = value`` pairs of :class:`EnvConfig`, optionally with
    ``preset = "smoke"`` to start from a preset. A relative ``map_file`` is taken relative to
    the TOML file's folder. A file that is not UTF-8 text is refused without quoting it.
    """
    if "\0" in str(path):  # (no file has such a name; Path would raise its own error)
        raise ConfigError(f"config: {str(path)!r}: not a file name (a NUL)")
    p = Path(path)
    try:
        if p.exists() and not p.is_file():  # a folder, a pipe or a device: never read
            raise ConfigError(f"config: {p}: not a regular file")
        if p.stat().st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"config: {p}: larger than {MAX_CONFIG_BYTES:,} bytes")
        data_bytes = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"config: cannot read {p}: {exc.strerror or exc}") from None
    try:
        text = data_bytes.decode("utf-8")
    except UnicodeDecodeError:  # (its message would quote the file's bytes)
        raise ConfigError(f"config: {p}: not a UTF-8 TOML file") from None
    try:
        data = parse_toml(text)
    except ValueError as exc:  # (a TOMLDecodeError, or nested too deeply)
        raise ConfigError(f"config: {p} is not valid TOML: {exc}") from None
    mf = data.get("map_file")
    if isinstance(mf, str) and not Path(mf).is_absolute():
        data["map_file"] = str(p.parent / mf)
    return data


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """Parse ``key=value`` strings; values are TOML literals, else plain strings."""
    out: dict[str, Any] = {}
    for item in items:
        if not isinstance(item, str):
            raise ConfigError(f"{item!r:.60}: override must be a key=value string")
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"{item}: override must look like key=value")
        raw = raw.strip()
        try:
            value = parse_toml(f"v = {raw}")["v"]
        except ValueError:  # (not a TOML literal: the plain string)
            value = raw
        out[key] = value
    return out


def resolve_config(
    base: EnvConfig | str | None = None,
    config_file: str | Path | None = None,
    overrides: Mapping[str, Any] | Iterable[str] | None = None,
) -> EnvConfig:
    """Build a config from a preset (or config), then a TOML file, then single-key overrides.

    ``overrides`` is a mapping or an iterable of ``key=value`` strings. Later sources win.
    A ``map_file`` is read here (:meth:`EnvConfig.from_map_file`), unless it is the one of a
    ``base`` config, whose map is then kept as it is. Size and count keys given explicitly
    (in the file or the overrides) must agree with the map.
    """
    base_map = None
    if isinstance(base, EnvConfig):
        values = {k: getattr(base, k) for k in _FIELD_TYPES}
        base_map = base._map
    else:
        name = base or "paper"
        if name not in PRESETS:
            raise ConfigError(f"preset: unknown preset {name!r} (choose from {', '.join(PRESETS)})")
        values = dict(PRESETS[name])
    given: set[str] = set()  # keys set explicitly (file, overrides), not by a preset
    if config_file is not None:
        data = load_config(config_file)
        given.update(k for k in data if k != "preset")
        pname = data.pop("preset", None)
        if pname is not None:
            if not isinstance(pname, str) or pname not in PRESETS:
                raise ConfigError(
                    f"preset: unknown preset {pname!r} (choose from {', '.join(PRESETS)})"
                )
            values = dict(PRESETS[pname])
        values.update(data)
    if overrides is not None:
        if not isinstance(overrides, Mapping):
            overrides = parse_overrides(overrides)
        given.update(overrides)
        values.update(overrides)
    explicit = {k: v for k, v in values.items() if k in _MAP_KEYS and k in given}
    if values.get("map_file") is not None:
        # The map file defines these; drop inherited preset values so they cannot conflict.
        for key in _MAP_KEYS:
            values.pop(key, None)
    cfg = _build(values, base_map)
    if cfg.map_file is not None:
        for key, v in explicit.items():
            if v != getattr(cfg, key):
                raise ConfigError(
                    f"{key}: {v!r} conflicts with map_file {cfg.map_file} "
                    f"(the map has {getattr(cfg, key)})"
                )
    return cfg


_MAP_KEYS = ("height", "width", "n_drones", "n_victims", "n_obstacles", "n_hazards")
"""Keys a map file defines."""
