"""Training, checkpoints, exact resume (also after SIGKILL), models, evaluation and their CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stigmarl.cli import main
from stigmarl.config import ConfigError, preset, resolve_config
from stigmarl.evaluation import RECORD_COLUMNS, eval_world, evaluate
from stigmarl.io import LOCK_NAME, FolderInUse, sha256_file
from stigmarl.training import (
    MAX_EPISODES,
    ModelError,
    TrainConfig,
    epsilon,
    load_model,
    resume_config,
    train,
)
from tests.helpers import argv, checkpointed, kill_mid_run

SMOKE = preset("smoke")
EXE = str(Path(sys.executable).with_name("stigmarl"))


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_epsilon_schedule():
    assert epsilon(0) == 1.0
    assert round(epsilon(5000), 4) == 0.1353
    assert epsilon(10_000) == 0.05 and epsilon(100_000) == 0.05
    assert all(epsilon(e) >= 0.05 for e in range(0, 20_000, 97))


@pytest.mark.parametrize(
    "kwargs,key",
    [
        ({"episodes": 0}, "episodes"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"discount": 1.5}, "discount"),
        ({"q_sharing": "pooled"}, "q_sharing"),
        ({"episodes": 2.5}, "episodes"),
        ({"checkpoint_every": 0}, "checkpoint_every"),
        ({"episodes": True}, "episodes"),
        ({"episodes": MAX_EPISODES + 1}, "episodes"),
        ({"episodes": 10**30}, "episodes"),
        ({"checkpoint_every": MAX_EPISODES + 1}, "checkpoint_every"),
        ({"learning_rate": True}, "learning_rate"),
        ({"q_init": float("nan")}, "q_init"),
        ({"q_init": float("inf")}, "q_init"),
        ({"q_sharing": 1}, "q_sharing"),
    ],
)
def test_train_config_validation(kwargs, key):
    with pytest.raises(ConfigError, match=f"^{key}:"):
        TrainConfig(**kwargs)


@pytest.fixture(scope="module")
def smoke_model(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("model") / "hybrid"
    train("hybrid", 0, SMOKE, TrainConfig(episodes=2000, checkpoint_every=400), out)
    return out


def test_training_output_layout_and_compact_model(smoke_model):
    names = sorted(p.name for p in smoke_model.iterdir())
    assert names == ["config.json", "manifest.json", "model-0002000.npz", "train_log.csv"]
    manifest = json.loads((smoke_model / "manifest.json").read_text())
    assert manifest["episodes_done"] == 2000 and manifest["method"] == "hybrid"
    assert manifest["config_hash"] == SMOKE.config_hash()
    assert manifest["file_sha256"]["model"] == sha256_file(smoke_model / "model-0002000.npz")
    lines = (smoke_model / "train_log.csv").read_text().splitlines()
    assert lines[0] == "episode,epsilon,team_return,coverage_pct,victims_pct"
    assert len(lines) == 2001 and lines[1].startswith("0,1.0,")
    model = load_model(smoke_model)
    assert model.q.shape == (3, 276_480, 5)
    assert manifest["rows_stored"] == int(model.touched.sum())
    untouched = model.q[~model.touched]
    assert np.all(untouched == 2.0)  # optimistic init where training never went
    full_size = model.q.nbytes
    assert (smoke_model / "model-0002000.npz").stat().st_size < full_size / 50


@pytest.mark.slow
def test_training_is_deterministic(tmp_path, smoke_model):
    out = tmp_path / "again"
    train("hybrid", 0, SMOKE, TrainConfig(episodes=2000, checkpoint_every=400), out)
    assert _files(out) == _files(smoke_model)


def test_learning_beats_random_on_smoke(smoke_model):
    model = load_model(smoke_model)
    learned = evaluate("hybrid", SMOKE, model=model, maps=30)
    rand = evaluate("random", SMOKE, maps=30, seeds=range(3))
    cov_learned = np.mean([r["coverage_pct"] for r in learned.records])
    cov_random = np.mean([r["coverage_pct"] for r in rand.records])
    assert cov_learned > cov_random + 3.0, (cov_learned, cov_random)


@pytest.mark.slow
def test_resume_in_process_equals_uninterrupted(tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    tc = TrainConfig(episodes=600, checkpoint_every=100)
    train("rl_only", 3, SMOKE, tc, full)
    train("rl_only", 3, SMOKE, TrainConfig(episodes=300, checkpoint_every=100), part)
    res = train("rl_only", 3, SMOKE, tc, part, resume=True)
    assert res.resumed_from == 300
    assert _files(part) == _files(full)


@pytest.mark.slow
def test_sigkill_then_resume_is_byte_identical(tmp_path):
    args = argv(
        "train --method hybrid --preset smoke --seed 1 --episodes 6000 --checkpoint-every 100"
    )
    ref = tmp_path / "ref"
    assert main([*args, "--out", str(ref)]) == 0
    victim = tmp_path / "killed"
    progress = checkpointed(victim / "manifest.json", "episodes_done")
    done = kill_mid_run([EXE, *args, "--out", str(victim)], progress, 500)
    assert 500 <= done < 6000, done  # killed mid-run, a checkpoint left behind
    assert main([*args, "--out", str(victim), "--resume"]) == 0
    assert _files(victim) == _files(ref)


def _cli(capsys, *argv):
    code = main(list(argv))
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["train", "--method", "hybrid", "--episodes", "-3"], "--episodes"),
        (["train", "--method", "genius"], "--method"),
        (["train", "--method", "random"], "not a learned method"),
        (["train", "--method", "hybrid", "--set", "q_sharing=pooled"], "q_sharing"),
        (
            ["train", "--method", "hybrid", "--set", "comm_delay=2"],
            "comm_delay: training runs in global comm, which has no links",
        ),
        (
            ["train", "--method", "ippo", "--set", "link_model=distance"],
            "link_model: training runs in global comm, which has no links",
        ),
        (["evaluate", "--method", "hybrid"], "needs a trained model"),
        (["evaluate", "--method", "genius"], "--method"),
        (["evaluate", "--method", "hybrid", "--model", "/nonexistent"], "manifest.json"),
        (["evaluate", "--method", "random", "--model", "/tmp"], "takes no model"),
        (["evaluate", "--method", "random", "--maps", "0"], "--maps"),
    ],
)
def test_cli_bad_input(capsys, tmp_path, argv, needle):
    if "--out" not in argv:
        argv = [*argv, "--out", str(tmp_path / "o")]
    code, err = _cli(capsys, *argv)
    assert code == 2 and err.startswith("stigmarl: error:") and err.count("\n") == 1, err
    assert needle in err


def test_cli_refuses_non_empty_out_and_keeps_it(capsys, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    code, err = _cli(capsys, "train", "--method", "hybrid", "--preset", "smoke", "--out", str(out))
    assert code == 2 and "not empty" in err
    code, err = _cli(
        capsys, "evaluate", "--method", "random", "--preset", "smoke", "--out", str(out)
    )
    assert code == 2 and "not empty" in err
    assert _files(out) == {"precious.txt": b"keep me"}
    code, err = _cli(
        capsys, *argv("train --method hybrid --preset smoke --out", tmp_path / "none", "--resume")
    )
    assert code == 2 and "no checkpoint" in err


def test_resume_with_other_settings_is_refused(capsys, tmp_path):
    out = tmp_path / "o"
    base = argv("train --method hybrid --preset smoke --episodes 50 --out", out)
    assert main(base) == 0
    before = _files(out)
    code, err = _cli(capsys, *base, "--resume", "--set", "learning_rate=0.5")
    assert code == 2 and "learning_rate differs" in err
    code, err = _cli(capsys, *base, "--resume", "--set", "n_drones=2")  # (the key behind the hash)
    assert code == 2 and "n_drones differs from the checkpoint (checkpoint 3, now 2)" in err
    # the fault keys, which the config hash leaves out, too (and config.json is kept)
    code, err = _cli(capsys, *base, "--resume", "--set", "detection_model=exponential")
    assert code == 2 and "detection_model differs" in err
    assert _files(out) == before
    harsh = argv("train --method hybrid --preset smoke --episodes 50 --out", tmp_path / "h")
    assert main([*harsh, "--set", "failure_rate=0.01"]) == 0
    code, err = _cli(capsys, *harsh, "--resume", "--set", "failure_rate=0.2")
    assert (
        code == 2 and "failure_rate differs from the checkpoint (checkpoint 0.01, now 0.2)" in err
    )


def test_mismatched_model_is_refused_with_the_difference(capsys, smoke_model, tmp_path):
    code, err = _cli(
        capsys, *argv("evaluate --method rl_only --model", smoke_model, "--out", tmp_path / "a")
    )
    assert code == 2 and "trained for 'hybrid'" in err
    base = ["evaluate", "--method", "hybrid", "--model", str(smoke_model), "--preset", "smoke"]
    code, err = _cli(capsys, *base, "--set", "n_drones=2", "--out", str(tmp_path / "b"))
    assert code == 2 and "drone count differs" in err
    code, err = _cli(capsys, *base, "--set", "comm_radius=3", "--out", str(tmp_path / "c"))
    assert code == 2 and "config hash differs" in err
    assert err.rstrip().endswith("(comm_radius: the model has 6.0, the env 3.0)"), err
    more = ["--set", "comm_radius=3", "--set", "max_steps=70", "--set", "sensing_radius=1"]
    code, err = _cli(capsys, *base, *more, "--out", str(tmp_path / "d"))
    assert err.rstrip().endswith("(comm_radius: the model has 6.0, the env 3.0, and 2 more keys)")


def test_evaluate_cli_outputs(capsys, smoke_model, tmp_path):
    out = tmp_path / "ev"
    assert (
        main(
            argv(
                "evaluate --method hybrid --model",
                smoke_model,
                "--maps 4 --comm local --dropout 0.5 --out",
                out,
            )
        )
        == 0
    )
    lines = (out / "episodes.csv").read_text().splitlines()
    assert lines[0].split(",") == list(RECORD_COLUMNS)
    # renamed from train_seed, map_seed: one name per concept
    assert lines[0].startswith("method,run_seed,map_index,comm,dropout,coverage_pct,")
    assert len(lines) == 5 and all(ln.startswith("hybrid,0,") for ln in lines[1:])
    assert [ln.split(",")[2] for ln in lines[1:]] == ["0", "1", "2", "3"]
    curves = np.load(out / "curves.npz", allow_pickle=False)["coverage"]
    assert curves.shape == (4, SMOKE.max_steps)
    assert json.loads((out / "config.json").read_text())["height"] == 12
    cov = [float(ln.split(",")[5]) for ln in lines[1:]]
    assert np.allclose(curves[:, -1], cov)


def test_same_evaluation_maps_for_every_method():
    a = evaluate("random", SMOKE, maps=3, seeds=[0, 1])
    b = evaluate("stigmergy", SMOKE, maps=3)
    assert [r["map_index"] for r in a.records] == [0, 1, 2, 0, 1, 2]
    assert [r["map_index"] for r in b.records] == [0, 1, 2]
    w0 = eval_world(SMOKE, 0, 1)
    w1 = eval_world(SMOKE, 0, 1)
    assert w0.to_text() == w1.to_text()
    assert eval_world(SMOKE, 0, 2).to_text() != w0.to_text()


def test_shared_q_table(tmp_path):
    out = tmp_path / "shared"
    train("no_density", 0, SMOKE, TrainConfig(episodes=200, q_sharing="shared"), out)
    model = load_model(out)
    assert model.q.shape == (1, 92_160, 5)
    res = evaluate("no_density", SMOKE, model=model, maps=2)
    assert len(res.records) == 2


def test_drones_that_fail_learn_nothing_after_their_last_step(tmp_path):
    # all three smoke drones fail on step 1: each learns that step's transition alone, as the
    # end of its episode (reward 0, nothing bootstrapped), and nothing of the other 299 steps
    out = tmp_path / "failed"
    cfg = SMOKE.replace(failure_schedule=((1, 0), (1, 1), (1, 2)))
    train("hybrid", 0, cfg, TrainConfig(episodes=1), out)
    model = load_model(out)
    changed = np.argwhere(model.q != TrainConfig().q_init)
    assert sorted(changed[:, 0].tolist()) == [0, 1, 2]  # one entry of each drone's table
    assert (model.q[tuple(changed.T)] == 2.0 + 0.18 * (0.0 - 2.0)).all()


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


def test_a_model_trained_on_a_map_reloads_its_config(tmp_path):
    (tmp_path / "scene.txt").write_text("D..#V\n.~...\n..D..\n")
    cfg = resolve_config("smoke", overrides=[f"map_file={tmp_path / 'scene.txt'}"])
    out = tmp_path / "model"
    train("hybrid", 0, cfg, TrainConfig(episodes=3), out)
    model = load_model(out)
    again = model.env_config()  # the manifest holds the path: the map is read again
    assert again == cfg and again.config_hash() == cfg.config_hash()
    model.check_for("hybrid", again)
    assert evaluate("hybrid", again, model=model, maps=1).records
    from stigmarl.experiments.runner import _env_from_spec

    assert _env_from_spec({"env": json.loads(cfg.to_json())}) == cfg


# ---------------------------------------------------------------------- one writer, resume
_HOLD_LOCK = """
import sys, time
from stigmarl.io import folder_lock
with folder_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(120)
"""


def test_a_second_process_gets_folder_in_use_and_touches_nothing(tmp_path):
    out = tmp_path / "run"
    tc = TrainConfig(episodes=4, checkpoint_every=2)
    train("hybrid", 0, SMOKE, tc, out)
    src = str(Path(__import__("stigmarl").__file__).parents[1])
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD_LOCK, str(out)],
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": src},
    )
    try:
        assert holder.stdout.readline() == b"locked\n"
        before = _files(out)
        assert before[LOCK_NAME] == f"{holder.pid}\n".encode()
        more = TrainConfig(episodes=6, checkpoint_every=2)
        for kwargs in ({}, {"force": True}, {"resume": True}):
            with pytest.raises(
                FolderInUse, match=f"^--out: {out} is in use by process {holder.pid}$"
            ):
                train("hybrid", 0, SMOKE, more, out, **kwargs)
            assert _files(out) == before
    finally:
        holder.kill()
        holder.wait()
    assert load_model(out).manifest["episodes_done"] == 4  # the first run's result, intact
    assert train("hybrid", 0, SMOKE, more, out, resume=True).resumed_from == 4


class _Stop(Exception):
    pass


def _stop_at(episode: int):
    def on_episode(e: int, row: tuple) -> None:
        if e == episode:
            raise _Stop

    return on_episode


def test_resume_continues_the_runs_own_total(tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    tc = TrainConfig(episodes=40, checkpoint_every=20)
    train("rl_only", 2, SMOKE, tc, full)
    with pytest.raises(_Stop):
        train("rl_only", 2, SMOKE, tc, part, on_episode=_stop_at(25))
    assert json.loads((part / "manifest.json").read_text())["episodes_done"] == 20
    assert resume_config(part, {"episodes": 60}) == TrainConfig(episodes=60, checkpoint_every=20)
    again = resume_config(part, {})  # every key not given is the run's own, not the default
    assert again == tc and again.episodes != TrainConfig().episodes
    assert train("rl_only", 2, SMOKE, again, part, resume=True).resumed_from == 20
    assert _files(part) == _files(full)


def test_a_run_killed_before_its_first_checkpoint_resumes_from_0(tmp_path):
    ref, out = tmp_path / "ref", tmp_path / "killed"
    tc = TrainConfig(episodes=6, checkpoint_every=3)
    train("hybrid", 4, SMOKE, tc, ref)
    leftovers = {
        "config.json": SMOKE.to_json().encode(),
        LOCK_NAME: b"999999\n",  # a SIGKILLed holder leaves its lock file (not its lock)
        ".model-0000000.npz.k1ll3d.tmp": b"PK half",
        "model-0000000.npz": b"written before its manifest",
    }
    out.mkdir()
    for name, data in leftovers.items():
        (out / name).write_bytes(data)
    with pytest.raises(ModelError, match="is not empty"):  # a plain rerun: --resume or --force
        train("hybrid", 4, SMOKE, tc, out)
    assert resume_config(out, {"checkpoint_every": 3}) == TrainConfig(checkpoint_every=3)
    other = SMOKE.replace(n_drones=2)
    with pytest.raises(ModelError, match=r"config.json names another config \(n_drones: 3"):
        train("hybrid", 4, other, tc, out, resume=True)
    stale_lock_taken = {k: v for k, v in leftovers.items() if k != LOCK_NAME}
    assert _files(out) == stale_lock_taken  # the lock file goes with the lock's release
    (out / "notes.txt").write_text("not a training file")
    with pytest.raises(ModelError, match="has no checkpoint"):
        train("hybrid", 4, SMOKE, tc, out, resume=True)
    (out / "notes.txt").unlink()
    assert train("hybrid", 4, SMOKE, tc, out, resume=True).resumed_from == 0
    assert _files(out) == _files(ref)


def test_a_folder_that_lost_its_manifest_is_not_restarted_over_its_training(tmp_path):
    out = tmp_path / "run"
    train("hybrid", 4, SMOKE, TrainConfig(episodes=6, checkpoint_every=3), out)
    (out / "manifest.json").unlink()  # lost: the model and the log of 6 episodes remain
    before = _files(out)
    with pytest.raises(ModelError, match="has no checkpoint"):
        train("hybrid", 4, SMOKE, TrainConfig(episodes=9, checkpoint_every=3), out, resume=True)
    assert _files(out) == before
