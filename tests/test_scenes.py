"""Hand-built scenes with exact expected values, run through both engines (SPEC §2–§7, §11).

Every expected number below is worked out by hand from SPEC with the paper's parameters:
``r_s = 2`` (5 x 5 window), deposits 0.8 / 1.5 / 1.0, ``rho = (0.05, 0.02, 0.03, 0.04)``,
``D = (0.08, 0.05, 0.06, 0.07)``, cones of 1 + 3 + 5 cells, ``r_c = 6``, ``tau_max = 100``.
After ``reset`` the fields are exactly the deposits (Eq. 1 on all-zero fields).
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from stigmarl.config import EnvConfig
from stigmarl.sim.features import discretise
from stigmarl.sim.maps import generate_world
from stigmarl.sim.params import FEATURE_SETS, n_states, pack
from stigmarl.sim.reference import ReferenceEngine
from tests.helpers import (
    COMM,
    COVERAGE,
    HOVER,
    RISK,
    VICTIM,
    E,
    N,
    S,
    W,
    empty_rows,
    scene,
    started,
    window_mask,
)

CONE = 3.2 / 9  # a full 9-cell cone whose first two rings (4 cells) hold 0.8 each
STEPS = {N: (-1, 0), S: (1, 0), W: (0, -1), E: (0, 1), HOVER: (0, 0)}

# Table 3 radices in order: tau_c, tau_v, risk, battery, obstacles, victim_dir, coverage_dir,
# density.
RADICES = (6, 6, 2, 4, 16, 5, 4, 3)
FACTORS = ("tau_c", "tau_v", "risk", "battery", "obstacles", "victim_dir", "coverage_dir",
           "density")  # fmt: skip
NONE = 4  # victim direction "none"


def mixed_radix(values: dict[str, int], names: tuple[str, ...] = FACTORS) -> int:
    """State index of the factor ``values`` over ``names`` (first most significant)."""
    index = 0
    for name in names:
        index = index * RADICES[FACTORS.index(name)] + values[name]
    return index


def decode(index: int) -> dict[str, int]:
    """Hybrid state index back to its eight Table 3 factors."""
    out = {}
    for name, radix in zip(reversed(FACTORS), reversed(RADICES), strict=True):
        index, out[name] = divmod(index, radix)
    assert index == 0
    return out


def terms(victim=0.0, cells=0.0, neigh=0.0, energy=0.0, coll=0.0, haz=0.0) -> list[float]:
    """Expected ``reward_terms`` row: signed contributions in SPEC §7 order."""
    return [victim, cells, neigh, energy, coll, haz]


MOVE, HOVER_COST = -0.1, -0.05  # energy terms: 0.1 * 1.0 and 0.1 * 0.5


def assert_terms(engine, expected_rows) -> None:
    expected = np.array(expected_rows, dtype=float)
    np.testing.assert_allclose(engine.reward_terms, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(engine.rewards, expected.sum(axis=1), rtol=1e-12, atol=1e-12)


def center_scene(**marks):
    """9 x 9 free grid, one drone at (4, 4), other cells as given."""
    return scene(empty_rows(9, 9, drones=[(4, 4)], **marks))


# ====================================================================== sensing and fields
def test_reset_fields_are_exactly_the_deposits(engine_cls) -> None:
    world, cfg = center_scene(victims=[(2, 4)], hazards=[(5, 6), (0, 0)])
    eng = started(engine_cls, world, cfg)
    win = window_mask((9, 9), 4, 4)
    assert eng.fields.shape == (1, 4, 9, 9)
    np.testing.assert_array_equal(eng.fields[0, COVERAGE], 0.8 * win)
    victim = np.zeros((9, 9))
    victim[2, 4] = 1.5
    np.testing.assert_array_equal(eng.fields[0, VICTIM], victim)
    risk = np.zeros((9, 9))
    risk[5, 6] = 1.0  # the hazard at (0, 0) is outside the window
    np.testing.assert_array_equal(eng.fields[0, RISK], risk)
    np.testing.assert_array_equal(eng.fields[0, COMM], 0.0)  # one drone: no links
    np.testing.assert_array_equal(eng.covered, win)
    np.testing.assert_array_equal(eng.detected, [True])
    np.testing.assert_array_equal(eng.new_cells, [25])
    np.testing.assert_array_equal(eng.new_victims, [1])
    np.testing.assert_array_equal(eng.rewards, [0.0])  # no reward at reset
    np.testing.assert_array_equal(eng.reward_terms, np.zeros((1, 6)))
    # hazards are not obstacles: the denominator is all 81 cells
    assert eng.metrics()["coverage_pct"] == pytest.approx(25 / 81 * 100, rel=1e-12)


def test_coverage_counts_non_obstacle_cells(engine_cls) -> None:
    world, cfg = scene(empty_rows(5, 5, drones=[(2, 2)], obstacles=[(1, 1)], hazards=[(0, 4)]))
    eng = started(engine_cls, world, cfg)
    expected = np.ones((5, 5), dtype=bool)
    expected[1, 1] = False  # obstacles are never "covered"
    np.testing.assert_array_equal(eng.covered, expected)
    np.testing.assert_array_equal(eng.new_cells, [24])
    assert eng.metrics()["coverage_pct"] == 100.0
    # but the coverage deposit lands on every in-grid window cell, the obstacle included
    np.testing.assert_array_equal(eng.fields[0, COVERAGE], np.full((5, 5), 0.8))


def test_one_hover_step_is_eq1(engine_cls) -> None:
    # tau' = (1 - rho) tau + D * sum_n (tau_n - tau) + deposit, from the reset deposits
    world, cfg = center_scene(victims=[(2, 4)], hazards=[(5, 6)])
    eng = started(engine_cls, world, cfg)
    eng.step([HOVER])
    cov, vic, risk = eng.fields[0, COVERAGE], eng.fields[0, VICTIM], eng.fields[0, RISK]
    expected_cov = {
        (4, 4): 0.95 * 0.8 + 0.8,  # interior: lap 0 -> 1.56
        (2, 2): 0.95 * 0.8 + 0.08 * (-1.6) + 0.8,  # window corner: 1.432
        (2, 4): 0.95 * 0.8 + 0.08 * (-0.8) + 0.8,  # window edge: 1.496
        (1, 4): 0.08 * 0.8,  # just outside: 0.064
        (1, 2): 0.08 * 0.8,
        (1, 1): 0.0,  # diagonal to the window corner: no 4-neighbour holds pheromone
        (0, 0): 0.0,
    }
    for cell, value in expected_cov.items():
        assert cov[cell] == pytest.approx(value, rel=1e-12, abs=1e-15), cell
    assert cov.sum() == pytest.approx(0.95 * 20.0 + 20.0, rel=1e-12)  # closed edge: no loss
    # victim: no new detection, so only decay and diffusion
    assert vic[2, 4] == pytest.approx(0.98 * 1.5 + 0.05 * (-6.0), rel=1e-12)  # 1.17
    assert vic[1, 4] == pytest.approx(0.05 * 1.5, rel=1e-12)
    assert vic.sum() == pytest.approx(0.98 * 1.5, rel=1e-12)
    # risk: the hazard is still in the window, so it gets another 1.0
    assert risk[5, 6] == pytest.approx(0.97 * 1.0 + 0.06 * (-4.0) + 1.0, rel=1e-12)  # 1.73
    assert risk[4, 6] == pytest.approx(0.06 * 1.0, rel=1e-12)


def test_grid_edge_is_closed(engine_cls) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[(0, 0)]))
    eng = started(engine_cls, world, cfg)
    eng.step([HOVER])
    cov = eng.fields[0, COVERAGE]
    # (0, 0) has only two in-grid neighbours, both 0.8: lap = 0 (an open edge would give -1.6)
    assert cov[0, 0] == pytest.approx(1.56, rel=1e-12)
    assert cov[0, 2] == pytest.approx(0.76 - 0.064 + 0.8, rel=1e-12)
    assert cov[2, 2] == pytest.approx(0.76 - 0.128 + 0.8, rel=1e-12)
    assert cov[0, 3] == pytest.approx(0.064, rel=1e-12)
    assert cov.sum() == pytest.approx(0.95 * 7.2 + 7.2, rel=1e-12)


# ====================================================================== cones and directions
def test_features_of_a_centred_drone(engine_cls) -> None:
    world, cfg = center_scene(victims=[(2, 4)])
    eng = started(engine_cls, world, cfg)
    f = eng.features[0]
    assert f.dtype == np.float64
    expected = [0.8, 0.0, 0.0, 0.0, 1.0,  # tau_c, tau_v, tau_r, tau_m, b_norm
                1.5 / 9, 0.0, 0.0, 0.0,  # victim cones: the victim is in the N cone's ring 2
                CONE, CONE, CONE, CONE,  # coverage cones: rings 1-2 inside the window
                0.0, 0.0, 0.0, 0.0, 0.0]  # fmt: skip
    np.testing.assert_allclose(f, expected, rtol=1e-12, atol=0)
    # tau_c 0.8 -> bin 3; battery 1.0 -> 3; victim N; coverage ties -> N; no neighbours
    assert eng.state_index[0] == 141120
    assert decode(141120) == dict(tau_c=3, tau_v=0, risk=0, battery=3, obstacles=0,
                                  victim_dir=N, coverage_dir=N, density=0)  # fmt: skip
    assert eng.obs.dtype == np.float32 and eng.obs.shape == (1, 18)
    np.testing.assert_array_equal(eng.obs, eng.features.astype(np.float32))


@pytest.mark.parametrize("direction", [N, S, W, E])
def test_victim_direction(engine_cls, direction: int) -> None:
    dr, dc = STEPS[direction]
    world, cfg = center_scene(victims=[(4 + 2 * dr, 4 + 2 * dc)])
    eng = started(engine_cls, world, cfg)
    v = eng.features[0, 5:9]
    expected = np.zeros(4)
    expected[direction] = 1.5 / 9
    np.testing.assert_allclose(v, expected, rtol=1e-12, atol=0)
    assert decode(int(eng.state_index[0]))["victim_dir"] == direction


@pytest.mark.parametrize(
    ("victims", "expected_dir"),
    [
        ([(2, 6)], NONE),  # Chebyshev 2 but diagonal: in no cone
        ([(3, 4)], N),  # ring 1
        ([(2, 4), (4, 5)], N),  # N and E tie at 1.5 / 9: the first wins
        ([(2, 4), (3, 6), (5, 6)], E),  # E cone ring 2 holds two victims
        ([(5, 4), (4, 3)], S),  # S and W tie: S comes first
    ],
)
def test_victim_direction_cases(engine_cls, victims, expected_dir) -> None:
    world, cfg = center_scene(victims=victims)
    eng = started(engine_cls, world, cfg)
    assert decode(int(eng.state_index[0]))["victim_dir"] == expected_dir


@pytest.mark.parametrize(("deposit", "expected_dir"), [(0.36, NONE), (0.54, N)])
def test_victim_direction_threshold(engine_cls, deposit: float, expected_dir: int) -> None:
    # cone mean = deposit / 9: 0.04 is not above 0.05, 0.06 is
    world, cfg = center_scene(victims=[(2, 4)])
    cfg = cfg.replace(deposit_victim=deposit)
    eng = started(engine_cls, world, cfg)
    assert eng.features[0, 5] == pytest.approx(deposit / 9, rel=1e-12)
    assert decode(int(eng.state_index[0]))["victim_dir"] == expected_dir


EDGE_CASES = [
    # (rows, cols, drone, expected c_N, c_S, c_W, c_E, coverage dir, obstacle bits)
    pytest.param(9, 9, (0, 4), ("max", CONE, 0.4, 0.4), S, 1, id="top-edge"),
    pytest.param(9, 9, (0, 0), ("max", 0.4, "max", 0.4), S, 1 + 4, id="top-left"),
    pytest.param(9, 9, (8, 8), (0.4, "max", 0.4, "max"), N, 2 + 8, id="bottom-right"),
    pytest.param(9, 9, (4, 8), (0.4, 0.4, CONE, "max"), W, 8, id="right-edge"),
    pytest.param(1, 9, (0, 4), ("max", "max", 1.6 / 3, 1.6 / 3), W, 1 + 2, id="one-row"),
    pytest.param(9, 1, (4, 0), (1.6 / 3, 1.6 / 3, "max", "max"), N, 4 + 8, id="one-col"),
]


@pytest.mark.parametrize("tau_max", [100.0, 50.0])
@pytest.mark.parametrize(("h", "w", "drone", "cones", "cdir", "bits"), EDGE_CASES)
def test_edge_cones(engine_cls, h, w, drone, cones, cdir, bits, tau_max) -> None:
    world, cfg = scene(empty_rows(h, w, drones=[drone]), tau_max=tau_max)
    eng = started(engine_cls, world, cfg)
    f = eng.features[0]
    expected_c = [tau_max if c == "max" else c for c in cones]
    np.testing.assert_allclose(f[9:13], expected_c, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(f[5:9], 0.0)  # no victim pheromone anywhere; empty cone: 0
    w_bits = [(bits >> d) & 1 for d in range(4)]
    np.testing.assert_array_equal(f[14:18], w_bits)
    factors = decode(int(eng.state_index[0]))
    assert factors["coverage_dir"] == cdir
    assert factors["obstacles"] == bits


def test_empty_cone_has_zero_victim_mean_next_to_a_victim(engine_cls) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[(0, 4)], victims=[(2, 4)]))
    eng = started(engine_cls, world, cfg)
    np.testing.assert_allclose(eng.features[0, 5:9], [0.0, 1.5 / 9, 0.0, 0.0], rtol=1e-12)
    assert decode(int(eng.state_index[0]))["victim_dir"] == S


@pytest.mark.parametrize("shape", [(5, 9), (9, 5)])
def test_cones_on_a_non_square_grid(engine_cls, shape) -> None:
    h, w = shape
    world, cfg = scene(empty_rows(h, w, drones=[(h // 2, w // 2)]))
    eng = started(engine_cls, world, cfg)
    # in 5 x 9 the window spans all rows: N / S cones lose ring 3 (4 cells, all 0.8)
    short, full = 0.8, CONE
    expected = [short, short, full, full] if h == 5 else [full, full, short, short]
    np.testing.assert_allclose(eng.features[0, 9:13], expected, rtol=1e-12)
    assert decode(int(eng.state_index[0]))["coverage_dir"] == (W if h == 5 else N)


@pytest.mark.parametrize(
    ("obstacles", "bits"),
    [([(3, 4)], 1), ([(5, 4)], 2), ([(4, 3)], 4), ([(4, 5)], 8),
     ([(3, 4), (5, 4), (4, 3), (4, 5)], 15), ([(3, 3), (5, 5)], 0)],
)  # fmt: skip
def test_obstacle_bits(engine_cls, obstacles, bits) -> None:
    world, cfg = center_scene(obstacles=obstacles)
    eng = started(engine_cls, world, cfg)
    np.testing.assert_array_equal(eng.features[0, 14:18], [(bits >> d) & 1 for d in range(4)])
    assert decode(int(eng.state_index[0]))["obstacles"] == bits


def test_features_are_clipped_to_tau_max(engine_cls) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[(4, 4)]), tau_max=0.5)
    eng = started(engine_cls, world, cfg)
    assert eng.fields[0, COVERAGE, 4, 4] == 0.8
    assert eng.features[0, 0] == 0.5
    np.testing.assert_allclose(eng.features[0, 9:13], CONE, rtol=1e-12)  # below 0.5
    eng.step([HOVER])
    assert eng.fields[0, COVERAGE, 4, 4] == pytest.approx(1.56, rel=1e-12)
    assert eng.features[0, 0] == 0.5
    # the N cone now averages (1.56 + 3 * 1.496 + 5 * 0.064) / 9 = 0.7076, clipped to 0.5
    np.testing.assert_array_equal(eng.features[0, 9:13], 0.5)


def test_battery_feature(engine_cls) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[(4, 4)]), max_steps=8)
    eng = started(engine_cls, world, cfg)
    bins = [3, 3, 3, 2, 2, 1, 1, 0, 0]  # min(3, floor(4 (8 - t) / 8)) for t = 0..8
    for t in range(9):
        if t:
            eng.step([HOVER])
        assert eng.features[0, 4] == (8 - t) / 8
        assert decode(int(eng.state_index[0]))["battery"] == bins[t]
    with pytest.raises(RuntimeError):
        eng.step([HOVER])


# ====================================================================== discretiser
def vec(tau_c=0.0, tau_v=0.0, tau_r=0.0, b=1.0, v=(0.0,) * 4, c=(1.0,) * 4, w=(0,) * 4):
    """A hand-made 18-feature vector (tau_m and rho_neigh do not enter the state)."""
    return np.array([tau_c, tau_v, tau_r, 0.0, b, *v, *c, 0.0, *w], dtype=np.float64)


def compiled_index(cfg: EnvConfig, features: str, f: np.ndarray, n_neigh: int) -> int:
    # discretise(f, n_neigh, <Params arrays by name>): look the arrays up by parameter name so
    # the test follows kernel-signature refactors (e.g. radix/factors -> weights)
    p = pack(cfg, features)
    names = list(inspect.signature(discretise.py_func).parameters)[2:]
    return int(discretise(f, n_neigh, *(getattr(p, name) for name in names)))


def reference_index(cfg: EnvConfig, features: str, f: np.ndarray, n_neigh: int) -> int:
    return int(ReferenceEngine(cfg, features)._state_index(f.tolist(), n_neigh))


@pytest.fixture(params=[compiled_index, reference_index], ids=["compiled", "reference"])
def index_of(request):
    return request.param


BASE = dict(tau_c=0, tau_v=0, risk=0, battery=3, obstacles=0, victim_dir=NONE, coverage_dir=N,
            density=0)  # fmt: skip
BIN_VALUES = [(0.0, 0), (0.0099, 0), (0.01, 1), (0.05, 1), (0.1, 2), (0.4999, 2), (0.5, 3),
              (1.4999, 3), (1.5, 4), (3.9999, 4), (4.0, 5), (100.0, 5)]  # fmt: skip
DISCRETE_CASES = (
    [pytest.param(dict(tau_c=x), 0, "tau_c", b, id=f"tau_c={x}") for x, b in BIN_VALUES]
    + [pytest.param(dict(tau_v=x), 0, "tau_v", b, id=f"tau_v={x}") for x, b in BIN_VALUES]
    + [
        pytest.param(dict(tau_r=0.1), 0, "risk", 0, id="risk-at-threshold"),
        pytest.param(dict(tau_r=0.1000001), 0, "risk", 1, id="risk-above"),
        pytest.param(dict(tau_r=5.0), 0, "risk", 1, id="risk-high"),
        pytest.param(dict(b=0.75), 0, "battery", 3, id="b=0.75"),
        pytest.param(dict(b=0.7499), 0, "battery", 2, id="b=0.7499"),
        pytest.param(dict(b=0.5), 0, "battery", 2, id="b=0.5"),
        pytest.param(dict(b=0.25), 0, "battery", 1, id="b=0.25"),
        pytest.param(dict(b=0.2499), 0, "battery", 0, id="b=0.2499"),
        pytest.param(dict(b=0.0), 0, "battery", 0, id="b=0"),
        pytest.param(dict(w=(1, 0, 1, 1)), 0, "obstacles", 13, id="w=1011"),
        pytest.param(dict(w=(0, 1, 0, 0)), 0, "obstacles", 2, id="w=0100"),
        pytest.param(dict(v=(0.05, 0, 0, 0)), 0, "victim_dir", NONE, id="v-at-threshold"),
        pytest.param(dict(v=(0.0501, 0, 0, 0)), 0, "victim_dir", N, id="v-above"),
        pytest.param(dict(v=(0.1, 0.2, 0.2, 0)), 0, "victim_dir", S, id="v-tie-S-W"),
        pytest.param(dict(v=(0.3,) * 4), 0, "victim_dir", N, id="v-all-equal"),
        pytest.param(dict(v=(0, 0, 0, 0.06)), 0, "victim_dir", E, id="v-E"),
        pytest.param(dict(c=(1, 0.5, 0.5, 1)), 0, "coverage_dir", S, id="c-tie-S-W"),
        pytest.param(dict(c=(1, 1, 1, 0.2)), 0, "coverage_dir", E, id="c-E"),
        pytest.param(dict(c=(100, 100, 0.4, 0.4)), 0, "coverage_dir", W, id="c-W"),
        pytest.param(dict(c=(0.0,) * 4), 0, "coverage_dir", N, id="c-all-zero"),
    ]
    + [
        pytest.param({}, k, "density", b, id=f"neigh={k}")
        for k, b in [(0, 0), (1, 1), (2, 1), (3, 2), (9, 2)]
    ]  # fmt: skip
)


@pytest.mark.parametrize(("kwargs", "n_neigh", "factor", "expected"), DISCRETE_CASES)
def test_discretiser_factor(index_of, kwargs, n_neigh, factor, expected) -> None:
    index = index_of(EnvConfig(), "hybrid", vec(**kwargs), n_neigh)
    assert decode(index) == {**BASE, factor: expected}


MAX_VECTOR = vec(tau_c=100, tau_v=100, tau_r=1, b=1.0, c=(1, 1, 1, 0), w=(1, 1, 1, 1))


@pytest.mark.parametrize(
    ("features", "count"),
    [("hybrid", 276_480), ("rl_only", 4_608), ("no_gradient", 13_824), ("no_density", 92_160)],
)
def test_state_counts_and_largest_index(index_of, features: str, count: int) -> None:
    cfg = EnvConfig()
    assert n_states(cfg, features) == count
    assert ReferenceEngine(cfg, features).n_states == count
    # every factor at its largest value (victim NONE = 4, coverage E = 3, density 2)
    assert index_of(cfg, features, MAX_VECTOR, 5) == count - 1


@pytest.mark.parametrize(
    ("features", "expected"),
    [
        ("hybrid", 141120),
        ("rl_only", ((3 * 6 + 0) * 2 * 4 + 3) * 16),  # tau_c, tau_v, risk, battery, obstacles
        ("no_gradient", ((3 * 6 * 2 * 4 + 3) * 16) * 3),  # ... then density
        ("no_density", ((3 * 6 * 2 * 4 + 3) * 16 * 5 + N) * 4 + N),  # hybrid without density
    ],
)
def test_state_index_per_feature_set(engine_cls, features: str, expected: int) -> None:
    world, cfg = center_scene(victims=[(2, 4)])
    eng = started(engine_cls, world, cfg, features=features)
    assert int(eng.state_index[0]) == expected
    cols = list(FEATURE_SETS[features][0])
    assert eng.obs.shape == (1, len(cols))
    np.testing.assert_array_equal(eng.obs, eng.features[:, cols].astype(np.float32))


@pytest.mark.parametrize("features", sorted(FEATURE_SETS))
def test_state_index_in_range_over_an_episode(engine_cls, features: str) -> None:
    cfg = EnvConfig(height=12, width=12, n_drones=3, n_victims=4, n_obstacles=10, n_hazards=4,
                    max_steps=60)  # fmt: skip
    world = generate_world(cfg, np.random.default_rng(1))
    eng = started(engine_cls, world, cfg, features=features)
    rng = np.random.default_rng(2)
    limit = n_states(cfg, features)
    for _ in range(cfg.max_steps):
        eng.step(rng.integers(0, 5, size=cfg.n_drones))
        assert ((eng.state_index >= 0) & (eng.state_index < limit)).all()


# ====================================================================== rewards
@pytest.mark.parametrize("action", [N, S, W, E])
def test_move_into_new_cells(engine_cls, action: int) -> None:
    world, cfg = center_scene()
    eng = started(engine_cls, world, cfg)
    eng.step([action])
    dr, dc = STEPS[action]
    np.testing.assert_array_equal(eng.pos, [[4 + dr, 4 + dc]])
    np.testing.assert_array_equal(eng.new_cells, [5])  # one new row / column of 5 cells
    assert_terms(eng, [terms(cells=5 / 5, energy=MOVE)])  # reward 0.9
    assert eng.metrics()["coverage_pct"] == pytest.approx(30 / 81 * 100)


def test_hover_costs_half_energy(engine_cls) -> None:
    world, cfg = center_scene()
    eng = started(engine_cls, world, cfg)
    eng.step([HOVER])
    np.testing.assert_array_equal(eng.pos, [[4, 4]])
    np.testing.assert_array_equal(eng.collided, [False])
    assert_terms(eng, [terms(energy=HOVER_COST)])


def test_victim_detection_reward(engine_cls) -> None:
    world, cfg = center_scene(victims=[(4, 7), (2, 7)])  # both at Chebyshev 3
    eng = started(engine_cls, world, cfg)
    np.testing.assert_array_equal(eng.detected, [False, False])
    assert eng.metrics()["first_victim_step"] == cfg.max_steps
    assert eng.metrics()["first_victim_found"] is False
    eng.step([E])  # at (4, 5) both are within Chebyshev 2
    np.testing.assert_array_equal(eng.detected, [True, True])
    np.testing.assert_array_equal(eng.new_victims, [2])
    assert_terms(eng, [terms(victim=10.0, cells=1.0, energy=MOVE)])
    assert eng.fields[0, VICTIM, 4, 7] == 1.5  # fresh deposit on a zero field
    assert eng.fields[0, VICTIM, 2, 7] == 1.5
    m = eng.metrics()
    assert (m["first_victim_step"], m["first_victim_found"], m["victims_pct"]) == (1, True, 100.0)
    eng.step([W])  # already detected: no second reward
    assert_terms(eng, [terms(energy=MOVE)])


@pytest.mark.parametrize(
    ("offset", "seen"),
    [((2, 2), True), ((-2, -2), True), ((-2, 0), True), ((0, 2), True), ((2, -1), True),
     ((3, 0), False), ((0, -3), False), ((3, 3), False), ((-3, 2), False),
     ((2, 3), False)],
)  # fmt: skip
def test_detection_window_edge(engine_cls, offset, seen: bool) -> None:
    world, cfg = center_scene(victims=[(4 + offset[0], 4 + offset[1])])
    eng = started(engine_cls, world, cfg)
    np.testing.assert_array_equal(eng.detected, [seen])
    np.testing.assert_array_equal(eng.new_victims, [int(seen)])
    m = eng.metrics()
    assert m["first_victim_step"] == (0 if seen else cfg.max_steps)
    assert m["first_victim_found"] is seen
    assert m["victims_pct"] == (100.0 if seen else 0.0)


def test_never_detected_victim_gives_max_steps(engine_cls) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[(4, 4)], victims=[(0, 0)]), max_steps=4)
    eng = started(engine_cls, world, cfg)
    for _ in range(4):
        eng.step([HOVER])
    m = eng.metrics()
    assert (m["first_victim_step"], m["first_victim_found"], m["victims_pct"]) == (4, False, 0.0)
    np.testing.assert_allclose(m["coverage_curve"], [25 / 81 * 100] * 4, rtol=1e-12)


# Two drones: (0, 0) and the offset cell. Euclidean distance decides, not Chebyshev or Manhattan.
NEIGHBOUR_CASES = [
    ((0, 6), True),  # 6.0
    ((6, 0), True),
    ((4, 4), True),  # 5.66
    ((3, 5), True),  # 5.83, Manhattan 8
    ((0, 7), False),  # 7.0
    ((4, 5), False),  # 6.40, Chebyshev 5
    ((5, 4), False),
    ((6, 6), False),  # 8.49
]


@pytest.mark.parametrize(("other", "within"), NEIGHBOUR_CASES)
def test_neighbour_bonus_and_density(engine_cls, other, within: bool) -> None:
    world, cfg = scene(empty_rows(8, 8, drones=[(0, 0), other]))
    eng = started(engine_cls, world, cfg)
    np.testing.assert_array_equal(eng.links, [[False, within], [within, False]])
    np.testing.assert_array_equal(eng.features[:, 13], [float(within)] * 2)  # 1 / (N - 1)
    np.testing.assert_array_equal(eng.features[:, 3], [float(within)] * 2)  # comm: 1 / (N - 1)
    eng.step([HOVER, HOVER])
    bonus = 0.3 if within else 0.0
    assert_terms(eng, [terms(neigh=bonus, energy=HOVER_COST)] * 2)
    assert [decode(int(s))["density"] for s in eng.state_index] == [int(within)] * 2


@pytest.mark.parametrize(
    ("drone", "obstacles", "action"),
    [((4, 4), [(3, 4)], N), ((4, 4), [(4, 5)], E), ((0, 4), [], N), ((8, 4), [], S),
     ((4, 0), [], W), ((4, 8), [], E)],
)  # fmt: skip
def test_blocked_move_is_a_collision(engine_cls, drone, obstacles, action) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[drone], obstacles=obstacles))
    eng = started(engine_cls, world, cfg)
    eng.step([action])
    np.testing.assert_array_equal(eng.pos, [drone])  # stays in place
    np.testing.assert_array_equal(eng.collided, [True])
    np.testing.assert_array_equal(eng.new_cells, [0])
    assert_terms(eng, [terms(energy=MOVE, coll=-2.0)])  # -2.1
    assert eng.metrics()["collisions"] == 1


@pytest.mark.parametrize(
    ("drones", "actions", "final", "collided", "energies"),
    [
        # both move onto (4, 4)
        ([(4, 3), (4, 5)], [E, W], [(4, 4), (4, 4)], True, [MOVE, MOVE]),
        # one hovers, the other joins it: both collide
        ([(4, 4), (4, 5)], [HOVER, W], [(4, 4), (4, 4)], True, [HOVER_COST, MOVE]),
        # swapping cells is not sharing one
        ([(4, 4), (4, 5)], [E, W], [(4, 5), (4, 4)], False, [MOVE, MOVE]),
    ],
)
def test_shared_cell_collision(engine_cls, drones, actions, final, collided, energies) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=drones))
    eng = started(engine_cls, world, cfg)
    eng.step(actions)
    np.testing.assert_array_equal(eng.pos, final)
    np.testing.assert_array_equal(eng.collided, [collided, collided])
    np.testing.assert_array_equal(eng.new_cells, [0, 0])  # the other drone saw those cells
    coll = -2.0 if collided else 0.0
    assert_terms(eng, [terms(neigh=0.3, energy=e, coll=coll) for e in energies])
    assert eng.metrics()["collisions"] == (2 if collided else 0)


def test_hazard_entry_only_when_moving_onto_it(engine_cls) -> None:
    world, cfg = center_scene(hazards=[(4, 5), (4, 6)], obstacles=[(4, 7)])
    eng = started(engine_cls, world, cfg)
    sequence = [
        # action, position after, entered, collided, expected terms
        # the new column 7 holds the obstacle: 4 new cells
        (E, (4, 5), True, False, terms(cells=4 / 5, energy=MOVE, haz=-1.5)),  # -0.8
        (HOVER, (4, 5), False, False, terms(energy=HOVER_COST)),  # hovering on it: no entry
        (E, (4, 6), True, False, terms(cells=1.0, energy=MOVE, haz=-1.5)),  # hazard to hazard
        (E, (4, 6), False, True, terms(energy=MOVE, coll=-2.0)),  # blocked, stays on hazard
        (W, (4, 5), True, False, terms(energy=MOVE, haz=-1.5)),
        (W, (4, 4), False, False, terms(energy=MOVE)),  # back onto a free cell
    ]
    for action, pos, entered, collided, row in sequence:
        eng.step([action])
        np.testing.assert_array_equal(eng.pos, [pos])
        np.testing.assert_array_equal(eng.entered_hazard, [entered])
        np.testing.assert_array_equal(eng.collided, [collided])
        assert_terms(eng, [row])
    m = eng.metrics()
    assert (m["hazard_entries"], m["collisions"]) == (3, 1)
    assert m["team_return"] == pytest.approx(-0.8 - 0.05 - 0.6 - 2.1 - 1.6 - 0.1, rel=1e-12)


def test_two_drones_entering_one_hazard(engine_cls) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[(4, 4), (4, 6)], hazards=[(4, 5)]))
    eng = started(engine_cls, world, cfg)
    eng.step([E, W])
    np.testing.assert_array_equal(eng.entered_hazard, [True, True])
    np.testing.assert_array_equal(eng.collided, [True, True])
    assert_terms(eng, [terms(neigh=0.3, energy=MOVE, coll=-2.0, haz=-1.5)] * 2)  # -3.3 each


def test_both_drones_credited_for_the_same_new_cell(engine_cls) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[(4, 2), (4, 6)], victims=[(1, 4)]))
    eng = started(engine_cls, world, cfg)
    np.testing.assert_array_equal(eng.new_cells, [25, 25])
    assert eng.metrics()["coverage_pct"] == pytest.approx(45 / 81 * 100)
    eng.step([N, N])
    # row 1: cols 0..4 and 4..8; (1, 4) is new for both; the victim at (1, 4) too
    np.testing.assert_array_equal(eng.new_cells, [5, 5])
    np.testing.assert_array_equal(eng.new_victims, [1, 1])
    assert_terms(eng, [terms(victim=5.0, cells=1.0, neigh=0.3, energy=MOVE)] * 2)
    assert eng.fields[0, VICTIM, 1, 4] == 3.0  # each detecting drone deposits 1.5
    assert eng.metrics()["coverage_pct"] == pytest.approx(54 / 81 * 100)


@pytest.mark.parametrize(
    ("shape", "start", "new_by_action"),
    [
        # 5 x 9: the window spans every row, so N / S find nothing new, E / W a column of 5
        ((5, 9), (2, 4), {N: 0, S: 0, W: 5, E: 5}),
        ((9, 5), (4, 2), {N: 5, S: 5, W: 0, E: 0}),
    ],
)
def test_non_square_moves(engine_cls, shape, start, new_by_action) -> None:
    h, w = shape
    for action, new in new_by_action.items():
        world, cfg = scene(empty_rows(h, w, drones=[start]))
        eng = started(engine_cls, world, cfg)
        assert eng.fields.shape == (1, 4, h, w)
        assert eng.covered.shape == (h, w)
        assert eng.metrics()["coverage_pct"] == pytest.approx(25 / 45 * 100)
        eng.step([action])
        dr, dc = STEPS[action]
        np.testing.assert_array_equal(eng.pos, [[start[0] + dr, start[1] + dc]])
        np.testing.assert_array_equal(eng.new_cells, [new])
        np.testing.assert_array_equal(
            eng.covered,
            window_mask(shape, *start) | window_mask(shape, start[0] + dr, start[1] + dc),
        )
        assert eng.metrics()["coverage_pct"] == pytest.approx((25 + new) / 45 * 100)


def test_walking_to_the_far_edge_of_a_wide_grid(engine_cls) -> None:
    world, cfg = scene(empty_rows(5, 9, drones=[(2, 4)]))
    eng = started(engine_cls, world, cfg)
    for _ in range(4):
        eng.step([E])
    np.testing.assert_array_equal(eng.pos, [[2, 8]])
    np.testing.assert_array_equal(eng.collided, [False])
    eng.step([E])
    np.testing.assert_array_equal(eng.pos, [[2, 8]])
    np.testing.assert_array_equal(eng.collided, [True])
    for _ in range(2):
        eng.step([N])
    np.testing.assert_array_equal(eng.pos, [[0, 8]])
    eng.step([N])
    np.testing.assert_array_equal(eng.collided, [True])


# ====================================================================== communication
LINE = empty_rows(3, 13, drones=[(0, 0), (0, 6), (0, 12)])  # 0-1 and 1-2 at 6.0, 0-2 at 12.0
LINE_LINKS = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=bool)


def own_map(drone: tuple[int, int], comm: float) -> np.ndarray:
    """``(4, 3, 13)`` the reset deposits of one drone of the ``LINE`` scene."""
    out = np.zeros((4, 3, 13))
    out[COVERAGE] = 0.8 * window_mask((3, 13), *drone)
    out[COMM][drone] = comm
    return out


def test_comm_deposit_is_links_over_n_minus_1(engine_cls) -> None:
    world, cfg = scene(LINE)
    eng = started(engine_cls, world, cfg)
    np.testing.assert_array_equal(eng.links, LINE_LINKS)
    comm = np.zeros((3, 13))
    comm[0, 0], comm[0, 6], comm[0, 12] = 0.5, 1.0, 0.5
    np.testing.assert_array_equal(eng.fields[0, COMM], comm)
    np.testing.assert_array_equal(eng.features[:, 3], [0.5, 1.0, 0.5])  # tau_m
    np.testing.assert_array_equal(eng.features[:, 13], [0.5, 1.0, 0.5])  # rho_neigh
    assert [decode(int(s))["density"] for s in eng.state_index] == [1, 1, 1]


def test_local_mode_merges_one_hop(engine_cls) -> None:
    world, cfg = scene(LINE)
    eng = started(engine_cls, world, cfg, comm="local", dropout=0.0)
    np.testing.assert_array_equal(eng.links, LINE_LINKS)
    own = [own_map(d, c) for d, c in zip([(0, 0), (0, 6), (0, 12)], [0.5, 1.0, 0.5], strict=True)]
    assert eng.fields.shape == (3, 4, 3, 13)
    np.testing.assert_array_equal(eng.fields[0], np.maximum(own[0], own[1]))
    np.testing.assert_array_equal(eng.fields[1], np.maximum(np.maximum(own[0], own[1]), own[2]))
    np.testing.assert_array_equal(eng.fields[2], np.maximum(own[1], own[2]))
    # drone 0 reads its own map: drone 2's window is two hops away and not in it yet
    assert eng.fields[0, COVERAGE, 0, 12] == 0.0
    np.testing.assert_array_equal(eng.features[:, 3], [0.5, 1.0, 0.5])


def test_local_mode_without_links(engine_cls) -> None:
    world, cfg = scene(LINE)
    eng = started(engine_cls, world, cfg, comm="local", dropout=1.0)
    np.testing.assert_array_equal(eng.links, np.zeros((3, 3), dtype=bool))
    for i, drone in enumerate([(0, 0), (0, 6), (0, 12)]):
        np.testing.assert_array_equal(eng.fields[i], own_map(drone, 0.0))
    # density and the neighbour bonus use physical positions and ignore dropout
    np.testing.assert_array_equal(eng.features[:, 13], [0.5, 1.0, 0.5])
    eng.step([HOVER] * 3)
    assert_terms(eng, [terms(neigh=0.3, energy=HOVER_COST)] * 3)
    np.testing.assert_array_equal(eng.links, np.zeros((3, 3), dtype=bool))


def test_dropout_one_never_links(engine_cls) -> None:
    cfg = EnvConfig(height=12, width=12, n_drones=6, n_victims=4, n_obstacles=10, n_hazards=4,
                    max_steps=40)  # fmt: skip
    world = generate_world(cfg, np.random.default_rng(4))
    eng = started(engine_cls, world, cfg, comm="local", dropout=1.0)
    rng = np.random.default_rng(5)
    for _ in range(cfg.max_steps):
        eng.step(rng.integers(0, 5, size=cfg.n_drones))
        assert not eng.links.any()
        np.testing.assert_array_equal(eng.fields[:, COMM], 0.0)
        np.testing.assert_array_equal(eng.features[:, 3], 0.0)


def test_local_links_follow_the_comm_stream(engine_cls) -> None:
    # one U[0, 1) draw per pair (0,1), (0,2), (1,2) at reset and every step; up iff u < 0.5
    world, cfg = scene(LINE)
    comm_rng = np.random.default_rng(21)
    eng = engine_cls(cfg, comm="local", dropout=0.5)
    eng.reset(world, comm_rng)
    mirror = np.random.default_rng(21)
    seen = set()
    for t in range(12):
        if t:
            eng.step([HOVER] * 3)
        u = mirror.random(3)
        up01, up12 = bool(u[0] < 0.5), bool(u[2] < 0.5)  # drones 0 and 2 are 12 apart
        expected = np.array([[0, up01, 0], [up01, 0, up12], [0, up12, 0]], dtype=bool)
        np.testing.assert_array_equal(eng.links, expected, err_msg=f"step {t}")
        seen.add((up01, up12))
    assert len(seen) >= 3  # the scene exercised links both up and down
    assert comm_rng.random() == mirror.random()  # exactly 3 draws per step, no more


def test_global_comm_draws_nothing(engine_cls) -> None:
    world, cfg = scene(LINE)
    comm_rng = np.random.default_rng(22)
    eng = engine_cls(cfg)
    eng.reset(world, comm_rng)
    for _ in range(5):
        eng.step([E, W, HOVER])
    assert comm_rng.random() == np.random.default_rng(22).random()


def test_steps_to_90_coverage(engine_cls) -> None:
    # 5 x 9: 25 cells at reset; W, W add columns 1 and 0; E x 4 reaches columns 7 and 8
    world, cfg = scene(empty_rows(5, 9, drones=[(2, 4)]), max_steps=10)
    eng = started(engine_cls, world, cfg)
    assert eng.metrics()["steps_to_90_coverage"] == cfg.max_steps
    counts = [30, 35, 35, 35, 40, 45]  # 40 / 45 = 88.9 % is not yet 90 %
    for action, count in zip([W, W, E, E, E, E], counts, strict=True):
        eng.step([action])
        assert eng.covered.sum() == count
    m = eng.metrics()
    assert m["steps_to_90_coverage"] == 6
    np.testing.assert_allclose(m["coverage_curve"], np.array(counts) / 45 * 100, rtol=1e-12)


def test_full_coverage_at_reset_gives_steps_to_90_zero(engine_cls) -> None:
    world, cfg = scene(empty_rows(5, 5, drones=[(2, 2)], victims=[(0, 0)]))
    m = started(engine_cls, world, cfg).metrics()
    assert (m["coverage_pct"], m["steps_to_90_coverage"], m["first_victim_step"]) == (100.0, 0, 0)
    assert len(m["coverage_curve"]) == 0


def test_discretise_takes_a_strided_feature_vector() -> None:
    """A column of a feature matrix (not contiguous) gives the same state as its copy."""
    cfg = EnvConfig()
    rows = np.stack([vec(tau_c=0.3, tau_v=2.0, v=(0.1, 0.9, 0.2, 0.0), w=(1, 0, 0, 1)),
                     vec(tau_c=5.0, b=0.2, c=(0.5, 0.1, 0.4, 0.3))])  # fmt: skip
    for k in range(2):
        col = np.ascontiguousarray(rows.T)[:, k]  # (18,) with stride 2
        assert not col.flags.c_contiguous
        assert compiled_index(cfg, "hybrid", col, 2) == compiled_index(cfg, "hybrid",
                                                                         col.copy(), 2)  # fmt: skip
