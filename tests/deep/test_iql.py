"""IQL end to end: the greedy policy, the epsilon schedule, determinism, exact resume (also
after SIGKILL) with the replay buffer and target network in the checkpoint, refused tampered,
pickled or mismatched checkpoints, evaluation and replay through the shared loading code, and
learning on smoke."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
from safetensors.torch import save  # noqa: E402

from stigmarl.checkpoints import ModelError  # noqa: E402
from stigmarl.cli import main  # noqa: E402
from stigmarl.config import ConfigError, preset  # noqa: E402
from stigmarl.deep import checkpoints as ckpt  # noqa: E402
from stigmarl.deep import ippo, iql, load_model  # noqa: E402
from stigmarl.deep.rollout import sample_actions  # noqa: E402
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
# a buffer that wraps within the tests' runs, updates from the second iteration on
SMALL = {"buffer_size": 5000, "learning_starts": BATCH + 1}


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _train(out: Path, iterations: int = 3, **kw) -> iql.TrainResult:
    tc = iql.Config(total_steps=iterations * BATCH, checkpoint_every=1, **SMALL)
    return iql.train("iql", 0, SMOKE, tc, out, **kw)


def _rewrite_manifest(run: Path, **changes) -> None:
    """Edit the manifest and recompute its own sha256, as a deliberate tamperer would."""
    manifest = json.loads((run / "manifest.json").read_text())
    manifest.update(changes)
    manifest["manifest_sha256"] = ckpt.manifest_sha256(manifest)
    (run / "manifest.json").write_text(json.dumps(manifest))


class Stop(Exception):
    pass


def _tensors(run: Path) -> dict:
    return ckpt.read_tensors(run, ckpt.read_manifest(run))


def test_registry_row_names_its_learner():
    row = get_method("iql")
    assert row.deep and row.trained and not row.learned
    assert row.learner == "stigmarl.deep.iql" and row.learner_module() is iql
    assert row.streams == get_method("ippo").streams and row.features == "hybrid"
    assert row.colour not in (get_method("ippo").colour, get_method("mappo").colour)
    assert row.label == "IQL"
    assert iql.LOG_COLUMNS[:2] == ippo.LOG_COLUMNS[:2] and iql.LOG_COLUMNS[3] == "team_return"


def test_the_policy_is_greedy_with_ties_to_the_lowest_action():
    net = iql.QNetwork(np.ones(4, np.float32), 2, 8, seed=0)
    with torch.no_grad():
        net.q[-1].weight.zero_()
        net.q[-1].bias.copy_(torch.tensor([0.0, 2.0, 2.0, 1.0, -1.0]))  # a tie of 1 and 2
        probs = net.action_probs(torch.rand(6, 4), torch.tensor([0, 1, 0, 1, 0, 1]))
    assert torch.equal(probs, torch.eye(5)[[1] * 6])
    # the evaluation's inverse-CDF draw picks the arg-max whatever its uniform
    for u in (0.0, 0.3, 0.999999):
        assert sample_actions(probs, torch.full((6,), u)).tolist() == [1] * 6


def test_epsilon_decays_linearly_then_stays():
    tc = iql.Config(start_e=1.0, end_e=0.05, exploration_fraction=0.5)
    assert iql.epsilon(tc, 0, 1000) == 1.0
    assert iql.epsilon(tc, 250, 1000) == pytest.approx(0.525)
    assert iql.epsilon(tc, 500, 1000) == pytest.approx(0.05)
    assert iql.epsilon(tc, 900, 1000) == 0.05


def test_replay_buffer_is_a_ring():
    buf = iql.ReplayBuffer(4, 2)
    for k in range(3):
        n = 2
        obs = np.full((n, 2), k, np.float32)
        buf.add(obs, np.full(n, k), np.full(n, k), obs + 1, np.zeros(n), np.arange(n))
    assert buf.count[0] == 6 and buf.size == 4
    assert buf.action.tolist() == [2, 2, 1, 1]  # the oldest two overwritten
    obs, act, *_ = buf.sample(np.random.default_rng(0), 10)
    assert obs.shape == (10, 2) and set(act.tolist()) <= {1, 2}


def test_same_seed_same_bits(tmp_path):
    _train(tmp_path / "a")
    _train(tmp_path / "b")
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a == b
    assert set(a) == {"config.json", "manifest.json", "model-0000003.safetensors", "train_log.csv"}
    lines = a["train_log.csv"].decode().splitlines()
    assert lines[0].split(",") == list(iql.LOG_COLUMNS) and len(lines) == 4
    assert lines[1].split(",")[4] == "nan" and lines[3].split(",")[4] != "nan"  # updates from 2
    manifest = json.loads(a["manifest.json"])
    assert manifest["learner"] == "stigmarl.deep.iql"
    assert manifest["train_config"]["buffer_size"] == 5000
    tensors = ckpt.read_tensors(tmp_path / "a", manifest)
    assert int(tensors["train.replay.count"][0]) == 3 * BATCH  # (no failures on smoke)
    assert tensors["train.replay.obs"].shape == (5000, 18)
    assert "net.q.0.weight" in tensors and "train.target.q.0.weight" in tensors
    assert "adam.0.exp_avg" in tensors
    other = iql.train("iql", 1, SMOKE, iql.Config(total_steps=BATCH, **SMALL), tmp_path / "c")
    assert other.iterations == 1
    assert _files(tmp_path / "c")["model-0000001.safetensors"] != a["model-0000003.safetensors"]


def test_interrupted_run_resumes_to_the_same_bits(tmp_path):
    _train(tmp_path / "ref", iterations=4)

    def stop_after_three(done, total, row):
        if row[0] == 3:
            raise Stop

    with pytest.raises(Stop):
        _train(tmp_path / "cut", iterations=4, on_iteration=stop_after_three)
    manifest = json.loads((tmp_path / "cut" / "manifest.json").read_text())
    assert manifest["iterations_done"] == 2  # iteration 3 was logged, not yet checkpointed
    res = _train(tmp_path / "cut", iterations=4, resume=True)
    assert res.resumed_from == 2
    assert _files(tmp_path / "cut") == _files(tmp_path / "ref")


def test_a_run_stopped_before_its_first_update_resumes_to_the_same_bits(tmp_path):
    # SMALL's first update comes in iteration 2: the checkpoint of iteration 1 has no Adam
    # state, and a resume from it is no tampered one
    assert iql.first_update_iteration(iql.Config(**SMALL), SMOKE.max_steps, 48) == 2
    _train(tmp_path / "ref", iterations=3)

    def stop_at_two(done, total, row):
        if row[0] == 2:
            raise Stop

    with pytest.raises(Stop):
        _train(tmp_path / "cut", iterations=3, on_iteration=stop_at_two)
    assert not any(k.startswith("adam.") for k in _tensors(tmp_path / "cut"))
    assert _train(tmp_path / "cut", iterations=3, resume=True).resumed_from == 1
    assert _files(tmp_path / "cut") == _files(tmp_path / "ref")


@pytest.mark.parametrize(
    ("learning_starts", "train_frequency", "first"),
    [
        (10_000, 1, 4),  # step 209 of 60 a smoke iteration (48 rows a step): iteration 4
        (1, 1, 1),
        (48 * 60, 1, 1),  # step 60: the last of iteration 1
        (48 * 60 + 1, 1, 2),
        (1, 7, 1),
        (48 * 58, 7, 2),  # step 58 is not a multiple of 7: step 63, in iteration 2
    ],
)
def test_first_update_iteration(learning_starts, train_frequency, first):
    tc = iql.Config(learning_starts=learning_starts, train_frequency=train_frequency)
    assert iql.first_update_iteration(tc, SMOKE.max_steps, 48) == first


def test_polyak_target_updates_resume_too(tmp_path):
    tc = iql.Config(total_steps=3 * BATCH, checkpoint_every=2, tau=0.1, **SMALL)
    iql.train("iql", 0, SMOKE, tc, tmp_path / "ref")

    def stop_at_three(done, total, row):
        if row[0] == 3:
            raise Stop

    with pytest.raises(Stop):
        iql.train("iql", 0, SMOKE, tc, tmp_path / "cut", on_iteration=stop_at_three)
    assert iql.train("iql", 0, SMOKE, tc, tmp_path / "cut", resume=True).resumed_from == 2
    assert _files(tmp_path / "cut") == _files(tmp_path / "ref")
    tensors = ckpt.read_tensors(tmp_path / "ref", ckpt.read_manifest(tmp_path / "ref"))
    assert not torch.equal(tensors["net.q.0.weight"], tensors["train.target.q.0.weight"])


def test_safetensors_round_trip_is_bit_exact(tmp_path):
    _train(tmp_path / "run", iterations=2)
    manifest = ckpt.read_manifest(tmp_path / "run")
    tensors = ckpt.read_tensors(tmp_path / "run", manifest)
    net, target = iql.build_network(manifest), iql.build_network(manifest)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    buf = iql.ReplayBuffer(5000, 18)
    state = {f"target.{k}": v for k, v in target.state_dict().items()}
    state.update({f"replay.{k}": torch.from_numpy(v) for k, v in buf.arrays().items()})
    ckpt.restore(tensors, net, opt, "--resume", state)
    again = ckpt._tensors(net, opt)
    again.update({f"train.{k}": v for k, v in state.items()})
    assert set(again) == set(tensors)
    for k, v in tensors.items():
        assert again[k].dtype == v.dtype and torch.equal(again[k], v), k
    assert buf.count[0] == 2 * BATCH and buf.size == 5000  # the numpy arrays were filled
    model = load_model(tmp_path / "run")  # to act: the training state is not read
    assert isinstance(model.network, iql.QNetwork)
    for k, v in model.network.state_dict().items():
        assert torch.equal(v, tensors[f"net.{k}"])


def test_tampered_pickled_or_mismatched_models_are_refused(tmp_path, capsys):
    run = tmp_path / "run"
    _train(run, iterations=1)
    out = tmp_path / "eval"
    model_file = run / "model-0000001.safetensors"
    good = model_file.read_bytes()

    def refused(model: Path, method: str = "iql") -> str:
        args = ["evaluate", "--method", method, "--model", str(model), "--out", str(out)]
        assert main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        return err[0]

    # a flipped byte: the file no longer matches its manifest
    model_file.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
    assert "does not match its manifest" in refused(run)
    model_file.write_bytes(good)

    # a pickle in place of the tensors, the hashes recomputed: parsed by safetensors only
    pt = tmp_path / "weights.pt"
    torch.save({"w": torch.zeros(3)}, pt)
    model_file.write_bytes(pt.read_bytes())
    manifest = json.loads((run / "manifest.json").read_text())
    sha = ckpt.hashlib.sha256(pt.read_bytes()).hexdigest()
    _rewrite_manifest(run, file_sha256={"model": sha})
    assert "not a valid safetensors file" in refused(run)
    assert "pickle files such as .pt are never read" in refused(pt)
    model_file.write_bytes(good)
    _rewrite_manifest(run, file_sha256=manifest["file_sha256"])
    assert load_model(run).method == "iql"

    # an edited manifest, its own hash not recomputed
    edited = json.loads((run / "manifest.json").read_text())
    (run / "manifest.json").write_text(json.dumps({**edited, "seed": 5}))
    assert "manifest_sha256" in refused(run)
    (run / "manifest.json").write_text(json.dumps(edited))

    # an IPPO model given to iql, then passed off as IQL's
    other = tmp_path / "ippo"
    ippo.train("ippo", 0, SMOKE, ippo.Config(total_steps=BATCH), other)
    assert "method differs" in refused(other)
    _rewrite_manifest(other, method="iql", learner="stigmarl.deep.iql")
    assert "train_config does not fit" in refused(other)
    # ... with IQL's train config too: the tensors do not fit the Q-network
    _rewrite_manifest(other, train_config=manifest["train_config"])
    with pytest.raises(ModelError, match="tensors do not fit the network"):
        load_model(other)
    # an IQL model passed off as IPPO's
    _rewrite_manifest(run, method="ippo", learner="stigmarl.deep.ippo")
    assert "train_config does not fit" in refused(run, "ippo")
    # resuming an IPPO run as IQL
    assert main(["train", "--method", "iql", "--out", str(tmp_path / "ippo"), "--resume"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_evaluation_is_greedy_paired_and_writes_episodes_csv(tmp_path, capsys):
    _train(tmp_path / "run", iterations=2)
    assert_evaluation_is_paired("iql", load_model(tmp_path / "run"))
    assert_evaluate_command_writes_episodes("iql", tmp_path / "run", tmp_path / "eval")


def test_replay_re_simulates_the_evaluation_run(tmp_path):
    _train(tmp_path / "run", iterations=1)
    assert_replay_matches_evaluation("iql", load_model(tmp_path / "run"))


@pytest.mark.parametrize(
    "name,value,needle",
    [
        ("train.replay.drone", 99, "train.replay.drone holds 99, outside 0..2"),
        ("train.replay.action", -1, "train.replay.action holds -1, outside 0..4"),
    ],
)
def test_a_re_signed_replay_out_of_range_is_refused(tmp_path, name, value, needle):
    def stop_after_three(done, total, row):
        if row[0] == 3:
            raise Stop

    run = tmp_path / "run"
    with pytest.raises(Stop):  # an unfinished run: 2 of 4 iterations checkpointed
        _train(run, iterations=4, on_iteration=stop_after_three)
    manifest = json.loads((run / "manifest.json").read_text())
    tensors = ckpt.read_tensors(run, manifest)
    tensors[name].view(-1)[0] = value
    data = save(tensors)
    (run / manifest["model_file"]).write_bytes(data)
    sha = ckpt.hashlib.sha256(data).hexdigest()
    _rewrite_manifest(run, file_sha256={**manifest["file_sha256"], "model": sha})
    with pytest.raises(ModelError, match=needle):
        _train(run, iterations=4, resume=True)


def test_bad_settings_are_refused_with_one_line(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"buffer_size: .* use buffer_size <= "):
        iql.train("iql", 0, SMOKE, iql.Config(buffer_size=10**7), tmp_path / "big")
    assert not (tmp_path / "big").exists()
    run = ["train", "--method", "iql", "--out", str(tmp_path / "cli")]
    for bad in ("end_e=2", "tau=0", "exploration_fraction=0", "buffer_size=x", "start_e=0.01"):
        assert main([*run, "--set", bad]) == 2, bad
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and bad.split("=")[0] in err[0], err
    for config in (iql.Config, ippo.Config):  # (the key given, not both)
        with pytest.raises(ConfigError, match=r"^hidden: must be in \[1, 4096\], got 100000000$"):
            config(hidden=10**8)
    with pytest.raises(ConfigError, match="not trained by stigmarl.deep.iql"):
        iql.train("ippo", 0, SMOKE, iql.Config(total_steps=BATCH), tmp_path / "x")
    with pytest.raises(ConfigError, match="takes its own Config"):
        iql.train("iql", 0, SMOKE, ippo.Config(total_steps=BATCH), tmp_path / "y")
    _train(tmp_path / "run", iterations=1)
    tc = iql.Config(total_steps=BATCH, checkpoint_every=1, **SMALL)
    with pytest.raises(ModelError, match="seed differs"):
        iql.train("iql", 3, SMOKE, tc, tmp_path / "run", resume=True)
    with pytest.raises(ModelError, match="not empty"):
        _train(tmp_path / "run", iterations=1)


@pytest.mark.slow
def test_beats_the_random_walk_on_smoke(tmp_path, capsys):
    # the short budget: 100 iterations of 16 smoke episodes (288,000 agent-steps, ~15 s);
    # the greedy policy of the initial weights is a baseline to beat too
    args = ["--preset", "smoke", "--seed", "0"]
    run = tmp_path / "run"
    assert main(["train", "--method", "iql", *args, "--steps", "288000", "--out", str(run)]) == 0
    log = (run / "train_log.csv").read_text().splitlines()
    assert len(log) == 101 and log[0].split(",") == list(iql.LOG_COLUMNS)
    ours = evaluate("iql", SMOKE, model=load_model(run), maps=30)
    walk = evaluate("random", SMOKE, maps=30)
    first_run = tmp_path / "first"
    iql.train("iql", 0, SMOKE, iql.Config(total_steps=1), first_run)  # no update yet
    first = evaluate("iql", SMOKE, model=load_model(first_run), maps=30)

    def mean(res):
        return sum(r["team_return"] for r in res.records) / len(res.records)

    print(
        f"iql team return {mean(ours):.2f}, initial weights {mean(first):.2f}, "
        f"random walk {mean(walk):.2f}",
        file=sys.stderr,
    )
    assert mean(ours) > mean(walk) and mean(ours) > mean(first) + 5


@pytest.mark.slow
def test_sigkill_then_resume_is_byte_identical(tmp_path):
    args = ["train", "--method", "iql", "--preset", "smoke", "--seed", "2"]
    args += ["--steps", str(40 * BATCH), "--checkpoint-every", "1"]
    args += ["--set", "buffer_size=20000", "--set", f"learning_starts={BATCH}"]
    ref = tmp_path / "ref"
    assert main([*args, "--out", str(ref)]) == 0
    victim = tmp_path / "killed"
    progress = checkpointed(victim / "manifest.json", "iterations_done")
    done = kill_mid_run([EXE, *args, "--out", str(victim)], progress, 8)
    assert 8 <= done < 40, done  # killed mid-run (the buffer wrapped), a checkpoint left
    assert main([*args, "--out", str(victim), "--resume"]) == 0
    assert _files(victim) == _files(ref)
