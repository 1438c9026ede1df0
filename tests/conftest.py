"""Shared test helpers: the hypothesis profile, hand-built scenes and the engines under test."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from stigmarl.config import EnvConfig
from stigmarl.sim.engine import Engine
from stigmarl.sim.maps import HAZARD, OBSTACLE, World, parse_map_text
from stigmarl.sim.reference import ReferenceEngine

# Derandomized so CI never flakes; no deadline because the first call of a numba kernel
# compiles (or loads its cache) and can take seconds.
settings.register_profile(
    "ci",
    deadline=None,
    max_examples=30,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("ci")

ENGINES = (Engine, ReferenceEngine)
"""Both engine classes: every hand-built scene runs through the compiled one and the oracle."""

N, S, W, E, HOVER = 0, 1, 2, 3, 4
"""Actions (SPEC §2)."""

COVERAGE, VICTIM, RISK, COMM = 0, 1, 2, 3
"""Pheromone layers (SPEC §4)."""


@pytest.fixture(params=ENGINES, ids=lambda cls: cls.__name__)
def engine_cls(request: pytest.FixtureRequest) -> type:
    """The engine class under test: the compiled ``Engine`` and the ``ReferenceEngine``."""
    return request.param


def world_from_rows(rows: Sequence[str]) -> World:
    """A :class:`World` from text rows (``.`` free, ``#`` obstacle, ``~`` hazard, ``V``, ``D``)."""
    return parse_map_text("\n".join(rows) + "\n")


def config_for(world: World, max_steps: int = 20, **overrides: object) -> EnvConfig:
    """A generation-valid config whose size and counts match ``world``.

    The start square is the smallest odd square holding the drones and the exclusion zone is
    the same size, so the generation-fit checks (§1) pass for small hand-built scenes.
    """
    h, w = world.shape
    n = int(world.starts.shape[0])
    side = math.isqrt(n - 1) + 1  # smallest side with side**2 >= n
    side += 1 - side % 2  # odd
    values: dict[str, object] = {
        "height": h,
        "width": w,
        "n_drones": n,
        "n_victims": int(world.victims.shape[0]),
        "n_obstacles": int((world.kinds == OBSTACLE).sum()),
        "n_hazards": int((world.kinds == HAZARD).sum()),
        "exclusion_size": side,
        "start_size": side,
        "max_steps": max_steps,
    }
    values.update(overrides)
    return EnvConfig(**values)


def scene(rows: Sequence[str], max_steps: int = 20, **overrides: object) -> tuple[World, EnvConfig]:
    """The world of ``rows`` and a config matching it."""
    world = world_from_rows(rows)
    return world, config_for(world, max_steps=max_steps, **overrides)


def empty_rows(height: int, width: int, drones: Sequence[tuple[int, int]] = (),
               victims: Sequence[tuple[int, int]] = (), obstacles: Sequence[tuple[int, int]] = (),
               hazards: Sequence[tuple[int, int]] = ()) -> list[str]:  # fmt: skip
    """Text rows of a free ``height x width`` grid with the given cells marked."""
    grid = [["."] * width for _ in range(height)]
    for cells, ch in ((obstacles, "#"), (hazards, "~"), (victims, "V"), (drones, "D")):
        for r, c in cells:
            grid[r][c] = ch
    return ["".join(row) for row in grid]


def started(engine_cls: type, world: World, config: EnvConfig, comm: str = "global",
            dropout: float = 0.0, features: str = "hybrid", comm_seed: int = 0):  # fmt: skip
    """An engine of ``engine_cls`` reset on ``world``."""
    engine = engine_cls(config, features=features, comm=comm, dropout=dropout)
    engine.reset(world, np.random.default_rng(comm_seed))
    return engine


def window_mask(shape: tuple[int, int], r: int, c: int, radius: int = 2) -> np.ndarray:
    """``(H, W) bool``: the in-grid cells within Chebyshev ``radius`` of ``(r, c)``."""
    mask = np.zeros(shape, dtype=bool)
    mask[max(0, r - radius) : r + radius + 1, max(0, c - radius) : c + radius + 1] = True
    return mask
