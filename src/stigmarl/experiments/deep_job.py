"""A run's deep training job in a process of its own, so that a training worker stays small.

A worker of ``reproduce`` or of a study runs one job after another. After several deep
trainings its heap stays larger than any one of them needs: in the full ``deep`` preset the
two workers peaked at 1.47 and 1.63 GB, where one ``stigmarl train`` of the largest (MAPPO
on ``patch``) peaks at 0.84-0.95 GiB (880,324-998,896 KiB) over its 2 M agent-steps. So
:func:`train_in_child` runs each deep training in a fresh interpreter on the worker's
``sys.path`` (:data:`CHILD_CODE`): it reads the job as JSON on stdin, trains into the job's
model folder (continuing from its checkpoint when there is one, as ``--resume`` does) and
exits, handing all its memory back; the worker waits for it. The child's stdout and stderr
go to the worker's stderr; a failure comes back as JSON in a temporary file. On Linux the
child dies with its worker (``PR_SET_PDEATHSIG``), as the worker dies with the runner.

The same code runs in the child as in the worker, on the same inputs (the job's env config,
training config, seed and the method's registry row), so the weights are the same bits.
Settings a caller changed in a module at run time (e.g. ``stigmarl.deep.iql.REPLAY_LIMIT``)
do not reach the child; a method whose learner module is the caller's ``__main__``, which a
fresh process cannot import, trains in the worker as before.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import fields
from importlib import import_module
from pathlib import Path
from typing import Any

from stigmarl.config import EnvConfig
from stigmarl.methods import Method, get_method, method_names, register_method

__all__ = ["CHILD_CODE", "JobFailed", "in_child", "start_seconds", "train_here", "train_in_child"]

_ROW_SKIPPED = ("decide", "after", "memory")  # (a deep row has no kernels nor memory)

CHILD_CODE = (
    "import json, sys; sys.path[:0] = json.loads(sys.argv[1]); "
    "from stigmarl.experiments.deep_job import main; main(sys.argv[2], int(sys.argv[3]))"
)
"""What the child runs (``python -c``): the worker's ``sys.path`` first, then :func:`main`
(a module the package imports, so not run with ``-m``)."""


class JobFailed(Exception):
    """The child's training failed: ``error`` (``Type: message``) and its ``traceback``."""

    def __init__(self, error: str, tb: str) -> None:
        super().__init__(error)
        self.error = error
        self.traceback = tb


def in_child(row: Method) -> bool:
    """Whether ``row``'s training runs in a process of its own: a deep row whose learner is
    not the caller's ``__main__``."""
    return row.deep and not (row.learner or "").startswith("__main__")


def _child(job: dict[str, Any], result: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", CHILD_CODE, json.dumps(sys.path), str(result), str(os.getpid())],
        input=json.dumps(job).encode(),
        stdout=2,  # (to stderr: the result is in the file, and the worker's stdout is the run's)
        check=False,
    )


def train_in_child(
    row: Method, seed: int, env: EnvConfig, train: dict[str, Any], out: Path, resume: bool
) -> None:
    """Train deep method ``row`` into ``out`` in a fresh interpreter and wait for it.

    Raises :class:`JobFailed` with the child's error and traceback when it fails, or with its
    exit code or signal when it dies without a word.
    """
    job = {
        "row": {f.name: getattr(row, f.name) for f in fields(row) if f.name not in _ROW_SKIPPED},
        "seed": seed,
        "env": json.loads(env.to_json(every_key=True)),  # (a map file: with its sha256)
        "train": train,
        "out": str(out),
        "resume": resume,
    }
    with tempfile.TemporaryDirectory(prefix="stigmarl-deep-job-") as tmp:
        result = Path(tmp) / "failure.json"
        proc = _child(job, result)
        if proc.returncode == 0:
            return
        if result.is_file():
            failure = json.loads(result.read_text(encoding="utf-8"))
            raise JobFailed(failure["error"], failure["traceback"])
    code = proc.returncode
    how = f"exited with code {code}"
    if code < 0:
        name = signal.Signals(-code).name if -code in signal.valid_signals() else str(-code)
        how = f"was killed by {name}" + (" (out of memory?)" if -code == signal.SIGKILL else "")
    raise JobFailed(f"the deep training process {how}", "(its output is above, on stderr)")


def start_seconds(row: Method) -> float:
    """Wall seconds a child takes to start and import ``row``'s learner (what each deep
    training job pays on top of its training: a study's ``--dry-run`` adds it), measured once
    per learner module in a process."""
    return _start_seconds(row.learner)


@functools.cache
def _start_seconds(learner: str) -> float:
    with tempfile.TemporaryDirectory(prefix="stigmarl-deep-job-") as tmp:
        t0 = time.perf_counter()
        proc = _child({"probe": learner}, Path(tmp) / "failure.json")
        seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise JobFailed(f"the deep training process exited with code {proc.returncode}", "")
    return seconds


def _run(job: dict[str, Any]) -> None:
    if "probe" in job:
        import_module(job["probe"])
        return
    values = dict(job["row"])
    for name in ("streams", "options"):
        values[name] = tuple(values[name])
    row = Method(decide=None, **values)
    if row.name not in method_names() or get_method(row.name) != row:
        register_method(row, replace=True)  # (a row the caller registered or changed)
    env = EnvConfig.from_dict(job["env"])
    train_here(row, job["seed"], env, job["train"], Path(job["out"]), job["resume"])


def train_here(
    row: Method, seed: int, env: EnvConfig, train: dict[str, Any], out: Path, resume: bool
) -> None:
    """Train deep method ``row`` into ``out`` in this process (arguments as
    :func:`train_in_child`): what the child runs, and a worker for a learner it cannot hand
    to one (:func:`in_child`)."""
    learner = row.learner_module()
    config = learner.Config(**train)
    learner.train(row.name, seed, env, config, out, resume=resume, force=True)


def main(result: str, parent: int) -> None:
    """The child (:data:`CHILD_CODE`): one job from stdin; on failure its error and traceback
    as JSON in the file ``result`` and exit code 1."""
    from stigmarl._child import die_with_parent

    die_with_parent(parent)
    try:
        _run(json.loads(sys.stdin.read()))
    except Exception as exc:  # noqa: BLE001 - handed to the worker, which records it
        failure = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
        Path(result).write_text(json.dumps(failure), encoding="utf-8")
        sys.exit(1)
