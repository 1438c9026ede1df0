"""The pheromone field update (Eq. 1, SPEC §4) and the local-comm max-merge (§6) on
hand-built scenes with exact expected values.

Every expected number is worked out by hand from SPEC with the paper's parameters
(listed in :mod:`tests.helpers`); the scenes run through both engines (``engine_cls``).
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.helpers import (
    COVERAGE,
    HOVER,
    LINE,
    LINE_LINKS,
    RISK,
    VICTIM,
    center_scene,
    empty_rows,
    own_map,
    scene,
    started,
)


# ====================================================================== Eq. (1)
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


# ====================================================================== local-comm max-merge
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
    np.testing.assert_array_equal(eng.feature_values[:, 3], [0.5, 1.0, 0.5])
