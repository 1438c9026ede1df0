"""Property tests (hypothesis, profile ``ci``): fields, monotone progress and metric ranges."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from stigmarl.config import EnvConfig
from stigmarl.sim.engine import Engine
from stigmarl.sim.fields import diffuse
from stigmarl.sim.maps import OBSTACLE, generate_world
from stigmarl.sim.params import n_states
from stigmarl.sim.reference import field_update


@st.composite
def episodes(draw: st.DrawFn) -> dict:
    """A random small world config, a comm mode and seeds for one short episode."""
    exclusion = draw(st.sampled_from([1, 3, 5]))
    start = draw(st.sampled_from([s for s in (1, 3, 5) if s <= exclusion]))
    h = draw(st.integers(max(exclusion, 1), 12))
    w = draw(st.integers(max(exclusion, 1), 12))
    available = h * w - exclusion**2
    n_obj = draw(st.integers(0, min(available, 40)))
    n_obs = draw(st.integers(0, n_obj))
    n_haz = draw(st.integers(0, n_obj - n_obs))
    cfg = EnvConfig(
        height=h,
        width=w,
        n_drones=draw(st.integers(1, min(start * start, 6))),
        n_obstacles=n_obs,
        n_hazards=n_haz,
        n_victims=n_obj - n_obs - n_haz,
        exclusion_size=exclusion,
        start_size=start,
        max_steps=draw(st.integers(1, 40)),
    )
    comm = draw(st.sampled_from(["global", "local"]))
    dropout = draw(st.sampled_from([0.0, 0.5, 1.0])) if comm == "local" else 0.0
    return dict(cfg=cfg, comm=comm, dropout=dropout, seed=draw(st.integers(0, 2**31)))


def run(case: dict, on_step) -> Engine:
    """Reset an Engine on the case's world and step it with random actions, calling
    ``on_step(engine, previous_covered, previous_detected)`` after reset and every step."""
    cfg = case["cfg"]
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(case["seed"]).spawn(3)]
    world = generate_world(cfg, rngs[0])
    eng = Engine(cfg, comm=case["comm"], dropout=case["dropout"])
    eng.reset(world, rngs[1])
    on_step(eng, np.zeros_like(eng.covered), np.zeros_like(eng.detected))
    for _ in range(cfg.max_steps):
        covered, detected = eng.covered.copy(), eng.detected.copy()
        eng.step(rngs[2].integers(0, 5, size=cfg.n_drones))
        on_step(eng, covered, detected)
    return eng


@given(case=episodes())
def test_fields_stay_finite_and_non_negative(case: dict) -> None:
    tau_max = case["cfg"].tau_max

    def check(eng, _covered, _detected):
        assert np.isfinite(eng.fields).all()
        assert (eng.fields >= 0.0).all()
        f = eng.feature_values
        assert np.isfinite(f).all()
        assert ((f[:, :4] >= 0) & (f[:, :4] <= tau_max)).all()
        assert ((f[:, 5:13] >= 0) & (f[:, 5:13] <= tau_max)).all()
        assert ((f[:, 4] >= 0) & (f[:, 4] <= 1)).all()
        assert ((f[:, 13] >= 0) & (f[:, 13] <= 1)).all()
        assert np.isin(f[:, 14:18], [0.0, 1.0]).all()

    run(case, check)


@given(case=episodes())
def test_coverage_and_detections_never_decrease(case: dict) -> None:
    kinds = None

    def check(eng, covered, detected):
        nonlocal kinds
        kinds = eng.world.kinds
        assert (eng.covered | covered == eng.covered).all(), "a covered cell was uncovered"
        assert (eng.detected | detected == eng.detected).all(), "a detection was lost"
        assert not eng.covered[kinds == OBSTACLE].any()
        assert eng.new_cells.sum() >= eng.covered.sum() - covered.sum()
        assert eng.new_victims.sum() >= eng.detected.sum() - detected.sum()

    eng = run(case, check)
    curve = eng.metrics()["coverage_curve"]
    assert (np.diff(curve) >= 0).all()


@given(case=episodes())
def test_metrics_are_in_range(case: dict) -> None:
    cfg = case["cfg"]
    limit = n_states(cfg, "hybrid")

    def check(eng, _covered, _detected):
        assert ((eng.state_index >= 0) & (eng.state_index < limit)).all()

    eng = run(case, check)
    m = eng.metrics()
    n, t = cfg.n_drones, cfg.max_steps
    n_free = int((eng.world.kinds != OBSTACLE).sum())
    assert 0.0 < m["coverage_pct"] <= 100.0
    assert m["coverage_pct"] == eng.covered.sum() / n_free * 100.0
    assert 0.0 <= m["victims_pct"] <= 100.0
    assert 0 <= m["first_victim_step"] <= t
    assert m["first_victim_found"] == (m["victims_pct"] > 0)
    assert 0 <= m["steps_to_90_coverage"] <= t
    assert 0 <= m["collisions"] <= n * t
    assert 0 <= m["hazard_entries"] <= n * t
    best = 5.0 * cfg.n_victims + 25 / 5 + 0.3  # per drone per step
    worst = -(0.1 + 2.0 + 1.5)
    assert worst * n * t - 1e-9 <= m["team_return"] <= best * n * t + 1e-9
    curve = m["coverage_curve"]
    assert curve.shape == (t,)
    assert ((curve > 0) & (curve <= 100)).all()
    assert curve[-1] == m["coverage_pct"]


# ---------------------------------------------------------------------- the field update alone
def field_arrays(max_side: int = 8):
    shapes = st.tuples(
        st.integers(1, 2), st.just(4), st.integers(1, max_side), st.integers(1, max_side)
    )
    # no subnormals: their rounding is not relative, and pheromone never gets that small
    values = st.one_of(st.just(0.0), st.floats(1e-100, 1e3))
    return hnp.arrays(np.float64, shapes, elements=values)


@given(src=field_arrays(), diff=st.lists(st.floats(0.0, 0.249), min_size=4, max_size=4))
def test_diffusion_conserves_each_layer(src: np.ndarray, diff: list[float]) -> None:
    dst = np.full_like(src, np.nan)
    diffuse(src, dst, np.ones(4), np.array(diff))
    assert (dst >= 0.0).all()
    before = src.sum(axis=(2, 3))
    after = dst.sum(axis=(2, 3))
    np.testing.assert_allclose(after, before, rtol=1e-9, atol=1e-9 * max(1.0, before.max()))


@given(
    src=field_arrays(),
    keep=st.lists(st.floats(0.5, 1.0), min_size=4, max_size=4),
    diff=st.lists(st.floats(0.0, 0.124), min_size=4, max_size=4),
)
def test_evaporation_scales_each_layer_total(src, keep, diff) -> None:
    dst = np.empty_like(src)
    diffuse(src, dst, np.array(keep), np.array(diff))
    assert (dst >= 0.0).all()
    expected = src.sum(axis=(2, 3)) * np.array(keep)
    np.testing.assert_allclose(
        dst.sum(axis=(2, 3)), expected, rtol=1e-9, atol=1e-9 * max(1.0, expected.max())
    )


@given(
    src=field_arrays(),
    rho=st.lists(st.floats(0.0, 0.5), min_size=4, max_size=4),
    diff=st.lists(st.floats(0.0, 0.124), min_size=4, max_size=4),
)
def test_diffuse_matches_the_reference_update(src, rho, diff) -> None:
    dst = np.empty_like(src)
    diffuse(src, dst, np.array([1.0 - r for r in rho]), np.array(diff))
    for m in range(src.shape[0]):
        for k in range(4):
            expected = field_update(src[m, k], np.zeros_like(src[m, k]), rho[k], diff[k])
            np.testing.assert_allclose(dst[m, k], expected, rtol=1e-12, atol=1e-300)
