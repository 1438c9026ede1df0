"""QMIX and VDN end to end: the mixers (QMIX monotonic in every drone's value, VDN exactly
the sum), the ring of joint transitions, determinism, exact resume (also after SIGKILL) with
the buffer and target networks in the checkpoint, refused tampered, pickled or mismatched
checkpoints, evaluation and replay through the shared loading code, and learning on smoke."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
from safetensors import SafetensorError  # noqa: E402
from safetensors.torch import save  # noqa: E402

from stigmarl.checkpoints import ModelError  # noqa: E402
from stigmarl.cli import main  # noqa: E402
from stigmarl.config import ConfigError, preset  # noqa: E402
from stigmarl.deep import checkpoints as ckpt  # noqa: E402
from stigmarl.deep import iql, load_model, qmix, vdn  # noqa: E402
from stigmarl.evaluation import evaluate  # noqa: E402
from stigmarl.io import _umask  # noqa: E402
from stigmarl.methods import get_method, method_names  # noqa: E402
from tests.deep.model_checks import (  # noqa: E402
    assert_evaluate_command_writes_episodes,
    assert_evaluation_is_paired,
    assert_replay_matches_evaluation,
)
from tests.helpers import checkpointed, kill_mid_run  # noqa: E402

SMOKE = preset("smoke")
STEPS = SMOKE.max_steps * 16  # world-steps of one iteration (960)
BATCH = STEPS * SMOKE.n_drones  # agent-steps of one iteration (2880)
EXE = str(Path(sys.executable).with_name("stigmarl"))
# a buffer that wraps within the tests' runs, updates from the second iteration on
SMALL = {"buffer_size": 2000, "learning_starts": BATCH + 1}
LEARNERS = {"qmix": qmix, "vdn": vdn}


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _train(method: str, out: Path, iterations: int = 3, **kw) -> qmix.TrainResult:
    module = LEARNERS[method]
    tc = module.Config(total_steps=iterations * BATCH, checkpoint_every=1, **SMALL)
    return module.train(method, 0, SMOKE, tc, out, **kw)


def _rewrite_manifest(run: Path, **changes) -> None:
    """Edit the manifest and recompute its own sha256, as a deliberate tamperer would."""
    manifest = json.loads((run / "manifest.json").read_text())
    manifest.update(changes)
    manifest["manifest_sha256"] = ckpt.manifest_sha256(manifest)
    (run / "manifest.json").write_text(json.dumps(manifest))


def _mixer(n_drones: int = 3, seed: int = 0) -> qmix.QMixer:
    high = np.ones((11, 12, 12), np.float32)
    gen = torch.Generator().manual_seed(seed)
    return qmix.QMixer(high, n_drones, 32, 64, 16, gen)


class Stop(Exception):
    pass


def test_registry_rows_name_their_learners():
    colours = [get_method(m).colour for m in method_names()]
    assert len(set(colours)) == len(colours)  # no colour repeats
    for name, module in LEARNERS.items():
        row = get_method(name)
        assert row.deep and row.trained and not row.learned
        assert row.learner == f"stigmarl.deep.{name}" and row.learner_module() is module
        assert row.streams == get_method("iql").streams and row.features == "hybrid"
        assert row.label == name.upper()
        assert module.LOG_COLUMNS == iql.LOG_COLUMNS
    assert qmix.Config.mixer == "qmix" and vdn.Config.mixer == "vdn"
    assert "mixing_embed_dim" in qmix.Config.keys() and "mixing_embed_dim" not in vdn.Config.keys()
    assert "mixer" not in qmix.Config.keys()


def test_vdn_mixes_by_the_exact_sum():
    q = torch.randn(7, 3, dtype=torch.float32)
    assert torch.equal(qmix.VDNMixer()(q, None), q.sum(-1))
    assert list(qmix.VDNMixer().parameters()) == []


def test_qmix_is_monotonic_in_every_drone_value():
    mixer = _mixer()
    gen = torch.Generator().manual_seed(1)
    states = torch.rand(64, 11, 12, 12, generator=gen)
    q = torch.randn(64, 3, generator=gen, requires_grad=True)
    q_tot = mixer(q, states)
    (grad,) = torch.autograd.grad(q_tot.sum(), q)
    assert (grad >= 0).all() and (grad > 0).any()  # dQ_tot / dQ_i >= 0, not all flat
    with torch.no_grad():
        for i in range(3):
            for delta in (1e-3, 0.5, 10.0):
                higher = q.clone()
                higher[:, i] += delta
                assert (mixer(higher, states) >= q_tot).all(), (i, delta)
        # the weights depend on the state: other states mix the same values otherwise
        other = mixer(q, torch.rand(64, 11, 12, 12, generator=gen))
        assert not torch.allclose(other, q_tot)


def test_joint_replay_buffer_is_a_ring_of_world_steps():
    buf = qmix.JointReplayBuffer(4, 2, 3, (11, 2, 2))
    for k in range(3):
        n = 2  # two worlds' transitions a step
        obs = np.full((n, 2, 3), k, np.float32)
        state = np.full((n, 11, 2, 2), k, np.float32)
        buf.add(
            obs=obs,
            next_obs=obs + 1,
            action=np.full((n, 2), k),
            flying=np.ones((n, 2)),
            next_flying=np.ones((n, 2)),
            reward=np.full(n, k),
            done=np.zeros(n),
            state=state,
            next_state=state + 1,
        )
    assert buf.count[0] == 6 and buf.size == 4
    assert buf.reward.tolist() == [2, 2, 1, 1]  # the oldest two overwritten
    assert buf.state[:, 0, 0, 0].tolist() == [2, 2, 1, 1]
    b = buf.sample(np.random.default_rng(0), 10)
    assert b["obs"].shape == (10, 2, 3) and b["state"].shape == (10, 11, 2, 2)
    assert set(b["reward"].tolist()) <= {1.0, 2.0}
    assert torch.equal(b["obs"][:, 0, 0], b["state"][:, 0, 0, 0])  # rows drawn together
    no_state = qmix.JointReplayBuffer(4, 2, 3, None)
    assert "state" not in no_state.arrays() and "count" in no_state.arrays()
    assert qmix.JointReplayBuffer.n_bytes(1, 2, 3, 44) == 2 * (24 + 8 + 8) + 8 + 2 * 44 * 4


@pytest.mark.parametrize("method", ["qmix", "vdn"])
def test_same_seed_same_bits(tmp_path, method):
    _train(method, tmp_path / "a")
    _train(method, tmp_path / "b")
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a == b
    assert set(a) == {"config.json", "manifest.json", "model-0000003.safetensors", "train_log.csv"}
    lines = a["train_log.csv"].decode().splitlines()
    assert lines[0].split(",") == list(qmix.LOG_COLUMNS) and len(lines) == 4
    assert lines[1].split(",")[4] == "nan" and lines[3].split(",")[4] != "nan"  # updates from 2
    manifest = json.loads(a["manifest.json"])
    assert manifest["learner"] == f"stigmarl.deep.{method}"
    tensors = ckpt.read_tensors(tmp_path / "a", manifest)
    assert int(tensors["train.replay.count"][0]) == 3 * STEPS  # joint transitions
    assert tensors["train.replay.obs"].shape == (2000, 3, 18)
    assert "net.agent.q.0.weight" in tensors and "train.target.agent.q.0.weight" in tensors
    assert ("train.replay.state" in tensors) == (method == "qmix")
    assert ("net.mixer.hyper_w1.weight" in tensors) == (method == "qmix")
    if method == "qmix":
        assert tensors["train.replay.next_state"].shape == (2000, 11, 12, 12)
    other = _train(method, tmp_path / "c", iterations=1)
    assert other.iterations == 1
    assert _files(tmp_path / "c")["model-0000001.safetensors"] != a["model-0000003.safetensors"]


def test_qmix_and_vdn_learn_differently(tmp_path):
    _train("qmix", tmp_path / "q", iterations=2)
    _train("vdn", tmp_path / "v", iterations=2)
    q_log = (tmp_path / "q" / "train_log.csv").read_text().splitlines()
    v_log = (tmp_path / "v" / "train_log.csv").read_text().splitlines()
    assert q_log[1] == v_log[1]  # the same first iteration: no update yet, the same agent
    assert q_log[2] != v_log[2]


def test_a_failed_drone_is_masked_out_of_the_mix(tmp_path):
    # drone 1 fails at step 10 (the vector step t = 9, after its move): that transition still
    # counts it, the later ones mask it out, in every world
    cfg = SMOKE.replace(failure_schedule=[[10, 1]])
    tc = qmix.Config(total_steps=BATCH, buffer_size=STEPS)
    qmix.train("qmix", 0, cfg, tc, tmp_path / "run")
    tensors = ckpt.read_tensors(tmp_path / "run", ckpt.read_manifest(tmp_path / "run"))
    flying = tensors["train.replay.flying"].view(SMOKE.max_steps, 16, 3)
    next_flying = tensors["train.replay.next_flying"].view(SMOKE.max_steps, 16, 3)
    assert (flying[:10] == 1).all() and (flying[10:, :, 1] == 0).all()
    assert (flying[:, :, [0, 2]] == 1).all()
    assert torch.equal(next_flying[:-1], flying[1:]) and (next_flying[-1] == 0).all()
    done = tensors["train.replay.done"].view(SMOKE.max_steps, 16)
    assert (done[-1] == 1).all() and (done[:-1] == 0).all()
    # the mix of masked values does not depend on the failed drone's value
    mixer, states = _mixer(), torch.rand(5, 11, 12, 12)
    q, mask = torch.randn(5, 3), torch.tensor([1.0, 0.0, 1.0])
    other = q.clone()
    other[:, 1] += 100.0
    assert torch.equal(mixer(q * mask, states), mixer(other * mask, states))


@pytest.mark.parametrize("method", ["qmix", "vdn"])
def test_interrupted_run_resumes_to_the_same_bits(tmp_path, method):
    _train(method, tmp_path / "ref", iterations=4)

    def stop_after_three(done, total, row):
        if row[0] == 3:
            raise Stop

    with pytest.raises(Stop):
        _train(method, tmp_path / "cut", iterations=4, on_iteration=stop_after_three)
    manifest = json.loads((tmp_path / "cut" / "manifest.json").read_text())
    assert manifest["iterations_done"] == 2  # iteration 3 was logged, not yet checkpointed
    res = _train(method, tmp_path / "cut", iterations=4, resume=True)
    assert res.resumed_from == 2
    assert _files(tmp_path / "cut") == _files(tmp_path / "ref")


def test_polyak_target_updates_resume_too(tmp_path):
    tc = qmix.Config(total_steps=3 * BATCH, checkpoint_every=2, tau=0.1, **SMALL)
    qmix.train("qmix", 0, SMOKE, tc, tmp_path / "ref")

    def stop_at_three(done, total, row):
        if row[0] == 3:
            raise Stop

    with pytest.raises(Stop):
        qmix.train("qmix", 0, SMOKE, tc, tmp_path / "cut", on_iteration=stop_at_three)
    assert qmix.train("qmix", 0, SMOKE, tc, tmp_path / "cut", resume=True).resumed_from == 2
    assert _files(tmp_path / "cut") == _files(tmp_path / "ref")
    tensors = ckpt.read_tensors(tmp_path / "ref", ckpt.read_manifest(tmp_path / "ref"))
    for name in ("agent.q.0.weight", "mixer.hyper_w1.weight"):
        assert not torch.equal(tensors[f"net.{name}"], tensors[f"train.target.{name}"])


def test_safetensors_round_trip_is_bit_exact(tmp_path):
    _train("qmix", tmp_path / "run", iterations=2)
    manifest = ckpt.read_manifest(tmp_path / "run")
    tensors = ckpt.read_tensors(tmp_path / "run", manifest)
    net, target = qmix.build_network(manifest), qmix.build_network(manifest)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    buf = qmix.JointReplayBuffer(2000, 3, 18, (11, 12, 12))
    state = {f"target.{k}": v for k, v in target.state_dict().items()}
    state.update({f"replay.{k}": torch.from_numpy(v) for k, v in buf.arrays().items()})
    ckpt.restore(tensors, net, opt, "--resume", state)
    again = ckpt._tensors(net, opt)
    again.update({f"train.{k}": v for k, v in state.items()})
    assert set(again) == set(tensors)
    for k, v in tensors.items():
        assert again[k].dtype == v.dtype and torch.equal(again[k], v), k
    assert buf.count[0] == buf.size == 2 * STEPS  # the numpy arrays were filled
    # written by save_file from the tensors' memory: the very bytes of safetensors' save(),
    # with the usual file mode (not its temp file's 0600), and no temp file left
    saved = save(tensors, metadata={"format": ckpt.FORMAT})
    model_file = tmp_path / "run" / manifest["model_file"]
    assert model_file.read_bytes() == saved
    assert model_file.stat().st_mode & 0o777 == 0o666 & ~_umask()
    assert not [p.name for p in (tmp_path / "run").iterdir() if p.name.startswith(".tmp")]
    model = load_model(tmp_path / "run")  # to act: the training state is not read
    assert isinstance(model.network, qmix.QMixNetwork)
    assert isinstance(model.network.mixer, qmix.QMixer)
    for k, v in model.network.state_dict().items():
        assert torch.equal(v, tensors[f"net.{k}"])
    # the policy is the agent's greedy one
    obs, ids = torch.rand(6, 18) * model.network.agent.obs_high, torch.arange(3).repeat(2)
    probs = model.network.action_probs(obs, ids)
    assert torch.equal(probs.sum(-1), torch.ones(6)) and set(probs.flatten().tolist()) <= {0, 1}


def test_a_full_disk_while_saving_is_an_os_error_naming_the_model_file(tmp_path, monkeypatch):
    """safetensors reports its I/O errors as a SafetensorError; the command line reports an
    OSError in one line (exit 2), so the checkpoint raises that OSError, naming the file."""
    import safetensors.torch

    def full(*_args, **_kwargs):
        raise SafetensorError(
            "Error while serializing: I/O error: No space left on device (os error 28)"
        )

    monkeypatch.setattr(safetensors.torch, "save_file", full)
    with pytest.raises(OSError) as info:
        _train("qmix", tmp_path / "run", iterations=1)
    assert info.value.errno == 28 and info.value.strerror == os.strerror(28)
    assert info.value.filename == str(tmp_path / "run" / "model-0000000.safetensors")
    assert not [p for p in (tmp_path / "run").iterdir() if p.name.endswith(".tmp")]


def test_tampered_pickled_or_mismatched_models_are_refused(tmp_path, capsys):
    run = tmp_path / "run"
    _train("qmix", run, iterations=1)
    out = tmp_path / "eval"
    model_file = run / "model-0000001.safetensors"
    good = model_file.read_bytes()

    def refused(model: Path, method: str = "qmix") -> str:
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
    assert load_model(run).method == "qmix"

    # an edited manifest, its own hash not recomputed
    edited = json.loads((run / "manifest.json").read_text())
    (run / "manifest.json").write_text(json.dumps({**edited, "seed": 5}))
    assert "manifest_sha256" in refused(run)
    (run / "manifest.json").write_text(json.dumps(edited))

    # a VDN model given to qmix, then passed off as QMIX's: its tensors lack the mixer's
    other = tmp_path / "vdn"
    _train("vdn", other, iterations=1)
    assert "method differs" in refused(other)
    _rewrite_manifest(other, method="qmix", learner="stigmarl.deep.qmix")
    assert "tensors do not fit the network" in refused(other)
    # an IQL model passed off as QMIX's (IQL's train config fits QMIX's: the defaults fill
    # in the mixer's sizes), its tensors are the bare Q-network's
    iql_run = tmp_path / "iql"
    iql.train("iql", 0, SMOKE, iql.Config(total_steps=BATCH), iql_run)
    _rewrite_manifest(iql_run, method="qmix", learner="stigmarl.deep.qmix")
    assert "tensors do not fit the network" in refused(iql_run)
    # a QMIX model passed off as VDN's
    _rewrite_manifest(run, method="vdn", learner="stigmarl.deep.vdn")
    assert "train_config does not fit" in refused(run, "vdn")
    # resuming a VDN run as QMIX
    assert main(["train", "--method", "qmix", "--out", str(tmp_path / "vdn"), "--resume"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "name,value,command,needle",
    [
        ("train.replay.action", 99, "resume", "train.replay.action holds 99, outside 0..4"),
        ("adam.0.step", -5.0, "resume", "adam.0.step is -5.0, not a count of steps"),
        ("adam.0.step", 2.5, "resume", "adam.0.step is 2.5, not a count of steps"),
        ("adam.1.exp_avg_sq", -1.0, "resume", "adam.1.exp_avg_sq holds a negative value"),
        ("net.agent.q.0.weight", float("nan"), "evaluate", "net.agent.q.0.weight holds a NaN"),
        ("train.replay.reward", float("inf"), "resume", "train.replay.reward holds a NaN or an"),
    ],
)
def test_re_signed_checkpoints_with_values_no_run_writes_are_refused(
    tmp_path, capsys, name, value, command, needle
):
    # the manifest's hashes only show the file is the one it names: a tamperer recomputes
    # them, and torch then failed inside (an index out of range, a complex Adam step)
    run = tmp_path / "run"

    def stop_after_three(done, total, row):
        if row[0] == 3:
            raise Stop

    with pytest.raises(Stop):  # an unfinished run: 2 of 4 iterations checkpointed
        _train("qmix", run, iterations=4, on_iteration=stop_after_three)
    manifest = json.loads((run / "manifest.json").read_text())
    model_file = run / manifest["model_file"]
    tensors = ckpt.read_tensors(run, manifest)
    assert name in tensors, sorted(tensors)
    tensors[name].view(-1)[0] = value
    data = save(tensors)
    model_file.write_bytes(data)
    sha = ckpt.hashlib.sha256(data).hexdigest()
    _rewrite_manifest(run, file_sha256={**manifest["file_sha256"], "model": sha})
    before = _files(run)
    if command == "resume":
        args = f"train --method qmix --preset smoke --steps {4 * BATCH} --out {run} --resume"
        args += " --set buffer_size=2000 --set learning_starts=" + str(BATCH + 1)
    else:
        args = f"evaluate --method qmix --preset smoke --model {run} --out {tmp_path / 'e'}"
    assert main(args.split()) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert _files(run) == before


@pytest.mark.parametrize("method", ["qmix", "vdn"])
def test_evaluation_is_greedy_paired_and_writes_episodes_csv(tmp_path, method):
    _train(method, tmp_path / "run", iterations=2)
    assert_evaluation_is_paired(method, load_model(tmp_path / "run"))
    assert_evaluate_command_writes_episodes(method, tmp_path / "run", tmp_path / "eval")


def test_replay_re_simulates_the_evaluation_run(tmp_path):
    _train("qmix", tmp_path / "run", iterations=1)
    assert_replay_matches_evaluation("qmix", load_model(tmp_path / "run"))


def test_train_fits_qmix_buffer_to_the_paper_world(tmp_path, capsys):
    from stigmarl.cli import _fit_memory_defaults

    paper = preset("paper")
    tc = _fit_memory_defaults(qmix, "qmix", paper, qmix.Config(), set())
    assert tc == qmix.Config(buffer_size=898)  # the largest under iql.REPLAY_LIMIT
    assert "training with buffer_size = 898" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"use buffer_size <= 898"):
        qmix.check_fits("qmix", paper, qmix.Config(buffer_size=899))
    assert _fit_memory_defaults(vdn, "vdn", paper, vdn.Config(), set()) == vdn.Config()
    huge = paper.replace(height=1300, width=1300)  # one transition's two states: 149 MB
    with pytest.raises(ConfigError, match=r"^height, width: one joint transition takes 149 MB"):
        qmix.check_fits("qmix", huge, qmix.Config(buffer_size=1))
    assert _fit_memory_defaults(qmix, "qmix", huge, qmix.Config(), set()) == qmix.Config()


def test_bad_settings_are_refused_with_one_line(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"buffer_size: .* use buffer_size <= 9"):
        qmix.train("qmix", 0, SMOKE, qmix.Config(buffer_size=10**5), tmp_path / "big")
    assert not (tmp_path / "big").exists()
    # VDN stores no states: the same buffer fits
    assert vdn.Config(buffer_size=10**5).buffer_size == 10**5
    for method, bad in [
        ("qmix", "end_e=2"),
        ("qmix", "tau=0"),
        ("qmix", "mixing_embed_dim=0"),
        ("qmix", "hypernet_embed=5000"),
        ("vdn", "buffer_size=x"),
        ("vdn", "mixing_embed_dim=8"),  # QMIX's alone
    ]:
        run = ["train", "--method", method, "--out", str(tmp_path / "cli")]
        assert main([*run, "--set", bad]) == 2, bad
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and bad.split("=")[0] in err[0], err
    with pytest.raises(ConfigError, match="not trained by stigmarl.deep.qmix"):
        qmix.train("vdn", 0, SMOKE, qmix.Config(total_steps=BATCH), tmp_path / "x")
    with pytest.raises(ConfigError, match="takes its own Config"):
        vdn.train("vdn", 0, SMOKE, qmix.Config(total_steps=BATCH), tmp_path / "y")
    _train("vdn", tmp_path / "run", iterations=1)
    tc = vdn.Config(total_steps=BATCH, checkpoint_every=1, **SMALL)
    with pytest.raises(ModelError, match="seed differs"):
        vdn.train("vdn", 3, SMOKE, tc, tmp_path / "run", resume=True)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["qmix", "vdn"])
def test_beats_the_random_walk_on_smoke(tmp_path, method):
    # the short budget: 100 iterations of 16 smoke episodes (288,000 agent-steps; VDN ~20 s,
    # QMIX ~70 s); the greedy policy of the initial weights is a baseline to beat too
    args = ["--preset", "smoke", "--seed", "0"]
    run = tmp_path / "run"
    assert main(["train", "--method", method, *args, "--steps", "288000", "--out", str(run)]) == 0
    log = (run / "train_log.csv").read_text().splitlines()
    assert len(log) == 101 and log[0].split(",") == list(qmix.LOG_COLUMNS)
    ours = evaluate(method, SMOKE, model=load_model(run), maps=30)
    walk = evaluate("random", SMOKE, maps=30)
    first_run = tmp_path / "first"
    module = LEARNERS[method]
    module.train(method, 0, SMOKE, module.Config(total_steps=1), first_run)  # no update yet
    first = evaluate(method, SMOKE, model=load_model(first_run), maps=30)

    def mean(res):
        return sum(r["team_return"] for r in res.records) / len(res.records)

    print(
        f"{method} team return {mean(ours):.2f}, initial weights {mean(first):.2f}, "
        f"random walk {mean(walk):.2f}",
        file=sys.stderr,
    )
    assert mean(ours) > mean(walk) and mean(ours) > mean(first) + 5


@pytest.mark.slow
def test_sigkill_then_resume_is_byte_identical(tmp_path):
    args = ["train", "--method", "qmix", "--preset", "smoke", "--seed", "2"]
    args += ["--steps", str(30 * BATCH), "--checkpoint-every", "1"]
    args += ["--set", "buffer_size=3000", "--set", f"learning_starts={BATCH}"]
    ref = tmp_path / "ref"
    assert main([*args, "--out", str(ref)]) == 0
    victim = tmp_path / "killed"
    progress = checkpointed(victim / "manifest.json", "iterations_done")
    done = kill_mid_run([EXE, *args, "--out", str(victim)], progress, 6)
    assert 6 <= done < 30, done  # killed mid-run (the buffer wrapped), a checkpoint left
    assert main([*args, "--out", str(victim), "--resume"]) == 0
    assert _files(victim) == _files(ref)
