"""A run's deep training job in a process of its own: the same model files as training in
the worker, the child's error handed back, a row the caller registered known to the child,
and the worker's memory left as it was."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

pytest.importorskip("torch")

from stigmarl.config import preset  # noqa: E402
from stigmarl.deep import ippo  # noqa: E402
from stigmarl.experiments.deep_job import JobFailed, in_child, train_in_child  # noqa: E402
from stigmarl.methods import get_method, method_names, register_method  # noqa: E402

SMOKE = preset("smoke")
BATCH = SMOKE.max_steps * 16 * SMOKE.n_drones  # agent-steps of one IPPO iteration


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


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
    register_method(row)
    try:
        train_in_child(row, 0, SMOKE, _train_dict(), tmp_path / "m", resume=False)
    finally:
        from stigmarl import methods

        methods._REGISTRY.pop("ippo_no_gradient")
    manifest = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert manifest["method"] == "ippo_no_gradient" and manifest["features"] == "no_gradient"
    assert "ippo_no_gradient" not in method_names()


def test_the_childs_error_and_traceback_come_back(tmp_path):
    bad = {**_train_dict(), "hidden": 0}
    with pytest.raises(JobFailed) as exc:
        train_in_child(get_method("ippo"), 0, SMOKE, bad, tmp_path / "m", resume=False)
    assert exc.value.error == "ConfigError: hidden: expected an integer in [1, 1e12], got 0"
    assert "Traceback" in exc.value.traceback and "deep_job.py" in exc.value.traceback


def test_a_child_that_dies_is_reported_with_its_exit_code(tmp_path, monkeypatch):
    import sys

    monkeypatch.setattr(sys, "executable", "/bin/false")  # (exits 1 without a word)
    with pytest.raises(JobFailed, match="^the deep training process exited with code 1$"):
        train_in_child(get_method("ippo"), 0, SMOKE, _train_dict(), tmp_path / "m", False)
