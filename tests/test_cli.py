"""The ``stigmarl`` command: outputs, and one-line errors with exit code 2 on bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from stigmarl.cli import main
from tests.helpers import argv


def _run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_run_prints_every_metric(capsys):
    code, out, err = _run(capsys, "run", "--preset", "smoke", "--method", "all")
    assert code == 0 and err == ""
    for key in (
        "coverage_pct",
        "victims_pct",
        "first_victim_step",
        "steps_to_90_coverage",
        "collisions",
        "hazard_entries",
        "team_return",
    ):
        assert key in out


def test_run_prints_the_fault_models_metrics_when_they_are_on(capsys):
    words = "run --preset smoke --method stigmergy --set false_alarm_rate=0.01"
    code, out, err = _run(capsys, *argv(f"{words} --set failure_schedule=[[3,0]]"))
    assert code == 0 and err == ""
    lines = {line.split()[0]: line.split()[1] for line in out.splitlines()[1:]}
    assert int(lines["false_alarms"]) > 0 and lines["drones_lost"] == "1"
    assert 0 < float(lines["coverage_at_first_failure"]) <= 100
    _, out, _ = _run(capsys, *argv("run --preset smoke --method stigmergy --set failure_rate=1e-9"))
    assert "  coverage_at_first_failure  none\n" in out  # no drone failed
    _, out, _ = _run(capsys, *argv("run --preset smoke --method stigmergy"))
    assert "false_alarms" not in out and "drones_lost" not in out  # SPEC's world


def test_run_json_is_deterministic(capsys):
    args = argv("run --preset smoke --json --seed 3 --comm local --dropout 0.5")
    _, first, _ = _run(capsys, *args)
    _, second, _ = _run(capsys, *args)
    assert first == second
    row = json.loads(first)
    assert row["method"] == "random" and row["comm"] == "local" and row["dropout"] == 0.5
    assert (row["eval_seed"], row["run_seed"], row["map_index"]) == (3, 0, 0)  # evaluate's run
    assert 0 <= row["coverage_pct"] <= 100


def test_run_out_writes_config_metrics_curves_and_refuses_to_overwrite(capsys, tmp_path):
    out = tmp_path / "run"
    code, _, _ = _run(
        capsys, "run", "--preset", "smoke", "--out", str(out), "--set", "max_steps=25"
    )
    assert code == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["max_steps"] == 25 and cfg["height"] == 12
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics[0]["method"] == "random"
    lines = (out / "curves.csv").read_text().splitlines()
    assert lines[0] == "method,step,coverage_pct" and len(lines) == 1 + 25
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, _, err = _run(capsys, "run", "--preset", "smoke", "--out", str(out))
    assert code == 2 and "not empty" in err and err.count("\n") == 1
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing lost


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["run", "--preset", "tiny"], "preset"),
        (["run", "--set", "bogus=1"], "bogus: unknown key"),
        (["run", "--set", "height=4.5"], "height"),
        (["run", "--set", "n_obstacles=99999"], "n_obstacles"),
        (["run", "--method", "genius"], "--method"),
        (["run", "--comm", "local", "--dropout", "2"], "--dropout"),
        (["run", "--dropout", "0.5"], "--dropout"),
        (["run", "--seed", "-1"], "non-negative"),
        (["run", "--config", "/nonexistent/x.toml"], "config"),
        (["run", "--set", "nokeyvalue"], "key=value"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, argv, needle):
    code, out, err = _run(capsys, *argv)
    assert code == 2
    assert err.startswith("stigmarl: error: ") and err.count("\n") == 1
    assert needle in err


NESTED = "[" * 100_000 + "]" * 100_000  # (Python's parsers recurse a level at a time)


@pytest.mark.parametrize("kind", ["config", "set", "study", "model manifest", "study manifest"])
def test_input_nested_too_deeply_is_one_line_and_exit_2(capsys, tmp_path, kind):
    if kind == "config":
        (tmp_path / "c.toml").write_text(f'preset = "smoke"\nx = {NESTED}\n')
        words, needle = ["run", "--config", str(tmp_path / "c.toml")], "nested too deeply"
    elif kind == "set":
        words, needle = (
            ["run", "--preset", "smoke", "--set", f"failure_schedule={NESTED}"],
            ("failure_schedule"),
        )
    elif kind == "study":
        (tmp_path / "s.toml").write_text(f'methods = ["random"]\nx = {NESTED}\n')
        words, needle = ["study", str(tmp_path / "s.toml"), "--dry-run"], "nested too deeply"
    elif kind == "model manifest":
        model = tmp_path / "model"
        assert main(argv("train --method hybrid --preset smoke --episodes 2 --out", model)) == 0
        (model / "manifest.json").write_text(NESTED)
        out = tmp_path / "e"
        words, needle = [*argv("evaluate --method hybrid --model", model, "--out", out)], "model"
    else:
        study = (
            'preset = "smoke"\nmethods = ["random"]\nreference = "random"\nseeds = 1\nmaps = 1\n'
        )
        (tmp_path / "s.toml").write_text(study)
        out = tmp_path / "study"
        assert main(argv("study", tmp_path / "s.toml", "--out", out)) == 0
        (out / "manifest.json").write_text(NESTED)
        words, needle = [*argv("study", tmp_path / "s.toml", "--out", out, "--resume")], "JSON"
    capsys.readouterr()
    code, _, err = _run(capsys, *words)
    assert code == 2, err
    assert err.startswith("stigmarl: error: ") and err.count("\n") == 1, err
    assert needle in err


def test_bad_map_file_names_line_and_column(capsys, tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("D....\n..x..\n")
    code, _, err = _run(capsys, "run", "--set", f"map_file={bad}")
    assert code == 2 and "line 2 column 3" in err and err.count("\n") == 1


def test_map_file_from_toml_and_map_command(capsys, tmp_path):
    (tmp_path / "scene.txt").write_text("D..#V\n.~...\n..D..\n")
    (tmp_path / "cfg.toml").write_text('preset = "smoke"\nmap_file = "scene.txt"\nmax_steps = 7\n')
    code, out, _ = _run(capsys, "config", "--config", str(tmp_path / "cfg.toml"))
    cfg = json.loads(out)
    assert code == 0 and (cfg["height"], cfg["width"], cfg["n_drones"]) == (3, 5, 2)
    assert cfg["n_victims"] == 1 and cfg["n_obstacles"] == 1 and cfg["n_hazards"] == 1
    code, out, _ = _run(capsys, "map", "--config", str(tmp_path / "cfg.toml"))
    assert out == "D..#V\n.~...\n..D..\n"
    code, out, _ = _run(capsys, "run", "--config", str(tmp_path / "cfg.toml"), "--json")
    assert code == 0 and json.loads(out)["victims_pct"] == 100.0  # V is 2 cells from D


def test_config_shows_every_key_with_its_default(capsys):
    from stigmarl.config import OPTIONAL_KEYS, EnvConfig, preset

    keys = "--set detection_model=exponential --set pod_range=3"
    code, out, _ = _run(capsys, *argv(f"config --preset smoke {keys}"))
    shown = json.loads(out)
    assert code == 0 and OPTIONAL_KEYS <= set(shown)  # the options and fault keys too
    assert (shown["link_model"], shown["eval_epsilon"], shown["pod_range"]) == ("iid", 0.0, 3.0)
    ours = preset("smoke").replace(detection_model="exponential", pod_range=3.0)
    assert EnvConfig.from_dict(shown) == ours
    # a saved config.json of SPEC's world still holds only what it always held
    assert not OPTIONAL_KEYS & set(json.loads(preset("smoke").to_json()))


@pytest.mark.slow
def test_console_script_argparse_error_exit_2():
    exe = Path(sys.executable).with_name("stigmarl")
    proc = subprocess.run(
        [str(exe), "run", "--comm", "carrier-pigeon"], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 2 and "--comm" in proc.stderr
    proc = subprocess.run(
        [str(exe), "run", "--preset", "smoke", "--json"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0 and json.loads(proc.stdout)["method"] == "random"


@pytest.mark.slow
def test_a_deep_train_does_not_import_the_tabular_episode_loop(tmp_path):
    """Importing ``stigmarl.training`` compiles the episode loop (on a cold cache minutes and
    some hundred MB a deep training process would keep); ``train --method ippo`` needs none
    of it, nor any method's decision kernel (60 MB)."""
    pytest.importorskip("torch")
    code = (
        "import sys; from stigmarl.cli import main; "
        "code = main(sys.argv[1:]); "
        "from stigmarl.policies import kernels as k; "
        "print(code, [m for m in ('stigmarl.rollout', 'stigmarl.training') if m in sys.modules], "
        "[n for n in dir(k) if getattr(getattr(k, n), 'overloads', None)])"
    )
    out = tmp_path / "run"
    flags = ["train", "--method", "ippo", "--preset", "smoke", "--steps", "1", "--out", str(out)]
    proc = subprocess.run(
        [sys.executable, "-c", code, *flags], capture_output=True, text=True, check=False
    )
    assert proc.stdout.splitlines()[-1] == "0 [] []", proc.stderr
    assert (out / "manifest.json").is_file()


# ---------------------------------------------------------------------- unwritable --out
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


def test_run_is_evaluates_run_on_every_map(capsys):
    """`run --map-index k` is the run (policy seed 0, map k) of `evaluate`, and `--method all`
    gives each method the numbers it has alone (one helper makes a run's streams)."""
    from stigmarl.config import preset
    from stigmarl.evaluation import evaluate

    def run(*args: str) -> list[dict]:
        assert main(["run", "--preset", "smoke", "--json", *args]) == 0
        return [json.loads(line) for line in capsys.readouterr().out.splitlines()]

    cfg = preset("smoke")
    rows = {r["map_index"]: r for r in evaluate("random", cfg, maps=3).records}
    for k in (0, 2):
        (got,) = run("--method", "random", "--map-index", str(k))
        assert got["coverage_pct"] == rows[k]["coverage_pct"]
        assert got["team_return"] == rows[k]["team_return"]
    together = run("--method", "all", "--map-index", "2")
    assert [r["method"] for r in together] == ["random", "frontier", "stigmergy"]
    for row in together:
        (alone,) = run("--method", row["method"], "--map-index", "2")
        assert alone == row


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--comm", "carrier-pigeon"], "--comm: unknown comm mode 'carrier-pigeon'"),
        (["--comm", "local", "--dropout", "lots"], "--dropout: must be a number in [0, 1]"),
        (["--comm", "local", "--dropout", "nan"], "--dropout: must be in [0, 1]"),
        (["--comm", "local", "--dropout", "-0.1"], "--dropout: must be in [0, 1]"),
        (["--dropout", "0.25"], "--dropout: link dropout needs comm='local'"),
    ],
)
@pytest.mark.parametrize("command", ["run", "evaluate", "replay"])
def test_bad_comm_is_one_line_exit_2_and_writes_nothing(capsys, tmp_path, command, argv, needle):
    """--comm and --dropout become one validated Comm before a command starts."""
    out = tmp_path / "out"
    extra = {
        "run": ["--out", str(out)],
        "evaluate": ["--method", "random", "--out", str(out)],
        "replay": ["--method", "random", "--out", str(out / "r.gif")],
    }[command]
    code, stdout, err = _run(capsys, command, "--preset", "smoke", *argv, *extra)
    assert code == 2 and stdout == ""
    assert err.startswith("stigmarl: error: ") and err.count("\n") == 1
    assert needle in err
    assert not out.exists()


def test_evaluate_and_replay_take_a_newly_registered_method(capsys, tmp_path, monkeypatch):
    import csv

    from stigmarl import methods
    from stigmarl.policies.kernels import random_decide

    m = methods.Method("walker", "rule", random_decide, "Walker", "#123456")
    monkeypatch.setitem(methods._REGISTRY, m.name, m)
    code, _, err = _run(
        capsys, *argv("evaluate --method walker --preset smoke --maps 2 --out", tmp_path / "ev")
    )
    assert code == 0, err
    rows = list(csv.DictReader((tmp_path / "ev" / "episodes.csv").open()))
    assert [(r["method"], r["run_seed"], r["map_index"]) for r in rows] == [
        ("walker", "0", "0"),
        ("walker", "0", "1"),
    ]
    code, _, err = _run(
        capsys,
        *argv(
            "replay --method walker --preset smoke --maps 2 --map-index 1 --out",
            tmp_path / "w.html",
        ),
    )
    assert code == 0, err


def test_evaluate_under_fault_models_records_their_metrics(capsys, tmp_path):
    import csv

    code, _, err = _run(
        capsys,
        "evaluate",
        *argv("--method frontier --preset smoke --maps 3 --out", tmp_path / "ev"),
        *argv("--set false_alarm_rate=0.01 --set failure_schedule=[[2,0]]"),
    )
    assert code == 0, err
    rows = list(csv.DictReader((tmp_path / "ev" / "episodes.csv").open()))
    assert list(rows[0])[-3:] == ["false_alarms", "drones_lost", "coverage_at_first_failure"]
    assert [r["drones_lost"] for r in rows] == ["1", "1", "1"]
    assert all(float(r["coverage_at_first_failure"]) > 0 for r in rows)
    code, _, err = _run(
        capsys,
        *argv("evaluate --method random --preset smoke --maps 1 --out"),
        str(tmp_path / "plain"),
    )
    header = (tmp_path / "plain" / "episodes.csv").read_text().splitlines()[0]
    assert header.endswith(",team_return")  # SPEC's world: SPEC's columns


def test_delay_and_corruption_run_in_local_comm_and_are_refused_in_global(capsys, tmp_path):
    keys = "--set comm_delay=2 --set comm_delay_jitter=1 --set map_corruption=0.05"
    code, out, err = _run(
        capsys, *argv(f"run --method stigmergy --preset smoke --comm local --json {keys}")
    )
    assert code == 0, err
    plain = _run(capsys, *argv("run --method stigmergy --preset smoke --comm local --json"))[1]
    assert json.loads(out) != json.loads(plain)  # the delay changes the run
    code, _, err = _run(
        capsys, *argv(f"evaluate --method stigmergy --preset smoke --out {tmp_path / 'e'} {keys}")
    )
    assert code == 2 and err.strip() == (
        "stigmarl: error: comm_delay: 2 needs comm='local' (global comm has no links)"
    )
    assert not (tmp_path / "e").exists()


@pytest.mark.parametrize(
    "keys,header",
    [
        ("", "global comm"),
        ("--comm local --dropout 0.2", "local comm, dropout 0.2"),
        (
            "--comm local --set link_model=gilbert_elliott --set ge_p_good=0.1",
            "local comm, link_model=gilbert_elliott, ge_p_good=0.1",
        ),
        ("--comm local --set comm_delay=2", "local comm, dropout 0.0, comm_delay=2"),
    ],
)
def test_run_and_evaluate_name_the_link_model_and_keys(capsys, tmp_path, keys, header):
    # a Gilbert-Elliott run read "local comm, dropout 0.0", as a lossless one
    code, out, err = _run(capsys, *argv(f"run --method frontier --preset smoke {keys}"))
    assert code == 0 and out.startswith(f"frontier (eval seed 0, map 0, {header}, "), (out, err)
    words = f"evaluate --method frontier --preset smoke --maps 1 --out {tmp_path / 'e'} {keys}"
    code, out, err = _run(capsys, *argv(words))
    assert code == 0 and f"(1 runs, {header}): coverage" in out, (out, err)


def test_the_link_keys_note_comes_only_once_the_out_folder_is_accepted(capsys, tmp_path):
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    study = tmp_path / "s.toml"
    study.write_text(
        'preset = "smoke"\nmethods = ["frontier"]\nreference = "frontier"\nseeds = 1\n'
        'maps = 1\ncomm = [{ comm = "global" }, { comm = "local" }]\n[base]\ncomm_delay = 2\n'
    )
    for words in (
        f"reproduce --preset smoke --set comm_delay=2 --out {full}",
        f"study {study} --out {full}",
    ):
        code, _, err = _run(capsys, *words.split())
        assert code == 2 and err.count("\n") == 1 and err.startswith("stigmarl: error: --out")
    assert (full / "keep.txt").read_text() == "mine" and len(list(full.iterdir())) == 1
    code, _, err = _run(capsys, *f"study {study} --out {tmp_path / 'new'} --dry-run".split())
    assert code == 0 and "note: the link keys" in err


def test_a_study_without_local_comm_refuses_link_keys(capsys, tmp_path):
    study = tmp_path / "g.toml"
    study.write_text(
        'preset = "smoke"\nmethods = ["frontier"]\nreference = "frontier"\nseeds = 1\n'
        "maps = 1\n[grid]\ncomm_delay = [0, 2]\n"
    )
    code, _, err = _run(capsys, *f"study {study} --out {tmp_path / 'o'}".split())
    assert code == 2 and err.startswith("stigmarl: error: comm_delay: needs a local-comm"), err
    assert "(in the condition comm_delay=2)" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------- the one error path
@pytest.mark.parametrize(
    "words,needle",
    [
        ("", "the following arguments are required: COMMAND"),
        ("fly", "COMMAND: invalid choice: 'fly'"),
        ("run --bogus", "unrecognized arguments: --bogus"),
        ("train --method hybrid --out {out} --episodes abc", "--episodes: expected an integer"),
        ("train --method hybrid --out {out} --episodes 0", "--episodes: must be >= 1"),
        ("train --method hybrid --resume --force --out {out}", "--force: starts over, --resume"),
        (
            "train --method hybrid --episodes 2 --set episodes=3 --out {out}",
            "--episodes: episodes is also set to 3 (--set or --config); give it once",
        ),
        (
            "train --method ippo --steps 2000 --set total_steps=5000 --out {out}",
            "--steps: total_steps is also set to 5000",
        ),
        (
            "train --method hybrid --checkpoint-every 2 --set checkpoint_every=3 --out {out}",
            "--checkpoint-every: checkpoint_every is also set to 3",
        ),
        ("reproduce --backend bogus --out {out}", "--backend: invalid choice: 'bogus'"),
        ("reproduce --workers 100000 --out {out}", "--workers: must be <= 1,024"),
        ("evaluate --method random --seeds 100000000000000000000 --out {out}", "--seeds: must be"),
        ("evaluate --method random --seed 1" + "0" * 30 + " --out {out}", "--seed: must be <="),
        ("evaluate --method random --maps 1e3 --out {out}", "--maps: expected an integer"),
        ("run --map-index " + "9" * 5000, "--map-index: expected an integer, got '999"),
        (
            "run --comm local --set height=2000 --set width=2000 --set n_drones=441 "
            "--set start_size=21 --set exclusion_size=21",
            "n_drones: local comm on a 2000 x 2000 grid with 441 drones needs about",
        ),
        ("run --set max_steps=99999999999999999999", "max_steps: "),
        ("run --set max_steps=1000000000000", "max_steps: "),
        ("train --method hybrid --set battery_bins=1000000000000 --out {out}", "battery_bins: "),
        ("reproduce --set eval_seed=true --out {out}", "eval_seed: "),
        ("reproduce --set dropouts=[true,false] --out {out}", "dropouts: "),
        (
            "reproduce --preset smoke --set dropouts=[] --set comm_delay=1 --out {out}",
            "comm_delay: needs the local-comm runs of a dropout sweep",
        ),
        ("reproduce --preset deep-quick --set map_corruption=0.1 --out {out}", "map_corruption: "),
        ("replay --method random --fps inf --out {out}/r.mp4", "--fps: must be a finite"),
        (
            "evaluate --method random --preset smoke --maps 100000 --seeds 1000 --out {out}",
            "--maps: 100_000_000 runs of 60 steps need 48.0 GB of coverage curves",
        ),
    ],
)
def test_flag_errors_are_one_line_exit_2_and_write_nothing(capsys, tmp_path, words, needle):
    out = tmp_path / "out"
    code, _, err = _run(capsys, *words.replace("{out}", str(out)).split())
    assert code == 2
    assert err.startswith("stigmarl: error: ") and err.count("\n") == 1, err
    assert needle in err, err
    assert not out.exists()  # refused before anything was created


def test_out_that_cannot_be_a_folder_names_it(capsys, tmp_path):
    dangling = tmp_path / "link"
    dangling.symlink_to(tmp_path / "nowhere")
    for out, needle in [
        (Path("/proc/stigmarl-x"), "--out: cannot create /proc/stigmarl-x"),
        (dangling, f"--out: {dangling} is a symbolic link to nothing"),
    ]:
        code, _, err = _run(capsys, "run", "--preset", "smoke", "--out", str(out))
        assert code == 2 and err.count("\n") == 1 and needle in err, err
    assert not (tmp_path / "nowhere").exists()


def test_an_os_error_names_its_file_and_a_memory_error_is_one_line(capsys, monkeypatch):
    import errno

    from stigmarl import cli

    def full_disk(args):
        raise OSError(errno.ENOSPC, "No space left on device", "/data/out/episodes.csv")

    def too_big(args):
        raise MemoryError()

    for command, expected in [
        (full_disk, "stigmarl: error: /data/out/episodes.csv: No space left on device\n"),
        (too_big, "stigmarl: error: out of memory: the config needs more memory than"),
    ]:
        monkeypatch.setitem(cli._COMMANDS, "config", command)
        code, _, err = _run(capsys, "config")
        assert code == 2 and err.startswith(expected) and err.count("\n") == 1, err


def test_an_internal_error_is_one_line_naming_its_saved_traceback(capsys, monkeypatch):
    from stigmarl import cli

    def broken(args):
        raise RuntimeError("a bug\nover two lines")

    monkeypatch.setitem(cli._COMMANDS, "config", broken)
    code, _, err = _run(capsys, "config")
    assert code == 1 and err.count("\n") == 1, err
    assert err.startswith("stigmarl: internal error: RuntimeError: a bug; over two lines (")
    saved = Path(err.split("full traceback in ")[1].split(";")[0])
    text = saved.read_text()
    saved.unlink()
    assert "Traceback (most recent call last)" in text and "RuntimeError: a bug" in text


# ---------------------------------------------------------------------- one writer per --out
_HOLD = (
    "import sys, time\n"
    "from stigmarl.io import folder_lock\n"
    "with folder_lock(sys.argv[1], lock_name=sys.argv[2]):\n"
    "    print('locked', flush=True)\n"
    "    time.sleep(60)\n"
)


@pytest.fixture
def held(tmp_path):
    """Another process holding the lock of a folder (or of one file in it) while the test runs."""
    procs = []

    def hold(folder: Path, lock_name: str = ".stigmarl.lock") -> int:
        proc = subprocess.Popen(
            [sys.executable, "-c", _HOLD, str(folder), lock_name],
            stdout=subprocess.PIPE,
            text=True,
        )
        procs.append(proc)
        assert proc.stdout.readline() == "locked\n"
        return proc.pid

    yield hold
    for proc in procs:
        proc.kill()
        proc.wait()


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize(
    "command,lock_name",
    [
        ("run --preset smoke --force --out {out}", ".stigmarl.lock"),
        ("evaluate --method random --preset smoke --maps 1 --force --out {out}", ".stigmarl.lock"),
        ("replay --method random --preset smoke --force --out {out}/r.html", ".r.html.lock"),
    ],
)
def test_a_second_writer_is_refused_and_touches_nothing(capsys, tmp_path, held, command, lock_name):
    out = tmp_path / "out"
    out.mkdir()
    (out / "kept.txt").write_text("earlier results")
    pid = held(out, lock_name)
    before = _tree(out)
    code, _, err = _run(capsys, *command.replace("{out}", str(out)).split())
    target = out / "r.html" if command.startswith("replay") else out
    assert code == 2
    assert err == f"stigmarl: error: --out: {target} is in use by process {pid}\n"
    assert _tree(out) == before


def test_the_lock_is_released_when_its_holder_is_killed(capsys, tmp_path, held):
    out = tmp_path / "out"
    pid = held(out)
    os.kill(pid, signal.SIGKILL)  # (this test's holder only: another file's may be running)
    os.waitpid(pid, 0)  # dead and reaped: its lock is released
    code, _, err = _run(capsys, "run", "--preset", "smoke", "--force", "--out", str(out))
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "curves.csv", "metrics.json"]


def test_a_refused_evaluate_leaves_no_empty_out_behind(capsys, tmp_path):
    from stigmarl.config import preset
    from stigmarl.training import TrainConfig, train

    model = tmp_path / "model"
    train("hybrid", 0, preset("smoke"), TrainConfig(episodes=2, checkpoint_every=2), model)
    out = tmp_path / "new" / "out"
    # refused by evaluate itself, after the --out lock made the folder: the model's config
    # is not the one asked for
    words = f"evaluate --method hybrid --model {model} --preset smoke --set n_drones=4"
    code, _, err = _run(capsys, *words.split(), "--out", str(out))
    assert code == 2 and err.count("\n") == 1 and "differs" in err, err
    assert not (tmp_path / "new").exists()


def test_train_resume_without_episodes_keeps_the_runs_own_total(capsys, tmp_path):
    out = str(tmp_path / "m")
    base = ["train", "--method", "hybrid", "--preset", "smoke", "--out", out]
    code, text, err = _run(capsys, *base, "--episodes", "6", "--checkpoint-every", "3")
    assert code == 0, err
    code, text, err = _run(capsys, *base, "--resume")  # not the default 5,000
    assert code == 0, err
    assert "6 episodes (resumed at 6)" in text and "last 6 episodes: coverage" in text
    assert json.loads((tmp_path / "m" / "manifest.json").read_text())["episodes_done"] == 6


def test_train_resume_builds_on_the_runs_own_config(capsys, tmp_path):
    # a smoke run resumed without --preset: its recorded config, not the paper preset
    out = str(tmp_path / "m")
    first = ["train", "--method", "hybrid", "--preset", "smoke", "--set", "max_steps=40"]
    code, _, err = _run(capsys, *first, "--episodes", "4", "--checkpoint-every", "2", "--out", out)
    assert code == 0, err
    code, text, err = _run(capsys, *argv("train --method hybrid --episodes 6 --resume --out"), out)
    assert code == 0, err
    assert "6 episodes (resumed at 4)" in text
    # a key given on resume goes over the recorded config, and a changed one is refused
    code, _, err = _run(
        capsys, *argv("train --method hybrid --resume --set max_steps=50 --out"), out
    )
    assert code == 2 and err.count("\n") == 1 and "differs" in err, err
    # a run killed before its first checkpoint left only its config.json: that is the base
    early = tmp_path / "early"
    early.mkdir()
    (early / "config.json").write_text((tmp_path / "m" / "config.json").read_text())
    code, text, err = _run(
        capsys, *argv("train --method hybrid --episodes 2 --resume --out"), str(early)
    )
    assert code == 0 and "2 episodes in" in text, err
    assert json.loads((early / "config.json").read_text())["max_steps"] == 40
    (early / "manifest.json").unlink()
    (early / "config.json").write_text("[1, 2]")
    code, _, err = _run(capsys, *argv("train --method hybrid --resume --out"), str(early))
    assert code == 2 and err.startswith("stigmarl: error: --resume: ") and err.count("\n") == 1


def test_evaluate_with_a_model_sets_keys_over_the_models_config(capsys, tmp_path):
    import csv

    model = tmp_path / "m"
    code, _, err = _run(
        capsys, *argv("train --method hybrid --preset smoke --episodes 3 --out"), str(model)
    )
    assert code == 0, err
    # --set alone: the smoke model's config with the key over it (not the paper preset,
    # whose 10 drones the 3-drone model would not fit)
    words = f"evaluate --method hybrid --model {model} --maps 2 --comm local --dropout 0.0"
    words += " --set link_model=gilbert_elliott --set ge_p_bad=0.5"
    code, _, err = _run(capsys, *words.split(), "--out", str(tmp_path / "ev"))
    assert code == 0, err
    cfg = json.loads((tmp_path / "ev" / "config.json").read_text())
    assert (cfg["n_drones"], cfg["height"], cfg["link_model"]) == (3, 12, "gilbert_elliott")
    rows = list(csv.DictReader((tmp_path / "ev" / "episodes.csv").open()))
    assert len(rows) == 2 and {r["comm"] for r in rows} == {"local"}


def test_reproduce_verify_only_lists_damaged_jobs_and_changes_nothing(capsys, tmp_path):
    out = tmp_path / "run"
    keys = "seeds=1 maps=1 episodes=4 learned=['hybrid'] dropout_methods=['hybrid'] "
    keys += "rules=['random'] dropouts=[0.0]"
    words = ["reproduce", "--preset", "smoke", "--workers", "1", "--out", str(out)]
    for key in keys.split():
        words += ["--set", key]
    code, _, err = _run(capsys, *words)
    assert code == 0, err
    manifest = json.loads((out / "manifest.json").read_text())
    job = next(j for j in manifest["jobs"] if j["kind"] == "eval" and j["method"] == "random")
    csv_path = out / "jobs" / job["key"] / "episodes.csv"
    csv_path.write_text(csv_path.read_text().replace(",", ";", 1))
    before = _tree(out)
    code, text, err = _run(capsys, *words, "--resume", "--verify-only")
    assert code == 1
    assert err == (
        f"stigmarl: job {job['key']} (eval random seed 0 global): jobs/{job['key']}/episodes.csv "
        "does not match its sha256 in done.json\n"
    )
    assert (
        text == f"verified {out}: 3 of 4 jobs intact, 1 damaged, 0 not finished (nothing changed)\n"
    )
    assert _tree(out) == before
    code, _, err = _run(capsys, *words, "--verify-only")
    assert code == 2 and err.startswith("stigmarl: error: --verify-only: needs --resume"), err


def test_a_reader_that_leaves_early_is_not_an_error():
    # `stigmarl config | head -1`: the pipe closes before the output is written
    exe = str(Path(sys.executable).with_name("stigmarl"))
    proc = subprocess.Popen(
        [exe, "config", "--preset", "smoke"], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 141 and err == b""  # (128 + SIGPIPE), and nothing said


def test_seeds_for_a_learned_method_is_refused_not_ignored(capsys, tmp_path):
    model, out = tmp_path / "model", tmp_path / "e"
    assert main(argv("train --method hybrid --preset smoke --episodes 2 --out", model)) == 0
    words = argv("evaluate --method hybrid --maps 2 --model", model, "--out", out)
    capsys.readouterr()
    assert main([*words, "--seeds", "3"]) == 2
    assert capsys.readouterr().err == (
        "stigmarl: error: --seeds: 'hybrid' runs with its model's training seed (one run a map)\n"
    )
    assert not out.exists()
    assert main(words) == 0  # (without it: one run a map)
    assert len((out / "episodes.csv").read_text().splitlines()) == 3
