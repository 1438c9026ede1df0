"""World generation (SPEC §1) and text maps."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from stigmarl.config import EnvConfig
from stigmarl.sim.maps import (
    FREE,
    HAZARD,
    OBSTACLE,
    World,
    generate_world,
    parse_map_text,
    world_for,
)


def band(lo: int, hi: int) -> set[int]:
    """Indices ``lo .. hi`` inclusive."""
    return set(range(lo, hi + 1))


def cells(array: np.ndarray) -> list[tuple[int, int]]:
    return [(int(r), int(c)) for r, c in array]


def check_world(
    cfg: EnvConfig,
    world: World,
    zone_rows: set[int],
    zone_cols: set[int],
    start_rows: set[int],
    start_cols: set[int],
) -> None:
    """Every §1 invariant of a generated world, with the zone and start bands given."""
    h, w = cfg.height, cfg.width
    kinds = world.kinds
    assert kinds.shape == (h, w) and kinds.dtype == np.int8
    assert set(np.unique(kinds)) <= {FREE, OBSTACLE, HAZARD}
    assert int((kinds == OBSTACLE).sum()) == cfg.n_obstacles
    assert int((kinds == HAZARD).sum()) == cfg.n_hazards
    assert world.victims.shape == (cfg.n_victims, 2)
    assert world.starts.shape == (cfg.n_drones, 2)
    victims, starts = cells(world.victims), cells(world.starts)
    assert len(set(victims)) == cfg.n_victims
    assert len(set(starts)) == cfg.n_drones
    for r, c in victims:
        assert 0 <= r < h and 0 <= c < w
        assert kinds[r, c] == FREE, "victims sit on free, non-hazard cells"
    in_zone = np.zeros((h, w), dtype=bool)
    in_zone[np.ix_(sorted(zone_rows), sorted(zone_cols))] = True
    assert (kinds[in_zone] == FREE).all(), "no obstacle or hazard in the exclusion zone"
    assert not any(in_zone[r, c] for r, c in victims), "no victim in the exclusion zone"
    for r, c in starts:
        assert r in start_rows and c in start_cols
        assert kinds[r, c] == FREE


# Zone and start bands computed by hand: c = size // 2; zone c-4..c+4; starts c-3..c+3.
GEOMETRIES = [
    # (height, width, zone rows, zone cols, start rows, start cols)
    pytest.param(40, 40, (16, 24), (16, 24), (17, 23), (17, 23), id="paper-40x40"),
    pytest.param(21, 30, (6, 14), (11, 19), (7, 13), (12, 18), id="21x30"),
    pytest.param(30, 17, (11, 19), (4, 12), (12, 18), (5, 11), id="30x17"),
    pytest.param(20, 9, (6, 14), (0, 8), (7, 13), (1, 7), id="20x9-zone-spans-width"),
]


@pytest.mark.parametrize(("h", "w", "zr", "zc", "sr", "sc"), GEOMETRIES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_generation_invariants(h, w, zr, zc, sr, sc, seed) -> None:
    n_obj = min(250, h * w - 81)
    cfg = EnvConfig(
        height=h,
        width=w,
        n_obstacles=n_obj * 18 // 25,
        n_hazards=n_obj // 5,
        n_victims=n_obj - n_obj * 18 // 25 - n_obj // 5,
    )
    world = generate_world(cfg, np.random.default_rng(seed))
    check_world(cfg, world, band(*zr), band(*zc), band(*sr), band(*sc))


def test_paper_counts() -> None:
    world = generate_world(EnvConfig(), np.random.default_rng(7))
    assert int((world.kinds == OBSTACLE).sum()) == 180
    assert int((world.kinds == HAZARD).sum()) == 50
    assert world.victims.shape == (20, 2)
    assert world.starts.shape == (10, 2)


@pytest.mark.parametrize(
    ("h", "w", "zone_rows", "zone_cols"),
    [(11, 12, (1, 9), (2, 10)), (9, 14, (0, 8), (3, 11))],
)
def test_full_grid_fills_exactly_the_outside_of_the_zone(h, w, zone_rows, zone_cols) -> None:
    # every cell outside the zone holds an object, so the zone is visible exactly
    available = h * w - 81
    cfg = EnvConfig(height=h, width=w, n_obstacles=available - 20, n_hazards=10, n_victims=10)
    world = generate_world(cfg, np.random.default_rng(3))
    occupied = world.kinds != FREE
    occupied[world.victims[:, 0], world.victims[:, 1]] = True
    expected_free = np.zeros((h, w), dtype=bool)
    expected_free[zone_rows[0] : zone_rows[1] + 1, zone_cols[0] : zone_cols[1] + 1] = True
    np.testing.assert_array_equal(~occupied, expected_free)


def test_starts_are_uniform_over_the_start_square() -> None:
    # one drone, 4,900 maps: each of the 49 cells expects 100 starts (sd ~ 10)
    cfg = EnvConfig(height=9, width=9, n_drones=1, n_obstacles=0, n_hazards=0, n_victims=0)
    rng = np.random.default_rng(11)
    counts = np.zeros((9, 9), dtype=int)
    for _ in range(4900):
        r, c = generate_world(cfg, rng).starts[0]
        counts[r, c] += 1
    inner = counts[1:8, 1:8]
    assert counts.sum() == inner.sum() == 4900
    assert inner.min() >= 60 and inner.max() <= 140


def test_objects_reach_every_cell_outside_the_zone() -> None:
    # 10 x 10 grid: the 19 cells outside the 9 x 9 zone (rows 1..9, cols 1..9) are row 0, col 0
    cfg = EnvConfig(height=10, width=10, n_drones=1, n_obstacles=1, n_hazards=0, n_victims=0)
    rng = np.random.default_rng(5)
    seen = set()
    for _ in range(600):
        world = generate_world(cfg, rng)
        seen.update(cells(np.argwhere(world.kinds == OBSTACLE)))
    expected = {(0, c) for c in range(10)} | {(r, 0) for r in range(10)}
    assert seen == expected


def test_same_seed_same_world_and_other_seed_other_world() -> None:
    cfg = EnvConfig()
    a = generate_world(cfg, np.random.default_rng(42))
    b = generate_world(cfg, np.random.default_rng(42))
    c = generate_world(cfg, np.random.default_rng(43))
    for name in ("kinds", "victims", "starts"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.kinds, c.kinds)


@st.composite
def small_configs(draw: st.DrawFn) -> EnvConfig:
    """Random generation-valid configs on small (possibly non-square) grids."""
    exclusion = draw(st.sampled_from([1, 3, 5, 7, 9]))
    start = draw(st.sampled_from([s for s in (1, 3, 5, 7, 9) if s <= exclusion]))
    h = draw(st.integers(exclusion, 16))
    w = draw(st.integers(exclusion, 16))
    available = h * w - exclusion**2
    n_obj = draw(st.integers(0, available))
    n_obs = draw(st.integers(0, n_obj))
    n_haz = draw(st.integers(0, n_obj - n_obs))
    n_drones = draw(st.integers(1, start * start))
    return EnvConfig(
        height=h,
        width=w,
        n_drones=n_drones,
        n_obstacles=n_obs,
        n_hazards=n_haz,
        n_victims=n_obj - n_obs - n_haz,
        exclusion_size=exclusion,
        start_size=start,
    )


@given(cfg=small_configs(), seed=st.integers(0, 2**32 - 1))
def test_generation_property(cfg: EnvConfig, seed: int) -> None:
    def central(size: int, n: int) -> set[int]:
        c = size // 2
        return band(c - n // 2, c + n // 2)

    world = generate_world(cfg, np.random.default_rng(seed))
    check_world(
        cfg,
        world,
        central(cfg.height, cfg.exclusion_size),
        central(cfg.width, cfg.exclusion_size),
        central(cfg.height, cfg.start_size),
        central(cfg.width, cfg.start_size),
    )
    again = generate_world(cfg, np.random.default_rng(seed))
    np.testing.assert_array_equal(world.kinds, again.kinds)
    np.testing.assert_array_equal(world.victims, again.victims)
    np.testing.assert_array_equal(world.starts, again.starts)


# ---------------------------------------------------------------------- text maps
SCENE = [
    ".D..#",
    "D.V~D",
    "~.D.V",
]


def test_parse_map_text() -> None:
    world = parse_map_text("\n".join(SCENE))
    np.testing.assert_array_equal(
        world.kinds,
        [
            [FREE, FREE, FREE, FREE, OBSTACLE],
            [FREE, FREE, FREE, HAZARD, FREE],
            [HAZARD, FREE, FREE, FREE, FREE],
        ],
    )
    # drones and victims are numbered in row-major order
    assert cells(world.starts) == [(0, 1), (1, 0), (1, 4), (2, 2)]
    assert cells(world.victims) == [(1, 2), (2, 4)]
    assert world.shape == (3, 5)
    index = world.victim_index()
    assert index[1, 2] == 0 and index[2, 4] == 1
    assert (index >= 0).sum() == 2


def test_to_text_round_trips_a_text_map() -> None:
    text = "\n".join(SCENE) + "\n"
    assert parse_map_text(text).to_text() == text


@pytest.mark.parametrize("seed", [0, 1])
def test_to_text_round_trips_a_generated_world(seed: int) -> None:
    world = generate_world(EnvConfig(height=21, width=30), np.random.default_rng(seed))
    again = parse_map_text(world.to_text())
    np.testing.assert_array_equal(again.kinds, world.kinds)
    # parsing numbers victims and drones row-major, so compare as sets
    assert set(cells(again.victims)) == set(cells(world.victims))
    assert set(cells(again.starts)) == set(cells(world.starts))
    assert again.to_text() == world.to_text()


def test_world_for_prefers_the_map_file(tmp_path) -> None:
    path = tmp_path / "scene.txt"
    path.write_text("\n".join(SCENE) + "\n")
    cfg = EnvConfig.from_map_file(str(path))
    world = world_for(cfg, np.random.default_rng(0))
    assert world is cfg.map_world
    assert world.to_text() == path.read_text()
    generated = world_for(EnvConfig(), np.random.default_rng(0))
    assert generated.shape == (40, 40)
