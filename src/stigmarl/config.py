"""Typed, frozen configuration of the world (SPEC §1–§7), presets, TOML loading and overrides.

Every parameter of the simulator lives in :class:`EnvConfig`, with the paper's values as
defaults. A config is validated when it is built: an unknown key, a wrong type or an impossible
value raises one :class:`ConfigError` naming the key and the reason.

Building an :class:`EnvConfig` never touches a file. A config with a text map holds the map
itself (the parsed world and the sha256 of the file's bytes), with ``map_file`` as the
absolute path it was read from; the map is read by :meth:`EnvConfig.from_map_file` (and
through it by :func:`resolve_config` and :meth:`EnvConfig.from_dict`), using
:mod:`stigmarl.maploader`. This module never imports :mod:`stigmarl.sim`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from stigmarl.errors import ConfigError

if TYPE_CHECKING:
    from stigmarl.maploader import MapFile

__all__ = [
    "ConfigError",
    "EnvConfig",
    "PRESETS",
    "load_config",
    "parse_overrides",
    "preset",
    "resolve_config",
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

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict of every key (tuples become lists)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name.startswith("_"):
                continue
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    def to_json(self) -> str:
        """Canonical JSON text of the resolved config (sorted keys)."""
        d = self.to_dict()
        if self._map is not None:
            d["map_sha256"] = self._map.sha256
        return json.dumps(d, indent=2, sort_keys=True) + "\n"

    def config_hash(self) -> str:
        """sha256 of the canonical JSON, with a map file counted by its content (not its
        path), so a model trained on a map is recognised wherever the file lies."""
        d = json.loads(self.to_json())
        d.pop("map_file", None)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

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


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return (isinstance(v, int | float)) and not isinstance(v, bool)


def _check_types(cfg: EnvConfig) -> None:
    for name, typ in _FIELD_TYPES.items():
        v = getattr(cfg, name)
        if typ == "int":
            if not _is_int(v):
                raise ConfigError(f"{name}: expected an integer, got {v!r}")
        elif typ == "float":
            if not _is_real(v) or not math.isfinite(v):
                raise ConfigError(f"{name}: expected a finite number, got {v!r}")
            object.__setattr__(cfg, name, float(v))
        elif typ == "str | None":
            if v is not None and not isinstance(v, str | Path):
                raise ConfigError(f"{name}: expected a file path, got {v!r}")
            if isinstance(v, Path):
                object.__setattr__(cfg, name, str(v))
        elif typ in ("Quad", "tuple[float, ...]", "tuple[int, ...]"):
            if isinstance(v, str) or not isinstance(v, Iterable):
                raise ConfigError(f"{name}: expected a list of numbers, got {v!r}")
            items = list(v)
            check = _is_int if typ == "tuple[int, ...]" else _is_real
            if not all(check(x) for x in items) or not all(math.isfinite(x) for x in items):
                kind = "integers" if typ == "tuple[int, ...]" else "finite numbers"
                raise ConfigError(f"{name}: expected a list of {kind}, got {v!r}")
            if typ == "Quad" and len(items) != 4:
                raise ConfigError(
                    f"{name}: expected 4 values (coverage, victim, risk, comm), got {len(items)}"
                )
            conv = int if typ == "tuple[int, ...]" else float
            object.__setattr__(cfg, name, tuple(conv(x) for x in items))
        else:  # pragma: no cover - guards new fields with unhandled types
            raise AssertionError(f"unhandled config type {typ} for {name}")


MAX_CELLS = 4_000_000
"""Largest grid accepted (2,000 x 2,000): each local-comm drone keeps 4 float64 layers."""


def _require(ok: bool, key: str, reason: str) -> None:
    if not ok:
        raise ConfigError(f"{key}: {reason}")


def _check_values(c: EnvConfig) -> None:
    _require(c.height >= 1, "height", f"must be >= 1, got {c.height}")
    _require(c.width >= 1, "width", f"must be >= 1, got {c.width}")
    _require(
        c.height * c.width <= MAX_CELLS,
        "height",
        f"a {c.height} x {c.width} grid exceeds {MAX_CELLS:,} cells (the memory of one run)",
    )
    _require(c.n_drones >= 1, "n_drones", f"must be >= 1, got {c.n_drones}")
    _require(c.n_drones <= 4096, "n_drones", f"must be <= 4096, got {c.n_drones}")
    for key in ("n_victims", "n_obstacles", "n_hazards"):
        _require(getattr(c, key) >= 0, key, f"must be >= 0, got {getattr(c, key)}")
    _require(c.max_steps >= 1, "max_steps", f"must be >= 1, got {c.max_steps}")
    _require(c.sensing_radius >= 0, "sensing_radius", f"must be >= 0, got {c.sensing_radius}")
    _require(c.comm_radius >= 0, "comm_radius", f"must be >= 0, got {c.comm_radius}")
    _require(c.cone_depth >= 1, "cone_depth", f"must be >= 1, got {c.cone_depth}")
    _require(c.tau_max > 0, "tau_max", f"must be > 0, got {c.tau_max}")
    _require(c.battery_bins >= 1, "battery_bins", f"must be >= 1, got {c.battery_bins}")
    for key in ("deposit_coverage", "deposit_victim", "deposit_risk"):
        _require(getattr(c, key) >= 0, key, f"must be >= 0, got {getattr(c, key)}")
    for key in ("energy_move", "energy_hover"):
        _require(getattr(c, key) >= 0, key, f"must be >= 0, got {getattr(c, key)}")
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
            all(a < b for a, b in zip(edges, edges[1:], strict=False)),
            key,
            f"edges must be strictly increasing, got {list(edges)}",
        )
    if c.map_file is None:
        _check_generation_fits(c)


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
    the TOML file's folder.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"config: cannot read {p}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: {p} is not valid TOML: {exc}") from None
    mf = data.get("map_file")
    if isinstance(mf, str) and not Path(mf).is_absolute():
        data["map_file"] = str(p.parent / mf)
    return data


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """Parse ``key=value`` strings; values are TOML literals, else plain strings."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"{item}: override must look like key=value")
        raw = raw.strip()
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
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
            if pname not in PRESETS:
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
