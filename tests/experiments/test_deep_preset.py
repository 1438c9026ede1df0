"""``stigmarl reproduce --preset deep-quick``: every deep learner trained and evaluated beside
hybrid and the rule-based methods, their tables, curves and report, byte-identical for any
number of workers and on a resume (issue 13, item 5)."""

from __future__ import annotations

import csv
import json
import shutil

import pytest

from stigmarl.cli import main
from stigmarl.experiments import resolve_protocol
from stigmarl.experiments.protocol import DEEP_PRESET, build_jobs
from tests.experiments.test_reproduce import snapshot

pytest.importorskip("torch")

DEEP = DEEP_PRESET["deep"]
BESIDE = ("random", "frontier", "stigmergy", "hybrid")


@pytest.fixture(scope="module")
def deep_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("deep") / "dq"
    assert main(["reproduce", "--preset", "deep-quick", "--workers", "2", "--out", str(out)]) == 0
    return out


def test_the_deep_presets_plan_every_deep_method_beside_hybrid():
    protocol, env, tc = resolve_protocol("deep-quick")
    assert protocol.deep == DEEP and protocol.learned == ("hybrid",) and not protocol.dropouts
    jobs = build_jobs(protocol, env, tc)
    train = [(j.method, j.seed) for j in jobs if j.kind == "train"]
    assert train == [(m, s) for m in ("hybrid", *DEEP) for s in (0, 1)]
    spec = next(j.spec for j in jobs if j.method == "mappo_patch" and j.kind == "train")
    assert spec["train"]["total_steps"] == protocol.deep_steps == 20_000
    assert spec["train"]["critic_channels"] == 16  # the learner's own Config, every key
    evals = [j for j in jobs if j.kind == "eval"]
    assert [j.method for j in evals[::2]] == [*BESIDE[:3], "hybrid", *DEEP]
    assert all(j.depends for j in evals if j.method in DEEP)
    # a deep budget changes only the deep jobs' keys
    more = build_jobs(*resolve_protocol("deep-quick", overrides=["deep_steps=30000"]))
    changed = {j.method for j, k in zip(jobs, more, strict=True) if j.key != k.key}
    assert changed == set(DEEP)
    full, _, _ = resolve_protocol("deep")
    assert (full.seeds, full.maps, full.deep_steps, full.deep) == (5, 30, 2_000_000, DEEP)


@pytest.mark.parametrize(
    "overrides,message",
    [
        (['deep=["hybrid"]'], "deep: 'hybrid' is not a deep method (choose from ippo, "),
        (['deep=["hybird"]'], "deep: unknown method 'hybird'"),
        (['deep=["ippo","ippo"]'], "deep: a method is listed twice in ['ippo', 'ippo']"),
        (["deep_steps=0"], "deep_steps: must be an integer in 1..10,000,000,000, got 0"),
        (
            ['dropout_methods=["ippo"]', "deep=[]"],
            "dropout_methods: 'ippo' is not among the learned or deep methods",
        ),
    ],
)
def test_deep_keys_are_checked(overrides, message):
    with pytest.raises(ValueError) as exc:
        resolve_protocol("deep-quick", overrides=[*overrides, "dropouts=[0.0]"])
    assert str(exc.value).startswith(message)


@pytest.mark.slow
def test_deep_quick_trains_evaluates_and_reports_every_deep_method(deep_run):
    manifest = json.loads((deep_run / "manifest.json").read_text())
    assert len(manifest["jobs"]) == 8 * 2 + 11 * 2
    assert all(j["status"] == "done" for j in manifest["jobs"])
    with (deep_run / "episodes.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 11 * 2 * 3
    assert {r["method"] for r in rows} == {*BESIDE, *DEEP}
    for m in DEEP:  # each deep model's training log, one row per iteration
        with (deep_run / "training" / f"{m}-seed1.csv").open() as fh:
            log = list(csv.DictReader(fh))
        assert int(log[-1]["agent_steps"]) >= 20_000, m
    with (deep_run / "tables" / "deep.csv").open() as fh:
        assert [r["method"] for r in csv.DictReader(fh)] == [*BESIDE, *DEEP]
    with (deep_run / "tables" / "deep_welch.csv").open() as fh:
        welch = list(csv.DictReader(fh))
    assert [(r["base"], r["other"]) for r in welch[::2]] == [
        *(("hybrid", m) for m in DEEP),
        ("mappo", "mappo_rl_only"),
        ("mappo", "mappo_patch"),
    ]
    png = deep_run / "figures" / "deep_learning_curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (deep_run / "report.md").read_text()
    assert "## Deep learners beside the paper's methods" in md and "### Deep ablation" in md
    assert "- QMIX (`qmix`): 2 training seeds ×" in md


@pytest.mark.slow
def test_deep_quick_is_the_same_with_one_worker_and_on_a_resume(deep_run, tmp_path, capsys):
    # the two-worker run with every seed-1 job removed, resumed on one worker: half of every
    # method's jobs (training and evaluation) are redone in one process, and every output is
    # the same bytes (a whole second run took 205 s here, this half of it about 100 s)
    one = tmp_path / "one"
    shutil.copytree(deep_run, one)
    jobs = json.loads((one / "manifest.json").read_text())["jobs"]
    redo = [j for j in jobs if j["seed"] == 1]
    assert {j["method"] for j in redo} == {*BESIDE, *DEEP} and len(redo) == len(jobs) // 2
    for job in redo:
        shutil.rmtree(one / "jobs" / job["key"])
    capsys.readouterr()
    args = ["reproduce", "--preset", "deep-quick", "--out", str(one), "--resume"]
    assert main([*args, "--workers", "1"]) == 0
    assert "38 jobs (19 reused)" in capsys.readouterr().out
    assert snapshot(one) == snapshot(deep_run)
    assert main(args) == 0
    line = capsys.readouterr().out
    assert "38 jobs (38 reused)" in line
    calls = json.loads((one / "wall_times.json").read_text())["calls"]
    assert len(calls) == 3 and f"; 3 calls in all: {sum(calls):.1f} s) -> " in line
    assert snapshot(one) == snapshot(deep_run)


def test_the_deep_preset_without_torch_is_one_line_and_writes_nothing(
    tmp_path, capsys, monkeypatch
):
    import sys

    monkeypatch.setitem(sys.modules, "torch", None)  # as if stigmarl[deep] were not installed
    code = main(["reproduce", "--preset", "deep-quick", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("stigmarl: error: method: deep learners need torch")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "override,message",
    [
        ("deep_config={mappo={bogus=1}}", "deep_config: mappo: 'bogus' is not a key of "),
        ("deep_config={mappo={num_envs=0}}", "deep_config: mappo: num_envs: expected an integer"),
        ("deep_config={hybrid={a=1}}", "deep_config: 'hybrid' is not a deep method"),
        ("deep_config=3", "deep_config: expected a table of tables by method, got 3"),
        ("deep_config={qmix={total_steps=5}}", "deep_config: qmix: set the budget with deep_"),
    ],
)
def test_deep_config_is_checked_before_any_job(override, message):
    with pytest.raises(ValueError) as exc:
        build_jobs(*resolve_protocol("deep", overrides=[override]))
    assert str(exc.value).startswith(message)


def test_deep_config_sets_a_learners_keys_and_only_its_jobs_keys():
    protocol, env, tc = resolve_protocol("deep")
    train = {j.method: j.spec["train"] for j in build_jobs(protocol, env, tc) if j.kind == "train"}
    assert [train[m]["num_envs"] for m in ("ippo", "mappo", "mappo_patch")] == [16, 2, 2]
    assert (train["qmix"]["buffer_size"], train["vdn"]["buffer_size"]) == (800, 5000)
    jobs = build_jobs(protocol, env, tc)
    other = resolve_protocol("deep", overrides=["deep_config={mappo={num_envs=3,hidden=32}}"])
    assert other[0].deep_config["mappo"] == {"num_envs": 3, "hidden": 32}
    assert other[0].deep_config["qmix"] == {"buffer_size": 800}  # the preset's other rows stay
    changed = {j.method for j, k in zip(jobs, build_jobs(*other), strict=True) if j.key != k.key}
    assert changed == {"mappo"}
    # a row of a deep method the protocol does not train is checked all the same
    bogus = ['deep=["ippo"]', "deep_config={qmix={bogus=1}}"]
    with pytest.raises(ValueError, match="^deep_config: qmix: 'bogus' is not a key of"):
        build_jobs(*resolve_protocol("deep", overrides=bogus))
    # a narrower `deep` leaves the other methods' rows unused
    two = build_jobs(*resolve_protocol("deep", overrides=['deep=["ippo","mappo"]']))
    assert {j.method for j in two if j.kind == "train"} == {"hybrid", "ippo", "mappo"}


@pytest.mark.parametrize(
    "override,message",
    [
        (
            "deep_config={mappo={num_envs=16}}",
            "deep_config: mappo: num_envs: a rollout of 16 worlds holds 563 MB of global states,"
            " over the 160 MB limit (ppo.STATE_BUFFER_LIMIT); use num_envs <= 4",
        ),
        (
            "deep_config={qmix={buffer_size=5000}}",
            "deep_config: qmix: buffer_size: 5000 joint transitions take 712 MB, over the 128 MB"
            " limit (iql.REPLAY_LIMIT); use buffer_size <= 898",
        ),
        (
            "deep_config={iql={buffer_size=10000000}}",
            "deep_config: iql: buffer_size: 10000000 transitions take",
        ),
    ],
)
def test_a_learner_over_its_memory_limits_is_refused_before_any_job(
    override, message, tmp_path, capsys
):
    with pytest.raises(ValueError) as exc:
        build_jobs(*resolve_protocol("deep", overrides=[override]))
    assert str(exc.value).startswith(message)
    out = tmp_path / "o"
    assert main(["reproduce", "--preset", "deep", "--set", override, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"stigmarl: error: {message}") and err.count("\n") == 1
    assert not out.exists()
