"""Run the job grid on a backend (:mod:`~stigmarl.experiments.backends`), cache, resume, assemble.

Layout of the output folder::

    manifest.json      every job: key, kind, method, seed, condition, status, outputs
    jobs/<key>/        one folder per job; ``done.json`` is written last (commit marker)
    episodes.csv       every evaluation run (SPEC §10), in job order
    curves.npz         ``coverage`` (runs, steps), row-aligned with episodes.csv
    training/          one training log per learned method and seed
    tables/ figures/ report.md report.html      (stigmarl.analysis)
    run_info.json      machine, versions and wall time per phase (differs between runs)

Everything but ``run_info.json`` and the report's final "Run metadata" section is
byte-identical between runs of the same protocol, whatever the backend or the number of
workers, and between an uninterrupted run and one killed and resumed.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stigmarl import __version__
from stigmarl.config import EnvConfig
from stigmarl.evaluation import OLD_COLUMNS, RECORD_COLUMNS, EvalResult, evaluate
from stigmarl.experiments.backends import LocalBackend, RayBackend, RunError
from stigmarl.experiments.protocol import Job, Protocol, build_jobs
from stigmarl.io import (
    atomic_write_bytes,
    atomic_write_text,
    load_npz,
    remove_stale_temps,
    save_npz,
    sha256_file,
)
from stigmarl.sim.comm import Comm
from stigmarl.training import TrainConfig, load_model, train

__all__ = ["ReproduceResult", "execute", "reproduce"]

FORMAT = "stigmarl-reproduce"
FORMAT_VERSION = 1


# ---------------------------------------------------------------------- one job
def _env_from_spec(spec: dict[str, Any]) -> EnvConfig:
    values = {k: v for k, v in spec["env"].items() if k != "map_sha256"}
    return EnvConfig.from_dict(values)


def execute(spec: dict[str, Any], key: str, jobs_dir: str) -> dict[str, Any]:
    """Run one job (in a worker process) and return its status record.

    Never raises: a failure is returned as ``{"status": "failed", "error", "traceback"}``.
    A job whose ``done.json`` exists is not run again.
    """
    folder = Path(jobs_dir) / key
    done = folder / "done.json"
    if done.is_file():
        return json.loads(done.read_text())
    start = time.perf_counter()
    try:
        env = _env_from_spec(spec)
        if spec["kind"] == "train":
            model_dir = folder / "model"
            remove_stale_temps(model_dir)  # a write cut short by a kill
            resume = (model_dir / "manifest.json").is_file()
            train(
                spec["method"],
                spec["seed"],
                env,
                TrainConfig(**spec["train"]),
                model_dir,
                resume=resume,
                force=True,
            )
            model_file = json.loads((model_dir / "manifest.json").read_text())["model_file"]
            names = ("config.json", "manifest.json", "train_log.csv", model_file)
            outputs = sorted(f"model/{name}" for name in names)
        else:
            model = None
            if spec["model"] is not None:
                model = load_model(Path(jobs_dir) / spec["model"] / "model")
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
            "wall_seconds": time.perf_counter() - start,
        }
        atomic_write_text(done, json.dumps(record, indent=2, sort_keys=True) + "\n")
        return record
    except Exception as exc:  # noqa: BLE001 - reported with its traceback, never raised
        return {
            "key": key,
            "status": "failed",
            "error": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(),
            "wall_seconds": time.perf_counter() - start,
        }


# ---------------------------------------------------------------------- the run
@dataclass(frozen=True)
class ReproduceResult:
    """Outcome of :func:`reproduce`."""

    out: Path
    jobs: int
    reused: int
    failed: list[dict[str, Any]]
    phases: dict[str, float]


def _manifest(
    protocol: Protocol,
    env: EnvConfig,
    tc: TrainConfig,
    jobs: list[Job],
    status: dict[str, dict[str, Any]],
) -> dict[str, Any]:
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
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "stigmarl_version": __version__,
        "protocol": protocol.to_dict(),
        "config": env.to_dict(),
        "config_hash": env.config_hash(),
        "train_config": tc.to_dict(),
        "jobs": entries,
    }


def _prepare(out: Path, resume: bool, keys: list[str]) -> None:
    if out.exists() and not out.is_dir():
        raise RunError(f"--out: {out} exists and is not a folder")
    if not resume:
        if out.is_dir() and any(out.iterdir()):
            raise RunError(f"--out: {out} is not empty (use --resume to continue that run)")
        return
    manifest = out / "manifest.json"
    if not manifest.is_file():
        raise RunError(f"--resume: {out} has no manifest.json of an earlier run")
    try:
        old = json.loads(manifest.read_text())
    except ValueError:
        raise RunError(f"--resume: {manifest} is not valid JSON") from None
    old_keys = [j.get("key") for j in old.get("jobs", [])]
    if old.get("format") != FORMAT or old_keys != keys:
        raise RunError(
            f"--resume: {out} holds a run of another protocol or config (its job keys differ)"
        )


def reproduce(
    protocol: Protocol,
    env: EnvConfig,
    train_config: TrainConfig,
    out: str | Path,
    *,
    workers: int | None = None,
    backend: str = "local",
    ray_address: str | None = None,
    resume: bool = False,
    progress: Callable[[int, int, str], None] | None = None,
    preset_name: str = "custom",
) -> ReproduceResult:
    """Run (or resume) the protocol into ``out`` and write every output (module docstring).

    Args:
        workers: parallel jobs (default: every core).
        backend: ``local`` (process pool) or ``ray``.
        ray_address: a running Ray cluster (``HOST:PORT``); default a local Ray instance.
        resume: reuse the finished jobs of an earlier run in ``out``.
        progress: called with (done, total, label) as jobs finish.
    """
    out = Path(out)
    if backend not in ("local", "ray"):
        raise RunError(f"--backend: unknown backend {backend!r} (choose from local, ray)")
    if ray_address and backend != "ray":
        raise RunError("--ray-address: needs --backend ray")
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise RunError(f"--workers: must be >= 1, got {workers}")
    jobs = build_jobs(protocol, env, train_config)
    _prepare(out, resume, [j.key for j in jobs])
    if resume:
        remove_stale_temps(out, recursive=True)  # writes cut short when the run was killed
    jobs_dir = out / "jobs"
    jobs_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    status: dict[str, dict[str, Any]] = {}
    reused = 0
    for job in jobs:
        done = jobs_dir / job.key / "done.json"
        if done.is_file():
            status[job.key] = json.loads(done.read_text())
            reused += 1
    atomic_write_text(
        out / "manifest.json", _dumps(_manifest(protocol, env, train_config, jobs, status))
    )
    phase_end: dict[str, float] = {}
    todo = [j for j in jobs if j.key not in status]
    if progress is not None:
        progress(reused, len(jobs), "cached jobs")
    if todo:
        be = (
            RayBackend(workers, ray_address, execute)
            if backend == "ray"
            else LocalBackend(workers, execute)
        )
        try:
            _schedule(
                be,
                todo,
                status,
                jobs_dir,
                out,
                protocol,
                env,
                train_config,
                jobs,
                progress,
                phase_end,
                started,
            )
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
        "train_seconds": phase_end.get("train", 0.0),
        "evaluate_seconds": phase_end.get("eval", 0.0),
    }
    if not failed:
        t0 = time.perf_counter()
        meta = _assemble(
            out,
            jobs,
            jobs_dir,
            protocol,
            env,
            train_config,
            preset_name,
            phases,
            workers,
            backend,
            reused,
        )
        phases["analysis_seconds"] = time.perf_counter() - t0
        phases["total_seconds"] = time.perf_counter() - started
        meta["wall_time"] = phases
        atomic_write_text(out / "run_info.json", _dumps(meta))
    return ReproduceResult(out=out, jobs=len(jobs), reused=reused, failed=failed, phases=phases)


def _dumps(obj: Any) -> str:
    return json.dumps(obj, indent=2, sort_keys=True) + "\n"


def _schedule(
    be, todo, status, jobs_dir, out, protocol, env, tc, jobs, progress, phase_end, started
) -> None:
    """Submit jobs as their dependencies finish; record each outcome in the manifest.

    At most ``be.workers`` jobs are in flight, so a job is only lost with the worker that
    runs it. When a worker dies (a broken pool: an OOM kill, a crash in compiled code) the
    jobs that were running are re-run one at a time on a fresh pool: a job that breaks it
    then is the one at fault and is marked failed; the others finish.
    """
    from concurrent.futures.process import BrokenProcessPool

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
        left = [j for j in waiting + suspects + list(running.values()) if j.kind == job.kind]
        if not left:
            phase_end[job.kind] = time.perf_counter() - started
        if progress is not None:
            progress(n_done, len(jobs), job.label)

    while waiting or running or suspects:
        for job in [j for j in waiting if blocked(j)]:
            waiting.remove(job)
            finish(
                job, {"key": job.key, "status": "skipped", "error": "a job it depends on failed"}
            )
        if suspects:
            if not running:
                job = suspects.pop(0)
                running[be.submit(job.spec, job.key, str(jobs_dir))] = job
        else:
            for job in [j for j in waiting if ready(j)][: max(0, be.workers - len(running))]:
                waiting.remove(job)
                running[be.submit(job.spec, job.key, str(jobs_dir))] = job
        if not running:
            continue
        alone = len(running) == 1
        finished, _ = be.wait(list(running))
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
        atomic_write_text(out / "manifest.json", _dumps(_manifest(protocol, env, tc, jobs, status)))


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
            rows.append(row)
    return rows


def _assemble(
    out, jobs, jobs_dir, protocol, env, tc, preset_name, phases, workers, backend, reused
) -> dict[str, Any]:
    """Write episodes.csv, curves.npz, training logs and the analysis outputs."""
    records: list[dict[str, Any]] = []
    curves: list[np.ndarray] = []
    text = io.StringIO()
    text.write(",".join(RECORD_COLUMNS) + "\n")
    train_logs: dict[tuple[str, int], np.ndarray] = {}
    (out / "training").mkdir(exist_ok=True)
    for job in jobs:
        folder = jobs_dir / job.key
        if job.kind == "train":
            log = (folder / "model" / "train_log.csv").read_bytes()
            atomic_write_bytes(out / "training" / f"{job.method}-seed{job.seed}.csv", log)
            rows = list(csv.DictReader(io.StringIO(log.decode())))
            train_logs[job.method, job.seed] = np.array([float(r["team_return"]) for r in rows])
            continue
        lines = (folder / "episodes.csv").read_text().splitlines(keepends=True)
        text.write("".join(lines[1:]))
        records.extend(_read_records(folder / "episodes.csv"))
        curves.append(load_npz(folder / "curves.npz")["coverage"])
    atomic_write_text(out / "episodes.csv", text.getvalue())
    all_curves = np.concatenate(curves) if curves else np.zeros((0, env.max_steps))
    save_npz(out / "curves.npz", {"coverage": all_curves})
    meta = _metadata(protocol, env, tc, preset_name, workers, backend, len(jobs), reused)
    meta["wall_time"] = phases
    from stigmarl.analysis.report import write_report

    write_report(out, records, all_curves, train_logs, meta)
    return meta


def _metadata(protocol, env, tc, preset_name, workers, backend, n_jobs, reused) -> dict:
    from importlib import metadata as md

    versions = {"python": platform.python_version(), "stigmarl": __version__}
    for dist in ("numpy", "numba", "scipy", "matplotlib", "pettingzoo", "gymnasium", "ray"):
        try:
            versions[dist] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    return {
        "preset": preset_name,
        "protocol": protocol.to_dict(),
        "config_hash": env.config_hash(),
        "train_config": tc.to_dict(),
        "versions": versions,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.machine(),
            "cpus": os.cpu_count(),
        },
        "backend": backend,
        "workers": workers,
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
