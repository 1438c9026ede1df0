"""A run's deep training job in a process of its own: the same model files as training in
the worker, the child's error handed back, a row the caller registered known to the child,
and the worker's memory left as it was."""

from __future__ import annotations

import dataclasses
import json
from contextlib import contextmanager
from pathlib import Path

import pytest

pytest.importorskip("torch")

from stigmarl import methods  # noqa: E402
from stigmarl.config import preset  # noqa: E402
from stigmarl.deep import ippo  # noqa: E402
from stigmarl.experiments.deep_job import (  # noqa: E402
    JobFailed,
    in_child,
    start_seconds,
    train_in_child,
)
from stigmarl.methods import get_method, method_names, register_method  # noqa: E402

SMOKE = preset("smoke")
BATCH = SMOKE.max_steps * 16 * SMOKE.n_drones  # agent-steps of one IPPO iteration


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@contextmanager
def _registered(row):
    """``row`` in the method registry inside the block only."""
    register_method(row)
    try:
        yield row
    finally:
        methods._REGISTRY.pop(row.name)


def _train_dict(steps: int = BATCH) -> dict:
    return dataclasses.asdict(ippo.Config(total_steps=steps, checkpoint_every=1))


def test_only_deep_rows_a_fresh_interpreter_can_import_train_in_a_child():
    assert in_child(get_method("ippo")) and in_child(get_method("mappo_patch"))
    assert not in_child(get_method("hybrid")) and not in_child(get_method("random"))
    mine = dataclasses.replace(get_method("ippo"), name="mine", learner="__main__")
    assert not in_child(mine)


def test_a_child_writes_the_model_files_of_training_in_this_process(tmp_path, monkeypatch):
    here, there = tmp_path / "here", tmp_path / "there"
    ippo.train("ippo", 3, SMOKE, ippo.Config(**_train_dict()), here, force=True)

    def not_here(*args, **kwargs):
        raise AssertionError("trained in this process")

    monkeypatch.setattr(ippo, "train", not_here)  # (the child has its own)
    train_in_child(get_method("ippo"), 3, SMOKE, _train_dict(), there, resume=False)
    assert _files(there) == _files(here)  # the weights, the manifest and the log, bit for bit


class Stop(Exception):
    pass


def test_a_child_resumes_from_the_checkpoint_it_finds(tmp_path):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    tc = ippo.Config(**_train_dict(2 * BATCH))
    ippo.train("ippo", 1, SMOKE, tc, whole, force=True)

    def stop(done, total, row):
        raise Stop  # (after the first iteration's checkpoint: a run cut short)

    with pytest.raises(Stop):
        ippo.train("ippo", 1, SMOKE, tc, cut, force=True, on_iteration=stop)
    train_in_child(get_method("ippo"), 1, SMOKE, _train_dict(2 * BATCH), cut, resume=True)
    assert _files(cut) == _files(whole)


def test_a_row_registered_here_is_known_to_the_child(tmp_path):
    row = dataclasses.replace(get_method("ippo"), name="ippo_no_gradient", features="no_gradient")
    with _registered(row):
        train_in_child(row, 0, SMOKE, _train_dict(), tmp_path / "m", resume=False)
    manifest = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert manifest["method"] == "ippo_no_gradient" and manifest["features"] == "no_gradient"
    assert "ippo_no_gradient" not in method_names()


def test_the_childs_error_and_traceback_come_back(tmp_path):
    bad = {**_train_dict(), "hidden": 0}
    with pytest.raises(JobFailed) as exc:
        train_in_child(get_method("ippo"), 0, SMOKE, bad, tmp_path / "m", resume=False)
    assert exc.value.error == "ConfigError: hidden: expected an integer in [1, 1e12], got 0"
    assert "Traceback" in exc.value.traceback and "deep_job.py" in exc.value.traceback


@pytest.mark.parametrize(
    "script,message",
    [
        ("exit 3", "exited with code 3"),
        ("kill -9 $$", r"was killed by SIGKILL \(out of memory\?\)"),
    ],
)
def test_a_child_that_dies_without_a_word_is_reported(tmp_path, monkeypatch, script, message):
    import sys

    fake = tmp_path / "python"
    fake.write_text(f"#!/bin/sh\n{script}\n")
    fake.chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(fake))
    with pytest.raises(JobFailed, match=f"^the deep training process {message}$"):
        train_in_child(get_method("ippo"), 0, SMOKE, _train_dict(), tmp_path / "m", False)


def test_a_learner_on_the_callers_sys_path_imports_in_the_child(tmp_path, monkeypatch):
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "my_learner.py").write_text(  # IPPO under another module's name
        "from stigmarl.deep.ippo import *  # noqa: F403\n"
        "from stigmarl.deep.ippo import Config, build_network, check_fits  # noqa: F401\n"
        "from stigmarl.deep.ppo import train_learner\n\n\n"
        "def train(method, seed, config, train_config, out, **kw):\n"
        "    return train_learner(__name__, method, seed, config, train_config, out, **kw)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path / "lib"))  # (not on PYTHONPATH: the child's)
    row = dataclasses.replace(get_method("ippo"), name="ippo_mine", learner="my_learner")
    with _registered(row):
        train_in_child(row, 0, SMOKE, _train_dict(), tmp_path / "m", resume=False)
    assert json.loads((tmp_path / "m" / "manifest.json").read_text())["method"] == "ippo_mine"


def test_the_start_of_a_child_is_timed():
    assert 0.0 < start_seconds(get_method("ippo")) < 120.0


def test_a_failed_child_makes_a_failed_job_record_with_its_error(tmp_path):
    from stigmarl.experiments import resolve_protocol
    from stigmarl.experiments.protocol import build_jobs
    from stigmarl.experiments.runner import execute

    job = next(
        j
        for j in build_jobs(*resolve_protocol("deep-quick"))
        if j.kind == "train" and j.method == "ippo"
    )
    spec = {**job.spec, "train": {**job.spec["train"], "hidden": 0}}
    record = execute(spec, job.key, str(tmp_path))
    assert record["status"] == "failed"
    assert record["error"] == "ConfigError: hidden: expected an integer in [1, 1e12], got 0"
    assert "deep_job.py" in record["traceback"] and "Traceback" in record["traceback"]
