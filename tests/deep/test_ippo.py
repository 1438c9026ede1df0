"""IPPO end to end: determinism, exact resume (also after SIGKILL), safetensors checkpoints,
refused pickles and tampered files, evaluation on the paired maps, and learning on smoke."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from stigmarl.checkpoints import ModelError  # noqa: E402
from stigmarl.cli import main  # noqa: E402
from stigmarl.config import ConfigError, preset  # noqa: E402
from stigmarl.deep import (  # noqa: E402
    TORCH_THREADS,
    ippo,  # noqa: E402
    load_model,
)
from stigmarl.deep import checkpoints as ckpt  # noqa: E402
from stigmarl.evaluation import evaluate  # noqa: E402
from stigmarl.methods import get_method  # noqa: E402
from tests.deep.model_checks import (  # noqa: E402
    assert_evaluate_command_writes_episodes,
    assert_evaluation_is_paired,
    assert_replay_matches_evaluation,
)
from tests.helpers import checkpointed, kill_mid_run  # noqa: E402

SMOKE = preset("smoke")
BATCH = SMOKE.max_steps * 16 * SMOKE.n_drones  # agent-steps of one iteration (2880)
EXE = str(Path(sys.executable).with_name("stigmarl"))


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _train(out: Path, iterations: int = 3, **kw) -> ippo.TrainResult:
    tc = ippo.Config(total_steps=iterations * BATCH, checkpoint_every=1)
    return ippo.train("ippo", 0, SMOKE, tc, out, **kw)


class Stop(Exception):
    pass


def test_registry_row_names_a_lazy_learner():
    row = get_method("ippo")
    assert row.deep and row.trained and not row.learned
    assert row.decide is None and row.learner == "stigmarl.deep.ippo"
    assert row.learner_module() is ippo
    assert torch.get_num_threads() == TORCH_THREADS


def test_same_seed_same_bits(tmp_path):
    _train(tmp_path / "a")
    _train(tmp_path / "b")
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a == b
    assert set(a) == {"config.json", "manifest.json", "model-0000003.safetensors", "train_log.csv"}
    lines = a["train_log.csv"].decode().splitlines()
    assert lines[0].split(",") == list(ippo.LOG_COLUMNS) and len(lines) == 4
    other = ippo.train("ippo", 1, SMOKE, ippo.Config(total_steps=BATCH), tmp_path / "c")
    assert other.iterations == 1
    assert _files(tmp_path / "c")["model-0000001.safetensors"] != a["model-0000003.safetensors"]


def test_interrupted_run_resumes_to_the_same_bits(tmp_path):
    _train(tmp_path / "ref", iterations=4)

    def stop_after_two(done, total, row):
        if row[0] == 2:
            raise Stop

    with pytest.raises(Stop):
        _train(tmp_path / "cut", iterations=4, on_iteration=stop_after_two)
    manifest = json.loads((tmp_path / "cut" / "manifest.json").read_text())
    assert manifest["iterations_done"] == 1  # iteration 2 was logged, not yet checkpointed
    res = _train(tmp_path / "cut", iterations=4, resume=True)
    assert res.resumed_from == 1
    assert _files(tmp_path / "cut") == _files(tmp_path / "ref")


def test_safetensors_round_trip_is_bit_exact(tmp_path):
    _train(tmp_path / "run", iterations=2)
    manifest = ckpt.read_manifest(tmp_path / "run")
    tensors = ckpt.read_tensors(tmp_path / "run", manifest)
    net = ippo.build_network(manifest)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, eps=1e-5)
    ckpt.restore(tensors, net, opt)
    again = ckpt._tensors(net, opt)
    assert set(again) == set(tensors)
    assert any(k.startswith("adam.") and k.endswith(".step") for k in again)
    for k, v in tensors.items():
        assert again[k].dtype == v.dtype and torch.equal(again[k], v), k
    model = load_model(tmp_path / "run")
    for k, v in model.network.state_dict().items():
        assert torch.equal(v, tensors[f"net.{k}"])


def test_tampered_or_pickled_models_are_refused(tmp_path, capsys):
    run = tmp_path / "run"
    _train(run, iterations=1)
    model_file = run / "model-0000001.safetensors"
    good = model_file.read_bytes()

    # a flipped byte: the file no longer matches its manifest
    model_file.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(ModelError, match="does not match its manifest"):
        load_model(run)
    out = tmp_path / "eval"
    assert main(["evaluate", "--method", "ippo", "--model", str(run), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not match its manifest" in err[0]

    # a pickle in place of the tensors, the manifest's hashes recomputed to match: the
    # bytes are parsed by safetensors only, never unpickled
    pt = tmp_path / "weights.pt"
    torch.save({"w": torch.zeros(3)}, pt)
    model_file.write_bytes(pt.read_bytes())
    manifest = json.loads((run / "manifest.json").read_text())
    manifest["file_sha256"]["model"] = ckpt.hashlib.sha256(pt.read_bytes()).hexdigest()
    manifest["manifest_sha256"] = ckpt.manifest_sha256(manifest)
    (run / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="not a valid safetensors file"):
        load_model(run)

    # a .pt file given as the model
    assert main(["evaluate", "--method", "ippo", "--model", str(pt), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pickle files such as .pt are never read" in err[0]

    # an edited manifest
    manifest["seed"] = 5
    (run / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="manifest_sha256"):
        load_model(run)


def test_evaluation_is_paired_and_deterministic(tmp_path):
    _train(tmp_path / "run", iterations=1)
    model = load_model(tmp_path / "run")
    assert_evaluation_is_paired("ippo", model)
    assert [r["run_seed"] for r in evaluate("ippo", SMOKE, model=model, maps=3).records] == [0] * 3
    assert_evaluate_command_writes_episodes("ippo", tmp_path / "run", tmp_path / "eval")


def test_resume_refuses_other_settings(tmp_path):
    _train(tmp_path / "run", iterations=1)
    with pytest.raises(ModelError, match="seed differs"):
        ippo.train("ippo", 3, SMOKE, ippo.Config(total_steps=BATCH), tmp_path / "run", resume=True)
    with pytest.raises(ModelError, match="not empty"):
        _train(tmp_path / "run", iterations=1)
    # a train config that differs is named by its first differing key, with both values
    longer = ippo.Config(total_steps=2 * BATCH, checkpoint_every=1)
    with pytest.raises(ModelError, match=r"total_steps differs .*checkpoint 2880, now 5760\)"):
        ippo.train("ippo", 0, SMOKE, longer, tmp_path / "run", resume=True)
    # so does a fault key, which the config hash leaves out (a model is evaluated under any)
    harsher = SMOKE.replace(failure_rate=0.5)
    same = ippo.Config(total_steps=BATCH, checkpoint_every=1)
    with pytest.raises(ModelError, match=r"failure_rate differs .*checkpoint 0.0, now 0.5\)"):
        ippo.train("ippo", 0, harsher, same, tmp_path / "run", resume=True)


def test_a_rollout_over_the_memory_limit_is_refused_with_one_line(tmp_path, capsys):
    from stigmarl.deep import ppo

    long = SMOKE.replace(max_steps=1_000_000)  # one world's rollout alone is too large
    with pytest.raises(ConfigError, match=r"^max_steps: a rollout of one world of 1000000 "):
        ippo.check_fits("ippo", long, ippo.Config())
    paper = preset("paper")  # 8 (F + N) + 64 bytes an agent-step
    per_world = paper.max_steps * paper.n_drones * (8 * (ppo.n_features("ippo", paper) + 10) + 64)
    most = ppo.ROLLOUT_LIMIT // per_world
    ippo.check_fits("ippo", paper, ippo.Config(num_envs=most))
    with pytest.raises(ConfigError, match=rf"^num_envs: .* use num_envs <= {most}$"):
        ippo.check_fits("ippo", paper, ippo.Config(num_envs=most + 1))
    out = tmp_path / "long"
    code = main(["train", "--method", "ippo", "--set", "max_steps=1000000", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("stigmarl: error: max_steps: ")
    assert not out.exists()


def test_resume_of_another_learners_run_is_refused_with_one_line(tmp_path, capsys):
    run = str(tmp_path / "iql")
    assert main([*"train --method iql --preset smoke --steps 1 --out".split(), run]) == 0
    before = sorted(p.name for p in Path(run).iterdir())
    for method in ("ippo", "mappo", "qmix"):
        assert main(["train", "--method", method, "--resume", "--out", run]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1] == (
            "stigmarl: error: --resume: method differs from the checkpoint (checkpoint "
            f"'iql', now '{method}')"
        )
    assert sorted(p.name for p in Path(run).iterdir()) == before


def test_resume_of_a_manifest_with_a_training_key_unknown_here_is_one_line(tmp_path, capsys):
    from stigmarl.checkpoints import manifest_sha256

    run = tmp_path / "run"
    assert main([*"train --method ippo --preset smoke --steps 1 --out".split(), str(run)]) == 0
    manifest = json.loads((run / "manifest.json").read_text())
    manifest["train_config"]["zzz"] = 1  # (edited, and sealed again as an editor would)
    manifest["manifest_sha256"] = manifest_sha256(manifest)
    (run / "manifest.json").write_text(json.dumps(manifest))
    before = _files(run)
    capsys.readouterr()
    assert main(["train", "--method", "ippo", "--resume", "--out", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train_config does not fit" in err[0] and "zzz" in err[0], err
    assert _files(run) == before


def test_cli_resume_builds_on_the_runs_own_config(tmp_path, capsys):
    # a smoke run resumed without --preset: the run's recorded config (not paper's)
    run = str(tmp_path / "run")
    assert main([*"train --method ippo --preset smoke --steps 2880 --out".split(), run]) == 0
    capsys.readouterr()
    assert main([*"train --method ippo --steps 2880 --resume --out".split(), run]) == 0
    assert "2,880 agent-steps in 1 iteration (resumed at iteration 1)" in capsys.readouterr()[0]


def test_cli_resume_on_another_machine_says_its_bits_will_differ(tmp_path, capsys, monkeypatch):
    run = str(tmp_path / "run")
    assert main([*"train --method ippo --preset smoke --steps 2880 --out".split(), run]) == 0
    here = json.loads((tmp_path / "run" / "manifest.json").read_text())["cpu_kernels"]
    capsys.readouterr()
    monkeypatch.setattr("stigmarl.deep.cpu_kernels", lambda: "avx9")
    assert main([*"train --method ippo --steps 2880 --resume --out".split(), run]) == 0
    assert capsys.readouterr().err.splitlines()[0] == (
        f"stigmarl: note: cpu_kernels: avx9 here, {here} in the checkpoint: the run goes on, "
        "but its weights will not be bit-identical to an uninterrupted run's"
    )


def test_a_model_or_resume_on_another_config_names_the_key(tmp_path, capsys):
    run = str(tmp_path / "run")
    assert main([*"train --method ippo --preset smoke --steps 2880 --out".split(), run]) == 0
    capsys.readouterr()
    words = f"evaluate --method ippo --model {run} --set comm_radius=3 --out {tmp_path / 'e'}"
    assert main(words.split()) == 2
    err = capsys.readouterr().err
    assert err.rstrip().endswith("(comm_radius: the model has 6.0, the env 3.0)"), err
    words = f"train --method ippo --steps 2880 --resume --set comm_radius=3 --out {run}"
    assert main(words.split()) == 2
    assert capsys.readouterr().err == (
        "stigmarl: error: --resume: comm_radius differs from the checkpoint (checkpoint 6.0, "
        "now 3.0)\n"
    )


def test_cli_says_when_it_rounds_the_steps_up_to_whole_iterations(tmp_path, capsys):
    # 4 smoke worlds: iterations of 60 x 4 x 3 = 720 agent-steps
    words = "train --method ippo --preset smoke --set num_envs=4 --out"
    assert main([*words.split(), str(tmp_path / "a"), "--steps", "1000"]) == 0
    out, err = capsys.readouterr()
    assert err == (
        "stigmarl: note: total_steps 1,000 rounded up to 1,440 agent-steps: a run trains whole "
        "iterations of 720 (max_steps x num_envs x n_drones = 60 x 4 x 3)\n"
    )
    assert "1,440 agent-steps in 2 iterations," in out
    assert main([*words.split(), str(tmp_path / "b"), "--steps", "720"]) == 0
    out, err = capsys.readouterr()
    assert err == "" and "720 agent-steps in 1 iteration," in out


@pytest.mark.slow
def test_beats_the_random_walk_on_smoke(tmp_path, capsys):
    # the short budget: 100 iterations of 16 smoke episodes (288,000 agent-steps, ~30 s)
    args = ["--preset", "smoke", "--seed", "0"]
    run = tmp_path / "run"
    assert main(["train", "--method", "ippo", *args, "--steps", "288000", "--out", str(run)]) == 0
    model = load_model(run)
    ours = evaluate("ippo", SMOKE, model=model, maps=30)
    walk = evaluate("random", SMOKE, maps=30)

    def mean(res):
        return sum(r["team_return"] for r in res.records) / len(res.records)

    print(f"ippo team return {mean(ours):.2f}, random walk {mean(walk):.2f}", file=sys.stderr)
    assert mean(ours) > mean(walk)


@pytest.mark.slow
def test_sigkill_then_resume_is_byte_identical(tmp_path):
    args = ["train", "--method", "ippo", "--preset", "smoke", "--seed", "2"]
    args += ["--steps", str(40 * BATCH), "--checkpoint-every", "1"]
    ref = tmp_path / "ref"
    assert main([*args, "--out", str(ref)]) == 0
    victim = tmp_path / "killed"
    progress = checkpointed(victim / "manifest.json", "iterations_done")
    done = kill_mid_run([EXE, *args, "--out", str(victim)], progress, 5)
    assert 5 <= done < 40, done  # killed mid-run, a checkpoint left behind
    assert main([*args, "--out", str(victim), "--resume"]) == 0
    assert _files(victim) == _files(ref)


def test_replay_re_simulates_the_evaluation_run(tmp_path):
    _train(tmp_path / "run", iterations=1)
    assert_replay_matches_evaluation("ippo", load_model(tmp_path / "run"))


def test_train_progress_shows_agent_steps_rate_and_the_return(tmp_path, capsys, monkeypatch):
    # in a log (not a terminal) a line at every update once LOG_EVERY has passed: with 0,
    # every iteration; its count, unit and return are the iteration's, as train_log.csv says
    import stigmarl.progress

    monkeypatch.setattr(stigmarl.progress, "LOG_EVERY", 0.0)
    out = tmp_path / "run"
    words = f"train --method ippo --preset smoke --steps {2 * BATCH} --out {out}"
    assert main(words.split()) == 0
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.startswith("train ippo seed 0  ")]
    log = (out / "train_log.csv").read_text().splitlines()
    returns = [float(r["team_return"]) for r in csv.DictReader(log)]
    assert len(lines) == 3  # two iterations and the last line at the end
    for line, done, ret in zip(
        lines, (BATCH, 2 * BATCH, 2 * BATCH), returns + returns[-1:], strict=True
    ):
        assert line.startswith(f"train ippo seed 0  {done}/{2 * BATCH} agent-step  "), line
        assert " agent-step/s  elapsed " in line and " ETA " in line
        assert line.endswith(f" return {ret:.1f}"), line
