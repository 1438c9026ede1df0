"""Same world, seeds and actions give bit-identical results (SPEC §9)."""

from __future__ import annotations

import numpy as np
import pytest

from stigmarl.config import EnvConfig, preset
from stigmarl.rollout import run_episode
from stigmarl.sim.engine import Engine
from stigmarl.sim.maps import generate_world
from stigmarl.sim.reference import ReferenceEngine

PAPER = EnvConfig()
SMOKE = preset("smoke")


def trajectory(
    cfg: EnvConfig,
    world,
    actions: np.ndarray,
    comm: str = "global",
    dropout: float = 0.0,
    comm_seed: int = 7,
    engine: Engine | None = None,
):
    """Every step's fields, positions, rewards and links, and the final metrics."""
    eng = engine or Engine(cfg, comm=comm, dropout=dropout)
    eng.reset(world, np.random.default_rng(comm_seed))
    record = {
        "fields": [eng.fields.copy()],
        "pos": [eng.pos.copy()],
        "rewards": [],
        "links": [eng.links.copy()],
        "features": [eng.feature_values.copy()],
    }
    for a in actions:
        eng.step(a)
        record["fields"].append(eng.fields.copy())
        record["pos"].append(eng.pos.copy())
        record["rewards"].append(eng.rewards.copy())
        record["links"].append(eng.links.copy())
        record["features"].append(eng.feature_values.copy())
    return {k: np.array(v) for k, v in record.items()}, eng.metrics()


def assert_identical(a: tuple, b: tuple) -> None:
    rec_a, m_a = a
    rec_b, m_b = b
    for key in rec_a:
        assert rec_a[key].tobytes() == rec_b[key].tobytes(), key  # bit-identical
    curve_a, curve_b = m_a.pop("coverage_curve"), m_b.pop("coverage_curve")
    assert curve_a.tobytes() == curve_b.tobytes()
    assert m_a == m_b


def random_actions(cfg: EnvConfig, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))


@pytest.mark.slow
@pytest.mark.parametrize(("comm", "dropout"), [("global", 0.0), ("local", 0.5)])
def test_engine_runs_are_bit_identical(comm: str, dropout: float) -> None:
    world = generate_world(PAPER, np.random.default_rng(1))
    actions = random_actions(PAPER, 2)
    first = trajectory(PAPER, world, actions, comm, dropout)
    second = trajectory(PAPER, world, actions, comm, dropout)
    assert_identical(first, second)


def test_reused_engine_equals_a_fresh_one() -> None:
    # a second reset must not leak fields, coverage or statistics from the first episode
    worlds = [generate_world(SMOKE, np.random.default_rng(s)) for s in (3, 4)]
    eng = Engine(SMOKE, comm="local", dropout=0.25)
    trajectory(SMOKE, worlds[0], random_actions(SMOKE, 5), engine=eng)
    reused = trajectory(SMOKE, worlds[1], random_actions(SMOKE, 6), engine=eng)
    fresh = trajectory(SMOKE, worlds[1], random_actions(SMOKE, 6), comm="local", dropout=0.25)
    assert_identical(reused, fresh)


def test_half_run_engine_reset_equals_a_fresh_one() -> None:
    world = generate_world(SMOKE, np.random.default_rng(8))
    eng = Engine(SMOKE)
    trajectory(SMOKE, world, random_actions(SMOKE, 9)[:17], engine=eng)
    assert_identical(
        trajectory(SMOKE, world, random_actions(SMOKE, 10), engine=eng),
        trajectory(SMOKE, world, random_actions(SMOKE, 10)),
    )


def episode(
    cfg: EnvConfig,
    world,
    policy_seed: int,
    comm_seed: int = 3,
    comm: str = "global",
    dropout: float = 0.0,
):
    return run_episode(
        cfg,
        world,
        "random",
        policy_rng=np.random.default_rng(policy_seed),
        comm_rng=np.random.default_rng(comm_seed),
        comm=comm,
        dropout=dropout,
        trace=True,
    )


@pytest.mark.parametrize(("comm", "dropout"), [("global", 0.0), ("local", 0.5)])
def test_run_episode_is_bit_identical(comm: str, dropout: float) -> None:
    world = generate_world(PAPER, np.random.default_rng(1))
    a = episode(PAPER, world, 5, comm=comm, dropout=dropout)
    b = episode(PAPER, world, 5, comm=comm, dropout=dropout)
    assert a.metrics == b.metrics
    assert a.coverage_curve.tobytes() == b.coverage_curve.tobytes()
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.actions, b.actions)


def test_different_policy_seeds_give_different_trajectories() -> None:
    world = generate_world(PAPER, np.random.default_rng(1))
    a, b = episode(PAPER, world, 5), episode(PAPER, world, 6)
    assert not np.array_equal(a.actions, b.actions)
    assert not np.array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.positions[0], b.positions[0])  # same starts


def test_different_comm_seeds_change_local_links_only() -> None:
    world = generate_world(PAPER, np.random.default_rng(1))
    actions = random_actions(PAPER, 2)
    a = trajectory(PAPER, world, actions, "local", 0.5, comm_seed=1)[0]
    b = trajectory(PAPER, world, actions, "local", 0.5, comm_seed=2)[0]
    assert not np.array_equal(a["links"], b["links"])
    assert not np.array_equal(a["fields"], b["fields"])
    np.testing.assert_array_equal(a["pos"], b["pos"])  # moves do not depend on links
    np.testing.assert_array_equal(a["rewards"], b["rewards"])  # nor do rewards (§6)


def test_global_comm_ignores_the_comm_stream() -> None:
    world = generate_world(PAPER, np.random.default_rng(1))
    actions = random_actions(PAPER, 2)
    assert_identical(
        trajectory(PAPER, world, actions, comm_seed=1),
        trajectory(PAPER, world, actions, comm_seed=2),
    )
    a, b = episode(PAPER, world, 5, comm_seed=1), episode(PAPER, world, 5, comm_seed=2)
    assert a.metrics == b.metrics
    np.testing.assert_array_equal(a.positions, b.positions)


def test_generation_is_bit_identical() -> None:
    a = generate_world(PAPER, np.random.default_rng(123))
    b = generate_world(PAPER, np.random.default_rng(123))
    assert a.to_text() == b.to_text()
    np.testing.assert_array_equal(a.victims, b.victims)
    np.testing.assert_array_equal(a.starts, b.starts)


ENGINE_MODES = [
    pytest.param(cls, comm, id=f"{cls.__name__}-{comm}")
    for cls in (Engine, ReferenceEngine)
    for comm in ("global", "local")
]


@pytest.mark.parametrize(("engine_cls", "comm"), ENGINE_MODES)
def test_a_rejected_step_changes_nothing(engine_cls, comm: str) -> None:
    world = generate_world(SMOKE, np.random.default_rng(12))
    actions = random_actions(SMOKE, 13)
    dropout = 0.5 if comm == "local" else 0.0

    def run(bad_step_at: int | None):
        eng = engine_cls(SMOKE, comm=comm, dropout=dropout)
        eng.reset(world, np.random.default_rng(14))
        out = []
        for t, a in enumerate(actions):
            if t == bad_step_at:
                with pytest.raises(ValueError):
                    eng.step([0, 5, 1])  # action 5 does not exist
                assert eng.t == t
            eng.step(a)
            out.append((eng.pos.copy(), eng.links.copy(), eng.fields.copy()))
        return out

    clean, interrupted = run(None), run(10)
    for t, (a, b) in enumerate(zip(clean, interrupted, strict=True)):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y, err_msg=f"step {t + 1}")


@pytest.mark.parametrize("engine_cls", [Engine, ReferenceEngine])
@pytest.mark.parametrize("bad", [[0, 1], [0, 1, 2, 3], [0, -1, 4], [0, 0, 5]])
def test_bad_actions_raise(engine_cls, bad) -> None:
    eng = engine_cls(SMOKE)
    eng.reset(generate_world(SMOKE, np.random.default_rng(0)), np.random.default_rng(0))
    with pytest.raises(ValueError):
        eng.step(bad)


@pytest.mark.parametrize("engine_cls", [Engine, ReferenceEngine])
@pytest.mark.parametrize("bad", [[4.9, 0, 0], 2], ids=["float", "scalar"])
def test_non_integer_actions_raise(engine_cls, bad) -> None:
    eng = engine_cls(SMOKE)
    eng.reset(generate_world(SMOKE, np.random.default_rng(0)), np.random.default_rng(0))
    with pytest.raises(ValueError):
        eng.step(bad)


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


ACTION_FORMS = {
    "list": lambda a: a.tolist(),
    "int32": lambda a: a.astype(np.int32),
    "uint8": lambda a: a.astype(np.uint8),
    "read-only int64": lambda a: _read_only(a.astype(np.int64)),
    "strided int64": lambda a: np.repeat(a.astype(np.int64), 2)[::2],
}


@pytest.mark.parametrize("form", list(ACTION_FORMS))
def test_engine_takes_every_integer_array_form(form: str) -> None:
    """The compiled step is called through its entry point for one argument type (C-contiguous
    writable int64, ``episode.compiled_step``): every other integer form the engine takes
    reaches it as that and steps exactly as a list does."""
    world = generate_world(SMOKE, np.random.default_rng(21))
    plan = np.asarray(random_actions(SMOKE, 22))

    def run(convert):
        eng = Engine(SMOKE, comm="local", dropout=0.3)
        eng.reset(world, np.random.default_rng(23))
        for a in plan:
            eng.step(convert(a))
        return eng.pos.copy(), eng.fields.copy(), eng.rewards.copy()

    for x, y in zip(run(ACTION_FORMS["list"]), run(ACTION_FORMS[form]), strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("engine_cls", [Engine, ReferenceEngine])
def test_step_before_reset_raises(engine_cls) -> None:
    with pytest.raises(RuntimeError):
        engine_cls(SMOKE).step([4, 4, 4])
