"""Training curves in TensorBoard: the CSV's rows as scalars against agent-steps, a resumed
run's curve without the rows a stopped run logged past its checkpoint, none without the
package."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("tensorboard")

from tensorboard.backend.event_processing.event_accumulator import (  # noqa: E402
    EventAccumulator,
)

from stigmarl.config import preset  # noqa: E402
from stigmarl.deep import curves, ippo, iql, qmix, vdn  # noqa: E402

SMOKE = preset("smoke")
BATCH = SMOKE.max_steps * 16 * SMOKE.n_drones  # agent-steps of one iteration


class Stop(Exception):
    pass


def _train(out: Path, iterations: int, **kw) -> None:
    tc = ippo.Config(total_steps=iterations * BATCH, checkpoint_every=1)
    ippo.train("ippo", 0, SMOKE, tc, out, **kw)


def _csv(out: Path) -> dict[str, list[float]]:
    with (out / "train_log.csv").open() as f:
        rows = list(csv.DictReader(f))
    return {k: [float(r[k]) for r in rows] for k in rows[0]}


def _board(out: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(out / curves.TENSORBOARD_DIR))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _want(log: dict[str, list[float]]) -> dict[str, list[tuple[int, float]]]:
    steps = [int(s) for s in log["agent_steps"]]

    def near(v: float):  # noqa: ANN202 - (TensorBoard keeps float32)
        return pytest.approx(v, rel=1e-6, abs=1e-30, nan_ok=True)

    return {
        f"train/{k}": [(s, near(v)) for s, v in zip(steps, vals, strict=True)]
        for k, vals in log.items()
        if k != "agent_steps"
    }


def test_every_log_column_is_a_scalar_against_agent_steps(tmp_path):
    _train(tmp_path, 2)
    log = _csv(tmp_path)
    assert log["agent_steps"] == [BATCH, 2 * BATCH]
    board = _board(tmp_path)
    assert set(board) == {f"train/{c}" for c in ippo.LOG_COLUMNS if c != "agent_steps"}
    assert board == _want(log)


def test_iql_logs_its_own_columns(tmp_path):
    # (before its first update, at 10,000 agent-steps, its losses are NaN in both)
    iql.train("iql", 0, SMOKE, iql.Config(total_steps=2 * BATCH), tmp_path)
    log = _csv(tmp_path)
    board = _board(tmp_path)
    assert set(board) == {f"train/{c}" for c in iql.LOG_COLUMNS if c != "agent_steps"}
    assert board == _want(log)


@pytest.mark.parametrize("module", [qmix, vdn], ids=["qmix", "vdn"])
def test_qmix_and_vdn_log_iql_columns(tmp_path, module):
    # (updates from the second iteration: real losses and Q_tot means in the curves)
    tc = module.Config(total_steps=2 * BATCH, buffer_size=2000, learning_starts=BATCH + 1)
    module.train(module.__name__.rsplit(".", 1)[1], 0, SMOKE, tc, tmp_path)
    log = _csv(tmp_path)
    board = _board(tmp_path)
    assert set(board) == {f"train/{c}" for c in iql.LOG_COLUMNS if c != "agent_steps"}
    assert board == _want(log)


def test_a_resumed_run_drops_the_rows_past_its_checkpoint(tmp_path):
    def stop_after_two(done, total, row):
        if row[0] == 2:  # iteration 2 logged (CSV row in memory, TensorBoard written) ...
            raise Stop  # ... and not checkpointed

    with pytest.raises(Stop):
        _train(tmp_path, 3, on_iteration=stop_after_two)
    _train(tmp_path, 3, resume=True)
    log = _csv(tmp_path)
    assert log["iteration"] == [1, 2, 3]
    assert _board(tmp_path) == _want(log)  # iteration 2 once: the resumed run's


@pytest.mark.parametrize("learner", ["ippo", "iql", "qmix"])
def test_a_resume_of_a_finished_run_adds_no_events_file(tmp_path, learner):
    module = {"ippo": ippo, "iql": iql, "qmix": qmix}[learner]
    tc = module.Config(total_steps=BATCH, checkpoint_every=1)
    module.train(learner, 0, SMOKE, tc, tmp_path)
    board = tmp_path / curves.TENSORBOARD_DIR
    before = sorted(p.name for p in board.iterdir())
    module.train(learner, 0, SMOKE, tc, tmp_path, resume=True)
    assert sorted(p.name for p in board.iterdir()) == before and len(before) == 1


def _last_in_order(out: Path) -> None:
    """Rename the run's events file to sort after any later one (TensorBoard reads a folder's
    files in name order; two written in the same second of one process can sort backwards)."""
    (old,) = (out / curves.TENSORBOARD_DIR).iterdir()
    old.rename(old.with_name("events.out.tfevents.9999999999.host.1.0"))


def _wall_times(out: Path) -> dict[tuple[str, int], float]:
    acc = EventAccumulator(str(out / curves.TENSORBOARD_DIR))
    acc.Reload()
    return {(t, e.step): e.wall_time for t in acc.Tags()["scalars"] for e in acc.Scalars(t)}


@pytest.mark.parametrize("out_of_order", [False, True], ids=["in-order", "out-of-order"])
def test_a_forced_run_starts_a_new_curve(tmp_path, out_of_order):
    _train(tmp_path, 2)
    if out_of_order:
        _last_in_order(tmp_path)
    _train(tmp_path, 1, force=True)
    board = _board(tmp_path)
    assert [s for s, _ in board["train/team_return"]] == [BATCH]
    assert len(list((tmp_path / curves.TENSORBOARD_DIR).iterdir())) == 1


def test_a_resume_keeps_its_rows_in_one_file_at_their_wall_times(tmp_path):
    def stop_after_two(done, total, row):
        if row[0] == 2:
            raise Stop

    with pytest.raises(Stop):
        _train(tmp_path, 3, on_iteration=stop_after_two)
    first = _wall_times(tmp_path)
    _last_in_order(tmp_path)  # the stopped run's file read last: no curve of its own
    _train(tmp_path, 3, resume=True)
    log = _csv(tmp_path)
    assert _board(tmp_path) == _want(log)
    assert len(list((tmp_path / curves.TENSORBOARD_DIR).iterdir())) == 1
    now = _wall_times(tmp_path)
    kept = {k: v for k, v in now.items() if k[1] == BATCH}  # iteration 1, before the checkpoint
    assert kept and kept == {k: first[k] for k in kept}
    assert all(now[k] > first[k] for k in now if k[1] == 2 * BATCH)  # iteration 2 trained again


def test_without_tensorboard_only_the_csv(tmp_path, monkeypatch):
    real = curves.importlib.util.find_spec
    monkeypatch.setattr(
        curves.importlib.util,
        "find_spec",
        lambda name, *a: None if name == "tensorboard" else real(name, *a),
    )
    _train(tmp_path, 1)
    assert (tmp_path / "train_log.csv").is_file()
    assert not (tmp_path / curves.TENSORBOARD_DIR).exists()
