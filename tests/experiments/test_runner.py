"""The job runner (``stigmarl.experiments.runner``): a finished job is reused only when its
outputs still match the sha256 in its ``done.json``, ``verify_only`` reports without
touching the folder, and one writer at a time holds the folder's lock."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from stigmarl.experiments import reproduce, resolve_protocol
from stigmarl.experiments.backends import RunError
from stigmarl.experiments.protocol import build_jobs
from stigmarl.experiments.runner import (
    DONE_KEYS,
    WALL_TIMES,
    Damaged,
    RunOptions,
    execute,
    verify_job,
)
from stigmarl.io import LOCK_NAME, FolderInUse, folder_lock, sha256_file
from tests.experiments.test_reproduce import snapshot

# four jobs: train hybrid 0; eval random 0 global, hybrid 0 global, hybrid 0 local 0
TINY = [
    "episodes=10",
    "maps=1",
    "seeds=1",
    'learned=["hybrid"]',
    'rules=["random"]',
    'dropout_methods=["hybrid"]',
    "dropouts=[0.0]",
]


@pytest.fixture(scope="module")
def tiny():
    return resolve_protocol("smoke", overrides=TINY)


@pytest.fixture(scope="module")
def tiny_jobs(tiny):
    return {j.label: j for j in build_jobs(*tiny)}


@pytest.fixture(scope="module")
def tiny_run(tiny, tmp_path_factory) -> Path:
    """A finished run of the tiny protocol; tests work on copies of it."""
    out = tmp_path_factory.mktemp("tiny") / "run"  # created by reproduce's folder lock
    res = reproduce(*tiny, out, RunOptions(workers=1))
    assert res.jobs == 4 and not res.failed and not res.damaged
    return out


@pytest.fixture
def run_copy(tiny_run, tmp_path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    return out


def _hashes(folder: Path) -> dict[str, str]:
    """Every file and folder under ``folder`` (hidden ones too): sha256, or ``dir``."""
    return {
        str(p.relative_to(folder)): "dir" if p.is_dir() else sha256_file(p)
        for p in sorted(folder.rglob("*"))
    }


def _tamper_csv_row(path: Path) -> None:
    """Change the coverage of the first run in an ``episodes.csv`` (still a valid file)."""
    lines = path.read_text().splitlines(keepends=True)
    column = lines[0].rstrip("\n").split(",").index("coverage_pct")
    cells = lines[1].split(",")
    cells[column] = str(float(cells[column]) / 2 + 1.0)
    lines[1] = ",".join(cells)
    path.write_text("".join(lines))


# ---------------------------------------------------------------------- verify_job
def _job_folder(tmp_path: Path, record: object) -> Path:
    folder = tmp_path / "jobs" / "abc123"
    folder.mkdir(parents=True)
    (folder / "episodes.csv").write_text("method\nrandom\n")
    (folder / "curves.npz").write_bytes(b"npz bytes")
    (folder / "done.json").write_text(json.dumps(record))
    return folder


def _good_record(key: str = "abc123") -> dict:
    return {
        "key": key,
        "status": "done",
        "outputs": ["curves.npz", "episodes.csv"],
        "sha256": {
            "curves.npz": hashlib.sha256(b"npz bytes").hexdigest(),
            "episodes.csv": hashlib.sha256(b"method\nrandom\n").hexdigest(),
        },
    }


def test_verify_job_accepts_a_finished_job_and_ignores_an_unfinished_one(tmp_path):
    folder = _job_folder(tmp_path, _good_record())
    assert verify_job(folder) == (_good_record(), None)
    old = dict(_good_record(), wall_seconds=1.5)  # as earlier versions wrote it
    (folder / "done.json").write_text(json.dumps(old))
    assert verify_job(folder) == (old, None)
    (folder / "done.json").unlink()
    assert verify_job(folder) == (None, None)


@pytest.mark.parametrize(
    "change,reason",
    [
        (lambda f: (f / "done.json").write_bytes(b"\x00\xff{garbage"), "is not valid JSON"),
        (lambda f: (f / "done.json").write_text("[1, 2]"), "is not a JSON object"),
        (lambda f: _rewrite(f, lambda r: r.pop("sha256")), "has no sha256"),
        (lambda f: _rewrite(f, lambda r: r.update(status="failed")), "has status 'failed'"),
        (lambda f: _rewrite(f, lambda r: r.update(key="other")), "record of job 'other'"),
        (lambda f: _rewrite(f, lambda r: r.update(outputs="curves.npz")), "not a list"),
        (
            lambda f: _rewrite(f, lambda r: r.update(outputs=["../x", "episodes.csv"])),
            "outside its job folder",
        ),
        (lambda f: _rewrite(f, lambda r: r["sha256"].pop("curves.npz")), "sha256 entries"),
        (lambda f: (f / "curves.npz").unlink(), "jobs/abc123/curves.npz is missing"),
        (
            lambda f: (f / "episodes.csv").write_text("method\nfrontier\n"),
            "jobs/abc123/episodes.csv does not match its sha256 in done.json",
        ),
    ],
)
def test_verify_job_names_what_is_wrong(tmp_path, change, reason):
    folder = _job_folder(tmp_path, _good_record())
    change(folder)
    record, why = verify_job(folder)
    assert record is None and reason in why and "\n" not in why


def _rewrite(folder: Path, edit) -> None:
    rec = json.loads((folder / "done.json").read_text())
    edit(rec)
    (folder / "done.json").write_text(json.dumps(rec))


def test_execute_runs_a_damaged_job_again(tiny_jobs, tmp_path, capsys):
    job = tiny_jobs["eval random seed 0 global"]
    first = execute(job.spec, job.key, str(tmp_path))
    assert first["status"] == "done" and first["wall_seconds"] > 0
    folder = tmp_path / job.key
    good = _hashes(folder)
    assert set(json.loads((folder / "done.json").read_text())) == set(DONE_KEYS)
    assert execute(job.spec, job.key, str(tmp_path)) == {
        k: v for k, v in first.items() if k != "wall_seconds"
    }  # reused
    _tamper_csv_row(folder / "episodes.csv")
    (folder / "stray.txt").write_text("left by hand")
    rec = execute(job.spec, job.key, str(tmp_path))
    assert rec["status"] == "done" and "wall_seconds" in rec  # it ran
    assert _hashes(folder) == good
    err = capsys.readouterr().err
    assert err == (
        f"stigmarl: job {job.key}: jobs/{job.key}/episodes.csv does not match its sha256 in "
        "done.json; running it again\n"
    )
    (folder / "done.json").write_bytes(b"\x00garbage")
    assert execute(job.spec, job.key, str(tmp_path))["status"] == "done"
    assert _hashes(folder) == good
    assert "done.json is not valid JSON" in capsys.readouterr().err


# ---------------------------------------------------------------------- verified reuse
def test_a_tampered_evaluation_output_is_run_again(tiny, tiny_jobs, tiny_run, run_copy, capsys):
    job = tiny_jobs["eval random seed 0 global"]
    _tamper_csv_row(run_copy / "jobs" / job.key / "episodes.csv")
    shutil.rmtree(run_copy / "tables")
    res = reproduce(*tiny, run_copy, RunOptions(workers=1, resume=True))
    reason = f"jobs/{job.key}/episodes.csv does not match its sha256 in done.json"
    assert res.damaged == [Damaged(job.key, job.label, reason)]
    assert res.reused == 3 and not res.failed
    err = capsys.readouterr().err
    assert err == f"stigmarl: job {job.key} ({job.label}): {reason}; running it again\n"
    assert snapshot(run_copy) == snapshot(tiny_run)
    # every job has its time: the reused ones the first call's, the one run again its own
    first, info = (json.loads((f / "run_info.json").read_text()) for f in (tiny_run, run_copy))
    assert set(info["job_seconds"]) == set(first["job_seconds"]) == set(tiny_jobs)
    for label, seconds in info["job_seconds"].items():
        assert (seconds == first["job_seconds"][label]) == (label != job.label)
    calls = json.loads((run_copy / WALL_TIMES).read_text())["calls"]
    assert len(calls) == 2 and calls[0] == first["wall_time"]["total_seconds"]
    wall = info["wall_time"]
    assert wall["calls"] == 2 and wall["all_calls_seconds"] == sum(calls)
    assert calls[1] == wall["total_seconds"] and "jobs_untimed" not in wall
    # the jobs' times by kind over both calls (the evaluation phase: this call's one job)
    by_kind = {"train": 0.0, "eval": 0.0}
    for j in tiny_jobs.values():
        by_kind[j.kind] += info["job_seconds"][j.label]
    assert wall["train_job_seconds"] == pytest.approx(by_kind["train"]) and by_kind["train"] > 0
    assert wall["evaluate_job_seconds"] == pytest.approx(by_kind["eval"])
    assert by_kind["eval"] > info["job_seconds"][job.label]


def test_a_tampered_model_is_trained_again_with_its_evaluations(
    tiny, tiny_jobs, tiny_run, run_copy, capsys
):
    train = tiny_jobs["train hybrid seed 0"]
    model = next((run_copy / "jobs" / train.key / "model").glob("model-*.npz"))
    data = bytearray(model.read_bytes())
    data[len(data) // 2] ^= 0xFF
    model.write_bytes(bytes(data))
    res = reproduce(*tiny, run_copy, RunOptions(workers=1, resume=True))
    rerun = ["train hybrid seed 0", "eval hybrid seed 0 global", "eval hybrid seed 0 local 0"]
    assert [d.label for d in res.damaged] == rerun
    assert "does not match its sha256" in res.damaged[0].reason
    assert all(f"depends on job {train.key}" in d.reason for d in res.damaged[1:])
    assert res.reused == 1 and not res.failed
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 3 and all(line.endswith("running it again") for line in lines)
    assert snapshot(run_copy) == snapshot(tiny_run)
    first, info = (json.loads((f / "run_info.json").read_text()) for f in (tiny_run, run_copy))
    changed = [k for k, v in info["job_seconds"].items() if v != first["job_seconds"][k]]
    assert sorted(changed) == sorted(rerun)  # the others keep the first call's times


def test_the_call_time_is_rewritten_while_jobs_run(tiny, tmp_path, monkeypatch):
    # every WallTimes.EVERY seconds with no job finished, this call's time so far (so a kill
    # loses at most that much of it)
    import stigmarl.experiments.runner as runner

    written = []
    real = runner.WallTimes.record

    def record(self, key=None, seconds=None):
        written.append(key)
        return real(self, key, seconds)

    monkeypatch.setattr(runner.WallTimes, "record", record)
    counts = []
    for every in (None, 0.001):  # never while jobs run, and every millisecond
        monkeypatch.setattr(runner.WallTimes, "EVERY", every)
        written.clear()
        res = reproduce(*tiny, tmp_path / f"run-{every}", RunOptions(workers=1))
        assert len([k for k in written if k is not None]) == res.jobs == 4
        counts.append(written.count(None))
    # each job takes longer than a millisecond, so at least one rewrite while they run; how many
    # depends on the host (each rewrite is an fsync), so no more is asked (CI saw 10 on a busy disk)
    assert counts[1] > counts[0], counts


@pytest.mark.parametrize("damage", ["missing", "garbage", "wrong shape"])
def test_earlier_calls_without_readable_times_leave_their_jobs_untimed(
    tiny, tiny_jobs, run_copy, damage, capsys
):
    times = run_copy / WALL_TIMES
    if damage == "missing":  # (as a run by an earlier version)
        times.unlink()
    else:
        times.write_text("\x00{" if damage == "garbage" else '{"calls": 3, "jobs": []}')
    job = tiny_jobs["eval random seed 0 global"]
    (run_copy / "jobs" / job.key / "done.json").unlink()
    res = reproduce(*tiny, run_copy, RunOptions(workers=1, resume=True))
    assert res.reused == 3 and not res.failed
    err = capsys.readouterr().err
    assert err == (
        ""
        if damage == "missing"
        else f"stigmarl: {times} cannot be read; the times of earlier calls are left out\n"
    )
    info = json.loads((run_copy / "run_info.json").read_text())
    assert list(info["job_seconds"]) == [job.label]
    wall = info["wall_time"]
    assert wall["calls"] == 1 and wall["jobs_untimed"] == 3
    assert wall["all_calls_seconds"] == wall["total_seconds"]


def test_a_damaged_done_json_is_an_unfinished_job(tiny, tiny_jobs, tiny_run, run_copy, capsys):
    job = tiny_jobs["eval hybrid seed 0 local 0"]
    (run_copy / "jobs" / job.key / "done.json").write_bytes(b"\x89garbage\x00{")
    res = reproduce(*tiny, run_copy, RunOptions(workers=1, resume=True))
    assert res.damaged == [
        Damaged(job.key, job.label, f"jobs/{job.key}/done.json is not valid JSON")
    ]
    assert res.reused == 3 and not res.failed
    assert capsys.readouterr().err.count("\n") == 1
    assert snapshot(run_copy) == snapshot(tiny_run)


# ---------------------------------------------------------------------- verify_only
def test_verify_only_lists_the_damaged_jobs_and_changes_nothing(tiny, tiny_jobs, run_copy):
    random_job = tiny_jobs["eval random seed 0 global"]
    local_job = tiny_jobs["eval hybrid seed 0 local 0"]
    _tamper_csv_row(run_copy / "jobs" / random_job.key / "episodes.csv")
    (run_copy / "jobs" / local_job.key / "done.json").write_text('{"status": "done"}')
    (run_copy / ".manifest.json.k1ll3d.tmp").write_text("{")  # a resume would remove it
    shutil.rmtree(run_copy / "tables")  # a resume would write it again
    before = _hashes(run_copy)
    res = reproduce(*tiny, run_copy, RunOptions(workers=1, resume=True, verify_only=True))
    assert res.damaged == [
        Damaged(
            random_job.key,
            random_job.label,
            f"jobs/{random_job.key}/episodes.csv does not match its sha256 in done.json",
        ),
        Damaged(
            local_job.key,
            local_job.label,
            f"jobs/{local_job.key}/done.json has no key, outputs, sha256",
        ),
    ]
    assert res.reused == 2 and res.jobs == 4 and not res.failed
    assert _hashes(run_copy) == before


def test_verify_only_of_an_intact_run_and_without_resume(tiny, tiny_run):
    before = _hashes(tiny_run)
    res = reproduce(*tiny, tiny_run, RunOptions(resume=True, verify_only=True))
    assert res.damaged == [] and res.reused == res.jobs == 4
    assert _hashes(tiny_run) == before
    with pytest.raises(RunError, match="^--verify-only: needs --resume"):
        reproduce(*tiny, tiny_run, RunOptions(verify_only=True))


# ---------------------------------------------------------------------- one writer
def test_a_second_writer_is_refused_and_changes_nothing(tiny, run_copy, capsys):
    from stigmarl.cli import main

    (run_copy / ".manifest.json.k1ll3d.tmp").write_text("{")  # a resume would remove it
    shutil.rmtree(run_copy / "tables")
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys\n"
            "from stigmarl.io import folder_lock\n"
            "with folder_lock(sys.argv[1]):\n"
            "    print('locked', flush=True)\n"
            "    sys.stdin.read()\n",
            str(run_copy),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline() == "locked\n"
        before = _hashes(run_copy)
        assert LOCK_NAME in before
        with pytest.raises(
            FolderInUse, match=f"^--out: {run_copy} is in use by process {holder.pid}$"
        ):
            reproduce(*tiny, run_copy, RunOptions(workers=1, resume=True))
        with pytest.raises(FolderInUse):
            reproduce(*tiny, run_copy, RunOptions(resume=True, verify_only=True))
        code = main(
            [
                "reproduce",
                "--preset",
                "smoke",
                *[a for o in TINY for a in ("--set", o)],
                "--resume",
                "--out",
                str(run_copy),
            ]
        )
        err = capsys.readouterr().err
        assert code == 2 and "is in use by process" in err and err.count("\n") == 1
        assert _hashes(run_copy) == before
    finally:
        holder.communicate("", timeout=30)
    assert holder.returncode == 0 and not (run_copy / LOCK_NAME).exists()


def test_the_run_holds_the_lock_and_a_new_folder_with_only_the_lock_is_empty(tiny, tmp_path):
    out = tmp_path / "new"
    seen = []

    def progress(done, total, label):
        assert (out / LOCK_NAME).is_file()
        with pytest.raises(FolderInUse):
            with folder_lock(out):
                pass
        seen.append(label)

    res = reproduce(*tiny, out, RunOptions(workers=1, progress=progress))
    assert not res.failed and len(seen) == 5  # "cached jobs", then each of the 4 jobs
    assert not (out / LOCK_NAME).exists()
    assert json.loads((out / "run_info.json").read_text())["jobs"] == 4
