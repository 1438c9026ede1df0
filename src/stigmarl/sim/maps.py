"""World generation from a map seed (SPEC §1) and text-map parsing.

A :class:`World` is the static part of an episode: cell kinds, victim cells and drone starts.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from stigmarl.errors import ConfigError

if TYPE_CHECKING:
    from stigmarl.config import EnvConfig

__all__ = [
    "FREE",
    "HAZARD",
    "OBSTACLE",
    "World",
    "generate_world",
    "parse_map_text",
    "world_for",
]

FREE, OBSTACLE, HAZARD = 0, 1, 2
_CHARS = {".": FREE, "#": OBSTACLE, "~": HAZARD, "V": FREE, "D": FREE}


@dataclass(frozen=True)
class World:
    """Static layout of one episode.

    Attributes:
        kinds: ``(H, W) int8`` cell kinds, ``FREE=0``, ``OBSTACLE=1``, ``HAZARD=2``.
        victims: ``(V, 2) int64`` victim cells ``(row, col)``, on free cells.
        starts: ``(N, 2) int64`` drone start cells ``(row, col)``, distinct and free.
    """

    kinds: np.ndarray
    victims: np.ndarray
    starts: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``."""
        return int(self.kinds.shape[0]), int(self.kinds.shape[1])

    def victim_index(self) -> np.ndarray:
        """``(H, W) int64``: the victim id on each cell, ``-1`` where there is none."""
        out = np.full(self.kinds.shape, -1, dtype=np.int64)
        out[self.victims[:, 0], self.victims[:, 1]] = np.arange(len(self.victims))
        return out

    def to_text(self) -> str:
        """The world as a text map (SPEC §1 characters); inverse of :func:`parse_map_text`."""
        chars = np.array([".", "#", "~"])[self.kinds]
        chars[self.victims[:, 0], self.victims[:, 1]] = "V"
        chars[self.starts[:, 0], self.starts[:, 1]] = "D"
        return "\n".join("".join(row) for row in chars) + "\n"


def _central(size: int, n: int) -> np.ndarray:
    """Indices ``c - n//2 .. c + n//2`` of the central band of an axis, ``c = size // 2``."""
    c = size // 2
    return np.arange(c - n // 2, c + n // 2 + 1)


def generate_world(config: EnvConfig, rng: np.random.Generator) -> World:
    """Draw a world from ``rng`` as SPEC §1 prescribes.

    Obstacles, hazards and victims are distinct cells drawn uniformly without replacement
    from the cells outside the central exclusion zone (obstacles first, then hazards, then
    victims); drones start on distinct cells of the central start square.
    """
    h, w = config.height, config.width
    candidates, start_cells = _cells(h, w, config.exclusion_size, config.start_size)
    n_obj = config.n_obstacles + config.n_hazards + config.n_victims
    picked = rng.choice(candidates, size=n_obj, replace=False)
    kinds = np.zeros(h * w, dtype=np.int8)
    kinds[picked[: config.n_obstacles]] = OBSTACLE
    kinds[picked[config.n_obstacles : config.n_obstacles + config.n_hazards]] = HAZARD
    victim_flat = picked[config.n_obstacles + config.n_hazards :]
    start_flat = rng.choice(start_cells, size=config.n_drones, replace=False)
    return World(
        kinds=kinds.reshape(h, w),
        victims=_rows_cols(victim_flat, w),
        starts=_rows_cols(start_flat, w),
    )


def _rows_cols(flat: np.ndarray, w: int) -> np.ndarray:
    """``(n, 2) int64`` (row, col) of flat cell indices."""
    out = np.empty((flat.shape[0], 2), dtype=np.int64)
    np.floor_divide(flat, w, out=out[:, 0])
    np.remainder(flat, w, out=out[:, 1])
    return out


@functools.lru_cache(maxsize=32)
def _cells(h: int, w: int, exclusion: int, start: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices of the cells outside the exclusion zone and of the start square
    (computed once per grid: training draws a world every episode). Read-only."""
    zone = np.zeros((h, w), dtype=bool)
    zone[np.ix_(_central(h, exclusion), _central(w, exclusion))] = True
    candidates = np.flatnonzero(~zone.ravel())
    rows, cols = _central(h, start), _central(w, start)
    start_cells = (rows[:, None] * w + cols[None, :]).ravel()
    candidates.flags.writeable = False
    start_cells.flags.writeable = False
    return candidates, start_cells


def world_for(config: EnvConfig, rng: np.random.Generator) -> World:
    """The episode's world: the config's map file if it has one, else a generated world."""
    if config.map_world is not None:
        return config.map_world
    return generate_world(config, rng)


def _describe(ch: str) -> str:
    """A bad map character for a message: quoted when it is printable ASCII, else only named
    (a message never echoes the rest of what may not be a map at all)."""
    if ch.isascii() and ch.isprintable():
        return f"character {ch!r}"
    return "non-ASCII character" if not ch.isascii() else "control character"


def parse_map_text(text: str, source: str = "<map>") -> World:
    """Parse a text map: ``.`` free, ``#`` obstacle, ``~`` hazard, ``V`` victim, ``D`` start.

    Trailing blank lines and trailing whitespace (including ``\\r``) are ignored. Drones are
    numbered in row-major order of their ``D`` cells.
    """
    lines = [ln.rstrip() for ln in text.splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    if not lines:
        raise ConfigError(f"map_file: {source} is empty")
    width = len(lines[0])
    for r, line in enumerate(lines):  # (before the grid: a ragged file's area is not its size)
        if len(line) != width:
            raise ConfigError(
                f"map_file: {source} line {r + 1}: {len(line)} columns, expected {width} "
                "(rows must all be the same length)"
            )
    kinds = np.zeros((len(lines), width), dtype=np.int8)
    victims: list[tuple[int, int]] = []
    starts: list[tuple[int, int]] = []
    for r, line in enumerate(lines):
        for c, ch in enumerate(line):
            if ch not in _CHARS:
                raise ConfigError(
                    f"map_file: {source} line {r + 1} column {c + 1}: unexpected "
                    f"{_describe(ch)} (allowed: . # ~ V D)"
                )
            kinds[r, c] = _CHARS[ch]
            if ch == "V":
                victims.append((r, c))
            elif ch == "D":
                starts.append((r, c))
    if not starts:
        raise ConfigError(f"map_file: {source} has no drone start 'D'")
    return World(
        kinds=kinds,
        victims=np.array(victims, dtype=np.int64).reshape(-1, 2),
        starts=np.array(starts, dtype=np.int64).reshape(-1, 2),
    )
