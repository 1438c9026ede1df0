"""A deep training run's record in its folder, the same for every learner (issue 13, item 4).

A learner's ``train`` holds a :class:`TrainingRun` for the whole run::

    with TrainingRun(out, fields, LOG_COLUMNS, config, tc, on_iteration) as run:
        start = run.begin(resume, force, net, optimizer, train_state)
        for it in range(start, run.iterations):
            ...                                       # rollout and update
            run.end_iteration((it + 1, (it + 1) * run.batch, ...))   # the log row
    return run.result()

It holds the folder's lock, starts the run or resumes it
(:func:`stigmarl.deep.checkpoints.start_run`; checkpoint 0 for a fresh run, the tensors read
back for a resumed one), and at the end of each iteration adds the row to ``train_log.csv``'s
text, to the TensorBoard curve (:mod:`stigmarl.deep.curves`) and to the progress callback,
then saves a checkpoint every ``checkpoint_every`` iterations and after the last. The log text
is saved with each checkpoint only, so the CSV always matches the weights beside it. An
iteration after which the network's weights are no longer finite (diverged updates) is not
recorded at all: the run stops there with a one-line :class:`~stigmarl.config.ConfigError`,
its folder keeping the last checkpoint (such weights are a model no one could load:
:func:`~stigmarl.deep.checkpoints.restore` refuses them).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from stigmarl.checkpoints import ModelError
from stigmarl.config import ConfigError, EnvConfig
from stigmarl.deep import checkpoints as ckpt
from stigmarl.deep import iteration_steps, resumed_machine_fields
from stigmarl.deep.curves import tensorboard_log
from stigmarl.io import folder_lock

if TYPE_CHECKING:
    import torch

__all__ = ["TrainResult", "TrainingRun", "log_line"]


@dataclass(frozen=True)
class TrainResult:
    """Summary of a finished run."""

    out: Path
    iterations: int
    agent_steps: int
    resumed_from: int
    wall_seconds: float
    final: dict[str, float]


def log_line(values: tuple) -> str:
    """One ``train_log.csv`` line of a log row (integers as such, floats by ``repr``)."""
    return ",".join(str(v) if isinstance(v, int) else repr(v) for v in values) + "\n"


class TrainingRun:
    """A run's folder, log, curve, progress and checkpoints (module docstring).

    Args:
        out: the run folder (locked while the ``with`` block runs).
        fields: the manifest's fields of the run (:func:`stigmarl.deep.ppo.manifest_fields`).
        columns: the log's columns; a row's first two are the iterations and agent-steps done,
            its fourth the team return (:attr:`TrainResult.final`).
        config: the env config (saved as ``config.json``).
        train_config: the learner's ``Config``: its ``num_envs`` worlds a rollout, so
            :attr:`batch` agent-steps an iteration (``max_steps x num_envs x n_drones``),
            :attr:`iterations` of them to reach its ``total_steps``, and a checkpoint after
            every ``checkpoint_every`` of them (and after the last).
        on_iteration: called with ``(agent_steps_done, agent_steps_total, row)`` after each
            iteration (progress bars), or None.
    """

    def __init__(
        self,
        out: Path,
        fields: dict[str, Any],
        columns: Sequence[str],
        config: EnvConfig,
        train_config: Any,
        on_iteration: Callable[[int, int, tuple], None] | None = None,
    ) -> None:
        self.out = Path(out)
        self.fields = fields
        self.columns = tuple(columns)
        self.config = config
        self.batch = iteration_steps(config, train_config.num_envs)
        self.iterations = -(-train_config.total_steps // self.batch)
        self.total = self.iterations * self.batch  # (total_steps rounded up to whole ones)
        self.checkpoint_every = train_config.checkpoint_every
        self.on_iteration = on_iteration
        self.start = 0
        self.log = ""
        self.last_row: tuple = ()
        self._saved: tuple = ()
        self._curves = None
        self._lock = None
        self._t0 = 0.0
        self._wall = 0.0

    def __enter__(self) -> TrainingRun:
        self._lock = folder_lock(self.out)
        self._lock.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self._wall = time.perf_counter() - self._t0 if self._t0 else 0.0
        try:
            if self._curves is not None:
                self._curves.close()
        finally:
            self._lock.__exit__(*exc)

    def begin(
        self,
        resume: bool,
        force: bool,
        network: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        train_state: dict[str, torch.Tensor] | None = None,
        *,
        bounds: Mapping[str, tuple[int, int]] | None = None,
        check: Callable[[int], None] | None = None,
        adam_from: int = 1,
    ) -> int:
        """Start the run, or resume it (``resume``; ``force`` starts over): return the
        iterations done.

        ``network``, ``optimizer`` and ``train_state`` (the learner's other training state,
        :func:`~stigmarl.deep.checkpoints.save_checkpoint`) are what each checkpoint saves:
        for a fresh run checkpoint 0 now; for a resumed one they are first read back from its
        checkpoint (``bounds``, the integer tensors' ranges,
        :func:`~stigmarl.deep.checkpoints.restore`), then ``check(iterations_done)`` may
        refuse what was read (a :class:`~stigmarl.checkpoints.ModelError`) before the
        TensorBoard curve is rewritten; a resume on another machine records both in its
        later checkpoints (:func:`~stigmarl.deep.resumed_machine_fields`). ``adam_from``:
        the first iteration with an update (1 for PPO; a Q-learner's first ones may only
        fill its buffer): a checkpoint from then on must hold Adam's state, which a resume
        without it would start afresh.
        """
        self._saved = (network, optimizer, train_state)
        manifest, self.log = ckpt.start_run(self.out, self.fields, resume, force)
        self.config.save_json(self.out / "config.json")
        if manifest is None:
            self.log = ",".join(self.columns) + "\n"
            self._save(0)
        else:
            self.start = manifest["iterations_done"]
            if self.start > self.iterations or manifest["agent_steps_done"] != (
                self.start * self.batch
            ):
                raise ModelError(
                    f"--resume: the checkpoint's iterations_done {self.start} and "
                    f"agent_steps_done {manifest['agent_steps_done']} do not fit a run of "
                    f"{self.iterations} iterations of {self.batch} agent-steps"
                )
            tensors = ckpt.read_tensors(self.out, manifest)
            if self.start >= adam_from and not any(k.startswith("adam.") for k in tensors):
                raise ModelError(  # (only checkpoints before the first update have none)
                    f"--resume: the checkpoint of iteration {self.start} holds no Adam state"
                )
            ckpt.restore(tensors, network, optimizer, "--resume", train_state, bounds)
            if check is not None:
                check(self.start)
            self.fields = {**self.fields, **resumed_machine_fields(manifest)}
        self._curves = tensorboard_log(
            self.out, self.columns, self.log, self.start * self.batch, self.total
        )
        self._t0 = time.perf_counter()
        return self.start

    def end_iteration(self, row: tuple) -> None:
        """Record an iteration's log row (its first field the iterations done): the log, the
        curve, the progress callback, and a checkpoint when one is due."""
        done = row[0]
        self._check_finite(done)
        self.last_row = row
        self.log += log_line(row)
        if self._curves is not None:
            self._curves.write(row)
        if self.on_iteration is not None:
            self.on_iteration(done * self.batch, self.total, row)
        if done % self.checkpoint_every == 0 or done == self.iterations:
            self._save(done)

    def result(self) -> TrainResult:
        """The run's summary (after the ``with`` block: its wall time is the loop's)."""
        final = {"team_return": self.last_row[3]} if self.last_row else {}
        return TrainResult(self.out, self.iterations, self.total, self.start, self._wall, final)

    def _check_finite(self, done: int) -> None:
        """Stop the run, recording nothing of iteration ``done``, when the network's weights
        are no longer finite."""
        if all(bool(p.isfinite().all()) for p in self._saved[0].parameters()):
            return
        kept = ckpt.read_manifest(self.out)["iterations_done"]
        raise ConfigError(
            f"training: the network's weights hold a NaN or an infinity after iteration "
            f"{done} (the updates diverged: a lower learning_rate may help); the folder keeps "
            f"the checkpoint of iteration {kept}"
        )

    def _save(self, done: int) -> None:
        network, optimizer, train_state = self._saved
        save = {**self.fields, "iterations_done": done, "agent_steps_done": done * self.batch}
        ckpt.save_checkpoint(self.out, save, network, optimizer, self.log, train_state)
