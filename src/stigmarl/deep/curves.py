"""Training curves to TensorBoard, when the ``tensorboard`` package is installed (issue 13,
item 4; ``pip install 'stigmarl[tensorboard]'``).

Every deep learner logs one row per iteration to ``train_log.csv``, which is saved with each
checkpoint (atomically, so it always matches the weights). :class:`TensorBoardLog` writes the
same rows as TensorBoard scalars, ``train/<column>`` against the ``agent_steps`` column, into
``DIR/tensorboard`` (torch's ``SummaryWriter``: TensorBoard's own event-file format, appended
as it goes, not a file of ours). A run starts a new events file holding the rows of the log
it starts from (none for a fresh or ``--force`` run; a resumed run's up to its checkpoint,
each at its first wall time) and then deletes the earlier files, so TensorBoard shows the
CSV's curve. (TensorBoard's own purge step was the first way: it relies on files sorting in
the order they were written, and two in the same second of one process sort by a counter as
text, ``...9`` after ``...10``.) A TensorBoard left running while a run is resumed keeps
what it read from the deleted file: restart it to see the resumed curve. The event files
hold wall times and are not part of the bit-identical outputs (weights, manifest,
``train_log.csv``).
"""

from __future__ import annotations

import csv
import importlib.util
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["TENSORBOARD_DIR", "TensorBoardLog", "tensorboard_log"]

TENSORBOARD_DIR = "tensorboard"
"""The run folder's sub-folder of TensorBoard event files."""


class TensorBoardLog:
    """A run's log rows as TensorBoard scalars (module docstring).

    Args:
        out: the run folder.
        columns: the log's column names (one of them ``agent_steps``, the x axis).
        log: the ``train_log.csv`` text the run starts from (header and kept rows; empty or
            the header alone for a fresh run).
    """

    def __init__(self, out: Path, columns: Sequence[str], log: str) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.columns = tuple(columns)
        self._x = self.columns.index("agent_steps")
        board = Path(out) / TENSORBOARD_DIR
        earlier = sorted(board.glob("*tfevents*")) if board.is_dir() else []
        wall_times = _wall_times(earlier)
        self._writer = SummaryWriter(str(board))
        for row in list(csv.reader(io.StringIO(log)))[1:]:
            self._add(row, wall_times)
        for path in earlier:  # after the kept rows are on disk: a kill here loses none
            path.unlink()

    def write(self, row: Sequence[Any]) -> None:
        """One log row (``columns`` order), now."""
        self._add(row, {})

    def _add(self, row: Sequence[Any], wall_times: Mapping[tuple[str, int], float]) -> None:
        """``row`` at the wall times ``wall_times[(tag, step)]`` (now for a scalar not in it)."""
        step = int(row[self._x])
        for name, value in zip(self.columns, row, strict=True):
            if name != "agent_steps":
                tag = f"train/{name}"
                when = wall_times.get((tag, step))
                self._writer.add_scalar(tag, float(value), step, walltime=when)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def _wall_times(files: Sequence[Path]) -> dict[tuple[str, int], float]:
    """``(tag, step) -> wall time`` of the scalars in TensorBoard event ``files``, a later
    file's in name order over an earlier one's. Two files hold the same row only when a run
    was killed between writing its file and deleting the earlier ones (the same first wall
    time in both), or in a folder of an earlier version (a stopped run's rows past its
    checkpoint: only their wall times can then be off, never a value: values are the CSV's)."""
    from tensorboard.backend.event_processing.event_accumulator import (
        SCALARS,
        EventAccumulator,
    )

    found: dict[tuple[str, int], float] = {}
    for path in files:
        events = EventAccumulator(str(path), size_guidance={SCALARS: 0})  # 0: keep all
        events.Reload()
        for tag in events.Tags()[SCALARS]:
            found.update(((tag, e.step), e.wall_time) for e in events.Scalars(tag))
    return found


def tensorboard_log(
    out: Path, columns: Sequence[str], log: str, steps_done: int, steps_total: int
) -> TensorBoardLog | None:
    """A :class:`TensorBoardLog` of the run in ``out`` starting from the log text ``log``,
    or None when ``tensorboard`` is not installed (the CSV is then the only curve) or no step
    is left to train (``steps_done >= steps_total``: a resume of a finished run, no new
    events file)."""
    if importlib.util.find_spec("tensorboard") is None or steps_done >= steps_total:
        return None
    return TensorBoardLog(out, columns, log)
