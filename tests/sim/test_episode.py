"""The per-run metrics of SPEC §10 (first victim step, steps to 90 % coverage, coverage
curve) on hand-built scenes with exact expected values.

Every expected number is worked out by hand from SPEC with the paper's parameters
(listed in :mod:`tests.helpers`); the scenes run through both engines (``engine_cls``).
"""

from __future__ import annotations

import numpy as np

from tests.helpers import HOVER, E, W, empty_rows, scene, started


# ====================================================================== metrics
def test_never_detected_victim_gives_max_steps(engine_cls) -> None:
    world, cfg = scene(empty_rows(9, 9, drones=[(4, 4)], victims=[(0, 0)]), max_steps=4)
    eng = started(engine_cls, world, cfg)
    for _ in range(4):
        eng.step([HOVER])
    m = eng.metrics()
    assert (m["first_victim_step"], m["first_victim_found"], m["victims_pct"]) == (4, False, 0.0)
    np.testing.assert_allclose(m["coverage_curve"], [25 / 81 * 100] * 4, rtol=1e-12)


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
