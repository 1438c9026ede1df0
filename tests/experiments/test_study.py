"""``stigmarl study``: parsing and its one-line errors, shared jobs, the quick scaling study
end to end (1 vs 2 workers byte for byte, resume after a lost job, dry run), and the quick
paper-sensitivity study (jobs a key cannot affect run once, the paper table and claim, resume
after kill -9)."""

from __future__ import annotations

import csv
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from stigmarl.analysis.readings import read_keys
from stigmarl.cli import main
from stigmarl.config import ConfigError
from stigmarl.experiments.study import load_study, parse_study
from tests.helpers import finished_jobs, kill_mid_run, wait_until_unlocked

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "studies" / "scaling-quick.toml"
# wall times: allowed to differ
VARYING = {"run_info.json", "wall_times.json", "timing.csv", "timing.png"}

BASE = {"preset": "smoke", "methods": ["random", "hybrid"], "reference": "random"}
BASE |= {"seeds": 2, "maps": 2, "episodes": 5}


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every output's bytes but the wall times (``VARYING``, a deep model's TensorBoard
    events)."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
        and p.name not in VARYING
        and "tensorboard" not in p.relative_to(folder).parts
    }


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"colour": 1}, "colour: unknown key"),
        ({"grid": {"bogus": [1]}}, "grid.bogus: unknown key"),
        ({"grid": {"n_drones": []}}, "grid.n_drones: expected a non-empty list"),
        ({"grid": {"n_drones": 3}}, "grid.n_drones: expected a non-empty list"),
        ({"grid": {"n_drones": ["three"]}}, "n_drones: "),
        ({"grid": {"learning_rate": [0.1, "x"]}}, "learning_rate: expected a finite number"),
        ({"reference": "frontier"}, "reference: 'frontier' is not among the methods"),
        ({"methods": ["random", "nope"]}, "methods: unknown name 'nope'"),
        ({"base": {"episodes": 3}}, "base.episodes: set it with the top-level episodes key"),
        ({"comm": [{"comm": "global", "dropout": 0.5}]}, "comm[0]: dropout"),
        ({"seeds": 0}, "seeds: must be an integer in 1..1,000"),
        ({"seeds": 100_000_000}, "seeds: must be an integer in 1..1,000"),  # (planned for ever)
        ({"maps": 10_000_000}, "maps: must be an integer in 1..100,000"),
        ({"eval_seed": 2**64}, "eval_seed: must be an integer in 0..9,223,372,036,854,775,807"),
        ({"episodes": 10**9}, "episodes: must be an integer in 1..10,000,000"),
        (
            {"grid": {"n_drones": [2, 3]}, "conditions": [{"n_drones": 2}]},
            "conditions[0].n_drones: also a grid key",
        ),
    ],
)
def test_bad_study_is_one_config_error(change, needle) -> None:
    with pytest.raises(ConfigError) as info:
        parse_study({**BASE, **change})
    assert needle in str(info.value)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("change", "where"),
    [
        ({"grid": {"learning_rate": [0.1, 0.2]}}, "grid.learning_rate"),
        ({"base": {"q_init": 1.0}}, "base.q_init"),
        ({"conditions": [{"discount": 0.9}]}, "conditions.discount"),
        ({"episodes": 100}, "episodes"),
    ],
)
def test_a_training_key_needs_a_learned_method(change, where) -> None:
    rules = {k: v for k, v in BASE.items() if k != "episodes"} | {"methods": ["random", "frontier"]}
    with pytest.raises(ConfigError, match=rf"^{where}: a training key, and no method"):
        parse_study({**rules, **change})
    parse_study({**rules, "methods": ["random", "hybrid"], **change})  # hybrid learns: fine


def test_wrong_type_names_the_condition() -> None:
    with pytest.raises(ConfigError, match=r"^n_drones: .*\(in the condition n_drones='x'\)$"):
        parse_study({**BASE, "grid": {"n_drones": [2, "x"]}})


def test_conditions_are_explicit_x_grid_x_comm() -> None:
    data = {
        **BASE,
        "grid": {"n_drones": [2, 3]},
        "conditions": [{"height": 12, "width": 12}, {"height": 14, "width": 14}],
        "comm": [{"comm": "global"}, {"comm": "local", "dropout": 0.5}],
    }
    study = parse_study(data)
    assert study.factors == ("n_drones", "height", "width")
    assert study.axes == ("n_drones", "height")
    got = [(c.values["height"], c.values["n_drones"], str(c.comm)) for c in study.conditions]
    assert got[:3] == [(12, 2, "global"), (12, 2, "local (dropout 0.5)"), (12, 3, "global")]
    assert len(got) == 8 and len(set(got)) == 8
    assert study.conditions[-1].env.height == 14 and study.conditions[-1].env.n_drones == 3


def test_a_job_no_grid_key_can_change_is_shared() -> None:
    study = parse_study({**BASE, "grid": {"learning_rate": [0.1, 0.2, 0.3]}})
    per_condition = [{j.method: [] for j in c.evals} for c in study.conditions]
    for c, by_method in zip(study.conditions, per_condition, strict=True):
        for j in c.evals:
            by_method[j.method].append(j.key)
    # the random walk reads no training key: one set of jobs, shared by the three conditions
    assert per_condition[0]["random"] == per_condition[1]["random"] == per_condition[2]["random"]
    assert len({k for p in per_condition for k in p["hybrid"]}) == 3 * 2
    kinds = [j.kind for j in study.jobs]
    assert kinds == ["train"] * 6 + ["eval"] * (2 + 6)  # 2 random evals once, 6 hybrid evals
    assert len({j.key for j in study.jobs}) == len(study.jobs)


@pytest.mark.parametrize(
    ("key", "values", "reader"),
    [
        ("eval_epsilon", [0.0, 0.1], "hybrid"),
        ("random_hover", [True, False], "random"),
        ("frontier_knowledge", ["shared", "own_sensed", "own_visited"], "frontier"),
    ],
)
def test_a_method_option_changes_only_the_jobs_of_the_methods_that_read_it(
    key: str, values: list, reader: str
) -> None:
    methods = ["random", "frontier", "stigmergy", "hybrid"]
    study = parse_study({**BASE, "methods": methods, "grid": {key: values}})
    keys = {m: set() for m in methods}
    for c in study.conditions:
        assert getattr(c.env, key) == c.values[key]
        for j in c.evals:
            keys[j.method].add(j.key)
    for m in methods:
        assert len(keys[m]) == 2 * (len(values) if m == reader else 1), m
    assert sum(j.kind == "train" for j in study.jobs) == 2  # training reads no option


@pytest.mark.parametrize(
    ("key", "values", "readers"),
    [
        ("eval_epsilon", [0.0, 0.1], "hybrid, rl_only, no_gradient, no_density"),
        ("frontier_knowledge", ["shared", "own_sensed"], "frontier"),
        ("random_hover", [True, False], "random"),
    ],
)
def test_a_method_option_no_method_of_the_study_reads_is_refused(
    key: str, values: list, readers: str
) -> None:
    data = {**BASE, "methods": ["stigmergy"], "reference": "stigmergy", "grid": {key: values}}
    with pytest.raises(ConfigError) as info:
        parse_study(data)
    assert str(info.value) == (
        f"grid.{key}: no method of the study reads it (read by: {readers}); it changes nothing"
    )


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("study") / "w2"
    assert main(["study", str(QUICK), "--out", str(out), "--workers", "2"]) == 0
    return out


def test_quick_study_outputs(quick_run: Path) -> None:
    study = load_study(QUICK)
    for name in ("episodes.csv", "summary.csv", "comparisons.csv", "report.md", "report.html"):
        assert (quick_run / name).is_file()
    rows = list(csv.DictReader((quick_run / "episodes.csv").open()))
    n_runs = len(study.conditions) * len(study.methods) * 2 * 2  # seeds x maps
    assert len(rows) == n_runs
    assert list(rows[0])[:7] == ["condition", *study.factors]
    summary = list(csv.DictReader((quick_run / "summary.csv").open()))
    assert len(summary) == len(study.conditions) * len(study.methods) * len(study.metrics)
    assert all(
        float(r["mean_ci_low"]) <= float(r["mean"]) <= float(r["mean_ci_high"]) for r in summary
    )
    comps = list(csv.DictReader((quick_run / "comparisons.csv").open()))
    assert {r["reference"] for r in comps} == {"frontier"}
    assert len(comps) == len(study.conditions) * 3 * len(study.metrics)
    heat = [f"heatmap_{m}.{ext}" for m in sorted(study.metrics) for ext in ("png", "svg")]
    assert sorted(p.name for p in (quick_run / "figures").iterdir()) == [
        "by_height.png",
        "by_height.svg",
        "by_n_drones.png",
        "by_n_drones.svg",
        *heat,
    ]
    assert len(list((quick_run / "jobs").iterdir())) == len(study.jobs)
    timing = list(csv.DictReader((quick_run / "timing.csv").open()))
    assert len(timing) == len(study.jobs) and all(float(r["seconds"]) > 0 for r in timing)
    assert (quick_run / "timing.png").read_bytes().startswith(b"\x89PNG")


def test_one_and_two_workers_agree_byte_for_byte(quick_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "w1"
    assert main(["study", str(QUICK), "--out", str(out), "--workers", "1"]) == 0
    assert snapshot(out) == snapshot(quick_run)


def test_resume_after_a_lost_job_gives_the_same_outputs(quick_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "resumed"
    shutil.copytree(quick_run, out)
    study = load_study(QUICK)
    victim = out / "jobs" / next(j.key for j in study.jobs if j.method == "frontier")
    (victim / "done.json").unlink()
    (out / "summary.csv").unlink()
    assert main(["study", str(QUICK), "--out", str(out), "--resume", "--workers", "1"]) == 0
    assert snapshot(out) == snapshot(quick_run)
    # every job keeps a row, the reused ones with the first call's time: only the lost job's
    # time is new (it ran again)
    first, timing = (list(csv.DictReader((f / "timing.csv").open())) for f in (quick_run, out))
    assert [r["key"] for r in timing] == [r["key"] for r in first]
    assert [r["key"] for r, f in zip(timing, first, strict=True) if r != f] == [victim.name]


def test_dry_run_counts_and_runs_nothing(quick_run: Path, tmp_path: Path, capsys) -> None:
    fresh = tmp_path / "never"
    assert main(["study", str(QUICK), "--out", str(fresh), "--dry-run"]) == 0
    assert not fresh.exists()
    out = capsys.readouterr().out
    assert "4 conditions, 40 distinct jobs (40 new, 0 cached" in out
    assert "c3: n_drones=3, height=16" in out
    before = snapshot(quick_run)
    assert main(["study", str(QUICK), "--out", str(quick_run), "--dry-run"]) == 0
    assert "(0 new, 40 cached" in capsys.readouterr().out
    assert snapshot(quick_run) == before


def test_dry_run_calibrates_each_job_in_the_world_and_comm_it_runs_in(tmp_path: Path) -> None:
    # trainings in the world without the fault keys, global comm; evaluations under each
    # condition in their own comm (the link keys left out in global comm)
    from stigmarl.experiments.study import dry_run

    grids = {"comm_delay": [0, 2], "false_alarm_rate": [0.0, 0.1]}
    study = parse_study(
        {**BASE, "comm": [{"comm": "global"}, {"comm": "local", "dropout": 0.0}], "grid": grids}
    )
    calls = []

    def calibrate(method, env, deep, comm):
        calls.append((method, comm and comm.mode, env.comm_delay, env.false_alarm_rate))
        return 0.0, 0.0

    dry_run(study, tmp_path / "never", calibrate)
    assert sorted(calls, key=str) == sorted(
        [("hybrid", None, 0, 0.0)]
        + [(m, "global", 0, fa) for m in ("random", "hybrid") for fa in (0.0, 0.1)]
        + [(m, "local", d, fa) for m in ("random", "hybrid") for d in (0, 2) for fa in (0.0, 0.1)],
        key=str,
    )


@pytest.mark.parametrize(
    ("comm", "grid"),
    [
        ('comm = [{ comm = "local", dropout = 0.0 }]\n', "comm_delay = [2, 0]"),
        ("", "failure_schedule = [[[55, 0]], []]"),  # (past the calibration's 50 steps)
        ('comm = [{ comm = "local", dropout = 0.0 }]\n', "comm_delay = [0, 55]"),  # (too)
    ],
)
def test_dry_run_of_a_study_with_fault_keys_runs_its_calibration(
    tmp_path, capsys, comm, grid
) -> None:
    # a delay applies to a local-comm study (a study without one refuses it:
    # test_a_study_without_local_comm_refuses_link_keys); its dry run, and that of a failure
    # at step 55, work (they failed: the calibration ran the delay in global comm, and kept a
    # failure at step 55 of a 60-step world in its 50-step episodes)
    path = tmp_path / "faults.toml"
    path.write_text(
        'preset = "smoke"\nmethods = ["random", "hybrid"]\nreference = "random"\n'
        f"seeds = 1\nmaps = 2\nepisodes = 5\n{comm}[grid]\n{grid}\n"
    )
    assert main(["study", str(path), "--out", str(tmp_path / "never"), "--dry-run"]) == 0
    assert "estimated CPU time" in capsys.readouterr().out
    assert not (tmp_path / "never").exists()


def test_run_info_is_strict_json_when_no_cost_exponent_can_be_fitted(tmp_path: Path) -> None:
    # every evaluation of one size: no fit, cost_exponent null (json.dumps wrote NaN)
    path = tmp_path / "same.toml"
    path.write_text(
        'preset = "smoke"\nmethods = ["random"]\nreference = "random"\nseeds = 1\nmaps = 1\n'
        "[grid]\nfalse_alarm_rate = [0.0, 0.1]\n"
    )
    assert main(["study", str(path), "--out", str(tmp_path / "out"), "--workers", "1"]) == 0

    def refuse(name: str) -> None:
        raise ValueError(f"not JSON: {name}")

    info = json.loads((tmp_path / "out" / "run_info.json").read_text(), parse_constant=refuse)
    assert info["cost_exponent"] is None
    assert not (tmp_path / "out" / "timing.png").exists()


def test_a_list_valued_factor_beside_another_gets_its_figures(tmp_path: Path) -> None:
    # failure_schedule's values are lists: the figures' panels key on them (a TypeError,
    # unhashable list, after every job had run)
    path = tmp_path / "schedules.toml"
    path.write_text(
        'preset = "smoke"\nmethods = ["frontier"]\nreference = "frontier"\nseeds = 1\n'
        "maps = 1\n[base]\nhazard_failure_prob = 0.5\nfalse_alarm_rate = 0.05\n"
        "[grid]\nfailure_schedule = [[], [[10, 0]]]\nfalse_alarm_rate = [0.0, 0.01]\n"
    )
    out = tmp_path / "out"
    assert main(["study", str(path), "--out", str(out), "--workers", "1"]) == 0
    # the [base] keys are named (config_hash, in the metadata, leaves the fault keys out),
    # but not one the grid sets
    assert (
        "Every condition sets ([base]): `hazard_failure_prob = 0.5`."
        in (out / "report.md").read_text()
    )
    for name in ("by_failure_schedule", "by_false_alarm_rate", "heatmap_coverage_pct"):
        assert (out / "figures" / f"{name}.png").is_file()
    wall = json.loads((out / "run_info.json").read_text())["wall_time"]  # (jobs by kind)
    assert wall["train_job_seconds"] == 0.0 and wall["evaluate_job_seconds"] > 0


def test_out_holding_another_study_is_refused(quick_run: Path, tmp_path: Path, capsys) -> None:
    other = tmp_path / "other.toml"
    other.write_text(QUICK.read_text().replace("maps = 2", "maps = 1"))
    before = snapshot(quick_run)
    assert main(["study", str(other), "--out", str(quick_run), "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("stigmarl: error: --out:") and "holds another study" in err
    assert "\n" not in err
    assert snapshot(quick_run) == before


def test_bad_study_file_is_one_line_exit_2(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('methods = ["random"]\nreference = "random"\n[grid]\nn_drones = []\n')
    assert main(["study", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err == "stigmarl: error: grid.n_drones: expected a non-empty list of values, got []\n"
    assert not (tmp_path / "o").exists()
    bad.write_bytes(b"methods = [\xff\xfe]\n")  # (not UTF-8: named, its bytes not quoted)
    assert main(["study", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == f"stigmarl: error: study: {bad}: not a UTF-8 TOML file\n"


def test_a_shared_job_runs_once_and_serves_every_condition(tmp_path: Path) -> None:
    from stigmarl.experiments.runner import RunOptions
    from stigmarl.experiments.study import run_study

    data = {**BASE, "seeds": 1, "maps": 1, "episodes": 2, "grid": {"learning_rate": [0.1, 0.2]}}
    study = parse_study(data)
    run_study(study, tmp_path / "o", RunOptions(workers=1))
    timing = list(csv.DictReader((tmp_path / "o" / "timing.csv").open()))
    ran = sorted((r["kind"], r["method"]) for r in timing)
    assert (
        ran
        == [("eval", "hybrid"), ("eval", "hybrid"), ("eval", "random")] + [("train", "hybrid")] * 2
    )
    rows = list(csv.DictReader((tmp_path / "o" / "episodes.csv").open()))
    walk = [r for r in rows if r["method"] == "random"]
    assert [r["learning_rate"] for r in walk] == ["0.1", "0.2"]
    drop = ("condition", "learning_rate")
    assert {k: v for k, v in walk[0].items() if k not in drop} == {
        k: v for k, v in walk[1].items() if k not in drop
    }


# ---------------------------------------------------------------------- the paper-sensitivity study
SENSITIVITY = ROOT / "studies" / "paper-sensitivity-quick.toml"
EXE = str(Path(sys.executable).with_name("stigmarl"))


def test_every_shipped_study_parses_and_has_a_quick_variant() -> None:
    studies = sorted(p for p in (ROOT / "studies").glob("*.toml") if "-quick" not in p.stem)
    assert [p.stem for p in studies] == ["paper-sensitivity", "robustness", "scaling"]
    for path in studies:
        full, quick = load_study(path), load_study(path.with_name(f"{path.stem}-quick.toml"))
        assert full.spec["grid"].keys() == quick.spec["grid"].keys()
        assert full.factors == quick.factors
        assert full.spec["methods"] == quick.spec["methods"]
        assert full.spec.get("paper") == quick.spec.get("paper")
        assert path.read_text().startswith("# ")  # the question, at the top


def test_each_method_reads_only_its_keys() -> None:
    study = load_study(SENSITIVITY)
    learned = ("eval_epsilon", "q_sharing", "episodes")
    assert {m: read_keys(study, m) for m in study.methods} == {
        "random": ("random_hover",),
        "frontier": ("frontier_knowledge",),
        "stigmergy": (),
        "rl_only": learned,
        "hybrid": learned,
    }
    assert study.default_condition.id == "c00"


@pytest.fixture(scope="module")
def sensitivity_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sensitivity") / "w2"
    assert main(["study", str(SENSITIVITY), "--out", str(out), "--workers", "2"]) == 0
    return out


def _rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.open()))


def test_sensitivity_jobs_a_key_cannot_affect_ran_once(sensitivity_run: Path) -> None:
    ran: dict[tuple[str, str], int] = {}
    for r in _rows(sensitivity_run / "timing.csv"):
        ran[r["kind"], r["method"]] = ran.get((r["kind"], r["method"]), 0) + 1
    # 2 seeds; learned: eval_epsilon 2 x q_sharing 2 x episodes 2 readings, 2 x 2 trainings
    assert ran == {
        ("train", "rl_only"): 8,
        ("train", "hybrid"): 8,
        ("eval", "random"): 4,
        ("eval", "frontier"): 6,
        ("eval", "stigmergy"): 2,
        ("eval", "rl_only"): 16,
        ("eval", "hybrid"): 16,
    }


def test_sensitivity_paper_table_is_default_and_nearest_reading(sensitivity_run: Path) -> None:
    from stigmarl.analysis.tables import PAPER_TABLE4

    study = load_study(SENSITIVITY)
    summary = {
        (r["condition"], r["method"], r["metric"]): r
        for r in _rows(sensitivity_run / "summary.csv")
    }
    episodes = _rows(sensitivity_run / "episodes.csv")
    rows = _rows(sensitivity_run / "paper.csv")
    cells = [(m, k) for m in study.methods for k in study.metrics if k in PAPER_TABLE4[m]]
    assert [(r["method"], r["metric"]) for r in rows] == cells
    for r in rows:
        m, k = r["method"], r["metric"]
        assert float(r["paper_mean"]) == PAPER_TABLE4[m][k][0]
        runs = [float(e[k]) for e in episodes if e["condition"] == "c00" and e["method"] == m]
        assert float(r["default_mean"]) == pytest.approx(np.mean(runs), abs=1e-12)
        gaps = {
            c.id: float(summary[c.id, m, k]["mean"]) - PAPER_TABLE4[m][k][0]
            for c in study.conditions
        }
        assert abs(float(r["nearest_gap"])) == min(abs(g) for g in gaps.values())
        assert float(r["nearest_gap"]) == gaps[r["nearest_condition"]]
        if r["nearest_reading"] != "default":
            changed = dict(kv.split("=") for kv in r["nearest_reading"].split(", "))
            assert set(changed) <= set(read_keys(study, m))
    report = (sensitivity_run / "report.md").read_text()
    assert report.index("## Against the paper") > report.index("## Run metadata")
    assert (
        "Under which readings, if any, does Hybrid beat Frontier search and Stigmergy only"
        in report
    )


def test_sensitivity_claim_follows_the_comparisons(sensitivity_run: Path) -> None:
    comps = {
        (r["condition"], r["method"], r["metric"]): r
        for r in _rows(sensitivity_run / "comparisons.csv")
    }
    claims = _rows(sensitivity_run / "paper_claim.csv")
    assert len(claims) == len(load_study(SENSITIVITY).conditions)
    for c in claims:
        holds = True
        for m in ("frontier", "stigmergy"):
            for k in ("coverage_pct", "victims_pct"):
                comp = comps[c["condition"], m, k]
                lead = -float(comp["mean_diff"])
                beaten = lead > 0 and float(comp["p_holm"]) < 0.05
                assert float(c[f"{m}_{k}_diff"]) == lead
                assert c[f"{m}_{k}_beaten"] == str(beaten).lower()
                holds = holds and beaten
        assert c["claim_holds"] == str(holds).lower()


def test_sensitivity_one_and_two_workers_agree(sensitivity_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "w1"
    assert main(["study", str(SENSITIVITY), "--out", str(out), "--workers", "1"]) == 0
    assert snapshot(out) == snapshot(sensitivity_run)


@pytest.mark.slow
def test_sensitivity_resume_after_kill_9_is_byte_identical(
    sensitivity_run: Path, tmp_path: Path
) -> None:
    out = tmp_path / "killed"
    cmd = [EXE, "study", str(SENSITIVITY), "--out", str(out), "--workers", "1"]
    done = kill_mid_run(cmd, finished_jobs(out), 20, group=True)  # its workers too
    assert 20 <= done < 60, done  # killed mid-run
    assert not (out / "report.md").exists()
    wait_until_unlocked(out)  # (its workers die with it, a moment later)
    assert main(["study", str(SENSITIVITY), "--out", str(out), "--resume", "--workers", "2"]) == 0
    assert snapshot(out) == snapshot(sensitivity_run)


# ---------------------------------------------------------------------- the robustness study
ROBUSTNESS = ROOT / "studies" / "robustness-quick.toml"


def test_robustness_study_runs_every_method_under_every_fault_model(tmp_path) -> None:
    out = tmp_path / "r"
    assert main(["study", str(ROBUSTNESS), "--out", str(out), "--workers", "2"]) == 0
    study = load_study(ROBUSTNESS)
    assert study.axes == ("label",) and study.factors[0] == "label"
    rows = _rows(out / "episodes.csv")
    assert list(rows[0])[-3:] == ["false_alarms", "drones_lost", "coverage_at_first_failure"]
    by_label = {}
    for r in rows:
        by_label.setdefault(r["label"], []).append(r)
    assert len(by_label) == 22 and {r["comm"] for r in rows} == {"local"}
    assert all(r["drones_lost"] == "" for r in by_label["none"])  # no failure model: no value
    assert all(r["drones_lost"] == "1" for r in by_label["one lost at step 30"])
    assert all(int(r["false_alarms"]) >= 0 for r in by_label["false alarms 0.02"])
    ran = [r["kind"] for r in _rows(out / "timing.csv")]
    assert ran.count("train") == 2 * 2  # trained once, clean, for every condition
    assert (out / "figures" / "by_label.png").is_file()
    assert main(["study", str(ROBUSTNESS), "--out", str(tmp_path / "w1"), "--workers", "1"]) == 0
    assert snapshot(tmp_path / "w1") == snapshot(out)


@pytest.mark.parametrize(
    ("conditions", "needle"),
    [
        ([{"label": "a", "n_drones": 2}, {"label": "a", "n_drones": 3}], "a label is given twice"),
        ([{"label": 3, "n_drones": 2}], "conditions[0].label: expected a non-empty string"),
        ([{"label": "x"}], "conditions[0]: an empty condition"),
    ],
)
def test_bad_condition_labels_are_refused(conditions, needle) -> None:
    with pytest.raises(ConfigError) as info:
        parse_study({**BASE, "conditions": conditions})
    assert needle in str(info.value)


def test_the_readme_example_study_is_valid(tmp_path: Path) -> None:
    # the README's example file, as a user would copy it (its first toml block)
    text = (ROOT / "README.md").read_text()
    example = text.split("```toml\n", 1)[1].split("```", 1)[0]
    assert example.startswith('preset = "paper"') and "[paper]" in example
    path = tmp_path / "example.toml"
    path.write_text(example)
    study = load_study(path)
    assert len(study.conditions) == 6  # 3 drone counts x 1 explicit condition x 2 comm modes
