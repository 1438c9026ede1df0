"""Training curves to TensorBoard, when the ``tensorboard`` package is installed (issue 13,
item 4; ``pip install 'stigmarl[tensorboard]'``).

Every deep learner logs one row per iteration to ``train_log.csv``, which is saved with each
checkpoint (atomically, so it always matches the weights). :class:`TensorBoardLog` writes the
same rows as TensorBoard scalars, ``train/<column>`` against the ``agent_steps`` column, into
``DIR/tensorboard`` (torch's ``SummaryWriter``: TensorBoard's own event-file format, appended
as it goes, not a file of ours). A resumed run purges the events past its checkpoint (the
ones a killed run wrote after it), a fresh or ``--force`` run every earlier event, so
TensorBoard shows the CSV's curve. The event files hold wall times and are not part of the
bit-identical outputs (weights, manifest, ``train_log.csv``).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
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
        steps_done: agent-steps of the checkpoint the run starts from (0: a fresh run).
    """

    def __init__(self, out: Path, columns: Sequence[str], steps_done: int) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.columns = tuple(columns)
        self._x = self.columns.index("agent_steps")
        # events at or past the purge step, left by an earlier run, are dropped by TensorBoard
        self._writer = SummaryWriter(str(Path(out) / TENSORBOARD_DIR), purge_step=steps_done + 1)

    def write(self, row: Sequence[Any]) -> None:
        """One log row (``columns`` order)."""
        step = int(row[self._x])
        for name, value in zip(self.columns, row, strict=True):
            if name != "agent_steps":
                self._writer.add_scalar(f"train/{name}", float(value), step)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def tensorboard_log(
    out: Path, columns: Sequence[str], steps_done: int, steps_total: int
) -> TensorBoardLog | None:
    """A :class:`TensorBoardLog` of the run in ``out``, or None when ``tensorboard`` is not
    installed (the CSV is then the only curve) or no step is left to train (a resume of a
    finished run: no new, empty events file)."""
    if importlib.util.find_spec("tensorboard") is None or steps_done >= steps_total:
        return None
    return TensorBoardLog(out, columns, steps_done)
