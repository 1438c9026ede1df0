"""The fault and sensing models (README, "Fault and sensing models"): drone failures,
exponential detection and false alarms, through the compiled engine and the reference.

Hand-built scenes with exact values, statistical tests of the rates against their formulas
(fixed seeds, tolerances of four standard errors), and compiled-versus-reference equivalence
over whole episodes with every model on.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stigmarl.config import EnvConfig, preset
from stigmarl.seeding import FAULT_STREAMS
from stigmarl.sim.maps import World, generate_world
from stigmarl.sim.metrics import failures_on
from stigmarl.sim.reference import ReferenceEngine
from tests.helpers import ENGINES, HOVER, VICTIM, E, scene
from tests.sim.test_engine_reference import odd_configs

R_VICTIM = 0


def streams(seed: int = 0) -> tuple[np.random.Generator, ...]:
    return tuple(np.random.default_rng([seed, k]) for k in range(len(FAULT_STREAMS)))


def start(engine_cls, world, cfg, seed: int = 0, comm: str = "global"):
    eng = engine_cls(cfg, comm=comm)
    eng.reset(world, np.random.default_rng(99), streams(seed))
    return eng


# ---------------------------------------------------------------------- failures
@pytest.mark.parametrize("engine_cls", ENGINES)
def test_a_drone_fails_on_its_scheduled_step_and_never_moves_again(engine_cls) -> None:
    world, cfg = scene(["D.......", "........", "D......."], failure_schedule=[[2, 0]])
    eng = start(engine_cls, world, cfg)
    path, rewards, working = [], [], []
    for _ in range(5):
        eng.step([E, E])
        path.append(tuple(eng.pos[0]))
        rewards.append(float(eng.rewards[0]))
        working.append(bool(eng.working[0]))
    assert path == [(0, 1), (0, 2), (0, 2), (0, 2), (0, 2)]  # moved in step 2, then stopped
    assert working == [True, False, False, False, False]
    assert rewards[0] != 0 and rewards[1:] == [0.0] * 4
    assert not eng.reward_terms[0].any()
    assert eng.working[1] and tuple(eng.pos[1]) == (2, 5)
    m = eng.metrics()
    assert m["drones_lost"] == 1
    # columns 0..3 sensed after step 1; in step 2 the failed drone senses nothing and drone 1,
    # at (2, 2), senses columns 0..4 of all three rows: 15 of the 24 cells
    assert m["coverage_at_first_failure"] == 15 / 24 * 100


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_a_failed_drone_deposits_nothing_and_is_no_neighbour(engine_cls) -> None:
    # two drones 5 cells apart (neighbours, r_c = 6), their windows disjoint; drone 0 fails
    world, cfg = scene(["D....D..", "........", "........"], failure_schedule=[[1, 0]])
    eng = start(engine_cls, world, cfg)
    assert eng.links[0, 1] and eng.fields[0, 0, 0, 0] == cfg.deposit_coverage
    eng.step([HOVER, HOVER])
    assert not eng.links.any()
    # cell (0, 0) and its neighbours held the same 0.8: no diffusion, no new deposit
    assert eng.fields[0, 0, 0, 0] == (1.0 - cfg.evaporation[0]) * cfg.deposit_coverage
    assert eng.reward_terms[1, 2] == 0.0  # drone 1 has no neighbour left
    assert eng.reward_terms[1, 1] == 0.0  # and its window was sensed already


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_hazard_failure_probability_one_fails_on_entry(engine_cls) -> None:
    world, cfg = scene(["D~......"], hazard_failure_prob=1.0)
    eng = start(engine_cls, world, cfg)
    eng.step([E])
    assert not eng.working[0] and eng.entered_hazard[0]
    assert eng.rewards[0] == 0.0
    eng.step([E])
    assert tuple(eng.pos[0]) == (0, 1)


@pytest.mark.parametrize("engine_cls", ENGINES)
@pytest.mark.parametrize("h", [0.3, 0.7])
def test_a_drone_fails_at_the_first_hazard_entry_whose_draw_is_below_the_probability(
    engine_cls, h
) -> None:
    # hazards on every other cell: the drone enters one at steps 1, 3, 5, 7, and draws from
    # the failures stream at each entry only (failure_rate 0); it fails at the first draw
    # below h and stays where it failed. Over 60 seeds the first entry fails a fraction h.
    world, cfg = scene(["D~.~.~.~."], max_steps=8, hazard_failure_prob=h)
    first_entry = 0
    for seed in range(60):
        draws = streams(seed)[FAULT_STREAMS.index("failures")].random(4)
        k = next((k for k, u in enumerate(draws) if u < h), None)  # the entry that fails
        eng = start(engine_cls, world, cfg, seed)
        failed_at = None
        for t in range(1, cfg.max_steps + 1):
            eng.step([E])
            if failed_at is None and not eng.working[0]:
                failed_at = t
        assert failed_at == (None if k is None else 2 * k + 1), seed
        assert tuple(eng.pos[0]) == (0, cfg.max_steps if k is None else 2 * k + 1)
        first_entry += k == 0
    se = math.sqrt(h * (1 - h) / 60)
    assert abs(first_entry / 60 - h) < 4 * se, first_entry


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_a_drone_failed_by_its_rate_draw_still_makes_its_hazard_draw(engine_cls) -> None:
    # the failures stream's draws in order: each working drone's rate draw, then its hazard
    # draw if it entered a hazard, even when the rate draw has failed it already
    u = streams(0)[FAULT_STREAMS.index("failures")].random(4)
    assert u[0] < 0.5 and u[1] < 0.5 and u[2] >= 0.5 and u[3] < 0.5  # (the seed's draws)
    world, cfg = scene(
        ["D~......", "........", "D......."], failure_rate=0.5, hazard_failure_prob=0.5
    )
    eng = start(engine_cls, world, cfg)
    eng.step([E, HOVER])  # drone 0: u[0] fails it, u[1] is its hazard draw; drone 1: u[2]
    assert eng.working.tolist() == [False, True]
    eng.step([HOVER, HOVER])  # drone 1 alone draws: u[3]
    assert eng.working.tolist() == [False, False]


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_a_failure_scheduled_on_the_last_step_happens(engine_cls) -> None:
    world, cfg = scene(["D.......", "........", "D......."], max_steps=3, failure_schedule=[[3, 1]])
    eng = start(engine_cls, world, cfg)
    for t in range(1, 4):
        eng.step([E, E])
        assert bool(eng.working[1]) == (t < 3), t
    assert eng.metrics()["drones_lost"] == 1


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_failure_rate_matches_a_geometric_lifetime(engine_cls) -> None:
    # each working drone fails with probability p per step: lifetimes are geometric, mean 1/p
    p = 0.2
    world, cfg = scene(["D.D.D", ".....", "D.D.D"], max_steps=60, failure_rate=p)
    lifetimes = []
    for seed in range(40):
        eng = start(engine_cls, world, cfg, seed)
        failed_at = [None] * cfg.n_drones
        for t in range(1, cfg.max_steps + 1):
            eng.step([HOVER] * cfg.n_drones)
            for i in range(cfg.n_drones):
                if failed_at[i] is None and not eng.working[i]:
                    failed_at[i] = t
        lifetimes += [t for t in failed_at if t is not None]
    n = len(lifetimes)
    assert n > 200
    mean, se = np.mean(lifetimes), math.sqrt((1 - p) / p**2 / n)
    assert abs(mean - 1 / p) < 4 * se, (mean, se)


# ---------------------------------------------------------------------- detection
@pytest.mark.parametrize("engine_cls", ENGINES)
def test_exponential_detection_takes_the_first_draw_below_the_formula(engine_cls) -> None:
    # a victim at Chebyshev distance 2, the drone hovering: one detection draw per step
    pod_at_zero, pod_range = 0.9, 1.5
    world, cfg = scene(
        ["D.V"],
        max_steps=40,
        detection_model="exponential",
        pod_at_zero=pod_at_zero,
        pod_range=pod_range,
    )
    p = pod_at_zero * math.exp(-2 / pod_range)
    u = streams(5)[0].random(40)
    want = int(np.argmax(u < p))
    eng = start(engine_cls, world, cfg, 5)
    found = 0 if eng.detected[0] else None
    for t in range(1, cfg.max_steps + 1):
        eng.step([HOVER])
        if found is None and eng.detected[0]:
            found = t
            assert eng.reward_terms[0, R_VICTIM] == cfg.reward_victim
    assert found == want
    assert eng.metrics()["coverage_pct"] == 100.0  # sensed cells are covered all the same


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_detection_probability_zero_never_detects(engine_cls) -> None:
    world, cfg = scene(["DV..."], detection_model="exponential", pod_at_zero=0.0)
    eng = start(engine_cls, world, cfg)
    for _ in range(cfg.max_steps):
        eng.step([HOVER])
    assert not eng.detected.any() and eng.metrics()["victims_pct"] == 0.0


@pytest.mark.parametrize("d", [0, 1, 2])
def test_detection_frequency_matches_the_formula(d: int) -> None:
    # the reset step's detection of a victim at distance d, over many streams (reference;
    # the compiled engine equals it, below)
    world, cfg = scene(
        ["D...."], detection_model="exponential", pod_at_zero=0.8, pod_range=1.25, n_victims=1
    )
    world = World(world.kinds, np.array([[0, d]]), world.starts)
    p = 0.8 * math.exp(-d / 1.25)
    trials = 3000
    hits = 0
    for seed in range(trials):
        eng = ReferenceEngine(cfg)
        eng.reset(world, np.random.default_rng(0), streams(seed))
        hits += bool(eng.detected.any())
    se = math.sqrt(p * (1 - p) / trials)
    assert abs(hits / trials - p) < 4 * se, (hits / trials, p)


# ---------------------------------------------------------------------- false alarms
@pytest.mark.parametrize("engine_cls", ENGINES)
def test_a_false_alarm_deposits_victim_pheromone_and_no_reward(engine_cls) -> None:
    world, cfg = scene(["D......V"], false_alarm_rate=1.0)
    eng = start(engine_cls, world, cfg)
    # reset: the window (columns 0..2) has three free cells without a victim, each an alarm;
    # the fields start at zero, so each holds exactly the victim deposit
    assert eng.fields[0, VICTIM, 0, :3].tolist() == [cfg.deposit_victim] * 3
    assert eng.fields[0, VICTIM, 0, 3:].tolist() == [0.0] * 5
    assert sorted(map(tuple, eng.alarms)) == [(0, 0), (0, 1), (0, 2)]
    eng.step([E])
    assert eng.reward_terms[0, R_VICTIM] == 0.0
    assert eng.metrics()["false_alarms"] == 3 + 4  # the window at column 1 has 4 cells
    assert eng.metrics()["victims_pct"] == 0.0


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_false_alarms_are_raised_on_free_cells_only(engine_cls) -> None:
    # the window holds one free cell (the drone's), a victim, obstacles and hazards: one
    # alarm a sensing pass, on the drone's cell
    world, cfg = scene(["~#~", "~DV", "#~~"], false_alarm_rate=1.0, max_steps=1)
    eng = start(engine_cls, world, cfg)
    assert [tuple(a) for a in eng.alarms] == [(1, 1)]
    eng.step([HOVER])
    assert eng.metrics()["false_alarms"] == 2


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_false_alarm_rate_is_the_fraction_of_sensed_empty_cells(engine_cls) -> None:
    rate = 0.3
    world, cfg = scene(["D...."] * 1, max_steps=200, false_alarm_rate=rate)
    eng = start(engine_cls, world, cfg, 3)
    for _ in range(cfg.max_steps):
        eng.step([HOVER])
    trials = 3 * (cfg.max_steps + 1)  # three cells in the window at every step and reset
    got = eng.metrics()["false_alarms"] / trials
    assert abs(got - rate) < 4 * math.sqrt(rate * (1 - rate) / trials), got


def test_models_draw_from_their_own_streams() -> None:
    # with the same actions, switching false alarms and failures on changes no detection
    cfg = preset("smoke").replace(detection_model="exponential", pod_range=1.0)
    world = generate_world(cfg, np.random.default_rng(1))
    actions = np.random.default_rng(2).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    runs = []
    for extra in ({}, {"false_alarm_rate": 0.2}):
        eng = ReferenceEngine(cfg.replace(**extra))
        eng.reset(world, np.random.default_rng(0), streams(4))
        seen = [eng.detected.copy()]
        for a in actions:
            eng.step(a)
            seen.append(eng.detected.copy())
        runs.append(np.array(seen))
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize("switched_on", [{"false_alarm_rate": 0.2}, {"map_corruption": 0.1}])
def test_switching_a_model_on_changes_no_draw_of_the_others(switched_on) -> None:
    # the same actions with every other drawing model on (Gilbert-Elliott links, exponential
    # detection, jitter, failures): switching false alarms or map corruption on changes no
    # link, no detection, no message age and no failure (neither changes where drones go)
    cfg = preset("smoke").replace(
        link_model="gilbert_elliott",
        ge_p_bad=0.2,
        ge_p_good=0.3,
        detection_model="exponential",
        pod_range=1.0,
        comm_delay=1,
        comm_delay_jitter=2,
        failure_rate=0.01,
    )
    world = generate_world(cfg, np.random.default_rng(1))
    actions = np.random.default_rng(2).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    runs = []
    for extra in ({}, switched_on):
        eng = ReferenceEngine(cfg.replace(**extra), comm="local")
        eng.reset(world, np.random.default_rng(0), streams(4))
        seen = []
        for a in actions:
            eng.step(a)
            seen.append(
                (eng.links.copy(), eng.detected.copy(), eng.ages.copy(), eng.working.copy())
            )
        runs.append([np.array(x) for x in zip(*seen, strict=True)])
    for name, before, after in zip(("links", "detected", "ages", "working"), *runs, strict=True):
        np.testing.assert_array_equal(before, after, err_msg=name)
    assert runs[0][0].any() and not runs[0][0].all()  # (links both up and down)
    assert not runs[0][3].all()  # (some drone failed)
    assert (runs[0][2] > 1).any()  # (some message came late by its jitter)


def test_fault_models_need_their_streams() -> None:
    world, cfg = scene(["D...."], false_alarm_rate=0.1)
    for engine_cls in ENGINES:
        with pytest.raises(ValueError, match="fault_rngs"):
            engine_cls(cfg).reset(world, np.random.default_rng(0))


def test_metrics_of_spec_world_have_no_fault_columns() -> None:
    world, cfg = scene(["D...."])
    eng = ReferenceEngine(cfg)
    eng.reset(world, np.random.default_rng(0))
    assert "false_alarms" not in eng.metrics() and "drones_lost" not in eng.metrics()
    failing = EnvConfig(**{**cfg.to_dict(), "failure_schedule": [[3, 0]]})
    eng = ReferenceEngine(failing)
    eng.reset(world, np.random.default_rng(0), streams())
    m = eng.metrics()
    assert m["drones_lost"] == 0 and m["coverage_at_first_failure"] is None


# ---------------------------------------------------------------------- compiled = reference
EVERY_MODEL = {
    "detection_model": "exponential",
    "pod_at_zero": 0.9,
    "pod_range": 1.5,
    "false_alarm_rate": 0.02,
    "failure_rate": 0.01,
    "hazard_failure_prob": 0.5,
    "failure_schedule": [[7, 0]],
}


@pytest.mark.parametrize(
    ("preset_name", "comm", "seed"),
    [("smoke", "global", 0), ("smoke", "local", 1), ("paper", "global", 2), ("paper", "local", 3)],
)
def test_compiled_equals_reference_with_every_model_on(preset_name, comm, seed) -> None:
    from stigmarl.sim.engine import Engine
    from tests.sim.test_engine_reference import assert_same_metrics, assert_same_state

    cfg = preset(preset_name).replace(**EVERY_MODEL)
    if preset_name == "paper":
        cfg = cfg.replace(max_steps=120)
    world = generate_world(cfg, np.random.default_rng(seed))
    fast = Engine(cfg, comm=comm, dropout=0.3 if comm == "local" else None)
    ref = ReferenceEngine(cfg, comm=comm, dropout=0.3 if comm == "local" else 0.0)
    fast.reset(world, np.random.default_rng(seed), streams(seed))
    ref.reset(world, np.random.default_rng(seed), streams(seed))
    actions = np.random.default_rng(seed + 7).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    lost = []
    for t in range(cfg.max_steps):
        fast.step(actions[t])
        ref.step(actions[t])
        assert_same_state(fast, ref, t + 1)
        np.testing.assert_array_equal(fast.working, ref.working)
        cells = np.array(sorted(set(ref.alarms)), dtype=np.int64).reshape(-1, 2)
        np.testing.assert_array_equal(fast.alarms, cells)  # (each cell once)
        lost.append(int((~fast.working).sum()))
    assert_same_metrics(fast.metrics(), ref.metrics())
    m = fast.metrics()
    assert m["false_alarms"] > 0 and m["drones_lost"] >= 1 and 0 < lost[6] <= lost[-1]


@pytest.mark.parametrize("comm", ["global", "local"])
@pytest.mark.parametrize("method", ["random", "frontier", "stigmergy"])
def test_whole_episode_equals_the_engine_with_every_model_on(method: str, comm: str) -> None:
    from stigmarl.rollout import run_episode
    from stigmarl.sim.engine import Engine

    cfg = preset("smoke").replace(**EVERY_MODEL)
    world = generate_world(cfg, np.random.default_rng(5))
    res = run_episode(
        cfg,
        world,
        method,
        policy_rng=np.random.default_rng(1),
        comm_rng=np.random.default_rng(2),
        comm=comm,
        dropout=0.3 if comm == "local" else None,
        fault_rngs=streams(3),
        trace=True,
    )
    eng = Engine(cfg, comm=comm, dropout=0.3 if comm == "local" else None)
    eng.reset(world, np.random.default_rng(2), streams(3))
    for t, a in enumerate(res.actions):
        eng.step(a)
        np.testing.assert_array_equal(eng.pos, res.positions[t + 1])
    got = eng.metrics()
    curve = got.pop("coverage_curve")
    assert got == res.metrics and curve.tobytes() == res.coverage_curve.tobytes()


# ---------------------------------------------------------------------- link models
def _link_history(engine_cls, world, cfg, steps, seed=0):
    eng = engine_cls(cfg, comm="local")
    eng.reset(world, np.random.default_rng(seed), streams())
    ups = [bool(eng.links[0, 1])]
    for _ in range(steps):
        eng.step([HOVER] * cfg.n_drones)
        ups.append(bool(eng.links[0, 1]))
    return ups


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_a_gilbert_elliott_link_is_down_exactly_while_its_chain_is_bad(engine_cls) -> None:
    # two drones in range, hovering; loss 1 when bad, 0 when good: the link is up iff the
    # chain is good, and the chain follows the comm stream's (u, v) pairs
    p, r = 0.3, 0.25
    world, cfg = scene(
        ["D.D", "...", "..."],
        max_steps=60,
        link_model="gilbert_elliott",
        ge_p_bad=p,
        ge_p_good=r,
    )
    u = np.random.default_rng(4).random(2 * (cfg.max_steps + 1))[::2]  # the chain's draws
    bad = [u[0] < p / (p + r)]
    for x in u[1:]:
        bad.append(not x < r if bad[-1] else x < p)
    got = _link_history(engine_cls, world, cfg, cfg.max_steps, seed=4)
    assert got == [not b for b in bad]
    runs = "".join("b" if b else "g" for b in bad).split("g")
    assert max(len(x) for x in runs) >= 3  # a burst of several steps, not just flicker


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_a_gilbert_elliott_link_loses_with_its_states_loss_rate(engine_cls) -> None:
    # losses strictly between 0 and 1: each step the pair's chain draw u moves the chain,
    # then its loss draw v takes the link down when v >= 1 - (the state's loss)
    p, r, good, bad = 0.3, 0.25, 0.2, 0.7
    world, cfg = scene(
        ["D.D", "...", "..."],
        max_steps=200,
        link_model="gilbert_elliott",
        ge_p_bad=p,
        ge_p_good=r,
        ge_loss_good=good,
        ge_loss_bad=bad,
    )
    draws = np.random.default_rng(4).random(2 * (cfg.max_steps + 1))
    u, v = draws[::2], draws[1::2]
    state = [u[0] < p / (p + r)]
    for x in u[1:]:
        state.append(not x < r if state[-1] else x < p)
    want = [bool(y < 1.0 - (bad if b else good)) for b, y in zip(state, v, strict=True)]
    assert _link_history(engine_cls, world, cfg, cfg.max_steps, seed=4) == want
    # both states lose some links and keep others: neither loss acts as 0 or 1
    for in_bad in (True, False):
        ups = {w for b, w in zip(state, want, strict=True) if b == in_bad}
        assert ups == {True, False}, in_bad


def test_gilbert_elliott_up_fraction_and_burst_length_match_the_chain() -> None:
    from stigmarl.sim.engine import Engine

    p, r = 0.05, 0.25
    world, cfg = scene(
        ["D.D", "...", "D.."],
        max_steps=4000,
        link_model="gilbert_elliott",
        ge_p_bad=p,
        ge_p_good=r,
    )
    eng = Engine(cfg, comm="local")
    eng.reset(world, np.random.default_rng(1), streams())
    iu = np.triu_indices(3, 1)
    history = [eng.links[iu].copy()]
    for _ in range(cfg.max_steps):
        eng.step([HOVER] * 3)
        history.append(eng.links[iu].copy())
    up = np.array(history)  # (T + 1, 3 pairs); every pair in range all along
    frac = up.mean()
    assert abs(frac - (1 - p / (p + r))) < 0.04, frac  # ~4 se with the chain's memory
    bursts = []
    for col in (~up).T:
        bursts += [len(b) for b in "".join("x" if d else "." for d in col).split(".") if b]
    se = math.sqrt((1 - r) / r**2 / len(bursts))
    assert abs(np.mean(bursts) - 1 / r) < 4 * se, (np.mean(bursts), se)


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_a_distance_link_is_up_with_the_logistic_probability(engine_cls) -> None:
    steep, mid = 10.0, 0.8
    world, cfg = scene(
        ["D...D", ".....", "....."],
        max_steps=1500,
        link_model="distance",
        link_steepness=steep,
        link_midpoint=mid,
    )
    ups = _link_history(engine_cls, world, cfg, cfg.max_steps)
    p = 1 / (1 + math.exp(steep * (4 / cfg.comm_radius - mid)))
    n = len(ups)
    assert abs(np.mean(ups) - p) < 4 * math.sqrt(p * (1 - p) / n), (np.mean(ups), p)
    # each draw decides: u < p (one draw per pair per step, as iid)
    u = np.random.default_rng(0).random(n)
    assert ups == [bool(x < p) for x in u]


@pytest.mark.parametrize("engine_cls", ENGINES)
@pytest.mark.parametrize(("midpoint", "up"), [(0.5, False), (1.0, True)])
def test_a_very_steep_distance_link_is_a_cut_off_at_its_midpoint(engine_cls, midpoint, up) -> None:
    # exp(1e4 * (4 / 6 - 0.5)) overflows: the link is down, in both engines (no error)
    world, cfg = scene(
        ["D...D", ".....", "....."],
        max_steps=20,
        link_model="distance",
        link_steepness=1e4,
        link_midpoint=midpoint,
    )
    assert cfg.comm_radius == 6.0
    assert _link_history(engine_cls, world, cfg, cfg.max_steps) == [up] * 21


def test_a_link_model_needs_local_comm_and_no_dropout() -> None:
    from stigmarl.sim.engine import Engine

    cfg = preset("smoke").replace(link_model="distance")
    for engine_cls in ENGINES:
        with pytest.raises(ValueError, match="link_model: 'distance' needs comm='local'"):
            engine_cls(cfg)
        with pytest.raises(ValueError, match="dropout: read by link_model = 'iid' only"):
            engine_cls(cfg, comm="local", dropout=0.2)
    assert Engine(cfg, comm="local").comm.local


@pytest.mark.parametrize("link_model", ["gilbert_elliott", "distance"])
@pytest.mark.parametrize(("preset_name", "seed"), [("smoke", 0), ("paper", 1)])
def test_compiled_equals_reference_with_each_link_model(link_model, preset_name, seed) -> None:
    from stigmarl.sim.engine import Engine
    from tests.sim.test_engine_reference import assert_same_metrics, assert_same_state

    cfg = preset(preset_name).replace(link_model=link_model, **EVERY_MODEL)
    if preset_name == "paper":
        cfg = cfg.replace(max_steps=80)
    world = generate_world(cfg, np.random.default_rng(seed))
    fast, ref = Engine(cfg, comm="local"), ReferenceEngine(cfg, comm="local")
    fast.reset(world, np.random.default_rng(seed), streams(seed))
    ref.reset(world, np.random.default_rng(seed), streams(seed))
    actions = np.random.default_rng(seed + 3).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    for t in range(cfg.max_steps):
        fast.step(actions[t])
        ref.step(actions[t])
        assert_same_state(fast, ref, t + 1)
    assert_same_metrics(fast.metrics(), ref.metrics())


# ---------------------------------------------------------------------- delay and corruption
@pytest.mark.parametrize("engine_cls", ENGINES)
@pytest.mark.parametrize("k", [1, 3])
def test_a_delayed_link_shows_the_neighbours_map_of_exactly_k_steps_ago(engine_cls, k) -> None:
    # drone 0 hovers at (0, 0); drone 1, in range, walks east. Without evaporation and
    # diffusion a cell's pheromone is the sum of its deposits so far, so on the cells drone 0
    # never senses (columns 2..) its map is exactly drone 1's map of step t - k, and empty
    # before step k. (With evaporation a delayed echo of drone 1's own older map, decayed
    # fewer times than drone 1's own copy, would raise it.)
    rows = ["D.D.........", "............", "............"]
    keys = {"comm_radius": 20.0, "diffusion": [0.0] * 4, "evaporation": [0.0] * 4}
    world, cfg = scene(rows, max_steps=12, comm_delay=k, **keys)
    eng = start(engine_cls, world, cfg, comm="local")
    lone = engine_cls(cfg.replace(comm_delay=0, comm_radius=0.0), comm="local")
    lone.reset(world, np.random.default_rng(99))  # drone 1's own maps: no merge
    far = np.s_[:3, :, cfg.sensing_radius + 1 :]  # (layers 0..2: the comm layer counts links)
    sent = [lone.fields[1][far].copy()]
    for t in range(1, cfg.max_steps + 1):
        eng.step([HOVER, E])
        lone.step([HOVER, E])
        sent.append(lone.fields[1][far].copy())
        assert (eng.ages[0, 1], eng.ages[1, 0], eng.ages[0, 0]) == (k, k, -1)
        if t < k:
            assert not eng.fields[0][far].any()
        else:
            np.testing.assert_array_equal(eng.fields[0][far], sent[t - k])
    assert sent[cfg.max_steps - k].any()


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_jitter_draws_each_message_age_from_its_own_stream(engine_cls) -> None:
    world, cfg = scene(["D.D.D", ".....", "....."], max_steps=40, comm_delay=2, comm_delay_jitter=3)
    eng = start(engine_cls, world, cfg, seed=6, comm="local")
    u = streams(6)[FAULT_STREAMS.index("delay_jitter")]
    ages = []
    for t in range(cfg.max_steps + 1):  # the reset merges too
        if t > 0:
            eng.step([HOVER] * 3)
        want = np.full((3, 3), -1)
        for i in range(3):  # receivers in order, their links in order
            for j in range(3):
                if i != j and eng.links[i, j]:
                    want[i, j] = 2 + int(u.random() * 4)
        np.testing.assert_array_equal(eng.ages, want)
        ages += list(want[want >= 0])
    assert sorted(set(ages)) == [2, 3, 4, 5]


def _merged_corruption(engine_cls, p: float, seed: int) -> tuple:
    """An engine after its reset's merge of two maps, and one of the same world without
    links (the maps as sent)."""
    rows = ["D......", ".......", ".......", "......D"]
    world, cfg = scene(rows, max_steps=3, comm_radius=20.0, sensing_radius=3, map_corruption=p)
    eng = start(engine_cls, world, cfg, seed=seed, comm="local")
    lone = engine_cls(cfg.replace(map_corruption=0.0, comm_radius=0.0), comm="local")
    lone.reset(world, np.random.default_rng(99))
    return eng, lone


@pytest.mark.parametrize("engine_cls", ENGINES)
def test_corruption_one_replaces_every_cell_by_a_uniform_draw_up_to_the_layer_max(
    engine_cls,
) -> None:
    eng, lone = _merged_corruption(engine_cls, 1.0, seed=2)
    own, theirs = lone.fields[0], lone.fields[1]
    rng = streams(2)[FAULT_STREAMS.index("map_corruption")]
    # receiver 0 first: per cell a gap draw (gap 0) and a value draw, 4 layers, then the
    # final gap draw; then receiver 1
    msg = np.empty_like(theirs)
    top = theirs.reshape(4, -1).max(axis=1)
    for q in range(msg.size):
        rng.random()
        msg.reshape(-1)[q] = rng.random() * top[q // theirs[0].size]
    # (layers 0..2: the comm layer counts the links, which the lone run has none of)
    np.testing.assert_array_equal(eng.fields[0][:3], np.maximum(own, msg)[:3])
    assert (msg[0] < top[0]).all() and (msg[0] > top[0] / 2).any() and not msg[1:3].any()


def test_corruption_rate_is_the_fraction_of_cells_replaced() -> None:
    # the reference's gap process corrupts each cell independently with probability p
    from stigmarl.sim.reference import ReferenceEngine as Ref

    p = 0.05
    world, cfg = scene(["D....", ".....", "....D"], max_steps=3, map_corruption=p)
    ref = Ref(cfg, comm="local")
    ref.reset(world, np.random.default_rng(0), streams(3))
    ref._sent[ref.t] = np.ones((3, 4, 3, 5))  # every cell 1: a corrupted one is below 1
    hits, n = 0, 0
    for _ in range(4000):
        ref.t = 0
        msg = ref._message(0, 1)
        hits += int((msg < 1).sum())
        n += msg.size
    se = math.sqrt(p * (1 - p) / n)
    assert abs(hits / n - p) < 4 * se, (hits / n, p)


def test_delay_and_corruption_need_local_comm() -> None:
    for key, value in (("comm_delay", 2), ("comm_delay_jitter", 1), ("map_corruption", 0.1)):
        cfg = preset("smoke").replace(**{key: value})
        for engine_cls in ENGINES:
            with pytest.raises(ValueError, match=f"{key}: {value!r} needs comm='local'"):
                engine_cls(cfg)


DELAY_AND_CORRUPTION = {"comm_delay": 2, "comm_delay_jitter": 2, "map_corruption": 0.03}
CORRUPTION_ALONE = {"map_corruption": 0.03}  # (one sent map kept: this step's messages only)
WIDE = {"max_steps": 30, "n_drones": 30, "start_size": 7, "exclusion_size": 9}
"""The paper world with maps beyond the cache (30 drones' 4 layers of 40 x 40)."""


@pytest.mark.parametrize("delay", [0, 1])
@pytest.mark.parametrize("rate", [0.4, 1.0])
def test_compiled_equals_reference_with_many_messages_corrupting_the_same_cells(
    delay, rate
) -> None:
    """Twelve drones in one crowd, every link up: each drone merges up to eleven messages,
    three a pass, and at these rates a cell is corrupted in two or three messages of one
    pass (at 1.0 in all of them); the compiled merge equals the reference's one message after
    the other."""
    from stigmarl.sim.engine import Engine
    from tests.sim.test_engine_reference import assert_same_state

    cfg = preset("paper").replace(
        n_drones=12, max_steps=6, comm_delay=delay, map_corruption=rate, comm_radius=60.0
    )
    world = generate_world(cfg, np.random.default_rng(5))
    fast = Engine(cfg, comm="local", dropout=0.0)
    ref = ReferenceEngine(cfg, comm="local", dropout=0.0)
    fast.reset(world, np.random.default_rng(5), streams(5))
    ref.reset(world, np.random.default_rng(5), streams(5))
    actions = np.random.default_rng(8).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    for t in range(cfg.max_steps):
        fast.step(actions[t])
        ref.step(actions[t])
        assert fast.links.sum() == 12 * 11  # (every pair linked)
        assert_same_state(fast, ref, t + 1)


@pytest.mark.parametrize("keys", [DELAY_AND_CORRUPTION, CORRUPTION_ALONE])
@pytest.mark.parametrize("link_model", ["iid", "gilbert_elliott"])
@pytest.mark.parametrize(("preset_name", "seed"), [("smoke", 0), ("paper", 1), ("wide", 2)])
def test_compiled_equals_reference_with_delay_and_corruption(
    link_model, preset_name, seed, keys
) -> None:
    from stigmarl.sim.engine import Engine
    from stigmarl.sim.fields import IN_CACHE_CELLS
    from tests.sim.test_engine_reference import assert_same_metrics, assert_same_state

    base = "paper" if preset_name == "wide" else preset_name
    cfg = preset(base).replace(link_model=link_model, **keys, **EVERY_MODEL)
    if preset_name == "paper":
        cfg = cfg.replace(max_steps=60)
    if preset_name == "wide":  # maps beyond the cache: corruption alone updates them in place
        cfg = cfg.replace(**WIDE)
    # in place (the current buffer stays) when the maps are beyond the cache (by_rows) and no
    # message of an earlier step is kept
    in_place = (
        cfg.n_drones * 4 * cfg.height * cfg.width > IN_CACHE_CELLS and keys is CORRUPTION_ALONE
    )
    world = generate_world(cfg, np.random.default_rng(seed))
    dropout = 0.2 if link_model == "iid" else None
    fast = Engine(cfg, comm="local", dropout=dropout)
    ref = ReferenceEngine(cfg, comm="local", dropout=dropout or 0.0)
    fast.reset(world, np.random.default_rng(seed), streams(seed))
    ref.reset(world, np.random.default_rng(seed), streams(seed))
    actions = np.random.default_rng(seed + 3).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    oldest = 0
    merged = 0
    read_from = set()  # where the messages of linked drones were kept: copied, or in place
    buffers = set()  # the current field buffer of each step
    for t in range(cfg.max_steps):
        fast.step(actions[t])
        buffers.add(int(fast.state.cur[0]))
        ref.step(actions[t])
        assert_same_state(fast, ref, t + 1)
        np.testing.assert_array_equal(fast.ages, ref.ages)
        oldest = max(oldest, int(fast.ages.max()))
        merged += int((fast.ages >= 0).sum())
        st_ = fast.state
        slot = (t + 1) % st_.sent_in.shape[0]
        read_from |= {bool(w >= 0) for w in st_.sent_in[slot][st_.links.any(axis=1)]}
    assert_same_metrics(fast.metrics(), ref.metrics())
    assert oldest == cfg.comm_delay + cfg.comm_delay_jitter
    assert merged > 0
    # with one step kept a drone linked only to earlier drones is read in place; with more,
    # every drone with links is copied
    assert read_from == ({False, True} if keys is CORRUPTION_ALONE else {False})
    assert (len(buffers) == 1) == in_place
    assert in_place == (preset_name == "wide" and keys is CORRUPTION_ALONE)  # (both cases met)


@pytest.mark.parametrize("keys", [DELAY_AND_CORRUPTION, CORRUPTION_ALONE])
@pytest.mark.parametrize("method", ["random", "stigmergy", "hybrid"])
@pytest.mark.parametrize("base", ["smoke", "wide"])
def test_whole_episode_equals_the_engine_with_delay_and_corruption(method: str, keys, base) -> None:
    from stigmarl.rollout import run_episode
    from stigmarl.sim.engine import Engine

    cfg = preset("smoke").replace(**keys)
    if base == "wide":  # maps beyond the cache (the episode's 3 live layers too): in place
        cfg = preset("paper").replace(**WIDE, **keys)
    world = generate_world(cfg, np.random.default_rng(5))
    q = None
    if method == "hybrid":
        from stigmarl.sim.params import n_states

        q = np.random.default_rng(0).random((1, n_states(cfg, "hybrid"), 5))
    res = run_episode(
        cfg,
        world,
        method,
        policy_rng=np.random.default_rng(1),
        comm_rng=np.random.default_rng(2),
        comm="local",
        dropout=0.1,
        fault_rngs=streams(3),
        q=q,
        trace=True,
    )
    eng = Engine(cfg, comm="local", dropout=0.1)
    eng.reset(world, np.random.default_rng(2), streams(3))
    for t, a in enumerate(res.actions):
        eng.step(a)
        np.testing.assert_array_equal(eng.pos, res.positions[t + 1])
    got = eng.metrics()
    curve = got.pop("coverage_curve")
    assert got == res.metrics and curve.tobytes() == res.coverage_curve.tobytes()


def _both_engines(cfg: EnvConfig, seed: int, dropout: float):  # noqa: ANN202
    """A random world of ``cfg`` in both engines (local comm), checked equal after the reset,
    and an episode of random actions: ``(world, compiled, reference, actions)``."""
    from stigmarl.sim.engine import Engine
    from tests.sim.test_engine_reference import assert_same_state

    world = generate_world(cfg, np.random.default_rng(seed))
    fast = Engine(cfg, comm="local", dropout=dropout)
    ref = ReferenceEngine(cfg, comm="local", dropout=dropout)
    fast.reset(world, np.random.default_rng(seed), streams(seed))
    ref.reset(world, np.random.default_rng(seed), streams(seed))
    assert_same_state(fast, ref, 0)
    actions = np.random.default_rng(seed + 1).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    return world, fast, ref, actions


@given(
    cfg=odd_configs(),
    seed=st.integers(0, 2**31),
    delay=st.integers(0, 3),
    jitter=st.integers(0, 2),
    corruption=st.sampled_from([0.0, 0.05, 0.5, 1.0]),
    dropout=st.sampled_from([0.0, 0.5]),
)
@settings(max_examples=40, deadline=None)
def test_delay_and_corruption_on_random_small_configs(
    cfg, seed, delay, jitter, corruption, dropout
) -> None:
    # compiled = reference on odd worlds; every merged map is at least the drone's own map
    # as sent (a max-merge), and every message's age is within comm_delay + 0..jitter
    from tests.sim.test_engine_reference import assert_same_state

    delay = min(delay, cfg.max_steps - 1)
    jitter = min(jitter, cfg.max_steps - 1 - delay)
    cfg = cfg.replace(comm_delay=delay, comm_delay_jitter=jitter, map_corruption=corruption)
    world, fast, ref, actions = _both_engines(cfg, seed, dropout)
    for t in range(cfg.max_steps):
        fast.step(actions[t])
        ref.step(actions[t])
        assert_same_state(fast, ref, t + 1)
        np.testing.assert_array_equal(fast.ages, ref.ages)
        sent = ref._sent[t + 1]  # the maps as sent this step
        assert (fast.fields >= sent).all()
        up = fast.ages >= 0
        assert ((fast.ages[up] >= delay) & (fast.ages[up] <= delay + jitter)).all()


@st.composite
def fault_models(draw: st.DrawFn, cfg: EnvConfig) -> dict:
    """Random keys of the link, detection, false-alarm and failure models for ``cfg``."""
    link = draw(st.sampled_from(["iid", "gilbert_elliott", "distance"]))
    keys: dict = {"link_model": link}
    if link == "gilbert_elliott":
        keys |= {
            "ge_p_bad": draw(st.sampled_from([0.0, 0.1, 0.5, 1.0])),
            "ge_p_good": draw(st.sampled_from([0.05, 0.5, 1.0])),
            "ge_loss_good": draw(st.sampled_from([0.0, 0.2])),
            "ge_loss_bad": draw(st.sampled_from([0.7, 1.0])),
        }
    elif link == "distance":
        keys |= {
            "link_steepness": draw(st.sampled_from([0.0, 4.0, 10.0, 1e4])),
            "link_midpoint": draw(st.sampled_from([0.0, 0.5, 1.0])),
        }
    if draw(st.booleans()):
        keys |= {
            "detection_model": "exponential",
            "pod_at_zero": draw(st.sampled_from([0.3, 1.0])),
            "pod_range": draw(st.sampled_from([0.5, 2.0])),
        }
    keys["false_alarm_rate"] = draw(st.sampled_from([0.0, 0.1, 1.0]))
    keys["failure_rate"] = draw(st.sampled_from([0.0, 0.05, 1.0]))
    keys["hazard_failure_prob"] = draw(st.sampled_from([0.0, 0.5, 1.0]))
    schedule = st.lists(  # (step, drone), each drone at most once
        st.tuples(st.integers(1, cfg.max_steps), st.integers(0, cfg.n_drones - 1)),
        max_size=3,
        unique_by=lambda e: e[1],
    )
    keys["failure_schedule"] = draw(schedule)
    return keys


@given(data=st.data(), cfg=odd_configs(), seed=st.integers(0, 2**31))
@settings(max_examples=40, deadline=None)
def test_link_detection_alarm_and_failure_models_on_random_small_configs(data, cfg, seed) -> None:
    # compiled = reference on odd worlds with random models on; a failed drone never works
    # again, never moves again and has no link; victims_pct counts true detections only
    from tests.sim.test_engine_reference import assert_same_metrics, assert_same_state

    cfg = cfg.replace(**data.draw(fault_models(cfg)))
    dropout = 0.3 if cfg.link_model == "iid" else 0.0
    world, fast, ref, actions = _both_engines(cfg, seed, dropout)
    failed_at = {}
    for t in range(cfg.max_steps):
        fast.step(actions[t])
        ref.step(actions[t])
        assert_same_state(fast, ref, t + 1)
        np.testing.assert_array_equal(fast.working, ref.working)
        for i in np.flatnonzero(~fast.working):
            failed_at.setdefault(int(i), (t + 1, fast.pos[i].copy()))
            assert (fast.pos[i] == failed_at[int(i)][1]).all()  # it never moves again
            assert not fast.links[i].any() and not fast.links[:, i].any()
        for step, drone in cfg.failure_schedule:
            assert fast.working[drone] == (step > t + 1 and drone not in failed_at)
    m = fast.metrics()
    assert_same_metrics(m, ref.metrics())
    if failures_on(cfg):
        assert m["drones_lost"] == int((~fast.working).sum()) == len(failed_at)
    n_victims = len(world.victims)
    assert m["victims_pct"] == (fast.detected.sum() / n_victims * 100.0 if n_victims else 0.0)
