"""The compiled Engine equals the plain-Python ReferenceEngine step by step (SPEC §2–§7, §11).

Every part of the state must be identical, bit for bit: the discrete state (positions,
coverage, detections, state indices, links) and the floating-point state (fields, features,
rewards), which the compiled kernels compute in the reference's order of operations.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from stigmarl.config import EnvConfig, preset
from stigmarl.rollout import run_episode
from stigmarl.sim.engine import Engine
from stigmarl.sim.maps import generate_world
from stigmarl.sim.params import FEATURE_SETS
from stigmarl.sim.reference import ReferenceEngine
from tests.helpers import empty_rows, scene

SAME = (
    "pos",
    "covered",
    "detected",
    "state_index",
    "links",
    "collided",
    "entered_hazard",
    "new_cells",
    "new_victims",
    "obs",
    "fields",
    "feature_values",
    "rewards",
    "reward_terms",
)


def assert_same_state(fast: Engine, ref: ReferenceEngine, t: int) -> None:
    for name in SAME:
        np.testing.assert_array_equal(
            getattr(fast, name), getattr(ref, name), err_msg=f"{name} at step {t}"
        )


def assert_same_metrics(fast: dict, ref: dict) -> None:
    assert fast.keys() == ref.keys()
    np.testing.assert_array_equal(fast["coverage_curve"], ref["coverage_curve"])
    assert fast["team_return"] == ref["team_return"]
    for key in fast.keys() - {"coverage_curve", "team_return"}:
        assert fast[key] == ref[key], key
        assert type(fast[key]) is type(ref[key]), key


def compare(
    cfg: EnvConfig, seed: int, features: str = "hybrid", comm: str = "global", dropout: float = 0.0
) -> None:
    """One episode of random actions through both engines, compared after every step."""
    map_seed, comm_seed, action_seed = np.random.SeedSequence(seed).spawn(3)
    world = generate_world(cfg, np.random.default_rng(map_seed))
    fast = Engine(cfg, features=features, comm=comm, dropout=dropout)
    ref = ReferenceEngine(cfg, features=features, comm=comm, dropout=dropout)
    fast.reset(world, np.random.default_rng(comm_seed))
    ref.reset(world, np.random.default_rng(comm_seed))
    assert_same_state(fast, ref, 0)
    assert_same_metrics(fast.metrics(), ref.metrics())
    actions = np.random.default_rng(action_seed).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    for t in range(cfg.max_steps):
        fast.step(actions[t])
        ref.step(actions[t])
        assert_same_state(fast, ref, t + 1)
    assert_same_metrics(fast.metrics(), ref.metrics())
    assert len(fast.metrics()["coverage_curve"]) == cfg.max_steps


PAPER = EnvConfig()
WIDE = EnvConfig(height=30, width=45, n_obstacles=90, n_hazards=30, n_victims=12, n_drones=8)
SMOKE = preset("smoke")


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paper_global(seed: int) -> None:
    compare(PAPER, seed)


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "dropout"), [(0, 0.3), (1, 0.3), (2, 0.0)])
def test_paper_local(seed: int, dropout: float) -> None:
    compare(PAPER, seed, comm="local", dropout=dropout)


@pytest.mark.slow
@pytest.mark.parametrize(("comm", "dropout"), [("global", 0.0), ("local", 0.5)])
def test_non_square(comm: str, dropout: float) -> None:
    compare(WIDE, 3, comm=comm, dropout=dropout)


@pytest.mark.parametrize("comm", ["global", "local"])
@pytest.mark.parametrize("features", sorted(FEATURE_SETS))
def test_smoke_every_feature_set(features: str, comm: str) -> None:
    compare(SMOKE, 4, features=features, comm=comm, dropout=0.25 if comm == "local" else 0.0)


@st.composite
def odd_configs(draw: st.DrawFn) -> EnvConfig:
    """Small worlds (down to one row or column) with non-default sensing, cones and radii."""
    h = draw(st.integers(1, 10))
    w = draw(st.integers(1, 10))
    n_drones = draw(st.integers(1, min(4, h * w)))
    # a start square must hold the drones and fit the grid; fall back to a map-sized zone
    side = next((s for s in (1, 3, 5, 7, 9) if s * s >= n_drones and s <= min(h, w)), None)
    if side is None:
        n_drones, side = 1, 1
    available = h * w - side * side
    n_obj = draw(st.integers(0, available))
    n_obs = draw(st.integers(0, n_obj))
    n_haz = draw(st.integers(0, n_obj - n_obs))
    return EnvConfig(
        height=h,
        width=w,
        n_drones=n_drones,
        n_obstacles=n_obs,
        n_hazards=n_haz,
        n_victims=n_obj - n_obs - n_haz,
        exclusion_size=side,
        start_size=side,
        max_steps=draw(st.integers(1, 25)),
        sensing_radius=draw(st.integers(0, 3)),
        cone_depth=draw(st.integers(1, 4)),
        comm_radius=draw(st.sampled_from([0.0, 1.0, 1.5, 3.0, 6.0])),
        tau_max=draw(st.sampled_from([0.5, 2.0, 100.0])),
        battery_bins=draw(st.integers(1, 5)),
    )


@given(
    cfg=odd_configs(),
    seed=st.integers(0, 2**31),
    features=st.sampled_from(sorted(FEATURE_SETS)),
    mode=st.sampled_from([("global", 0.0), ("local", 0.0), ("local", 0.5), ("local", 1.0)]),
)
def test_random_small_configs(cfg: EnvConfig, seed: int, features: str, mode) -> None:
    compare(cfg, seed, features=features, comm=mode[0], dropout=mode[1])


# ---------------------------------------------------------------------- run_episode
@pytest.mark.parametrize(
    ("cfg", "comm", "dropout"),
    [(PAPER, "global", 0.0), (PAPER, "local", 0.3), (WIDE, "global", 0.0)],
)
def test_run_episode_matches_stepping_the_engine(cfg: EnvConfig, comm: str, dropout: float):
    world = generate_world(cfg, np.random.default_rng(11))
    res = run_episode(
        cfg,
        world,
        "random",
        policy_rng=np.random.default_rng(12),
        comm_rng=np.random.default_rng(13),
        comm=comm,
        dropout=dropout,
        trace=True,
    )
    t_max, n = cfg.max_steps, cfg.n_drones
    assert res.positions.shape == (t_max + 1, n, 2)
    assert res.actions.shape == (t_max, n)
    assert res.coverage_curve.shape == (t_max,)
    assert ((res.actions >= 0) & (res.actions <= 4)).all()
    np.testing.assert_array_equal(res.positions[0], world.starts)
    for engine_cls in (Engine, ReferenceEngine) if comm == "global" else (Engine,):
        eng = engine_cls(cfg, comm=comm, dropout=dropout)
        eng.reset(world, np.random.default_rng(13))
        for t in range(t_max):
            eng.step(res.actions[t])
            np.testing.assert_array_equal(eng.pos, res.positions[t + 1], err_msg=f"step {t + 1}")
        assert_same_metrics(eng.metrics(), {**res.metrics, "coverage_curve": res.coverage_curve})


def test_random_policy_is_uniform() -> None:
    world = generate_world(PAPER, np.random.default_rng(0))
    res = run_episode(PAPER, world, policy_rng=np.random.default_rng(1), trace=True)
    counts = np.bincount(res.actions.ravel(), minlength=5)
    assert counts.sum() == 5000
    assert (counts > 850).all() and (counts < 1150).all()  # expected 1000 each, sd ~ 28


# ---------------------------------------------------------------------- exact ties
SYMMETRIC_SCENES = [
    # (rows, hover steps): every drone's surroundings are mirror-symmetric, so in exact
    # arithmetic its four coverage cones tie and Table 3 takes the first direction
    pytest.param(empty_rows(9, 9, drones=[(4, 4)]), 60, id="one-drone-9x9"),
    pytest.param(empty_rows(11, 11, drones=[(4, 4), (4, 6), (6, 4), (6, 6)]), 5, id="four-drones"),
]


@pytest.mark.parametrize(("rows", "steps"), SYMMETRIC_SCENES)
def test_symmetric_scene_state_index(rows, steps: int) -> None:
    world, cfg = scene(rows, max_steps=steps)
    fast, ref = Engine(cfg), ReferenceEngine(cfg)
    fast.reset(world, np.random.default_rng(0))
    ref.reset(world, np.random.default_rng(0))
    for t in range(steps):
        fast.step([4] * cfg.n_drones)
        ref.step([4] * cfg.n_drones)
        # ties are decided by the last bit, so the engines must round identically
        np.testing.assert_array_equal(fast.fields, ref.fields)
        np.testing.assert_array_equal(fast.feature_values, ref.feature_values)
        np.testing.assert_array_equal(fast.state_index, ref.state_index, err_msg=f"step {t + 1}")
