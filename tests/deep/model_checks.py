"""Checks every trained deep model passes, whatever its learner: evaluation, the
``evaluate`` command and replay (each learner's tests call them on a model of their own)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from stigmarl.checkpoints import ModelError
from stigmarl.cli import main
from stigmarl.config import preset
from stigmarl.evaluation import RECORD_COLUMNS, evaluate

SMOKE = preset("smoke")


def assert_evaluation_is_paired(method: str, model: Any) -> None:
    """``method``'s evaluation of ``model`` on the smoke maps: each run independent of the
    others (the first two of three maps are those of two), the record columns first, the
    method named in each row, and a world of another drone count refused."""
    a = evaluate(method, SMOKE, model=model, maps=3)
    b = evaluate(method, SMOKE, model=model, maps=2)
    assert a.records[:2] == b.records  # a run does not depend on the other runs
    assert list(a.records[0])[: len(RECORD_COLUMNS)] == list(RECORD_COLUMNS)
    assert [r["method"] for r in a.records] == [method] * 3
    assert a.curves.shape == (3, SMOKE.max_steps)
    with pytest.raises(ModelError, match="drone count differs"):
        evaluate(method, preset("paper"), model=model, maps=1)


def assert_evaluate_command_writes_episodes(method: str, run: Path, out: Path) -> None:
    """``stigmarl evaluate --method METHOD --model RUN --maps 3 --out OUT``: an
    ``episodes.csv`` of 3 runs of ``method`` with the record columns first."""
    args = ["evaluate", "--method", method, "--model", str(run), "--maps", "3", "--out", str(out)]
    assert main(args) == 0
    rows = (out / "episodes.csv").read_text().splitlines()
    assert rows[0].split(",")[: len(RECORD_COLUMNS)] == list(RECORD_COLUMNS) and len(rows) == 4
    assert rows[1].split(",")[0] == method


def assert_replay_matches_evaluation(method: str, model: Any) -> None:
    """A replay of map 1 of 2 re-simulates the evaluation's run: the same metrics."""
    from stigmarl import replay as rp

    record = evaluate(method, SMOKE, model=model, maps=2).records[1]
    episode = rp.simulate(rp.make_spec(method, SMOKE, model=model, map_index=1, maps=2))
    for key in ("coverage_pct", "victims_pct", "collisions", "team_return"):
        assert episode.metrics[key] == record[key], key
