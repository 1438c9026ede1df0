"""Regression tests for defects found in review: dead workers, stale temp files in job outputs,
duplicate protocol methods, malformed model manifests, unwritable --out locations, and map
files named by different paths or contradicted by explicit keys."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from stigmarl.cli import main
from stigmarl.config import ConfigError, resolve_config
from stigmarl.experiments import reproduce, resolve_protocol
from stigmarl.training import ModelError, TrainConfig, load_model, train

SCENE = "D..#V\n.~...\n..D..\n"


def test_a_worker_that_dies_fails_its_job_and_the_rest_finish(tmp_path, monkeypatch):
    import stigmarl.experiments.runner as runner

    protocol, env, tc = resolve_protocol("smoke", overrides=["episodes=20", "maps=2"])
    victim = next(j.key for j in runner.build_jobs(protocol, env, tc)
                  if j.label == "eval frontier seed 1 global")  # fmt: skip
    real = runner.evaluate

    def crashing(method, *args, seeds=None, **kwargs):
        if method == "frontier" and seeds == [1]:
            os._exit(137)  # the worker process dies, as on an OOM kill
        return real(method, *args, seeds=seeds, **kwargs)

    monkeypatch.setattr(runner, "evaluate", crashing)  # forked workers inherit the patch
    res = reproduce(protocol, env, tc, tmp_path / "run", workers=1)
    assert [f["label"] for f in res.failed] == ["eval frontier seed 1 global"]
    assert "worker died" in res.failed[0]["error"]
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    statuses = {j["key"]: j["status"] for j in manifest["jobs"]}
    assert statuses.pop(victim) == "failed"
    assert set(statuses.values()) == {"done"}


def test_training_job_outputs_ignore_an_interrupted_write(tmp_path):
    from stigmarl.experiments.runner import execute

    protocol, env, tc = resolve_protocol("smoke", overrides=["episodes=10"])
    job = next(j for j in __import__("stigmarl.experiments.protocol", fromlist=["x"])
               .build_jobs(protocol, env, tc) if j.kind == "train")  # fmt: skip
    model_dir = tmp_path / job.key / "model"
    model_dir.mkdir(parents=True)
    (model_dir / ".model-0000010.npz.abc123.tmp").write_bytes(b"half a file")
    rec = execute(job.spec, job.key, str(tmp_path))
    assert rec["status"] == "done"
    assert rec["outputs"] == ["model/config.json", "model/manifest.json",
                              "model/model-0000010.npz", "model/train_log.csv"]  # fmt: skip
    assert not list(model_dir.glob(".*.tmp"))


@pytest.mark.parametrize("override,key", [('learned=["hybrid","hybrid"]', "learned"),
                                          ('rules=["random","random"]', "rules"),
                                          ("dropouts=3", "dropouts"),
                                          ('dropouts=["a"]', "dropouts"),
                                          ('learned="hybrid"', "learned")])  # fmt: skip
def test_protocol_lists_are_checked(override, key):
    with pytest.raises(ConfigError, match=f"^{key}:"):
        resolve_protocol("smoke", overrides=[override])


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("m") / "model"
    train("hybrid", 0, resolve_config("smoke"), TrainConfig(episodes=5), out)
    return out


@pytest.mark.parametrize(
    "edit,needle",
    [
        ({"file_sha256": []}, "file_sha256 must be a dict"),
        ({"array_sha256": "x"}, "array_sha256 must be a dict"),
        ({"train_config": {}}, "train_config lacks 'q_init'"),
        ({"n_tables": "abc"}, "n_tables must be a int"),
        ({"seed": True}, "seed must be a int"),
    ],
)
def test_malformed_manifest_is_a_model_error(model_dir, tmp_path, edit, needle):
    bad = tmp_path / "bad"
    bad.mkdir()
    for p in model_dir.iterdir():
        (bad / p.name).write_bytes(p.read_bytes())
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest.update(edit)
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match=needle):
        load_model(bad)


def test_manifest_with_a_bad_config_is_one_line_exit_2(model_dir, tmp_path, capsys):
    bad = tmp_path / "badcfg"
    bad.mkdir()
    for p in model_dir.iterdir():
        (bad / p.name).write_bytes(p.read_bytes())
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["config"]["warp_drive"] = 1
    (bad / "manifest.json").write_text(json.dumps(manifest))
    code = main(["evaluate", "--method", "hybrid", "--model", str(bad), "--out",
                 str(tmp_path / "o")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "config is not valid" in err and err.count("\n") == 1


@pytest.mark.parametrize("command", ["evaluate", "replay", "run"])
def test_unwritable_out_is_one_line_exit_2(tmp_path, capsys, command):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    out = blocker / ("x.gif" if command == "replay" else "o")
    argv = [command, "--method", "random", "--preset", "smoke", "--out", str(out)]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("stigmarl: error: --out") and err.count("\n") == 1
    assert blocker.read_text() == "not a folder"


def test_map_file_hash_does_not_depend_on_the_path_spelling(tmp_path, monkeypatch):
    (tmp_path / "scene.txt").write_text(SCENE)
    monkeypatch.chdir(tmp_path)
    rel = resolve_config("smoke", overrides=["map_file=scene.txt"])
    absolute = resolve_config("smoke", overrides=[f"map_file={tmp_path / 'scene.txt'}"])
    assert rel.config_hash() == absolute.config_hash()
    assert Path(rel.map_file).is_absolute() and rel.map_file == absolute.map_file
    other = tmp_path / "copy"
    other.mkdir()
    (other / "scene.txt").write_text(SCENE)
    moved = resolve_config("smoke", overrides=[f"map_file={other / 'scene.txt'}"])
    assert moved.config_hash() == rel.config_hash()  # same content, another place
    (other / "scene.txt").write_text(SCENE.replace("V", "."))
    changed = resolve_config("smoke", overrides=[f"map_file={other / 'scene.txt'}"])
    assert changed.config_hash() != rel.config_hash()


def test_explicit_keys_that_contradict_the_map_are_refused(tmp_path):
    (tmp_path / "scene.txt").write_text(SCENE)
    path = str(tmp_path / "scene.txt")
    with pytest.raises(ConfigError, match="^n_drones: 7 conflicts with map_file"):
        resolve_config("smoke", overrides=[f"map_file={path}", "n_drones=7"])
    ok = resolve_config("smoke", overrides=[f"map_file={path}", "n_drones=2"])
    assert ok.n_drones == 2 and ok.height == 3  # the preset's 12 x 12 gives way to the map
    (tmp_path / "c.toml").write_text('preset = "smoke"\nn_drones = 4\nmap_file = "scene.txt"\n')
    with pytest.raises(ConfigError, match="^n_drones: 4 conflicts"):
        resolve_config(config_file=tmp_path / "c.toml")


def test_resume_removes_temp_files_left_by_a_kill(tmp_path):
    protocol, env, tc = resolve_protocol("smoke", overrides=["episodes=10", "maps=1"])
    out = tmp_path / "run"
    reproduce(protocol, env, tc, out, workers=1)
    before = {p.relative_to(out) for p in out.rglob("*") if p.is_file()}
    (out / ".manifest.json.k1ll3d.tmp").write_text("{")  # a kill during the manifest write
    job = next(p for p in (out / "jobs").iterdir() if (p / "model").is_dir())
    (job / "model" / ".train_log.csv.x.tmp").write_text("episode")
    reproduce(protocol, env, tc, out, workers=1, resume=True)
    after = {p.relative_to(out) for p in out.rglob("*") if p.is_file()}
    assert after == before


def test_train_resume_removes_temp_files_left_by_a_kill(tmp_path):
    out = tmp_path / "t"
    cfg = resolve_config("smoke")
    train("hybrid", 0, cfg, TrainConfig(episodes=4, checkpoint_every=2), out)
    (out / ".model-0000006.npz.zzz.tmp").write_bytes(b"PK")
    (out / "model-0000002.npz").write_bytes(b"an older checkpoint not yet deleted")
    train("hybrid", 0, cfg, TrainConfig(episodes=6, checkpoint_every=2), out, resume=True)
    assert not list(out.glob(".*.tmp"))
    names = sorted(p.name for p in out.iterdir())
    assert names == ["config.json", "manifest.json", "model-0000006.npz", "train_log.csv"]
