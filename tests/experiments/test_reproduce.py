"""``stigmarl reproduce``: end to end on the smoke protocol, byte-identical outputs across
worker counts, backends and a SIGKILL + resume, failed jobs, and refused input."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from stigmarl.cli import main
from stigmarl.deep import cpu_kernels
from stigmarl.experiments import RunOptions, reproduce, resolve_protocol
from stigmarl.io import sha256_file
from tests.helpers import argv, finished_jobs, kill_mid_run, wait_until_unlocked

EXE = str(Path(sys.executable).with_name("stigmarl"))
VARYING = {"run_info.json", "wall_times.json"}  # wall times and machine: allowed to differ
FIGURES = (
    "fig2_training_reward",
    "fig3_coverage_over_time",
    "fig4_benchmark",
    "fig5_ablation",
    "fig6_dropout",
)


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every output file's bytes; the report is cut before its run-metadata section (and a
    deep model's TensorBoard events, which hold wall times, are left out)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if not p.is_file() or p.name in VARYING or "tensorboard" in p.relative_to(folder).parts:
            continue
        data = p.read_bytes()
        if p.name in ("report.md", "report.html"):
            cut = data.find(b"Run metadata")
            assert cut > 0, f"{p.name} has no Run metadata section"
            data = data[:cut]
        out[str(p.relative_to(folder))] = data
    return out


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rep") / "smoke"
    assert main(["reproduce", "--preset", "smoke", "--workers", "2", "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_smoke_outputs_exist_and_parse(smoke_run):
    manifest = json.loads((smoke_run / "manifest.json").read_text())
    jobs = manifest["jobs"]
    # smoke: 4 learned x 2 seeds train; 7 methods x 2 seeds eval; 2 x 3 dropouts x 2 seeds
    assert len(jobs) == 8 + 14 + 12
    assert all(j["status"] == "done" and j["outputs"] for j in jobs)
    for j in jobs:
        for rel, digest in j["sha256"].items():
            assert sha256_file(smoke_run / rel) == digest
    with (smoke_run / "episodes.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == (14 + 12) * 3  # 3 maps per evaluation job
    assert list(rows[0])[:5] == ["method", "run_seed", "map_index", "comm", "dropout"]
    assert {r["method"] for r in rows} == {
        "random",
        "frontier",
        "stigmergy",
        "rl_only",
        "hybrid",
        "no_gradient",
        "no_density",
    }
    curves = np.load(smoke_run / "curves.npz", allow_pickle=False)["coverage"]
    assert curves.shape == (len(rows), 60)
    assert np.allclose(curves[:, -1], [float(r["coverage_pct"]) for r in rows])
    logs = sorted(p.name for p in (smoke_run / "training").iterdir())
    assert len(logs) == 8 and "hybrid-seed0.csv" in logs
    info = json.loads((smoke_run / "run_info.json").read_text())
    assert {"train_seconds", "evaluate_seconds", "analysis_seconds"} <= set(info["wall_time"])
    assert info["machine"]["cpu_kernels"] == cpu_kernels()


@pytest.mark.slow
def test_smoke_tables(smoke_run):
    tables = smoke_run / "tables"
    for name in ("table4.csv", "table5.csv", "table6.csv", "welch.csv"):
        with (tables / name).open() as fh:
            rows = list(csv.DictReader(fh))
        assert rows, name
    with (tables / "table4.csv").open() as fh:
        t4 = list(csv.DictReader(fh))
    assert [r["method"] for r in t4] == ["random", "frontier", "stigmergy", "rl_only", "hybrid"]
    with (tables / "welch.csv").open() as fh:
        welch = list(csv.DictReader(fh))
    others = {r["other"] if "other" in r else r["method"] for r in welch}
    assert len(others) == 6


@pytest.mark.slow
def test_smoke_figures_are_valid_images(smoke_run):
    import matplotlib.image as mpimg

    for name in FIGURES:
        png = smoke_run / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(png)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
        root = ET.parse(smoke_run / "figures" / f"{name}.svg").getroot()
        assert root.tag.endswith("svg")


@pytest.mark.slow
def test_smoke_report(smoke_run):
    md = (smoke_run / "report.md").read_text()
    html = (smoke_run / "report.html").read_text()
    for text in (md, html):
        assert "Table 4" in text and "Table 5" in text and "Table 6" in text
        assert "Welch" in text and "Run metadata" in text
        assert "99.2" in text  # the paper's inconsistency about Table 5 is stated
    assert "data:image/png;base64," in html
    assert "Fault and sensing models on" not in md  # SPEC's world: nothing said
    info = json.loads((smoke_run / "run_info.json").read_text())
    assert "fault_models" not in info


def test_a_report_under_fault_models_names_them(tmp_path):
    # config_hash leaves the fault keys out: without this, the report of a run under them
    # read exactly as that of a clean run
    out = tmp_path / "faults"
    keys = "--set comm_delay=1 --set false_alarm_rate=0.01 --set maps=1 --set seeds=1"
    assert main(argv(f"reproduce --preset smoke --workers 1 {keys} --out {out}")) == 0
    md = (out / "report.md").read_text()
    assert (
        "Fault and sensing models on (README, “Fault and sensing models”): `comm_delay = 1`, "
        "`false_alarm_rate = 0.01`. `comm_delay` acts on the local-comm runs only"
    ) in md
    info = json.loads((out / "run_info.json").read_text())
    assert info["fault_models"] == {"comm_delay": 1, "false_alarm_rate": 0.01}
    pytest.importorskip("torch")
    assert "torch" in info["versions"] and "safetensors" in info["versions"]


@pytest.mark.slow
def test_workers_one_equals_two(smoke_run, tmp_path):
    out = tmp_path / "w1"
    assert main(["reproduce", "--preset", "smoke", "--workers", "1", "--out", str(out)]) == 0
    assert snapshot(out) == snapshot(smoke_run)


@pytest.mark.slow
def test_ray_backend_equals_local(smoke_run, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    # in a process of its own: Ray leaves threads and signal handlers in the process that ran
    # it, and this worker forks process pools for later tests
    cmd = [EXE, *argv("reproduce --preset smoke --workers 2 --backend ray --out", out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    assert snapshot(out) == snapshot(smoke_run)


@pytest.mark.slow
def test_sigkill_then_resume_is_byte_identical(tmp_path):
    args = ["reproduce", "--preset", "smoke", "--set", "episodes=600", "--workers", "2"]
    ref = tmp_path / "ref"
    assert main([*args, "--out", str(ref)]) == 0
    victim = tmp_path / "victim"
    finished = kill_mid_run([EXE, *args, "--out", str(victim)], finished_jobs(victim), 4)
    assert 4 <= finished < 34, finished
    assert not (victim / "report.md").exists()
    wait_until_unlocked(victim)  # the workers die with the runner, a moment later
    assert main([*args, "--out", str(victim), "--resume"]) == 0
    assert snapshot(victim) == snapshot(ref)


@pytest.mark.slow
def test_failed_job_is_reported_and_the_rest_kept(tmp_path, monkeypatch, capsys):
    import stigmarl.experiments.runner as runner

    real_train = runner.train

    def flaky(method, *args, **kwargs):
        if method == "no_density":
            raise RuntimeError("simulated crash in no_density training")
        return real_train(method, *args, **kwargs)

    monkeypatch.setattr(runner, "train", flaky)  # forked workers inherit the patch
    protocol, env, tc = resolve_protocol("smoke")
    res = reproduce(protocol, env, tc, tmp_path / "f", RunOptions(workers=1))
    failed = {f["label"]: f for f in res.failed}
    assert "train no_density seed 0" in failed
    assert failed["train no_density seed 0"]["status"] == "failed"
    assert failed["eval no_density seed 0 global"]["status"] == "skipped"
    manifest = json.loads((tmp_path / "f" / "manifest.json").read_text())
    by_status: dict[str, int] = {}
    for j in manifest["jobs"]:
        by_status[j["status"]] = by_status.get(j["status"], 0) + 1
        if j["status"] == "failed":
            assert "simulated crash" in j["error"] and "Traceback" in j["traceback"]
            assert j["key"]
    assert by_status == {"done": 30, "failed": 2, "skipped": 2}
    assert "simulated crash" in capsys.readouterr().err
    assert not (tmp_path / "f" / "report.md").exists()
    # the finished jobs are reused when the run is resumed
    monkeypatch.setattr(runner, "train", real_train)
    res = reproduce(protocol, env, tc, tmp_path / "f", RunOptions(workers=1, resume=True))
    assert res.reused == 30 and not res.failed


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--preset", "gigantic"], "preset"),
        (["--preset", "smoke", "--set", "bogus_key=3"], "bogus_key"),
        (["--preset", "smoke", "--set", "seeds=0"], "seeds"),
        (
            ["--preset", "smoke", "--backend", "ray", "--ray-address", "127.0.0.1:1"],
            "--ray-address",
        ),
        (["--preset", "smoke", "--ray-address", "127.0.0.1:6379"], "--backend ray"),
        (["--preset", "smoke", "--workers", "0"], "--workers"),
    ],
)
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, extra, needle):
    out = tmp_path / "o"
    code = main(["reproduce", *extra, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("stigmarl: error:") and err.count("\n") == 1, err
    assert needle in err
    assert not out.exists()  # refused before anything was written: no folder left behind


def test_non_empty_out_without_resume_is_refused(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    code = main(["reproduce", "--preset", "smoke", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "not empty" in err and err.count("\n") == 1
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    code = main(["reproduce", "--preset", "smoke", "--out", str(tmp_path / "new"), "--resume"])
    assert code == 2 and "no manifest" in capsys.readouterr().err


@pytest.mark.slow
def test_resume_of_another_protocol_is_refused(smoke_run, capsys):
    code = main(
        ["reproduce", "--preset", "smoke", "--set", "maps=2", "--out", str(smoke_run), "--resume"]
    )
    err = capsys.readouterr().err
    assert code == 2 and "another protocol" in err


# ---------------------------------------------------------------------- dead workers
@pytest.mark.slow
def test_a_worker_that_dies_fails_its_job_and_the_rest_finish(tmp_path, monkeypatch):
    import stigmarl.experiments.runner as runner

    protocol, env, tc = resolve_protocol("smoke", overrides=["episodes=20", "maps=2"])
    victim = next(
        j.key
        for j in runner.build_jobs(protocol, env, tc)
        if j.label == "eval frontier seed 1 global"
    )
    real = runner.evaluate

    def crashing(method, *args, seeds=None, **kwargs):
        if method == "frontier" and seeds == [1]:
            os._exit(137)  # the worker process dies, as on an OOM kill
        return real(method, *args, seeds=seeds, **kwargs)

    monkeypatch.setattr(runner, "evaluate", crashing)  # forked workers inherit the patch
    res = reproduce(protocol, env, tc, tmp_path / "run", RunOptions(workers=1))
    assert [f["label"] for f in res.failed] == ["eval frontier seed 1 global"]
    assert "worker died" in res.failed[0]["error"]
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    statuses = {j["key"]: j["status"] for j in manifest["jobs"]}
    assert statuses.pop(victim) == "failed"
    assert set(statuses.values()) == {"done"}


def test_training_job_outputs_ignore_an_interrupted_write(tmp_path):
    from stigmarl.experiments.runner import execute

    protocol, env, tc = resolve_protocol("smoke", overrides=["episodes=10"])
    job = next(
        j
        for j in __import__("stigmarl.experiments.protocol", fromlist=["x"]).build_jobs(
            protocol, env, tc
        )
        if j.kind == "train"
    )
    model_dir = tmp_path / job.key / "model"
    model_dir.mkdir(parents=True)
    (model_dir / ".model-0000010.npz.abc123.tmp").write_bytes(b"half a file")
    rec = execute(job.spec, job.key, str(tmp_path))
    assert rec["status"] == "done"
    assert rec["outputs"] == [
        "model/config.json",
        "model/manifest.json",
        "model/model-0000010.npz",
        "model/train_log.csv",
    ]
    assert not list(model_dir.glob(".*.tmp"))


@pytest.mark.slow
def test_resume_removes_temp_files_left_by_a_kill(tmp_path):
    protocol, env, tc = resolve_protocol("smoke", overrides=["episodes=10", "maps=1"])
    out = tmp_path / "run"
    reproduce(protocol, env, tc, out, RunOptions(workers=1))
    before = {p.relative_to(out) for p in out.rglob("*") if p.is_file()}
    (out / ".manifest.json.k1ll3d.tmp").write_text("{")  # a kill during the manifest write
    job = next(p for p in (out / "jobs").iterdir() if (p / "model").is_dir())
    (job / "model" / ".train_log.csv.x.tmp").write_text("episode")
    reproduce(protocol, env, tc, out, RunOptions(workers=1, resume=True))
    after = {p.relative_to(out) for p in out.rglob("*") if p.is_file()}
    assert after == before


@pytest.mark.slow
def test_resume_reads_job_outputs_with_the_old_column_names(tmp_path):
    """Job folders written before the rename (``train_seed``, ``map_seed``) are reused by
    ``--resume`` (same job keys) and give the same outputs."""
    protocol, env, tc = resolve_protocol("smoke", overrides=["episodes=10", "maps=1"])
    out = tmp_path / "run"
    reproduce(protocol, env, tc, out, RunOptions(workers=1))
    before = snapshot(out)
    for csv_file in (out / "jobs").glob("*/episodes.csv"):
        text = csv_file.read_text()
        assert text.startswith("method,run_seed,map_index,")
        csv_file.write_text(
            text.replace("method,run_seed,map_index,", "method,train_seed,map_seed,", 1)
        )
        # as that version wrote it: done.json holds the sha256 of the file with the old names
        done = csv_file.with_name("done.json")
        rec = json.loads(done.read_text())
        rec["sha256"]["episodes.csv"] = sha256_file(csv_file)
        done.write_text(json.dumps(rec))
    res = reproduce(protocol, env, tc, out, RunOptions(workers=1, resume=True))
    assert res.reused == res.jobs and not res.failed
    after = snapshot(out)

    def derived(name: str) -> bool:  # the manifest lists the job files' sha256: not derived
        return not name.startswith("jobs/") and name != "manifest.json"

    assert [k for k in after if derived(k)] == [k for k in before if derived(k)]
    for k in after:
        if derived(k):
            assert after[k] == before[k], k
