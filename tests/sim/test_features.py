"""The 18 features of Eq. (2) and the Table 3 state index (SPEC §5) on hand-built scenes
and hand-made feature vectors, with exact expected values.

Every expected number is worked out by hand from SPEC with the paper's parameters
(listed in :mod:`tests.helpers`); the scenes run through both engines (``engine_cls``).
"""

from __future__ import annotations

import numpy as np
import pytest

from stigmarl.config import EnvConfig
from stigmarl.sim.features import discretise
from stigmarl.sim.maps import generate_world
from stigmarl.sim.params import FEATURE_SETS, feature_columns, n_states, pack
from stigmarl.sim.reference import ReferenceEngine
from tests.helpers import (
    CONE,
    COVERAGE,
    HOVER,
    NONE,
    STEPS,
    E,
    N,
    S,
    W,
    center_scene,
    decode,
    empty_rows,
    scene,
    started,
)


# ====================================================================== cones and directions
def test_features_of_a_centred_drone(engine_cls) -> None:
    world, cfg = center_scene(victims=[(2, 4)])
    eng = started(engine_cls, world, cfg)
    f = eng.feature_values[0]
    assert f.dtype == np.float64
    expected = [
        0.8,
        0.0,
        0.0,
        0.0,
        1.0,  # tau_c, tau_v, tau_r, tau_m, b_norm
        1.5 / 9,
        0.0,
        0.0,
        0.0,  # victim cones: the victim is in the N cone's ring 2
        CONE,
        CONE,
        CONE,
        CONE,  # coverage cones: rings 1-2 inside the window
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    ]
    np.testing.assert_allclose(f, expected, rtol=1e-12, atol=0)
    # tau_c 0.8 -> bin 3; battery 1.0 -> 3; victim N; coverage ties -> N; no neighbours
    assert eng.state_index[0] == 141120
    assert decode(141120) == dict(
        tau_c=3, tau_v=0, risk=0, battery=3, obstacles=0, victim_dir=N, coverage_dir=N, density=0
    )
    assert eng.obs.dtype == np.float32 and eng.obs.shape == (1, 18)
    np.testing.assert_array_equal(eng.obs, eng.feature_values.astype(np.float32))


@pytest.mark.parametrize("direction", [N, S, W, E])
def test_victim_direction(engine_cls, direction: int) -> None:
    dr, dc = STEPS[direction]
    world, cfg = center_scene(victims=[(4 + 2 * dr, 4 + 2 * dc)])
    eng = started(engine_cls, world, cfg)
    v = eng.feature_values[0, 5:9]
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
    assert eng.feature_values[0, 5] == pytest.approx(deposit / 9, rel=1e-12)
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
    f = eng.feature_values[0]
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
    np.testing.assert_allclose(eng.feature_values[0, 5:9], [0.0, 1.5 / 9, 0.0, 0.0], rtol=1e-12)
    assert decode(int(eng.state_index[0]))["victim_dir"] == S


@pytest.mark.parametrize("shape", [(5, 9), (9, 5)])
def test_cones_on_a_non_square_grid(engine_cls, shape) -> None:
    h, w = shape
    world, cfg = scene(empty_rows(h, w, drones=[(h // 2, w // 2)]))
    eng = started(engine_cls, world, cfg)
    # in 5 x 9 the window spans all rows: N / S cones lose ring 3 (4 cells, all 0.8)
    short, full = 0.8, CONE
    expected = [short, short, full, full] if h == 5 else [full, full, short, short]
    np.testing.assert_allclose(eng.feature_values[0, 9:13], expected, rtol=1e-12)
    assert decode(int(eng.state_index[0]))["coverage_dir"] == (W if h == 5 else N)


@pytest.mark.parametrize(
    ("obstacles", "bits"),
    [
        ([(3, 4)], 1),
        ([(5, 4)], 2),
        ([(4, 3)], 4),
        ([(4, 5)], 8),
        ([(3, 4), (5, 4), (4, 3), (4, 5)], 15),
        ([(3, 3), (5, 5)], 0),
    ],
)
def test_obstacle_bits(engine_cls, obstacles, bits) -> None:
    world, cfg = center_scene(obstacles=obstacles)
    eng = started(engine_cls, world, cfg)
    np.testing.assert_array_equal(eng.feature_values[0, 14:18], [(bits >> d) & 1 for d in range(4)])
    assert decode(int(eng.state_index[0]))["obstacles"] == bits


def test_features_are_clipped_to_tau_max(engine_cls) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[(4, 4)]), tau_max=0.5)
    eng = started(engine_cls, world, cfg)
    assert eng.fields[0, COVERAGE, 4, 4] == 0.8
    assert eng.feature_values[0, 0] == 0.5
    np.testing.assert_allclose(eng.feature_values[0, 9:13], CONE, rtol=1e-12)  # below 0.5
    eng.step([HOVER])
    assert eng.fields[0, COVERAGE, 4, 4] == pytest.approx(1.56, rel=1e-12)
    assert eng.feature_values[0, 0] == 0.5
    # the N cone now averages (1.56 + 3 * 1.496 + 5 * 0.064) / 9 = 0.7076, clipped to 0.5
    np.testing.assert_array_equal(eng.feature_values[0, 9:13], 0.5)


def test_battery_feature(engine_cls) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[(4, 4)]), max_steps=8)
    eng = started(engine_cls, world, cfg)
    bins = [3, 3, 3, 2, 2, 1, 1, 0, 0]  # min(3, floor(4 (8 - t) / 8)) for t = 0..8
    for t in range(9):
        if t:
            eng.step([HOVER])
        assert eng.feature_values[0, 4] == (8 - t) / 8
        assert decode(int(eng.state_index[0]))["battery"] == bins[t]
    with pytest.raises(RuntimeError):
        eng.step([HOVER])


# ====================================================================== discretiser
def vec(tau_c=0.0, tau_v=0.0, tau_r=0.0, b=1.0, v=(0.0,) * 4, c=(1.0,) * 4, w=(0,) * 4):
    """A hand-made 18-feature vector (tau_m and rho_neigh do not enter the state)."""
    return np.array([tau_c, tau_v, tau_r, 0.0, b, *v, *c, 0.0, *w], dtype=np.float64)


def compiled_index(cfg: EnvConfig, features: str, f: np.ndarray, n_neigh: int) -> int:
    # discretise(f, n_neigh, p): p is the named KernelParams the step kernels read
    return int(discretise(f, n_neigh, pack(cfg, features).kernel))


def reference_index(cfg: EnvConfig, features: str, f: np.ndarray, n_neigh: int) -> int:
    return int(ReferenceEngine(cfg, features)._state_index(f.tolist(), n_neigh))


@pytest.fixture(params=[compiled_index, reference_index], ids=["compiled", "reference"])
def index_of(request):
    return request.param


BASE = dict(
    tau_c=0, tau_v=0, risk=0, battery=3, obstacles=0, victim_dir=NONE, coverage_dir=N, density=0
)


BIN_VALUES = [
    (0.0, 0),
    (0.0099, 0),
    (0.01, 1),
    (0.05, 1),
    (0.1, 2),
    (0.4999, 2),
    (0.5, 3),
    (1.4999, 3),
    (1.5, 4),
    (3.9999, 4),
    (4.0, 5),
    (100.0, 5),
]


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
    ]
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
    cols = list(feature_columns(features))  # FEATURE_SETS holds names; these are columns
    assert eng.obs.shape == (1, len(cols))
    np.testing.assert_array_equal(eng.obs, eng.feature_values[:, cols].astype(np.float32))


@pytest.mark.parametrize("features", sorted(FEATURE_SETS))
def test_state_index_in_range_over_an_episode(engine_cls, features: str) -> None:
    cfg = EnvConfig(
        height=12, width=12, n_drones=3, n_victims=4, n_obstacles=10, n_hazards=4, max_steps=60
    )
    world = generate_world(cfg, np.random.default_rng(1))
    eng = started(engine_cls, world, cfg, features=features)
    rng = np.random.default_rng(2)
    limit = n_states(cfg, features)
    for _ in range(cfg.max_steps):
        eng.step(rng.integers(0, 5, size=cfg.n_drones))
        assert ((eng.state_index >= 0) & (eng.state_index < limit)).all()


def test_discretise_takes_a_strided_feature_vector() -> None:
    """A column of a feature matrix (not contiguous) gives the same state as its copy."""
    cfg = EnvConfig()
    rows = np.stack(
        [
            vec(tau_c=0.3, tau_v=2.0, v=(0.1, 0.9, 0.2, 0.0), w=(1, 0, 0, 1)),
            vec(tau_c=5.0, b=0.2, c=(0.5, 0.1, 0.4, 0.3)),
        ]
    )
    for k in range(2):
        col = np.ascontiguousarray(rows.T)[:, k]  # (18,) with stride 2
        assert not col.flags.c_contiguous
        assert compiled_index(cfg, "hybrid", col, 2) == compiled_index(cfg, "hybrid", col.copy(), 2)
