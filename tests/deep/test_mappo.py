"""MAPPO end to end: determinism, exact resume (also after SIGKILL), the critic on the global
state (used in training only), refused tampered or mismatched checkpoints, evaluation through
the shared loading code, and learning on smoke."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from stigmarl.checkpoints import ModelError  # noqa: E402
from stigmarl.cli import main  # noqa: E402
from stigmarl.config import ConfigError, preset  # noqa: E402
from stigmarl.deep import checkpoints as ckpt  # noqa: E402
from stigmarl.deep import ippo, load_model, mappo, ppo  # noqa: E402
from stigmarl.evaluation import evaluate  # noqa: E402
from stigmarl.methods import get_method  # noqa: E402
from stigmarl.vector import vector_env  # noqa: E402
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


def _train(out: Path, iterations: int = 3, **kw) -> ppo.TrainResult:
    tc = mappo.Config(total_steps=iterations * BATCH, checkpoint_every=1)
    return mappo.train("mappo", 0, SMOKE, tc, out, **kw)


def _rewrite_manifest(run: Path, **changes) -> None:
    """Edit the manifest and recompute its own sha256, as a deliberate tamperer would."""
    manifest = json.loads((run / "manifest.json").read_text())
    manifest.update(changes)
    manifest["manifest_sha256"] = ckpt.manifest_sha256(manifest)
    (run / "manifest.json").write_text(json.dumps(manifest))


class Stop(Exception):
    pass


def test_registry_row_names_its_learner():
    row = get_method("mappo")
    assert row.deep and row.trained and not row.learned
    assert row.learner == "stigmarl.deep.mappo" and row.learner_module() is mappo
    assert row.streams == get_method("ippo").streams and row.features == "hybrid"
    assert row.colour != get_method("ippo").colour and row.label == "MAPPO"
    assert set(mappo.Config.keys()) == {*ippo.Config.keys(), "critic_channels"}
    assert mappo.LOG_COLUMNS == ippo.LOG_COLUMNS


def test_the_critic_sees_the_global_state_and_one_value_per_drone():
    env = vector_env(SMOKE, 2, "hybrid", seed=0)
    obs, _ = env.reset(seed=0)
    states = torch.from_numpy(env.state())  # (2, 11, 12, 12)
    net = mappo.CentralisedActorCritic(
        env.single_observation_space.high, env.state_space.high[0], 3, 64, 16, seed=0
    )
    ids = torch.arange(3).repeat(2)
    x = net.inputs(torch.from_numpy(obs.reshape(6, -1)), ids)
    worlds = torch.arange(2).repeat_interleave(3)
    with torch.no_grad():
        v = net.value(x, states, worlds)
        assert v.shape == (6,) and len(set(v.tolist())) == 6  # one value per drone
        # the drone's value reads its world's state: the other world's state changes it
        swapped = net.value(x, states.flip(0), worlds)
        assert not torch.equal(v, swapped)
        # rows naming a state twice give what the rows of each state give alone
        again = net.value(x[[0, 3, 0]], states, torch.tensor([0, 1, 0]))
        assert torch.allclose(again, v[[0, 3, 0]], rtol=0, atol=1e-6)  # (batch rounding)
    # the actor is IPPO's: it reads the drone's observation and id only
    assert [type(m) for m in net.actor] == [
        type(m) for m in ippo.ActorCritic(env.single_observation_space.high, 3, 64, 0).actor
    ]


def test_same_seed_same_bits(tmp_path):
    _train(tmp_path / "a")
    _train(tmp_path / "b")
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a == b
    assert set(a) == {"config.json", "manifest.json", "model-0000003.safetensors", "train_log.csv"}
    lines = a["train_log.csv"].decode().splitlines()
    assert lines[0].split(",") == list(mappo.LOG_COLUMNS) and len(lines) == 4
    manifest = json.loads(a["manifest.json"])
    assert manifest["learner"] == "stigmarl.deep.mappo"
    assert manifest["train_config"]["critic_channels"] == 16
    tensors = ckpt.read_tensors(tmp_path / "a", manifest)
    assert "net.state_net.0.weight" in tensors and "net.state_high" in tensors
    other = mappo.train("mappo", 1, SMOKE, mappo.Config(total_steps=BATCH), tmp_path / "c")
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
    net = mappo.build_network(manifest)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, eps=1e-5)
    ckpt.restore(tensors, net, opt)
    again = ckpt._tensors(net, opt)
    assert set(again) == set(tensors)
    for k, v in tensors.items():
        assert again[k].dtype == v.dtype and torch.equal(again[k], v), k
    model = load_model(tmp_path / "run")
    assert isinstance(model.network, mappo.CentralisedActorCritic)
    for k, v in model.network.state_dict().items():
        assert torch.equal(v, tensors[f"net.{k}"])


def test_tampered_or_mismatched_models_are_refused(tmp_path, capsys):
    run = tmp_path / "run"
    _train(run, iterations=1)
    out = tmp_path / "eval"
    model_file = run / "model-0000001.safetensors"
    good = model_file.read_bytes()

    # a flipped byte: the file no longer matches its manifest
    model_file.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
    assert main(["evaluate", "--method", "mappo", "--model", str(run), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not match its manifest" in err[0]
    model_file.write_bytes(good)

    # a pickle in place of the tensors, the hashes recomputed: parsed by safetensors only
    pt = tmp_path / "weights.pt"
    torch.save({"w": torch.zeros(3)}, pt)
    model_file.write_bytes(pt.read_bytes())
    manifest = json.loads((run / "manifest.json").read_text())
    sha = ckpt.hashlib.sha256(pt.read_bytes()).hexdigest()
    _rewrite_manifest(run, file_sha256={"model": sha})
    with pytest.raises(ModelError, match="not a valid safetensors file"):
        load_model(run)
    model_file.write_bytes(good)
    _rewrite_manifest(run, file_sha256=manifest["file_sha256"])
    assert load_model(run).method == "mappo"

    # a MAPPO checkpoint passed off as IPPO's: its train config is not IPPO's
    _rewrite_manifest(run, method="ippo", learner="stigmarl.deep.ippo")
    assert main(["evaluate", "--method", "ippo", "--model", str(run), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train_config does not fit" in err[0]
    # ... and with IPPO's train config too: the tensors do not fit IPPO's network
    ippo_tc = {k: v for k, v in manifest["train_config"].items() if k != "critic_channels"}
    _rewrite_manifest(run, train_config=ippo_tc)
    with pytest.raises(ModelError, match="tensors do not fit the network"):
        load_model(run)
    # the learner named in the manifest must be the method's
    _rewrite_manifest(run, method="mappo", learner="stigmarl.deep.ippo")
    with pytest.raises(ModelError, match="not the deep learner of this model"):
        load_model(run)
    # an edited architecture: the tensors do not fit
    _rewrite_manifest(
        run, learner="stigmarl.deep.mappo", train_config={**ippo_tc, "critic_channels": 8}
    )
    with pytest.raises(ModelError, match="tensor net.state_net.0.weight is"):
        load_model(run)


def test_evaluation_uses_the_actor_only(tmp_path, monkeypatch, capsys):
    _train(tmp_path / "run", iterations=1)
    model = load_model(tmp_path / "run")

    def no_critic(*args):
        raise AssertionError("the critic ran outside training")

    monkeypatch.setattr(mappo.CentralisedActorCritic, "value", no_critic)
    assert_evaluation_is_paired("mappo", model)
    assert_evaluate_command_writes_episodes("mappo", tmp_path / "run", tmp_path / "eval")


def test_replay_re_simulates_the_evaluation_run(tmp_path):
    _train(tmp_path / "run", iterations=1)
    assert_replay_matches_evaluation("mappo", load_model(tmp_path / "run"))


def test_bad_settings_are_refused_with_one_line(tmp_path, capsys):
    # the paper grid's global states of 16 worlds exceed the rollout's state budget
    with pytest.raises(ConfigError, match=r"num_envs: .* use num_envs <= 4"):
        mappo.train("mappo", 0, preset("paper"), mappo.Config(), tmp_path / "paper")
    assert not (tmp_path / "paper").exists()
    run = ["train", "--method", "mappo", "--out", str(tmp_path / "cli")]
    assert main([*run, "--set", "critic_channels=0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "critic_channels" in err[0]
    # a learner trains only its own methods, with its own config
    with pytest.raises(ConfigError, match="not trained by stigmarl.deep.mappo"):
        mappo.train("ippo", 0, SMOKE, mappo.Config(total_steps=BATCH), tmp_path / "x")
    with pytest.raises(ConfigError, match="takes its own Config"):
        mappo.train("mappo", 0, SMOKE, ippo.Config(total_steps=BATCH), tmp_path / "y")
    _train(tmp_path / "run", iterations=1)
    with pytest.raises(ModelError, match="seed differs"):
        mappo.train(
            "mappo", 3, SMOKE, mappo.Config(total_steps=BATCH), tmp_path / "run", resume=True
        )


def test_train_lowers_a_default_that_does_not_fit_and_says_so(capsys):
    from stigmarl.cli import _fit_memory_defaults

    paper = preset("paper")  # 16 worlds' states do not fit; 4 do (5 do not)
    assert _fit_memory_defaults(mappo, "mappo", paper, mappo.Config(), set()) == mappo.Config(
        num_envs=4
    )
    err = capsys.readouterr().err
    assert "num_envs: the default 16 does not fit this world under mappo's memory limit; " in err
    assert "training with num_envs = 4" in err
    mappo.check_fits("mappo", paper, mappo.Config(num_envs=4))
    with pytest.raises(ConfigError, match="num_envs"):
        mappo.check_fits("mappo", paper, mappo.Config(num_envs=5))
    given = mappo.Config(num_envs=16)  # a value given is left for training to refuse
    assert _fit_memory_defaults(mappo, "mappo", paper, given, {"num_envs"}) is given
    assert _fit_memory_defaults(mappo, "mappo", SMOKE, mappo.Config(), set()) == mappo.Config()
    assert capsys.readouterr().err == ""
    # a world whose states alone are over the limit: named as such, and no default lowered
    large = preset("large")
    with pytest.raises(ConfigError, match=r"^max_steps: a rollout of one world of 1000 steps"):
        mappo.check_fits("mappo", large, mappo.Config(num_envs=1))
    assert _fit_memory_defaults(mappo, "mappo", large, mappo.Config(), set()) == mappo.Config()
    assert capsys.readouterr().err == ""
    # on the patch window the conv nets' activations count too (ppo.PATCH_SAMPLE_BYTES): 2
    fitted = _fit_memory_defaults(mappo, "mappo_patch", paper, mappo.Config(), set())
    assert fitted.num_envs == 2 and "training with num_envs = 2" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"^num_envs: a rollout of 3 worlds .* <= 2$"):
        mappo.check_fits("mappo_patch", paper, mappo.Config(num_envs=3))


@pytest.mark.slow
def test_beats_the_random_walk_on_smoke(tmp_path, capsys):
    # the short budget: 100 iterations of 16 smoke episodes (288,000 agent-steps, ~40 s);
    # the policy after one iteration (near the initial one) is a baseline to beat too
    args = ["--preset", "smoke", "--seed", "0"]
    run = tmp_path / "run"
    assert main(["train", "--method", "mappo", *args, "--steps", "288000", "--out", str(run)]) == 0
    log = (run / "train_log.csv").read_text().splitlines()
    assert len(log) == 101 and log[0].split(",") == list(mappo.LOG_COLUMNS)
    ours = evaluate("mappo", SMOKE, model=load_model(run), maps=30)
    walk = evaluate("random", SMOKE, maps=30)
    first_run = tmp_path / "first"
    mappo.train("mappo", 0, SMOKE, mappo.Config(total_steps=1), first_run)  # one iteration
    first = evaluate("mappo", SMOKE, model=load_model(first_run), maps=30)

    def mean(res):
        return sum(r["team_return"] for r in res.records) / len(res.records)

    print(
        f"mappo team return {mean(ours):.2f}, after one iteration {mean(first):.2f}, "
        f"random walk {mean(walk):.2f}",
        file=sys.stderr,
    )
    assert mean(ours) > mean(walk) and mean(ours) > mean(first) + 5


@pytest.mark.slow
def test_sigkill_then_resume_is_byte_identical(tmp_path):
    args = ["train", "--method", "mappo", "--preset", "smoke", "--seed", "2"]
    args += ["--steps", str(40 * BATCH), "--checkpoint-every", "1"]
    ref = tmp_path / "ref"
    assert main([*args, "--out", str(ref)]) == 0
    victim = tmp_path / "killed"
    progress = checkpointed(victim / "manifest.json", "iterations_done")
    done = kill_mid_run([EXE, *args, "--out", str(victim)], progress, 5)
    assert 5 <= done < 40, done  # killed mid-run, a checkpoint left behind
    assert main([*args, "--out", str(victim), "--resume"]) == 0
    assert _files(victim) == _files(ref)
