"""A training run's record (stigmarl.deep.record): checkpoint cadence, the log, progress,
the summary, and a resume refused after its tensors are read that leaves the folder as it was.
No training here: the rows are made up, the network is IPPO's, untrained."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from stigmarl.checkpoints import ModelError  # noqa: E402
from stigmarl.config import ConfigError, preset  # noqa: E402
from stigmarl.deep import checkpoints as ckpt  # noqa: E402
from stigmarl.deep import cpu_kernels, ippo, machine_changes  # noqa: E402
from stigmarl.deep.ppo import LOG_COLUMNS, manifest_fields  # noqa: E402
from stigmarl.deep.record import TrainingRun, log_line  # noqa: E402
from stigmarl.io import LOCK_NAME  # noqa: E402
from stigmarl.methods import get_method  # noqa: E402

SMOKE = preset("smoke")
BATCH = SMOKE.max_steps * 1 * SMOKE.n_drones  # agent-steps of an iteration with one world


def _run(out: Path, iterations: int, every: int, calls: list | None = None) -> TrainingRun:
    tc = ippo.Config(num_envs=1, total_steps=iterations * BATCH - 1, checkpoint_every=every)
    fields = manifest_fields(get_method("ippo"), 0, SMOKE, 18, tc)
    on_iteration = None if calls is None else (lambda *a: calls.append(a))
    return TrainingRun(out, fields, LOG_COLUMNS, SMOKE, tc, on_iteration)


def _net_and_optimizer(run: TrainingRun):
    """IPPO's network and an Adam that has made one step (so that it has a state to save)."""
    net = ippo.build_network(run.fields)
    opt = torch.optim.Adam(net.parameters())
    sum(p.sum() for p in net.parameters()).backward()
    opt.step()
    return net, opt


def _checkpointed(out: Path) -> None:
    """A run of 4 iterations stopped after checkpoint 1 (with Adam's state)."""
    with _run(out, 4, 1) as run:
        net, opt = _net_and_optimizer(run)
        run.begin(False, False, net, opt)
        run.end_iteration(_row(1))


def _row(done: int) -> tuple:
    """A made-up log row of iteration ``done`` (team return ``10 * done``)."""
    return (done, done * BATCH, 0.5, 10.0 * done, 0.1, 0.2, 0.3, 0.4, 0.5)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize(
    ("iterations", "every", "saved"),
    [
        (5, 2, [0, 2, 4, 5]),  # every 2 and after the last
        (4, 2, [0, 2, 4]),  # the last is one of them
        (3, 10, [0, 3]),  # fewer iterations than the cadence: checkpoint 0 and the last
        (3, 1, [0, 1, 2, 3]),
    ],
)
def test_checkpoints_are_due_every_k_iterations_and_after_the_last(
    tmp_path, monkeypatch, iterations, every, saved
):
    written = []
    real = ckpt.save_checkpoint
    monkeypatch.setattr(
        ckpt,
        "save_checkpoint",
        lambda out, f, *a: written.append(f["iterations_done"]) or real(out, f, *a),
    )
    run = _run(tmp_path / "run", iterations, every)
    assert (run.batch, run.iterations) == (BATCH, iterations)  # total_steps rounded up
    with run:
        net, opt = _net_and_optimizer(run)
        assert run.begin(False, False, net, opt) == 0
        for it in range(iterations):
            run.end_iteration(_row(it + 1))
    assert written == saved
    manifest = ckpt.read_manifest(tmp_path / "run")
    assert (manifest["iterations_done"], manifest["agent_steps_done"]) == (
        iterations,
        iterations * BATCH,
    )


def test_the_log_progress_and_summary_are_the_rows(tmp_path):
    calls = []
    run = _run(tmp_path / "run", 3, 2, calls)
    with run:
        net, opt = _net_and_optimizer(run)
        run.begin(False, False, net, opt)
        for it in range(3):
            run.end_iteration(_row(it + 1))
    lines = [",".join(LOG_COLUMNS) + "\n"] + [log_line(_row(k)) for k in (1, 2, 3)]
    assert (tmp_path / "run" / "train_log.csv").read_text() == "".join(lines)
    assert calls == [(k * BATCH, 3 * BATCH, _row(k)) for k in (1, 2, 3)]
    result = run.result()
    assert (result.iterations, result.agent_steps, result.resumed_from) == (3, 3 * BATCH, 0)
    assert result.final == {"team_return": 30.0} and result.wall_seconds >= 0.0


def test_a_resume_starts_at_the_checkpoint_with_its_log(tmp_path):
    out = tmp_path / "run"
    with _run(out, 5, 2) as run:
        net, opt = _net_and_optimizer(run)
        run.begin(False, False, net, opt)
        for it in range(3):  # stopped after iteration 3: the checkpoint is iteration 2's
            run.end_iteration(_row(it + 1))
    seen = []
    with _run(out, 5, 2) as run:
        net, opt = _net_and_optimizer(run)
        assert run.begin(True, False, net, opt, check=seen.append) == 2
        assert seen == [2]
        assert run.log == ",".join(LOG_COLUMNS) + "\n" + log_line(_row(1)) + log_line(_row(2))
        for it in range(2, 5):
            run.end_iteration(_row(it + 1))
    assert run.result().resumed_from == 2
    assert ckpt.read_manifest(out)["iterations_done"] == 5


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        ({"iterations_done": 9, "agent_steps_done": 9 * BATCH}, "do not fit a run of 4"),
        ({"agent_steps_done": 5}, "do not fit a run of 4"),
        ({"n_features": 10**12}, "n_features differs"),
        ({"n_drones": 5}, "n_drones differs"),
        ({"features": "xyz"}, "features differs"),
    ],
)
def test_a_resume_refuses_a_checkpoint_that_does_not_fit_its_run(tmp_path, edit, needle):
    # a manifest edited and sealed again (its own sha256 recomputed, as an editor could)
    from stigmarl.checkpoints import manifest_sha256

    out = tmp_path / "run"
    _checkpointed(out)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest.update(edit)
    manifest["manifest_sha256"] = manifest_sha256(manifest)
    (out / "manifest.json").write_text(json.dumps(manifest))
    before = _files(out)
    with pytest.raises(ModelError, match=needle), _run(out, 4, 1) as run:
        run.begin(True, False, *_net_and_optimizer(run))
    assert _files(out) == before


def test_a_resume_refuses_a_later_checkpoint_without_its_adam_state(tmp_path):
    out = tmp_path / "run"
    with _run(out, 4, 1) as run:
        net = ippo.build_network(run.fields)
        run.begin(False, False, net, torch.optim.Adam(net.parameters()))  # (never stepped)
        run.end_iteration(_row(1))
    with pytest.raises(ModelError, match="iteration 1 holds no Adam state"), _run(out, 4, 1) as run:
        run.begin(True, False, *_net_and_optimizer(run))


def test_a_resume_its_check_refuses_leaves_the_folder_as_it_was(tmp_path):
    out = tmp_path / "run"
    _checkpointed(out)
    before = _files(out)

    def refuse(done: int) -> None:
        raise ModelError(f"--resume: refused at {done}")

    with pytest.raises(ModelError, match="refused at 1"), _run(out, 4, 1) as run:
        net, opt = _net_and_optimizer(run)
        run.begin(True, False, net, opt, check=refuse)
    assert _files(out) == before  # (the TensorBoard events too, when it is installed)


def test_weights_that_are_no_longer_finite_are_never_saved(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match=r"^training: .* after iteration 2 .* iteration 1$"):
        with _run(out, 3, 1) as run:
            net, opt = _net_and_optimizer(run)
            run.begin(False, False, net, opt)
            run.end_iteration(_row(1))
            before = _files(out)
            with torch.no_grad():
                next(net.parameters())[0] = float("nan")  # (diverged updates)
            run.end_iteration(_row(2))
    del before[LOCK_NAME]  # (held while the run was on)
    assert _files(out) == before  # iteration 1's checkpoint, log, manifest and curve alone


@pytest.mark.parametrize(
    ("features", "env", "kernels"),
    [
        ({"avx512f": True, "avx2": True}, {}, "avx512"),
        ({"avx512f": False, "avx2": True}, {}, "avx2"),
        ({}, {}, "cortex-a72"),  # no x86 vector features: the CPU's name
        (RuntimeError, {}, "cortex-a72"),  # features LLVM cannot read
        ({"avx512f": True}, {"ONEDNN_MAX_CPU_ISA": "AVX2"}, "avx512, ONEDNN_MAX_CPU_ISA=AVX2"),
        ({"avx2": True}, {"DNNL_MAX_CPU_ISA": "SSE41"}, "avx2, DNNL_MAX_CPU_ISA=SSE41"),
    ],
)
def test_cpu_kernels_name_the_vector_instructions_and_onednns_cap(
    monkeypatch, features, env, kernels
):
    from llvmlite import binding

    def read_features() -> dict:
        if features is RuntimeError:
            raise RuntimeError("failed to get host cpu features")
        return features

    monkeypatch.setattr(binding, "get_host_cpu_features", read_features)
    monkeypatch.setattr(binding, "get_host_cpu_name", lambda: "cortex-a72")
    for var in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"):
        monkeypatch.delenv(var, raising=False)
    for var, value in env.items():
        monkeypatch.setenv(var, value)
    assert cpu_kernels() == kernels


@pytest.mark.parametrize(
    ("recorded", "changes"),
    [
        ({}, []),  # a manifest from before the machine was recorded
        ({"cpu_kernels": "HERE"}, []),
        ({"cpu_kernels": "avx9"}, [("cpu_kernels", "avx9", "HERE")]),
        ({"cpu_kernels": "avx9 then HERE"}, []),  # moved here before
        ({"cpu_kernels": "HERE then avx9"}, [("cpu_kernels", "HERE then avx9", "HERE")]),
        ({"torch_version": "1.0"}, [("torch_version", "1.0", torch.__version__)]),
        ({"torch_threads": 2}, [("torch_threads", 2, 1)]),
    ],
)
def test_machine_changes_are_the_recorded_machine_fields_that_differ_here(
    monkeypatch, recorded, changes
):
    monkeypatch.setattr("stigmarl.deep.cpu_kernels", lambda: "HERE")
    assert machine_changes(recorded) == changes


def test_a_resume_on_another_machine_records_both_in_its_checkpoints(tmp_path, monkeypatch):
    out = tmp_path / "run"
    _checkpointed(out)
    here = ckpt.read_manifest(out)["cpu_kernels"]
    assert here == cpu_kernels()
    monkeypatch.setattr("stigmarl.deep.cpu_kernels", lambda: "avx9")
    for done, recorded in [(2, f"{here} then avx9"), (3, f"{here} then avx9")]:
        with _run(out, 4, 1) as run:  # resumed twice on the other machine: named once
            net, opt = _net_and_optimizer(run)
            run.begin(True, False, net, opt)
            run.end_iteration(_row(done))
        manifest = ckpt.read_manifest(out)
        assert (manifest["iterations_done"], manifest["cpu_kernels"]) == (done, recorded)


def _seal(out: Path, manifest: dict) -> None:
    """Write ``manifest`` with its own sha256 recomputed, as an editor could."""
    from stigmarl.checkpoints import manifest_sha256

    manifest["manifest_sha256"] = manifest_sha256(manifest)
    (out / "manifest.json").write_text(json.dumps(manifest))


DROP = object()  # (the key removed from the manifest)


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("log_sha256", DROP, "lacks log_sha256"),
        ("train_config", DROP, "lacks train_config"),
        ("seed", True, "seed must be an integer, got True"),
        ("n_drones", 3.0, "n_drones must be an integer, got 3.0"),
        ("file_sha256", "abc", "file_sha256 must be an object, got 'abc'"),
        ("seed", -1, "seed must be an integer in 0..9223372036854775807"),
        ("seed", 2**63, "seed must be an integer in 0..9223372036854775807"),
        ("model_file", "../run/model-0000001.safetensors", "is not a model"),
        ("model_file", "model-0000001.pt", "is not a model"),
        ("file_sha256", {}, "file_sha256 lacks 'model'"),
        ("file_sha256", {"model": 5}, "file_sha256 lacks 'model'"),
        ("iterations_done", -1, "iterations_done must be non-negative"),
        ("agent_steps_done", -1, "agent_steps_done must be non-negative"),
    ],
)
def test_a_manifest_sealed_again_with_a_bad_value_is_refused_naming_it(
    tmp_path, key, value, needle
):
    out = tmp_path / "run"
    _checkpointed(out)
    manifest = json.loads((out / "manifest.json").read_text())
    if value is DROP:
        del manifest[key]
    else:
        manifest[key] = value
    _seal(out, manifest)
    with pytest.raises(ModelError, match=re.escape(needle)):
        ckpt.load_model(out)
    with pytest.raises(ModelError, match=re.escape(needle)), _run(out, 4, 1) as run:
        run.begin(True, False, *_net_and_optimizer(run))


def test_checkpoint_0_reads_back_with_no_iterations_done(tmp_path):
    out = tmp_path / "run"
    with _run(out, 4, 1) as run:
        net, opt = _net_and_optimizer(run)
        run.begin(False, False, net, opt)
    manifest = ckpt.read_manifest(out)
    assert (manifest["iterations_done"], manifest["agent_steps_done"]) == (0, 0)
    assert ckpt.load_model(out).manifest == manifest


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        # a weight of another dtype, the same shape: torch would have cast it silently
        (
            lambda ts: ts.update({"net.actor.0.weight": ts["net.actor.0.weight"].double()}),
            "is torch.float64",
        ),
        # Adam's step, a 0-d tensor, as a 1-d one
        (lambda ts: ts.update({"adam.0.step": ts["adam.0.step"].reshape(1)}), "needs a 0-d float"),
        # the Adam state of a parameter the network does not have
        (lambda ts: ts.update({"adam.99.step": ts["adam.0.step"]}), "unexpected ['adam.99.step']"),
    ],
    ids=["dtype", "step-shape", "extra-adam"],
)
def test_restore_for_training_refuses_tensors_that_differ_in_dtype_shape_or_name(
    tmp_path, edit, needle
):
    out = tmp_path / "run"
    _checkpointed(out)
    tensors = ckpt.read_tensors(out, ckpt.read_manifest(out))
    edit(tensors)
    net = ippo.build_network(json.loads((out / "manifest.json").read_text()))
    with pytest.raises(ModelError, match=re.escape(needle)):
        ckpt.restore(tensors, net, torch.optim.Adam(net.parameters()), "--resume")


def test_a_resume_deletes_a_model_left_by_a_kill_after_the_manifest(tmp_path):
    out = tmp_path / "run"
    _checkpointed(out)
    (out / "model-0000000.safetensors").write_bytes(b"an older checkpoint's model")
    (out / ".train_log.csv.abc.tmp").write_text("a cut write")
    with _run(out, 4, 1) as run:
        assert run.begin(True, False, *_net_and_optimizer(run)) == 1
    assert sorted(p.name for p in out.glob("*model-*")) == ["model-0000001.safetensors"]
    assert not list(out.glob(".*.tmp"))


def test_force_deletes_stale_temp_files_too(tmp_path):
    out = tmp_path / "run"
    _checkpointed(out)
    (out / ".manifest.json.abc.tmp").write_text("a cut write")
    with _run(out, 4, 1) as run:
        assert run.begin(False, True, *_net_and_optimizer(run)) == 0
    assert not list(out.glob(".*.tmp"))


def test_a_resume_without_a_manifest_but_a_model_file_is_refused(tmp_path):
    out = tmp_path / "run"
    _checkpointed(out)
    (out / "manifest.json").unlink()
    shutil.rmtree(out / "tensorboard", ignore_errors=True)  # (training's own files only)
    with pytest.raises(ModelError, match="has no checkpoint"), _run(out, 4, 1) as run:
        run.begin(True, False, *_net_and_optimizer(run))
    assert (out / "model-0000001.safetensors").is_file()


def test_a_resume_reads_the_log_up_to_the_checkpoint_when_a_kill_left_a_later_row(tmp_path):
    out = tmp_path / "run"
    _checkpointed(out)
    with (out / "train_log.csv").open("a") as log:  # (killed between the log and manifest)
        log.write(log_line(_row(2)))
    with _run(out, 4, 1) as run:
        assert run.begin(True, False, *_net_and_optimizer(run)) == 1
        assert run.log == ",".join(LOG_COLUMNS) + "\n" + log_line(_row(1))
