"""Run the job grid on a backend (:mod:`~stigmarl.experiments.backends`), cache, resume, assemble.

Layout of the output folder::

    manifest.json      every job: key, kind, method, seed, condition, status, outputs
    jobs/<key>/        one folder per job; ``done.json`` is written last (commit marker)
    episodes.csv       every evaluation run (SPEC §10), in job order
    curves.npz         ``coverage`` (runs, steps), row-aligned with episodes.csv
    training/          one training log per learned or deep method and seed
    tables/ figures/ report.md report.html      (stigmarl.analysis)
    run_info.json      machine, versions, wall time per phase and per job (differs
                       between runs)
    wall_times.json    wall seconds of each finished job and of each call that ran jobs
                       here, kept across resumes (:class:`WallTimes`; differs between runs)
    .stigmarl.lock     held while a run works in the folder (io.folder_lock; removed after)

Everything but ``run_info.json``, ``wall_times.json``, the report's final "Run metadata"
section and a deep model's TensorBoard events (``jobs/<key>/model/tensorboard/``, written
when ``tensorboard`` is installed: ``tensorboard --logdir OUT/jobs``; they hold wall times) is
byte-identical between runs of the same protocol, whatever the backend or the number of
workers, and between an uninterrupted run and one killed and resumed.

A finished job is reused only after :func:`verify_job`: its ``done.json`` is well formed
and every output it lists still has the sha256 recorded there. A job that fails the check
runs again from a clean folder, and so does every job that depends on it (the evaluations
of a model trained again); stderr gets one line per such job. ``verify_only`` reports them
without changing anything.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import shutil
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from stigmarl import __version__
from stigmarl.config import FAULT_KEYS, EnvConfig, keys_set
from stigmarl.deep import load_model as load_deep_model  # (imports torch only when called)
from stigmarl.evaluation import OLD_COLUMNS, RECORD_COLUMNS, EvalResult, evaluate
from stigmarl.experiments.backends import LocalBackend, RayBackend, RunError, check_ray
from stigmarl.experiments.deep_job import JobFailed, in_child, train_here, train_in_child
from stigmarl.experiments.protocol import Job, Protocol, build_jobs
from stigmarl.io import (
    atomic_write_bytes,
    atomic_write_text,
    folder_lock,
    is_empty_folder,
    load_npz,
    parse_json,
    remove_stale_temps,
    save_npz,
    sha256_file,
)
from stigmarl.methods import compile_kernels, get_method
from stigmarl.sim.comm import Comm
from stigmarl.training import TrainConfig, load_model, train

__all__ = [
    "Damaged",
    "JobRun",
    "ReproduceResult",
    "RunOptions",
    "WallTimes",
    "execute",
    "reproduce",
    "run_jobs",
    "verify_job",
]

FORMAT = "stigmarl-reproduce"
FORMAT_VERSION = 1
JOBS_DIR = "jobs"
"""The run folder's sub-folder of job folders (``OUT/jobs/<key>/``)."""


# ---------------------------------------------------------------------- one job
def _env_from_spec(spec: dict[str, Any]) -> EnvConfig:
    values = {k: v for k, v in spec["env"].items() if k != "map_sha256"}
    return EnvConfig.from_dict(values)


DONE_KEYS = ("key", "status", "outputs", "sha256")
"""What every ``done.json`` holds (older versions also wrote ``wall_seconds``)."""


def verify_job(folder: str | Path) -> tuple[dict[str, Any] | None, str | None]:
    """Check a job folder's ``done.json`` and the outputs it lists.

    Returns ``(record, None)`` for a finished job that can be reused; ``(None, reason)`` for
    one that cannot: a damaged ``done.json`` (not JSON, not an object, a key missing, a
    status other than ``done``, another job's key, sha256 entries that do not match its
    outputs) or an output missing or changed since; ``reason`` is one line naming the file
    as ``jobs/<key>/...``. ``(None, None)`` for a job that never finished (no ``done.json``).
    """
    folder = Path(folder)
    done = folder / "done.json"
    where = f"jobs/{folder.name}"
    if not done.is_file():
        return None, None
    try:
        rec = parse_json(done.read_text())
    except ValueError:  # also bytes that are not UTF-8
        return None, f"{where}/done.json is not valid JSON"
    if not isinstance(rec, dict):
        return None, f"{where}/done.json is not a JSON object"
    missing = [k for k in DONE_KEYS if k not in rec]
    if missing:
        return None, f"{where}/done.json has no {', '.join(missing)}"
    if rec["status"] != "done":
        return None, f"{where}/done.json has status {rec['status']!r}, not 'done'"
    if rec["key"] != folder.name:
        return None, f"{where}/done.json is the record of job {rec['key']!r}"
    outputs, digests = rec["outputs"], rec["sha256"]
    if (
        not isinstance(outputs, list)
        or not outputs
        or not all(isinstance(o, str) and o for o in outputs)
    ):
        return None, f"{where}/done.json: outputs is not a list of file names"
    if any(Path(o).is_absolute() or ".." in Path(o).parts for o in outputs):
        return None, f"{where}/done.json lists an output outside its job folder"
    if (
        not isinstance(digests, dict)
        or set(digests) != set(outputs)
        or not all(isinstance(h, str) for h in digests.values())
    ):
        return None, f"{where}/done.json: its sha256 entries do not match its outputs"
    for name in outputs:
        path = folder / name
        if not path.is_file():
            return None, f"{where}/{name} is missing"
        if sha256_file(path) != digests[name]:
            return None, f"{where}/{name} does not match its sha256 in done.json"
    return rec, None


def _discard(folder: Path) -> None:
    """Delete a job folder so that its job runs again from scratch; ``done.json`` goes last,
    so a kill part way leaves a job that still fails :func:`verify_job`."""
    done = folder / "done.json"
    for child in folder.iterdir():
        if child == done:
            continue
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()
    done.unlink(missing_ok=True)
    folder.rmdir()


def _rerun_line(job: str, reason: str) -> str:
    return f"stigmarl: {job}: {reason}; running it again"


def execute(spec: dict[str, Any], key: str, jobs_dir: str) -> dict[str, Any]:
    """Run one job (in a worker process) and return its status record.

    Never raises: a failure is returned as ``{"status": "failed", "error", "traceback"}``.
    A job whose ``done.json`` passes :func:`verify_job` is not run again; one that fails it
    runs again in a clean folder (the runner has done that already for the jobs it submits).
    The record of a job run here has its ``wall_seconds``; ``done.json`` does not (it is
    byte-identical between runs).
    """
    folder = Path(jobs_dir) / key
    done = folder / "done.json"
    record, damage = verify_job(folder)
    if record is not None:
        return record
    start = time.perf_counter()
    try:
        if damage is not None:
            print(_rerun_line(f"job {key}", damage), file=sys.stderr)
            _discard(folder)
        env = _env_from_spec(spec)
        row = get_method(spec["method"])
        if spec["kind"] == "train":
            model_dir = folder / "model"
            remove_stale_temps(model_dir)  # a write cut short by a kill
            resume = (model_dir / "manifest.json").is_file()
            job = (row, spec["seed"], env, spec["train"], model_dir, resume)
            if in_child(row):  # in a process of its own (deep_job: the worker stays small)
                train_in_child(*job)
            elif row.deep:  # its learner's loop and checkpoints (stigmarl.deep), here
                train_here(*job)
            else:
                config = TrainConfig(**spec["train"])
                train(row.name, spec["seed"], env, config, model_dir, resume=resume, force=True)
            model_file = parse_json((model_dir / "manifest.json").read_text())["model_file"]
            names = ("config.json", "manifest.json", "train_log.csv", model_file)
            outputs = sorted(f"model/{name}" for name in names)
        else:
            model = None
            if spec["model"] is not None:
                model_dir = Path(jobs_dir) / spec["model"] / "model"
                model = load_deep_model(model_dir) if row.deep else load_model(model_dir)
            seeds = None if model is not None else [spec["seed"]]
            res = evaluate(
                spec["method"],
                env,
                model=model,
                maps=spec["maps"],
                eval_seed=spec["eval_seed"],
                seeds=seeds,
                comm=Comm(spec["comm"], spec["dropout"]),
            )
            folder.mkdir(parents=True, exist_ok=True)
            res.save(folder)
            outputs = ["episodes.csv", "curves.npz"]
        record = {
            "key": key,
            "status": "done",
            "outputs": outputs,
            "sha256": {o: sha256_file(folder / o) for o in outputs},
        }
        atomic_write_text(done, _dumps(record))
        return {**record, "wall_seconds": time.perf_counter() - start}
    except Exception as exc:  # noqa: BLE001 - reported with its traceback, never raised
        child = isinstance(exc, JobFailed)  # (the deep training process's own)
        return {
            "key": key,
            "status": "failed",
            "error": exc.error if child else f"{type(exc).__name__}: {exc}",
            "traceback": exc.traceback if child else traceback.format_exc(),
            "wall_seconds": time.perf_counter() - start,
        }


# ---------------------------------------------------------------------- the run
class Damaged(NamedTuple):
    """A finished job that cannot be reused, and why (see :func:`verify_job`)."""

    key: str
    label: str
    reason: str


@dataclass(frozen=True)
class RunOptions:
    """How :func:`run_jobs` runs a job graph (the command's flags)."""

    workers: int | None = None
    """Parallel jobs (default: every core)."""
    backend: str = "local"
    """``local`` (process pool) or ``ray``."""
    ray_address: str | None = None
    """A running Ray cluster (``HOST:PORT``); default a local Ray instance."""
    resume: bool = False
    """Reuse the finished jobs of an earlier run in the folder that pass :func:`verify_job`;
    the others (and their dependants) run again."""
    verify_only: bool = False
    """With ``resume``, only check the finished jobs and change nothing."""
    progress: Callable[[int, int, str], None] | None = None
    """Called with (done, total, label) as jobs finish."""

    def checked(self) -> RunOptions:
        """These options with ``workers`` filled in; :class:`RunError` for a bad flag."""
        if self.backend not in ("local", "ray"):
            raise RunError(f"--backend: unknown backend {self.backend!r} (choose from local, ray)")
        if self.ray_address and self.backend != "ray":
            raise RunError("--ray-address: needs --backend ray")
        if self.verify_only and not self.resume:
            raise RunError("--verify-only: needs --resume (it checks the run in --out)")
        workers = self.workers or os.cpu_count() or 1
        if workers < 1:
            raise RunError(f"--workers: must be >= 1, got {workers}")
        if self.backend == "ray":
            check_ray(self.ray_address)  # (before the output folder is made)
        return replace(self, workers=workers)


WALL_TIMES = "wall_times.json"


@dataclass
class WallTimes:
    """``wall_times.json``: how long each finished job and each call of a run took, kept
    across resumes, so that a run killed and resumed reports its whole time (``done.json``
    holds no time: it is byte-identical between runs).

    The file is rewritten (atomically) as each job finishes and every :attr:`EVERY` seconds
    while jobs run: a call killed part way counts up to then. A job that runs again gets its
    new time (a training job that continued a killed call's checkpoint: the time of its
    rest); a reused job keeps the time of the call that ran it. Jobs finished by a version of
    stigmarl that kept no such file have no time (:attr:`untimed`).
    """

    EVERY = 30.0
    """Seconds between rewrites of the file while no job finishes."""

    path: Path
    calls: list[float]
    """Wall seconds of each call that ran jobs into the folder, in order; this call's last."""
    jobs: dict[str, float]
    """Wall seconds of each finished job, by key."""
    started: float
    """``time.perf_counter()`` at the start of this call."""
    untimed: int = 0
    """Finished jobs reused without a recorded time."""

    @classmethod
    def begin(cls, out: Path, reused: list[str], started: float) -> WallTimes:
        """This call's times in ``out``: an earlier call's file is carried on (its calls, and
        the times of the jobs ``reused`` by key); one that cannot be read is started again
        with one stderr line."""
        path = out / WALL_TIMES
        calls: list[float] = []
        jobs: dict[str, float] = {}
        if path.is_file():  # (a new run's folder is empty)
            try:
                old = parse_json(path.read_text())
                calls = [float(c) for c in old["calls"]]
                jobs = {k: float(old["jobs"][k]) for k in reused if k in old["jobs"]}
            except (ValueError, TypeError, KeyError, AttributeError):
                print(
                    f"stigmarl: {path} cannot be read; the times of earlier calls are left out",
                    file=sys.stderr,
                )
                calls, jobs = [], {}
        return cls(path, [*calls, 0.0], jobs, started, sum(k not in jobs for k in reused))

    def record(self, key: str | None = None, seconds: float | None = None) -> float:
        """Note job ``key``'s ``seconds`` (if given) and this call's time so far, write the
        file, and return this call's time."""
        if key is not None and seconds is not None:
            self.jobs[key] = seconds
        self.calls[-1] = time.perf_counter() - self.started
        atomic_write_text(self.path, _dumps({"calls": self.calls, "jobs": self.jobs}))
        return self.calls[-1]

    def summary(self) -> dict[str, float | int]:
        """``all_calls_seconds`` (every call's wall time, summed) and ``calls`` for
        ``run_info.json``, and ``jobs_untimed`` when some job has no time."""
        out: dict[str, float | int] = {
            "all_calls_seconds": sum(self.calls),
            "calls": len(self.calls),
        }
        if self.untimed:
            out["jobs_untimed"] = self.untimed
        return out


@dataclass(frozen=True)
class JobRun:
    """Outcome of :func:`run_jobs`."""

    jobs: list[Job]
    status: dict[str, dict[str, Any]]
    """Each job's record by key (``done.json`` content, or a failed / skipped record)."""
    reused: int
    """Finished jobs reused (with ``verify_only``: that a resume would reuse)."""
    failed: list[dict[str, Any]]
    """Failed and skipped jobs' records with their ``label``, in job order."""
    damaged: list[Damaged]
    """Finished jobs found unusable, in job order (see :class:`ReproduceResult`)."""
    phases: dict[str, float]
    """``train_seconds`` and ``evaluate_seconds``: when the last job of each kind finished in
    this call; ``train_job_seconds`` and ``evaluate_job_seconds``: the finished jobs' times
    of each kind over every call, summed."""
    times: WallTimes
    """Wall time of each finished job (by key) and of each call, this one's last (its
    ``started``: ``time.perf_counter()`` at the start of the run)."""


@dataclass(frozen=True)
class ReproduceResult:
    """Outcome of :func:`reproduce`."""

    out: Path
    jobs: int
    reused: int
    """Finished jobs reused (with ``verify_only``: that a resume would reuse)."""
    failed: list[dict[str, Any]]
    phases: dict[str, float]
    damaged: list[Damaged]
    """Finished jobs found unusable, in job order: run again (with ``verify_only``: that a
    resume would run again). A job whose dependency runs again is listed with that reason."""


def _manifest(header: dict[str, Any], jobs: list[Job], status: dict[str, dict[str, Any]]) -> dict:
    """``manifest.json``: the run's ``header`` fields and every job's entry."""
    entries = []
    for job in jobs:
        rec = status.get(job.key, {"status": "pending"})
        entry = {
            "key": job.key,
            "kind": job.kind,
            "method": job.method,
            "seed": job.seed,
            **job.comm.as_dict(),
            "depends": list(job.depends),
            "status": rec["status"],
        }
        if rec["status"] == "done":
            entry["outputs"] = [f"jobs/{job.key}/{o}" for o in rec["outputs"]]
            entry["sha256"] = {f"jobs/{job.key}/{o}": h for o, h in rec["sha256"].items()}
        elif rec["status"] in ("failed", "skipped"):
            entry["error"] = rec.get("error", "")
            if "traceback" in rec:
                entry["traceback"] = rec["traceback"]
        entries.append(entry)
    return {**header, "jobs": entries}


def _reproduce_header(protocol: Protocol, env: EnvConfig, tc: TrainConfig) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "stigmarl_version": __version__,
        "protocol": protocol.to_dict(),
        "config": env.to_dict(),
        "config_hash": env.config_hash(),
        "train_config": tc.to_dict(),
    }


IDENTITY_KEYS = ("format", "study_hash")
"""Header fields that must agree for ``--resume`` to continue a run (absent = equal)."""


def _prepare(out: Path, resume: bool, keys: list[str], header: dict[str, Any]) -> None:
    """Refuse an output folder that is not new (or, with ``resume``, not a run of ``keys``
    with the same :data:`IDENTITY_KEYS` in its manifest as ``header``)."""
    if not resume:
        if not is_empty_folder(out):  # the folder holds our own lock file
            raise RunError(f"--out: {out} is not empty (use --resume to continue that run)")
        return
    manifest = out / "manifest.json"
    if not manifest.is_file():
        raise RunError(f"--resume: {out} has no manifest.json of an earlier run")
    try:
        old = parse_json(manifest.read_text())
    except ValueError:
        raise RunError(f"--resume: {manifest} is not valid JSON") from None
    if isinstance(old, dict) and "study_hash" in header and old.get("format") == header["format"]:
        if old.get("study_hash") != header["study_hash"]:
            raise RunError(f"--out: {out} holds another study (its study_hash differs)")
    jobs = old.get("jobs", []) if isinstance(old, dict) else []
    old_keys = [j.get("key") if isinstance(j, dict) else None for j in jobs]
    same = isinstance(old, dict) and all(old.get(k) == header.get(k) for k in IDENTITY_KEYS)
    if not same or old_keys != keys:
        raise RunError(
            f"--resume: {out} holds a run of another protocol or config (its job keys differ)"
        )


def _check_jobs(jobs: list[Job], jobs_dir: Path) -> tuple[dict[str, dict[str, Any]], list[Damaged]]:
    """The records of the finished jobs that can be reused, and the finished ones that cannot.

    A job is reused when it passes :func:`verify_job` and every job it depends on is reused
    (the evaluations of a model that is trained again run again too).
    """
    label = {j.key: j.label for j in jobs}
    status: dict[str, dict[str, Any]] = {}
    damaged: list[Damaged] = []
    for job in jobs:  # training jobs come first: a dependency is decided before its dependants
        record, reason = verify_job(jobs_dir / job.key)
        if record is not None:
            stale = [d for d in job.depends if d not in status]
            if not stale:
                status[job.key] = record
                continue
            reason = f"it depends on job {stale[0]} ({label[stale[0]]}), which runs again"
        if reason is not None:
            damaged.append(Damaged(job.key, job.label, reason))
    return status, damaged


def run_jobs(
    jobs: list[Job],
    out: str | Path,
    header: dict[str, Any],
    options: RunOptions,
    assemble: Callable[[JobRun], None] | None = None,
) -> JobRun:
    """Run (or resume) a job graph into ``out/jobs`` under ``out``'s lock; the one runner of
    :func:`reproduce` and :func:`stigmarl.experiments.study.run_study`.

    ``jobs`` come in dependency order (a job after the jobs it depends on), keys unique.
    ``manifest.json`` holds ``header`` and every job's state, rewritten as jobs finish. The
    whole call holds ``out``'s :func:`~stigmarl.io.folder_lock`: a second run on the same
    folder gets :class:`~stigmarl.io.FolderInUse` and changes nothing. With ``resume``, the
    earlier run's manifest must have the same :data:`IDENTITY_KEYS` and job keys; stale
    temporary files are removed and damaged jobs run again (one stderr line each). When
    every job is done, ``assemble(run)`` writes the run's own outputs, still under the lock.
    With ``options.verify_only`` nothing is run, written or removed.
    """
    out = Path(out)
    options = options.checked()
    if out.exists() and not out.is_dir():
        raise RunError(f"--out: {out} exists and is not a folder")
    with folder_lock(out):
        _prepare(out, options.resume, [j.key for j in jobs], header)
        if options.verify_only:
            status, damaged = _check_jobs(jobs, out / JOBS_DIR)
            now = time.perf_counter()
            times = WallTimes(out / WALL_TIMES, [0.0], {}, now)  # (never written)
            return JobRun(jobs, status, len(status), [], damaged, {}, times)
        run = _run(out, jobs, header, options)
        if not run.failed and assemble is not None:
            assemble(run)
        return run


def reproduce(
    protocol: Protocol,
    env: EnvConfig,
    train_config: TrainConfig,
    out: str | Path,
    options: RunOptions | None = None,
    *,
    preset_name: str = "custom",
) -> ReproduceResult:
    """Run (or resume) the protocol into ``out`` and write every output (module docstring).

    The whole call holds ``out``'s :func:`~stigmarl.io.folder_lock`: a second run on the
    same folder gets :class:`~stigmarl.io.FolderInUse` and changes nothing.

    Args:
        options: how the jobs run (:class:`RunOptions`, as for a study: workers, backend,
            Ray address, resume, verify only, progress; default ``RunOptions()``). With
            ``resume``, the finished jobs of an earlier run in ``out`` that pass
            :func:`verify_job` are reused and the others (and their dependants) run again.
            ``verify_only`` only checks them: the result's ``damaged`` lists those a resume
            would run again, ``reused`` counts the others, and nothing in ``out`` changes (no
            job runs, no file is written or removed; the lock file is gone again after the
            call). The top-level outputs (episodes.csv, curves.npz, training/, tables/,
            figures/, the report) are not checked: nothing records their sha256, and every
            resume that finishes writes them again from the jobs.
        preset_name: the preset the report names.
    """
    out = Path(out)
    options = (options or RunOptions()).checked()
    jobs = build_jobs(protocol, env, train_config)
    phases: dict[str, float] = {}

    def assemble(run: JobRun) -> None:
        phases.update(run.phases)
        run.times.record()
        phases.update(run.times.summary())  # (the report's: up to the analysis)
        t0 = time.perf_counter()
        meta = _metadata(protocol, env, train_config, preset_name, options, len(jobs), run.reused)
        meta["wall_time"] = phases
        _assemble(out, jobs, env.max_steps, meta)
        phases["analysis_seconds"] = time.perf_counter() - t0
        phases["total_seconds"] = run.times.record()
        phases.update(run.times.summary())
        meta["wall_time"] = phases
        # wall time of each job, from the call that ran it (wall_times.json)
        meta["job_seconds"] = {
            j.label: run.times.jobs[j.key] for j in jobs if j.key in run.times.jobs
        }
        atomic_write_text(out / "run_info.json", _dumps(meta))

    run = run_jobs(jobs, out, _reproduce_header(protocol, env, train_config), options, assemble)
    return ReproduceResult(
        out=out,
        jobs=len(jobs),
        reused=run.reused,
        failed=run.failed,
        phases=phases or run.phases,
        damaged=run.damaged,
    )


def _run(out: Path, jobs: list[Job], header: dict[str, Any], options: RunOptions) -> JobRun:
    """The body of :func:`run_jobs`, under the folder's lock."""
    if options.resume:
        remove_stale_temps(out, recursive=True)  # writes cut short when the run was killed
    jobs_dir = out / JOBS_DIR
    jobs_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    status, damaged = _check_jobs(jobs, jobs_dir)
    for d in damaged:
        print(_rerun_line(f"job {d.key} ({d.label})", d.reason), file=sys.stderr)
        _discard(jobs_dir / d.key)
    reused = len(status)
    times = WallTimes.begin(out, list(status), started)
    times.record()
    ledger = _Ledger(out, jobs, header, status, times, options.progress)
    ledger.write_manifest()
    todo = [j for j in jobs if j.key not in status]
    if options.progress is not None:
        options.progress(reused, len(jobs), "cached jobs")
    if todo:
        if options.backend != "ray":
            # (before the workers fork: each starts with its methods' kernels loaded)
            compile_kernels({j.method for j in todo})
        be = (
            RayBackend(options.workers, options.ray_address, execute)
            if options.backend == "ray"
            else LocalBackend(options.workers, execute)
        )
        try:
            _schedule(be, todo, ledger)
        except BaseException:
            be.close(abort=True)
            raise
        be.close()
    failed = [
        dict(status[j.key], label=j.label)
        for j in jobs
        if status[j.key]["status"] in ("failed", "skipped")
    ]
    phases = {
        "train_seconds": ledger.phase_end.get("train", 0.0),
        "evaluate_seconds": ledger.phase_end.get("eval", 0.0),
    }
    # every finished job's time by kind, over every call (worker-seconds: a resumed run's
    # phases above are its last call's)
    for kind, name in (("train", "train_job_seconds"), ("eval", "evaluate_job_seconds")):
        phases[name] = sum(times.jobs.get(j.key, 0.0) for j in jobs if j.kind == kind)
    return JobRun(jobs, status, reused, failed, damaged, phases, times)


def _dumps(obj: Any) -> str:
    return json.dumps(obj, indent=2, sort_keys=True) + "\n"


@dataclass
class _Ledger:
    """What a call of :func:`run_jobs` records as its jobs finish (by :func:`_schedule`)."""

    out: Path
    jobs: list[Job]
    header: dict[str, Any]
    status: dict[str, dict[str, Any]]
    """Each finished job's record by key (reused, done, failed or skipped)."""
    times: WallTimes
    progress: Callable[[int, int, str], None] | None
    phase_end: dict[str, float] = field(default_factory=dict)
    """Seconds into the call when the last job of each kind (``train``, ``eval``) ended."""

    def write_manifest(self) -> None:
        atomic_write_text(
            self.out / "manifest.json", _dumps(_manifest(self.header, self.jobs, self.status))
        )


def _schedule(be: LocalBackend | RayBackend, todo: list[Job], ledger: _Ledger) -> None:
    """Submit jobs as their dependencies finish; record each outcome in the ledger and the
    manifest.

    At most ``be.workers`` jobs are in flight, so a job is only lost with the worker that
    runs it. When a worker dies (a broken pool: an OOM kill, a crash in compiled code) the
    jobs that were running are re-run one at a time on a fresh pool: a job that breaks it
    then is the one at fault and is marked failed; the others finish.
    """
    from concurrent.futures.process import BrokenProcessPool

    status, times, jobs_dir = ledger.status, ledger.times, str(ledger.out / JOBS_DIR)
    waiting = list(todo)
    running: dict[Any, Job] = {}
    suspects: list[Job] = []  # were running when a worker died; re-run alone
    n_done = len(status)

    def ready(job: Job) -> bool:
        return all(status.get(d, {}).get("status") == "done" for d in job.depends)

    def blocked(job: Job) -> bool:
        return any(status.get(d, {}).get("status") in ("failed", "skipped") for d in job.depends)

    def finish(job: Job, rec: dict[str, Any]) -> None:
        nonlocal n_done
        status[job.key] = rec
        n_done += 1
        if rec["status"] == "failed":
            print(
                f"stigmarl: job {job.key} ({job.label}) failed: {rec['error']}\n"
                f"{rec.get('traceback', '')}",
                file=sys.stderr,
                end="",
            )
        if rec["status"] == "done":
            times.record(job.key, rec.get("wall_seconds"))
        left = [j for j in waiting + suspects + list(running.values()) if j.kind == job.kind]
        if not left:
            ledger.phase_end[job.kind] = time.perf_counter() - times.started
        if ledger.progress is not None:
            ledger.progress(n_done, len(ledger.jobs), job.label)

    while waiting or running or suspects:
        for job in [j for j in waiting if blocked(j)]:
            waiting.remove(job)
            finish(
                job, {"key": job.key, "status": "skipped", "error": "a job it depends on failed"}
            )
        if suspects:
            if not running:
                job = suspects.pop(0)
                running[be.submit(job.spec, job.key, jobs_dir)] = job
        else:
            for job in [j for j in waiting if ready(j)][: max(0, be.workers - len(running))]:
                waiting.remove(job)
                running[be.submit(job.spec, job.key, jobs_dir)] = job
        if not running:
            continue
        alone = len(running) == 1
        finished, _ = be.wait(list(running), timeout=WallTimes.EVERY)
        if not finished:  # long jobs: this call's time so far, in case it is killed
            times.record()
            continue
        broken = False
        for fut in finished:
            job = running.pop(fut)
            try:
                rec = be.result(fut)
            except BrokenProcessPool as exc:
                broken = True
                if not alone:  # which of the running jobs killed its worker is unknown
                    suspects.append(job)
                    continue
                rec = {
                    "key": job.key,
                    "status": "failed",
                    "error": f"its worker died ({type(exc).__name__}: {exc})",
                }
            except Exception as exc:  # noqa: BLE001 - e.g. a Ray worker crash for this task
                rec = {
                    "key": job.key,
                    "status": "failed",
                    "error": f"its worker died ({type(exc).__name__}: {exc})",
                    "traceback": traceback.format_exc(),
                }
            finish(job, rec)
        if broken:  # every job still on the broken pool is lost with it
            suspects.extend(running.values())
            running.clear()
            be.restart()
        ledger.write_manifest()


def _read_records(path: Path) -> list[dict[str, Any]]:
    """The runs of an ``episodes.csv``, typed; the columns of earlier files (``train_seed``,
    ``map_seed``, e.g. in the job folders of a run being resumed) under their current names."""
    rows = []
    with path.open(newline="") as fh:
        for rec in csv.DictReader(fh):
            row: dict[str, Any] = {OLD_COLUMNS.get(k, k): v for k, v in rec.items()}
            for k in (
                "run_seed",
                "map_index",
                "first_victim_step",
                "steps_to_90_coverage",
                "collisions",
                "hazard_entries",
            ):
                row[k] = int(row[k])
            for k in ("dropout", "coverage_pct", "victims_pct", "team_return"):
                row[k] = float(row[k])
            row["first_victim_found"] = row["first_victim_found"] == "True"
            for k in ("false_alarms", "drones_lost"):
                if k in row:
                    row[k] = int(row[k])
            if "coverage_at_first_failure" in row:
                v = row["coverage_at_first_failure"]
                row["coverage_at_first_failure"] = float(v) if v else None
            rows.append(row)
    return rows


def _assemble(out: Path, jobs: list[Job], max_steps: int, meta: dict[str, Any]) -> None:
    """Write episodes.csv, curves.npz, training logs and the analysis outputs (the report's
    run metadata ``meta``) from the finished jobs of ``out`` (episodes of ``max_steps``)."""
    jobs_dir = out / JOBS_DIR
    records: list[dict[str, Any]] = []
    curves: list[np.ndarray] = []
    text = io.StringIO()
    header = None  # every evaluation of one protocol has the same columns (one env config)
    train_logs: dict[tuple[str, int], np.ndarray] = {}
    deep_logs: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
    (out / "training").mkdir(exist_ok=True)
    for job in jobs:
        folder = jobs_dir / job.key
        if job.kind == "train":
            log = (folder / "model" / "train_log.csv").read_bytes()
            atomic_write_bytes(out / "training" / f"{job.method}-seed{job.seed}.csv", log)
            rows = list(csv.DictReader(io.StringIO(log.decode())))
            returns = np.array([float(r["team_return"]) for r in rows])
            if get_method(job.method).deep:  # one row per iteration, by agent-steps
                steps = np.array([int(r["agent_steps"]) for r in rows], dtype=np.int64)
                deep_logs[job.method, job.seed] = (steps, returns)
            else:  # one row per training episode
                train_logs[job.method, job.seed] = returns
            continue
        lines = (folder / "episodes.csv").read_text().splitlines(keepends=True)
        if header is None:  # (the current names of columns an earlier version named)
            header = ",".join(OLD_COLUMNS.get(c, c) for c in lines[0].rstrip("\n").split(","))
            text.write(header + "\n")
        text.write("".join(lines[1:]))
        records.extend(_read_records(folder / "episodes.csv"))
        curves.append(load_npz(folder / "curves.npz")["coverage"])
    if header is None:
        text.write(",".join(RECORD_COLUMNS) + "\n")
    atomic_write_text(out / "episodes.csv", text.getvalue())
    all_curves = np.concatenate(curves) if curves else np.zeros((0, max_steps))
    save_npz(out / "curves.npz", {"coverage": all_curves})
    from stigmarl.analysis.report import write_report

    write_report(out, records, all_curves, train_logs, meta, deep_logs=deep_logs)


RECORDED_VERSIONS = (
    *("numpy", "numba", "scipy", "matplotlib", "pettingzoo", "gymnasium", "ray"),
    *("torch", "safetensors"),  # (the deep learners' bits depend on torch's version)
)
"""The distributions whose installed versions a run's metadata records (those installed)."""


def _metadata(
    protocol: Protocol,
    env: EnvConfig,
    tc: TrainConfig,
    preset_name: str,
    options: RunOptions,
    n_jobs: int,
    reused: int,
) -> dict[str, Any]:
    """The report's run metadata: what ran (preset, protocol, configs), on what (versions,
    machine) and how (backend, workers, jobs run and reused)."""
    from importlib import metadata as md

    from stigmarl.deep import cpu_kernels  # (no torch: the CPU's vector instructions)

    versions = {"python": platform.python_version(), "stigmarl": __version__}
    for dist in RECORDED_VERSIONS:
        try:
            versions[dist] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    faults = {k: getattr(env, k) for k in keys_set(env, FAULT_KEYS)}
    return {
        "preset": preset_name,
        "protocol": protocol.to_dict(),
        "config_hash": env.config_hash(),
        # (config_hash leaves the fault keys out: the models train without them)
        **({"fault_models": faults} if faults else {}),
        "train_config": tc.to_dict(),
        "versions": versions,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.machine(),
            "cpus": os.cpu_count(),
            "cpu_kernels": cpu_kernels(),  # (a deep conv learner's bits depend on it)
        },
        "backend": options.backend,
        "workers": options.workers,
        "jobs": n_jobs,
        "jobs_reused": reused,
    }


def job_records(result_dir: str | Path) -> EvalResult:
    """Read a finished run's ``episodes.csv`` and ``curves.npz`` back as an EvalResult."""
    result_dir = Path(result_dir)
    return EvalResult(
        records=_read_records(result_dir / "episodes.csv"),
        curves=load_npz(result_dir / "curves.npz")["coverage"],
    )
