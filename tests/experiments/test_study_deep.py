"""A study with deep methods (issue 13): they train per condition and seed like a learned
method, on their learner's defaults, ``deep_config`` and ``deep_steps``; the keys only with a
deep method (an older study keeps its study_hash); one-line errors; without torch, the
one-line torch error before any job; and a small deep study end to end, byte-identical with
1 and 2 workers and on a resume, with a sane dry run."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import pytest

from stigmarl.cli import main
from stigmarl.config import ConfigError
from stigmarl.experiments.study import dry_run, job_episodes, load_study, parse_study
from tests.experiments.test_study import BASE, ROOT, snapshot

STUDY_HASHES = {  # the shipped studies' hashes before deep methods came to studies
    "paper-sensitivity-quick": "cac6d34354bc69ab63449c65",
    "paper-sensitivity": "5401ddcf16699a2d8b047b75",
    "robustness-quick": "290f25be2e867d36a9869450",
    "robustness": "12434eb12673ceacf09169e7",
    "scaling-quick": "f84a5e192dfcfaa19912fd45",
    "scaling": "6fee1ffce1bdfd31e2298421",
}

DEEP = {**BASE, "methods": ["random", "hybrid", "ippo"], "deep_steps": 6000}


def test_a_study_without_deep_methods_keeps_its_study_hash() -> None:
    for name, want in STUDY_HASHES.items():
        study = load_study(ROOT / "studies" / f"{name}.toml")
        assert "deep_steps" not in study.spec and "deep_config" not in study.spec
        assert study.study_hash == want, name


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"deep_steps": 1000},
            "deep_steps: no method of the study is deep (methods: random, hybrid); "
            "it changes nothing",
        ),
        (
            {"deep_config": {"ippo": {"num_envs": 2}}},
            "deep_config: no method of the study is deep (methods: random, hybrid); "
            "it changes nothing",
        ),
        (
            {**DEEP, "deep_steps": 0},
            "deep_steps: must be an integer in 1..10,000,000,000, got 0",
        ),
        (
            {**DEEP, "deep_steps": "many"},
            "deep_steps: must be an integer in 1..10,000,000,000, got 'many'",
        ),
        (
            {**DEEP, "deep_config": 3},
            "deep_config: expected a table of tables by method, got 3",
        ),
        (
            {**DEEP, "deep_config": {"mappo": {"num_envs": 2}}},
            "deep_config: 'mappo' is not a deep method of the study (ippo); it changes nothing",
        ),
        (
            {**DEEP, "deep_config": {"ippo": {"total_steps": 5}}},
            "deep_config: ippo: set the budget with deep_steps",
        ),
        (
            {**DEEP, "methods": ["random", "ippo"], "grid": {"learning_rate": [0.1, 0.2]}},
            "grid.learning_rate: a training key, and no method of the study is learned "
            "(tabular Q; methods: random, ippo); it changes nothing "
            "(a deep learner's keys go in deep_config)",
        ),
    ],
)
def test_bad_deep_keys_are_one_line(change, message) -> None:
    with pytest.raises(ConfigError) as info:
        parse_study({**BASE, **change})
    assert str(info.value) == message


@pytest.mark.parametrize(
    ("deep_config", "message"),
    [
        ({"ippo": {"bogus": 1}}, "deep_config: ippo: 'bogus' is not a key of stigmarl.deep.ippo"),
        ({"ippo": {"num_envs": 0}}, "deep_config: ippo: num_envs: expected an integer"),
    ],
)
def test_a_learner_key_is_checked_by_its_learner(deep_config, message) -> None:
    pytest.importorskip("torch")
    with pytest.raises(ConfigError) as info:
        parse_study({**DEEP, "deep_config": deep_config})
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


def test_the_deep_keys_are_in_the_spec_only_with_a_deep_method() -> None:
    pytest.importorskip("torch")
    plain = parse_study(BASE)
    assert "deep_steps" not in plain.spec
    study = parse_study(DEEP)
    assert study.spec["deep_steps"] == 6000 and study.spec["deep_config"] == {}
    assert parse_study({**DEEP, "deep_steps": 7000}).study_hash != study.study_hash
    default = parse_study({k: v for k, v in DEEP.items() if k != "deep_steps"})
    assert default.spec["deep_steps"] == 2_000_000  # the learners' default budget
    tuned = parse_study({**DEEP, "deep_config": {"ippo": {"num_envs": 2}}})
    assert tuned.spec["deep_config"] == {"ippo": {"num_envs": 2}}
    train = [j for j in tuned.jobs if j.kind == "train" and j.method == "ippo"]
    assert [j.spec["train"]["num_envs"] for j in train] == [2, 2]
    assert train[0].spec["train"]["total_steps"] == 6000


def test_deep_methods_train_per_seed_and_read_env_keys_not_training_keys() -> None:
    pytest.importorskip("torch")
    study = parse_study({**DEEP, "grid": {"learning_rate": [0.1, 0.2], "n_drones": [2, 3]}})
    trains = {}
    for j in study.jobs:
        if j.kind == "train":
            trains.setdefault(j.method, set()).add(j.key)
    # hybrid: 2 learning rates x 2 drone counts x 2 seeds; ippo: 2 drone counts x 2 seeds
    assert {m: len(k) for m, k in trains.items()} == {"hybrid": 8, "ippo": 4}
    for cond in study.conditions:
        ippo = [j for j in cond.evals if j.method == "ippo"]
        assert [len(j.depends) for j in ippo] == [1, 1]
        model = next(j for j in study.jobs if j.key == ippo[0].depends[0])
        assert model.spec["env"]["n_drones"] == cond.env.n_drones
    # a deep training job runs whole iterations of num_envs worlds (16 x 60 steps on smoke)
    job = next(j for j in study.jobs if j.method == "ippo" and j.kind == "train")
    env = study.conditions[0].env
    per_iteration = env.max_steps * 16 * env.n_drones
    assert job_episodes(job, env) == -(-6000 // per_iteration) * 16


@pytest.mark.parametrize(
    "grid",
    [
        {"false_alarm_rate": [0.0, 0.2]},
        {"link_model": ["iid", "distance"]},  # (a local-comm key: the training is global)
        {"comm_delay": [0, 2]},
    ],
)
def test_a_deep_study_trains_without_the_fault_keys(grid) -> None:
    pytest.importorskip("torch")
    methods = [*DEEP["methods"], "mappo", "iql"]
    study = parse_study(
        {**DEEP, "methods": methods, "comm": [{"comm": "local", "dropout": 0.0}], "grid": grid}
    )
    for method in ("ippo", "mappo", "iql"):
        trains = {j.key for j in study.jobs if j.kind == "train" and j.method == method}
        assert len(trains) == 2  # one model per seed serves both fault conditions


def test_a_deep_study_without_torch_is_one_line_and_writes_nothing(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    monkeypatch.setitem(sys.modules, "torch", None)  # as if stigmarl[deep] were not installed
    path = tmp_path / "deep.toml"
    path.write_text('preset = "smoke"\nmethods = ["random", "ippo"]\nreference = "random"\n')
    code = main(["study", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("stigmarl: error: method: deep learners need torch")
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------- end to end
SMALL = """\
# Does IPPO beat the random walk with 2 and 3 drones on the smoke world?
preset = "smoke"
methods = ["random", "ippo"]
reference = "random"
seeds = 2
maps = 2
deep_steps = 6000
[grid]
n_drones = [2, 3]
"""


@pytest.fixture(scope="module")
def deep_study(tmp_path_factory) -> tuple[Path, Path]:
    pytest.importorskip("torch")
    folder = tmp_path_factory.mktemp("deepstudy")
    path = folder / "deep.toml"
    path.write_text(SMALL)
    out = folder / "w2"
    assert main(["study", str(path), "--out", str(out), "--workers", "2"]) == 0
    return path, out


@pytest.mark.slow
def test_a_deep_study_runs_and_writes_its_outputs(deep_study) -> None:
    path, out = deep_study
    study = load_study(path)
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert len(rows) == 2 * 2 * 2 * 2  # conditions x methods x seeds x maps
    assert {r["method"] for r in rows} == {"random", "ippo"}
    comps = list(csv.DictReader((out / "comparisons.csv").open()))
    assert {(r["reference"], r["method"]) for r in comps} == {("random", "ippo")}
    assert "IPPO" in (out / "report.md").read_text()  # the registry's label
    timing = list(csv.DictReader((out / "timing.csv").open()))
    assert len(timing) == len(study.jobs) == 4 + 8
    deep_train = [r for r in timing if r["kind"] == "train"]
    assert {r["method"] for r in deep_train} == {"ippo"}
    # world-episodes of whole iterations: 16 worlds x 60 steps x n drones >= 6000 agent-steps
    assert sorted(int(r["episodes"]) for r in deep_train) == [48, 48, 64, 64]
    for r in deep_train:
        log = out / "jobs" / r["key"] / "model" / "train_log.csv"
        steps = [int(x["agent_steps"]) for x in csv.DictReader(log.open())]
        assert steps[-1] == int(r["episodes"]) * 60 * int(r["drones"])


@pytest.mark.slow
def test_a_deep_study_is_the_same_with_one_worker_and_on_a_resume(
    deep_study, tmp_path: Path
) -> None:
    path, out = deep_study
    one = tmp_path / "w1"
    assert main(["study", str(path), "--out", str(one), "--workers", "1"]) == 0
    assert snapshot(one) == snapshot(out)
    study = load_study(path)
    lost = next(j for j in study.jobs if j.kind == "train")  # a model and its evaluations
    (one / "jobs" / lost.key / "done.json").unlink()
    (one / "summary.csv").unlink()
    before = list(csv.DictReader((one / "timing.csv").open()))
    assert main(["study", str(path), "--out", str(one), "--resume", "--workers", "2"]) == 0
    assert snapshot(one) == snapshot(out)
    after = list(csv.DictReader((one / "timing.csv").open()))
    ran = [r["key"] for r, b in zip(after, before, strict=True) if r != b]  # new times
    # only the lost model trained again, and the evaluations of it (the runner's rule)
    assert ran == [j.key for j in study.jobs if lost.key in (j.key, *j.depends)]
    assert len(ran) == 2


@pytest.mark.slow
def test_a_deep_study_dry_run_calibrates_a_short_deep_training(deep_study, capsys) -> None:
    path, out = deep_study
    study = load_study(path)
    calls = []

    def calibrate(method, env, deep, comm):
        calls.append((method, env.n_drones, deep and deep["total_steps"], comm and comm.mode))
        return 0.5, 0.01

    plan = dry_run(study, out.with_name("never"), calibrate)
    # a training (comm None) and an evaluation calibration each, per world
    kinds = (("ippo", 6000, None), ("ippo", 6000, "global"), ("random", None, "global"))
    assert sorted(calls, key=str) == sorted(
        [(m, n, s, c) for m, s, c in kinds for n in (2, 3)], key=str
    )
    # 4 trainings of 64 or 48 episodes, 8 evaluations of 2 maps, each 0.5 s fixed
    assert plan.cpu_seconds == pytest.approx(12 * 0.5 + 0.01 * (2 * 64 + 2 * 48 + 8 * 2))
    assert not out.with_name("never").exists()
    assert main(["study", str(path), "--out", str(out), "--dry-run"]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    assert line.startswith("2 conditions, 12 distinct jobs (0 new, 12 cached")
    assert main(["study", str(path), "--out", str(out.with_name("fresh")), "--dry-run"]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    seconds = float(line.split("estimated CPU time ")[1].split(" s")[0])
    assert 0.0 < seconds < 600.0  # the real calibration: a few seconds of work


@pytest.mark.slow
def test_a_deep_training_estimate_counts_the_start_of_its_own_process(monkeypatch) -> None:
    import dataclasses

    from stigmarl.config import preset
    from stigmarl.deep import ippo
    from stigmarl.experiments import study as study_module
    from stigmarl.sim.comm import Comm

    monkeypatch.setattr(study_module, "start_seconds", lambda row: 1000.0)
    env = preset("smoke")
    deep = dataclasses.asdict(ippo.Config(num_envs=2))
    fixed, _ = study_module._episode_seconds("ippo", env, deep)  # its training job
    assert 1000.0 <= fixed < 1100.0
    fixed, _ = study_module._episode_seconds("ippo", env, deep, Comm("global"))  # evaluations
    assert fixed < 1000.0
