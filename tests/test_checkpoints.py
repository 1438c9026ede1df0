"""Model folders: the manifest's own hash, its values, the model file's headers and arrays."""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from stigmarl import maploader
from stigmarl.checkpoints import (
    MAX_Q_BYTES,
    ModelError,
    fault_key_change,
    load_model,
    manifest_sha256,
)
from stigmarl.cli import main
from stigmarl.config import MEMORY_LIMIT, preset, resolve_config
from stigmarl.io import save_npz, sha256_file
from stigmarl.training import TrainConfig, train

SMOKE = preset("smoke")
MODEL = "model-0000005.npz"


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("m") / "model"
    train("hybrid", 0, SMOKE, TrainConfig(episodes=5), out)
    return out


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for p in src.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return dst


def _edit(folder: Path, edit: Callable[[dict[str, Any]], None], seal: bool = True) -> None:
    """Change the manifest of ``folder``; ``seal`` also updates its ``manifest_sha256`` (a
    folder consistent in itself, as a deliberate edit would leave it)."""
    path = folder / "manifest.json"
    manifest = json.loads(path.read_text())
    edit(manifest)
    if seal:
        manifest["manifest_sha256"] = manifest_sha256(manifest)
    path.write_text(json.dumps(manifest))


def _set(key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(manifest: dict[str, Any]) -> None:
        *parents, last = key.split(".")
        d = manifest
        for k in parents:
            d = d[k]
        d[last] = value

    return edit


def test_a_written_manifest_verifies(model_dir):
    manifest = json.loads((model_dir / "manifest.json").read_text())
    assert manifest["format_version"] == 2
    assert manifest["manifest_sha256"] == manifest_sha256(manifest)
    assert load_model(model_dir).manifest == manifest


@pytest.mark.parametrize(
    "key,value",
    [
        ("train_config.q_init", float("nan")),
        ("train_config.q_init", 3.0),
        ("n_states", 10**15),
        ("n_tables", 2**70),
        ("config.comm_radius", 3),
        ("config.map_file", "/somewhere/else.txt"),
        ("manifest_sha256", "0" * 64),
    ],
)
def test_an_edited_manifest_does_not_match_its_hash(model_dir, tmp_path, key, value):
    bad = _copy(model_dir, tmp_path / "bad")
    _edit(bad, _set(key, value), seal=False)
    with pytest.raises(ModelError, match=r"manifest.json does not match its manifest_sha256"):
        load_model(bad)
    before = _files(bad)  # resume checks the hash before it uses or deletes anything
    with pytest.raises(ModelError, match=r"manifest.json does not match its manifest_sha256"):
        train("hybrid", 0, SMOKE, TrainConfig(episodes=10), bad, resume=True)
    assert _files(bad) == before


def test_a_map_file_in_an_edited_manifest_is_never_read(tmp_path, monkeypatch):
    (tmp_path / "scene.txt").write_text("D..#V\n.~...\n..D..\n")
    (tmp_path / "other.txt").write_text("D...V\n.....\n..D..\n")
    cfg = resolve_config("smoke", overrides=[f"map_file={tmp_path / 'scene.txt'}"])
    out = tmp_path / "model"
    train("hybrid", 0, cfg, TrainConfig(episodes=3), out)
    reads: list[str] = []
    real = maploader.read_map_file
    monkeypatch.setattr(maploader, "read_map_file", lambda p: reads.append(p) or real(p))
    load_model(out).env_config()
    assert reads == [str(tmp_path / "scene.txt")]  # the spy sees a read when there is one
    reads.clear()
    _edit(out, _set("config.map_file", str(tmp_path / "other.txt")), seal=False)
    code = main(
        ["evaluate", "--method", "hybrid", "--model", str(out), "--out", str(tmp_path / "e")]
    )
    assert code == 2 and reads == []
    with pytest.raises(ModelError, match="does not match its manifest_sha256"):
        load_model(out)
    assert reads == []


GIB = 2**30


@pytest.mark.parametrize(
    "key,value,needle",
    [  # a consistent (re-sealed) manifest is still checked on its own
        ("train_config.q_init", float("nan"), "q_init: expected a finite number"),
        ("train_config.episodes", True, "episodes: expected an integer"),
        (
            "n_states",
            10**15,
            "3 tables x 1000000000000000 states x 5 actions of float64 would "
            "need 1.2e\\+08 GB, more than the 8 GB limit",
        ),
        ("n_tables", 2**70, "would need 1.31e\\+19 GB, more than the 8 GB limit"),
        ("n_tables", 2, "n_tables must be 1 or n_drones"),
        ("n_states", 0, "must be >= 1"),
        ("n_actions", 4, "n_actions must be 5"),
        ("rows_stored", 10**12, "rows_stored must be in"),
        ("episodes_done", 99, "episodes_done must be in"),
        ("seed", -1, "seed must be an integer in 0..9223372036854775807"),
        ("seed", 2**70, "seed must be an integer in 0..9223372036854775807"),
        ("model_file", "../model-0000005.npz", "is not a model file name"),
        ("file_sha256", [], "file_sha256 must be an object"),
        ("array_sha256", "x", "array_sha256 must be an object"),
        ("train_config", {}, "train_config lacks 'q_init'"),
        ("n_tables", "abc", "n_tables must be an integer"),
        ("seed", True, "seed must be an integer"),
        ("format_version", 1, "format version 1 is not supported"),
        ("format_version", 99, "format version 99 is not supported"),
    ],
)
def test_manifest_values_are_checked(model_dir, tmp_path, key, value, needle):
    bad = _copy(model_dir, tmp_path / "bad")
    _edit(bad, _set(key, value))
    with pytest.raises(ModelError, match=needle) as info:
        load_model(bad)
    assert "\n" not in str(info.value)
    assert MAX_Q_BYTES == MEMORY_LIMIT


K = None
"""In a shape below: the manifest's row count."""


def _npy(shape: tuple[int, ...], dtype: str, data: bytes = b"") -> bytes:
    """A ``.npy`` member whose header claims ``shape`` (followed by ``data`` only)."""
    buf = io.BytesIO()
    header = {"descr": dtype, "fortran_order": False, "shape": shape}
    np.lib.format.write_array_header_1_0(buf, header)
    return buf.getvalue() + data


@pytest.mark.parametrize(
    "members,needle",
    [
        (
            {
                "table": ((10**12,), "<i8"),
                "row": ((10**12,), "<i8"),
                "values": ((10**12, 5), "<f8"),
            },
            r"table is int64 of shape \(1000000000000,\), the manifest needs int64 of shape",
        ),
        (
            {"table": ((K,), "<i8"), "row": ((K,), "<i8"), "values": ((10**12, 5), "<f8")},
            r"values is float64 of shape \(1000000000000, 5\), the manifest needs float64",
        ),
        ({"table": ((0,), "<i8"), "row": ((0,), "<i8")}, "expected row.npy, table.npy, values.npy"),
        (
            {
                "table": ((0,), "<i8"),
                "row": ((0,), "<i8"),
                "values": ((0, 5), "<f8"),
                "x": ((9,), "<f8"),
            },
            "expected row.npy, table.npy, values.npy",
        ),
        ({"table": ((0,), "|O"), "row": ((0,), "<i8"), "values": ((0, 5), "<f8")}, "pickled"),
    ],
)
def test_npz_headers_are_checked_before_any_array_is_read(model_dir, tmp_path, members, needle):
    bad = _copy(model_dir, tmp_path / "bad")
    k = json.loads((bad / "manifest.json").read_text())["rows_stored"]
    with zipfile.ZipFile(bad / MODEL, "w") as zf:
        for name, (shape, dtype) in members.items():
            shape = tuple(k if n is K else n for n in shape)
            zf.writestr(f"{name}.npy", _npy(shape, dtype, b"\0" * 64))
    _edit(bad, _set("file_sha256.model", sha256_file(bad / MODEL)))
    with pytest.raises(ModelError, match=needle):
        load_model(bad)


def test_truncated_corrupted_and_pickled_models_are_refused(model_dir, tmp_path):
    bad = _copy(model_dir, tmp_path / "trunc")
    data = (bad / MODEL).read_bytes()
    (bad / MODEL).write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError, match="does not match its manifest"):
        load_model(bad)
    # a truncated file whose manifest was updated to match it: the reader itself refuses it
    _edit(bad, _set("file_sha256.model", sha256_file(bad / MODEL)))
    with pytest.raises(ModelError, match="truncated or corrupted|not a valid"):
        load_model(bad)
    pick = _copy(model_dir, tmp_path / "pickle")
    np.savez(
        pick / MODEL,
        table=np.array([0]),
        row=np.array([0]),
        values=np.array([{"evil": 1}], dtype=object),
    )
    _edit(pick, _set("file_sha256.model", sha256_file(pick / MODEL)))
    with pytest.raises(ModelError, match="pickled"):
        load_model(pick)
    badjson = _copy(model_dir, tmp_path / "json")
    (badjson / "manifest.json").write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        load_model(badjson)
    tampered = _copy(model_dir, tmp_path / "tampered")
    arrays = dict(np.load(tampered / MODEL, allow_pickle=False))
    arrays["values"] = arrays["values"] + 1.0
    save_npz(tampered / MODEL, arrays)
    _edit(tampered, _set("file_sha256.model", sha256_file(tampered / MODEL)))
    with pytest.raises(ModelError, match="does not match its sha256"):
        load_model(tampered)


def test_q_values_that_are_not_finite_are_refused_though_resealed(model_dir, tmp_path):
    from stigmarl.io import sha256_array

    for bad_value in (float("nan"), float("inf")):
        bad = _copy(model_dir, tmp_path / f"bad-{bad_value}")
        arrays = dict(np.load(bad / MODEL, allow_pickle=False))
        arrays["values"] = arrays["values"].copy()
        arrays["values"][0, 0] = bad_value
        save_npz(bad / MODEL, arrays)
        _edit(bad, _set("file_sha256.model", sha256_file(bad / MODEL)))
        _edit(bad, _set("array_sha256.values", sha256_array(arrays["values"])))
        with pytest.raises(ModelError, match="Q-values hold a NaN or an infinity"):
            load_model(bad)


def test_manifest_with_a_bad_config_is_one_line_exit_2(model_dir, tmp_path, capsys):
    bad = _copy(model_dir, tmp_path / "badcfg")
    _edit(bad, _set("config.warp_drive", 1))
    code = main(
        ["evaluate", "--method", "hybrid", "--model", str(bad), "--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err
    assert code == 2 and "config is not valid" in err and err.count("\n") == 1


def test_a_binary_training_log_is_refused_on_resume_in_one_line(tmp_path, capsys):
    out = tmp_path / "run"
    train("hybrid", 0, SMOKE, TrainConfig(episodes=2, checkpoint_every=2), out)
    (out / "train_log.csv").write_bytes(b"\xff\xfe\x00garbage\x9c\n" * 3)
    before = _files(out)
    words = ["train", "--method", "hybrid", "--preset", "smoke", "--out", str(out)]
    code = main([*words, "--resume", "--episodes", "4"])
    err = capsys.readouterr().err
    assert code == 2
    assert err == f"stigmarl: error: --resume: {out}/train_log.csv does not match the checkpoint\n"
    assert _files(out) == before


@pytest.mark.parametrize(
    ("saved", "now", "change"),
    [
        ({}, {}, None),  # both at the defaults (a saved config leaves them out)
        ({}, {"false_alarm_rate": 0.0}, None),
        ({"failure_rate": 0}, {"failure_rate": 0.0}, None),  # 0 is 0.0
        ({"failure_schedule": [[3, 0], [1, 1]]}, {"failure_schedule": ((1, 1), (3, 0))}, None),
        ({}, {"failure_rate": 0.5}, ("failure_rate", 0.0, 0.5)),
        ({"detection_model": "exponential"}, {}, ("detection_model", "exponential", "perfect")),
        (
            {"failure_schedule": [[3, 0]]},
            {"failure_schedule": ((4, 0),)},
            ("failure_schedule", [[3, 0]], [[4, 0]]),
        ),
    ],
)
def test_fault_key_change_names_the_first_fault_key_that_differs(saved, now, change):
    assert fault_key_change(saved, now) == change
