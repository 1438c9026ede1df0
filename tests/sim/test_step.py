"""One transition (SPEC §2–§7): sensing and deposits, moves, collisions, hazards, rewards
and communication links, on hand-built scenes with exact expected values.

Every expected number is worked out by hand from SPEC with the paper's parameters
(listed in :mod:`tests.helpers`); the scenes run through both engines (``engine_cls``).
"""

from __future__ import annotations

import numpy as np
import pytest

from stigmarl.config import EnvConfig
from stigmarl.sim.maps import generate_world
from tests.helpers import (
    COMM,
    COVERAGE,
    HOVER,
    HOVER_COST,
    LINE,
    LINE_LINKS,
    MOVE,
    RISK,
    STEPS,
    VICTIM,
    E,
    N,
    S,
    W,
    assert_terms,
    center_scene,
    decode,
    empty_rows,
    own_map,
    scene,
    started,
    terms,
    window_mask,
)


# ====================================================================== sensing and deposits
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


@pytest.mark.parametrize(
    ("offset", "seen"),
    [
        ((2, 2), True),
        ((-2, -2), True),
        ((-2, 0), True),
        ((0, 2), True),
        ((2, -1), True),
        ((3, 0), False),
        ((0, -3), False),
        ((3, 3), False),
        ((-3, 2), False),
        ((2, 3), False),
    ],
)
def test_detection_window_edge(engine_cls, offset, seen: bool) -> None:
    world, cfg = center_scene(victims=[(4 + offset[0], 4 + offset[1])])
    eng = started(engine_cls, world, cfg)
    np.testing.assert_array_equal(eng.detected, [seen])
    np.testing.assert_array_equal(eng.new_victims, [int(seen)])
    m = eng.metrics()
    assert m["first_victim_step"] == (0 if seen else cfg.max_steps)
    assert m["first_victim_found"] is seen
    assert m["victims_pct"] == (100.0 if seen else 0.0)


# ====================================================================== moves and rewards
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
    np.testing.assert_array_equal(eng.feature_values[:, 13], [float(within)] * 2)  # 1 / (N - 1)
    np.testing.assert_array_equal(eng.feature_values[:, 3], [float(within)] * 2)  # comm: 1/(N-1)
    eng.step([HOVER, HOVER])
    bonus = 0.3 if within else 0.0
    assert_terms(eng, [terms(neigh=bonus, energy=HOVER_COST)] * 2)
    assert [decode(int(s))["density"] for s in eng.state_index] == [int(within)] * 2


@pytest.mark.parametrize(
    ("drone", "obstacles", "action"),
    [
        ((4, 4), [(3, 4)], N),
        ((4, 4), [(4, 5)], E),
        ((0, 4), [], N),
        ((8, 4), [], S),
        ((4, 0), [], W),
        ((4, 8), [], E),
    ],
)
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
def test_comm_deposit_is_links_over_n_minus_1(engine_cls) -> None:
    world, cfg = scene(LINE)
    eng = started(engine_cls, world, cfg)
    np.testing.assert_array_equal(eng.links, LINE_LINKS)
    comm = np.zeros((3, 13))
    comm[0, 0], comm[0, 6], comm[0, 12] = 0.5, 1.0, 0.5
    np.testing.assert_array_equal(eng.fields[0, COMM], comm)
    np.testing.assert_array_equal(eng.feature_values[:, 3], [0.5, 1.0, 0.5])  # tau_m
    np.testing.assert_array_equal(eng.feature_values[:, 13], [0.5, 1.0, 0.5])  # rho_neigh
    assert [decode(int(s))["density"] for s in eng.state_index] == [1, 1, 1]


def test_local_mode_without_links(engine_cls) -> None:
    world, cfg = scene(LINE)
    eng = started(engine_cls, world, cfg, comm="local", dropout=1.0)
    np.testing.assert_array_equal(eng.links, np.zeros((3, 3), dtype=bool))
    for i, drone in enumerate([(0, 0), (0, 6), (0, 12)]):
        np.testing.assert_array_equal(eng.fields[i], own_map(drone, 0.0))
    # density and the neighbour bonus use physical positions and ignore dropout
    np.testing.assert_array_equal(eng.feature_values[:, 13], [0.5, 1.0, 0.5])
    eng.step([HOVER] * 3)
    assert_terms(eng, [terms(neigh=0.3, energy=HOVER_COST)] * 3)
    np.testing.assert_array_equal(eng.links, np.zeros((3, 3), dtype=bool))


def test_dropout_one_never_links(engine_cls) -> None:
    cfg = EnvConfig(
        height=12, width=12, n_drones=6, n_victims=4, n_obstacles=10, n_hazards=4, max_steps=40
    )
    world = generate_world(cfg, np.random.default_rng(4))
    eng = started(engine_cls, world, cfg, comm="local", dropout=1.0)
    rng = np.random.default_rng(5)
    for _ in range(cfg.max_steps):
        eng.step(rng.integers(0, 5, size=cfg.n_drones))
        assert not eng.links.any()
        np.testing.assert_array_equal(eng.fields[:, COMM], 0.0)
        np.testing.assert_array_equal(eng.feature_values[:, 3], 0.0)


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
