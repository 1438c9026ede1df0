"""A run's deep training job in a process of its own, so that a training worker stays small.

A worker of ``reproduce`` or of a study runs one job after another. After several deep
trainings its heap stays larger than any one of them needs: in the full ``deep`` preset the
two workers peaked at 1.47 and 1.63 GB, where one ``stigmarl train`` of the largest (MAPPO on
``patch``) peaks at 933 MB. So :func:`train_in_child` runs each deep training in a fresh
interpreter, ``python -m stigmarl.experiments.deep_job``: it reads the job as JSON on stdin,
trains into the job's model folder (continuing from its checkpoint when there is one, as
``--resume`` does) and exits, handing all its memory back; the worker waits for it. The
child dies with its worker (``PR_SET_PDEATHSIG``), as the worker dies with the runner.

The same code runs in the child as in the worker, on the same inputs (the job's env config,
training config, seed and the method's registry row), so the weights are the same bits.
A method whose learner module is the caller's ``__main__`` cannot be imported by a fresh
process: it trains in the worker as before.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import traceback
from dataclasses import fields
from pathlib import Path
from typing import Any

from stigmarl.config import EnvConfig
from stigmarl.methods import Method, get_method, method_names, register_method

__all__ = ["JobFailed", "in_child", "train_in_child"]

_ROW_SKIPPED = ("decide", "after", "memory")  # (a deep row has no kernels nor memory)


class JobFailed(Exception):
    """The child's training failed: ``error`` (``Type: message``) and its ``traceback``."""

    def __init__(self, error: str, tb: str) -> None:
        super().__init__(error)
        self.error = error
        self.traceback = tb


def in_child(row: Method) -> bool:
    """Whether ``row``'s training runs in a process of its own (a deep row whose learner a
    fresh interpreter can import)."""
    return row.deep and not (row.learner or "").startswith("__main__")


def train_in_child(
    row: Method, seed: int, env: EnvConfig, train: dict[str, Any], out: Path, resume: bool
) -> None:
    """Train deep method ``row`` into ``out`` in a fresh interpreter and wait for it.

    Raises :class:`JobFailed` with the child's error and traceback when it fails (or dies:
    then the exit code and the end of its stderr).
    """
    job = {
        "row": {f.name: getattr(row, f.name) for f in fields(row) if f.name not in _ROW_SKIPPED},
        "seed": seed,
        "env": json.loads(env.to_json(every_key=True)),  # (a map file: with its sha256)
        "train": train,
        "out": str(out),
        "resume": resume,
    }
    package_root = str(Path(__file__).resolve().parents[2])  # (this stigmarl, not another)
    path = os.environ.get("PYTHONPATH")
    child_env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [package_root, path]))}
    proc = subprocess.run(
        [sys.executable, "-m", "stigmarl.experiments.deep_job"],
        input=json.dumps(job),
        capture_output=True,
        text=True,
        env=child_env,
        check=False,
    )
    if proc.returncode == 0:
        return
    try:
        failure = json.loads(proc.stdout.strip().splitlines()[-1])
        raise JobFailed(failure["error"], failure["traceback"])
    except (IndexError, ValueError, KeyError, TypeError):
        tail = proc.stderr.strip().splitlines()[-5:]
        raise JobFailed(
            f"the deep training process exited with code {proc.returncode}",
            "\n".join(tail),
        ) from None


def _run(job: dict[str, Any]) -> None:
    values = dict(job["row"])
    for name in ("streams", "options"):
        values[name] = tuple(values[name])
    row = Method(decide=None, **values)
    if row.name not in method_names() or get_method(row.name) != row:
        register_method(row, replace=True)  # (a row the caller registered or changed)
    learner = row.learner_module()
    env = EnvConfig.from_dict(job["env"])
    learner.train(
        row.name,
        job["seed"],
        env,
        learner.Config(**job["train"]),
        Path(job["out"]),
        resume=job["resume"],
        force=True,
    )


def main() -> None:
    """The child: one job from stdin; on failure one JSON line on stdout and exit code 1."""
    from stigmarl.experiments.backends import _die_with_parent

    _die_with_parent()
    out, sys.stdout = sys.stdout, sys.stderr  # (anything the training prints: not the result)
    try:
        _run(json.loads(sys.stdin.read()))
    except Exception as exc:  # noqa: BLE001 - handed to the worker, which records it
        failure = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
        out.write(json.dumps(failure) + "\n")
        out.flush()
        sys.exit(1)


if __name__ == "__main__":
    main()
