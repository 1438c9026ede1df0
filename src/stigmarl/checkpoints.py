"""Model folders of :func:`stigmarl.training.train`: checkpoint writing, resume checks, and
loading and verifying a trained model (:func:`load_model`, :class:`QModel`, :class:`ModelError`).

The folder layout and the crash-safe write order are described in :mod:`stigmarl.training`.

A manifest is trusted only after it verifies: it carries ``manifest_sha256``, the sha256 of
the canonical JSON of every other field (:func:`manifest_sha256`), checked right after its
format and version and before any other field is used (a ``map_file`` in its config is only
read after that, by :meth:`QModel.env_config`). Its values are then checked on their own
(sizes bounded by :data:`MAX_Q_BYTES`, ``q_init`` finite, the train config valid), and the
``.npy`` headers of the model file are checked against them before any array is read.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from stigmarl import __version__
from stigmarl.config import FAULT_KEYS, MAX_SEED, MEMORY_LIMIT, ConfigError, EnvConfig
from stigmarl.io import (
    LOCK_NAME,
    atomic_write_text,
    is_empty_folder,
    load_npz,
    parse_json,
    remove_stale_temps,
    save_npz,
    sha256_array,
    sha256_file,
)
from stigmarl.sim.params import n_states

if TYPE_CHECKING:
    from stigmarl.training import TrainConfig

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "LOG_COLUMNS",
    "MAX_Q_BYTES",
    "N_ACTIONS",
    "ModelError",
    "QModel",
    "check_q_size",
    "load_model",
    "manifest_sha256",
    "read_manifest",
    "start_run",
    "verified_manifest",
]

FORMAT = "stigmarl-qtable"
FORMAT_VERSION = 2
"""2: the manifest carries ``manifest_sha256``. Version 1 folders (no such hash) are refused:
retrain them (their content cannot be told from a tampered one)."""
MAX_Q_BYTES = MEMORY_LIMIT
"""Largest Q-tables (``n_tables x n_states x 5`` float64) training allocates or a model may
declare: the memory limit of one run (:data:`stigmarl.config.MEMORY_LIMIT`, 8 GB; the paper's
tables, 3 x 276,480 x 5, take 33 MB)."""
LOG_COLUMNS = ("episode", "epsilon", "team_return", "coverage_pct", "victims_pct")
N_ACTIONS = 5


class ModelError(ValueError):
    """A model folder is missing, corrupted, or does not match the env it is used with."""


@dataclass
class QModel:
    """Q-tables of one learned method.

    Attributes:
        method: learned method name (also its feature set).
        q: ``(T, S, 5) float64`` tables; ``T`` = drones, or 1 when shared.
        touched: ``(T, S) bool`` rows training has updated.
        manifest: the manifest it was loaded from or saved with.
    """

    method: str
    q: np.ndarray
    touched: np.ndarray
    manifest: dict[str, Any]

    @property
    def features(self) -> str:
        """Feature set of the method."""
        return self.method

    def env_config(self) -> EnvConfig:
        """The env config the model was trained with (raises :class:`ModelError`)."""
        try:
            return EnvConfig.from_dict(self.manifest["config"])
        except (ConfigError, TypeError) as exc:
            raise ModelError(f"model: its manifest's config is not valid: {exc}") from None

    @property
    def run_seed(self) -> int:
        """Root seed of the training run (the run seed of the model's evaluation runs)."""
        return int(self.manifest["seed"])

    def check_for(self, method: str, config: EnvConfig) -> None:
        """Raise :class:`ModelError` unless the model was trained for ``method`` on ``config``."""
        if self.method != method:
            raise ModelError(f"model: the model was trained for {self.method!r}, not {method!r}")
        self.check_env(config, method)

    def check_env(self, config: EnvConfig, features: str | None = None) -> None:
        """Raise :class:`ModelError` naming what differs between the model and an env."""
        m = self.manifest
        want = features or self.method
        checks = [
            ("feature set", m["features"], want),
            ("action count", m["n_actions"], N_ACTIONS),
            ("drone count", m["n_drones"], config.n_drones),
            ("state count", m["n_states"], n_states(config, want)),
            ("config hash", m["config_hash"], config.config_hash()),
        ]
        for what, have, need in checks:
            if have != need:
                raise ModelError(
                    f"model: {what} differs: the model has {have!r}, the env needs {need!r}"
                    + (config_difference(m.get("config"), config) if what == "config hash" else "")
                )


def config_key_changes(saved: Any, config: EnvConfig) -> list[tuple[str, Any, Any]]:
    """``(key, saved value, value now)`` of each key behind a config hash that differs from a
    model's saved config (``saved``, its manifest's ``config``), sorted by key; empty when the
    saved config cannot be read back."""
    try:
        model = EnvConfig.from_dict(saved)
    except (ConfigError, TypeError, ValueError):
        return []
    was, now = model.to_dict(every_key=True), config.to_dict(every_key=True)
    return [(k, was.get(k), now.get(k)) for k in model.hash_differences(config)]


def config_difference(saved: Any, config: EnvConfig) -> str:
    """`` (max_steps: the model has 60, the env 80)``: the first of
    :func:`config_key_changes`, or ``""``."""
    changes = config_key_changes(saved, config)
    if not changes:
        return ""
    key, have, need = changes[0]
    n = len(changes) - 1
    more = f", and {n} more key{'s' if n > 1 else ''}" if n else ""
    return f" ({key}: the model has {have!r}, the env {need!r}{more})"


def _compact(q: np.ndarray, touched: np.ndarray) -> dict[str, np.ndarray]:
    tables, rows = np.nonzero(touched)
    return {
        "table": tables.astype(np.int64),
        "row": rows.astype(np.int64),
        "values": q[tables, rows].astype(np.float64),
    }


def _model_name(episodes_done: int) -> str:
    return f"model-{episodes_done:07d}.npz"


def _log_text(rows: list[tuple], header: bool = True) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    if header:
        writer.writerow(LOG_COLUMNS)
    for e, eps, ret, cov, vic in rows:
        writer.writerow((e, repr(eps), repr(ret), repr(cov), repr(vic)))
    return buf.getvalue()


class _LogText:
    """The CSV text of the first ``done`` log rows, rendered once per row (a checkpoint then
    costs the new rows only, not the whole log again)."""

    def __init__(self) -> None:
        self._parts = [_log_text([])]
        self._rendered = 0

    def upto(self, rows: list[tuple], done: int) -> str:
        if done < self._rendered:
            raise ValueError("log: rows are only ever appended")
        self._parts.append(_log_text(rows[self._rendered : done], header=False))
        self._rendered = done
        return "".join(self._parts)


def check_q_size(n_tables: int, n_st: int, where: str) -> None:
    """Raise :class:`ModelError` (``"<where>: ..."``) when Q-tables of ``n_tables`` x ``n_st``
    states would exceed :data:`MAX_Q_BYTES`, saying how much memory they would need."""
    need = n_tables * n_st * N_ACTIONS * 8
    if need > MAX_Q_BYTES:
        raise ModelError(
            f"{where}: {n_tables} tables x {n_st} states x {N_ACTIONS} actions of float64 would "
            f"need {need / 1e9:.3g} GB, more than the {MAX_Q_BYTES / 1e9:g} GB limit"
        )


def manifest_sha256(manifest: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON (sorted keys, no spaces) of every field but
    ``manifest_sha256`` itself: what a manifest's ``manifest_sha256`` must be."""
    rest = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return hashlib.sha256(
        json.dumps(rest, sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()


def load_model(folder: str | Path) -> QModel:
    """Load and verify a model folder written by :func:`train`.

    Checks the manifest (format, version, its own sha256, then its values), the model
    file's sha256, its ``.npy`` headers against the manifest, every array's sha256, and
    reads the arrays with ``allow_pickle=False``. Raises :class:`ModelError`.
    """
    folder = Path(folder)
    return _load_q(folder, read_manifest(folder))


def _load_q(folder: Path, manifest: dict[str, Any]) -> QModel:
    """The model of a verified ``manifest`` (:func:`read_manifest`)."""
    path = folder / manifest["model_file"]
    if not path.is_file():
        raise ModelError(f"model: {path} is missing")
    if sha256_file(path) != manifest["file_sha256"]["model"]:
        raise ModelError(f"model: {path} does not match its manifest (corrupted or replaced)")
    n_tables, n_st = manifest["n_tables"], manifest["n_states"]
    k = manifest["rows_stored"]
    _check_npy_headers(
        path,
        {
            "table": ((k,), np.int64),
            "row": ((k,), np.int64),
            "values": ((k, N_ACTIONS), np.float64),
        },
    )
    try:
        arrays = load_npz(path)
    except ValueError as exc:
        raise ModelError(f"model: {exc}") from None
    for name in ("table", "row", "values"):
        if sha256_array(arrays[name]) != manifest["array_sha256"].get(name):
            raise ModelError(f"model: array {name!r} of {path} does not match its sha256")
    table, row, values = arrays["table"], arrays["row"], arrays["values"]
    if not np.isfinite(values).all():  # (training writes finite values only)
        raise ModelError(f"model: {path}: its Q-values hold a NaN or an infinity")
    if k and (table.min() < 0 or row.min() < 0 or table.max() >= n_tables or row.max() >= n_st):
        raise ModelError(f"model: {path} arrays do not fit {n_tables} tables of {n_st} states")
    q = np.full((n_tables, n_st, N_ACTIONS), float(manifest["train_config"]["q_init"]))
    touched = np.zeros((n_tables, n_st), dtype=np.bool_)
    q[table, row] = values
    touched[table, row] = True
    return QModel(method=manifest["method"], q=q, touched=touched, manifest=manifest)


def _check_npy_headers(path: Path, want: Mapping[str, tuple[tuple[int, ...], type]]) -> None:
    """Raise :class:`ModelError` unless the ``.npz`` at ``path`` holds exactly the arrays of
    ``want`` (name -> shape, dtype), judged from their ``.npy`` headers alone (no data read)."""
    fmt = np.lib.format
    readers = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}
    try:
        with zipfile.ZipFile(path) as zf:
            names = sorted(zf.namelist())
            expected = sorted(f"{name}.npy" for name in want)
            if names != expected:
                raise ModelError(
                    f"model: {path} holds {', '.join(names) or 'nothing'}, "
                    f"expected {', '.join(expected)}"
                )
            headers = {}
            for name in want:
                with zf.open(f"{name}.npy") as fh:
                    version = fmt.read_magic(fh)
                    if version not in readers:
                        raise ModelError(f"model: {path}: {name}.npy has .npy version {version}")
                    headers[name] = readers[version](fh)
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as exc:
        if isinstance(exc, ModelError):
            raise
        raise ModelError(f"model: {path}: truncated or corrupted ({exc})") from None
    if any(dtype.hasobject for _, _, dtype in headers.values()):
        raise ModelError(f"model: {path}: refused, it holds pickled objects")
    for name, (shape, dtype) in want.items():
        have_shape, _, have_dtype = headers[name]
        if have_shape != shape or have_dtype != np.dtype(dtype):
            raise ModelError(
                f"model: {path}: {name} is {have_dtype} of shape {have_shape}, the "
                f"manifest needs {np.dtype(dtype)} of shape {shape}"
            )


def verified_manifest(folder: Path, fmt: str, version: int, kind: str, hint: str = "") -> dict:
    """The ``manifest.json`` of model ``folder``, checked for its ``format`` (``fmt``, a
    ``kind`` manifest), its ``format_version`` (``version``; ``hint`` follows the refusal)
    and its own sha256; the caller checks its values."""
    path = folder / "manifest.json"
    if not path.is_file():
        raise ModelError(f"model: {folder} has no manifest.json (not a trained model folder)")
    try:
        manifest = parse_json(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ModelError(f"model: {path} is not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != fmt:
        raise ModelError(f"model: {path} is not a stigmarl {kind} manifest")
    if manifest.get("format_version") != version:
        raise ModelError(
            f"model: {path}: format version {manifest.get('format_version')!r} is not "
            f"supported (this stigmarl reads version {version}{hint})"
        )
    if manifest.get("manifest_sha256") != manifest_sha256(manifest):
        raise ModelError(f"model: {path} does not match its manifest_sha256 (edited or corrupted)")
    return manifest


def read_manifest(folder: Path) -> dict[str, Any]:
    """The manifest of ``folder``, verified (format, version, its sha256, then its values)."""
    manifest = verified_manifest(folder, FORMAT, FORMAT_VERSION, "Q-table", "; retrain the model")
    _check_manifest_values(folder / "manifest.json", manifest)
    return manifest


_MANIFEST_TYPES: dict[str, type] = {
    "method": str,
    "features": str,
    "n_actions": int,
    "n_drones": int,
    "n_tables": int,
    "n_states": int,
    "config": dict,
    "config_hash": str,
    "seed": int,
    "episodes_done": int,
    "model_file": str,
    "file_sha256": dict,
    "array_sha256": dict,
    "train_config": dict,
    "log_sha256": str,
    "rows_stored": int,
}


_JSON_KINDS = {str: "a string", int: "an integer", dict: "an object"}
"""How a message names a manifest field's JSON type."""


def check_field_types(path: Path, manifest: dict[str, Any], types: Mapping[str, type]) -> None:
    """A one-line :class:`ModelError` naming the fields of ``types`` that the manifest at
    ``path`` lacks, else the first one of another type (a bool is not an integer)."""
    missing = [k for k in types if k not in manifest]
    if missing:
        raise ModelError(f"model: {path} lacks {', '.join(missing)}")
    for key, typ in types.items():
        v = manifest[key]
        if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
            raise ModelError(f"model: {path}: {key} must be {_JSON_KINDS[typ]}, got {v!r:.60}")


def _check_manifest_values(path: Path, manifest: dict[str, Any]) -> None:
    """Types and ranges of a manifest's fields (whether or not its hash matched)."""
    from stigmarl.training import TrainConfig  # local: training imports this module

    check_field_types(path, manifest, _MANIFEST_TYPES)
    if not isinstance(manifest["file_sha256"].get("model"), str):
        raise ModelError(f"model: {path}: file_sha256 lacks 'model'")
    if "q_init" not in manifest["train_config"]:
        raise ModelError(f"model: {path}: train_config lacks 'q_init'")
    try:
        tc = TrainConfig(**manifest["train_config"])
    except (ConfigError, TypeError) as exc:
        raise ModelError(f"model: {path}: train_config: {exc}") from None
    fname = manifest["model_file"]
    if (
        "/" in fname
        or "\\" in fname
        or not fname.startswith("model-")
        or not fname.endswith(".npz")
    ):
        raise ModelError(f"model: {path}: model_file {fname!r:.60} is not a model file name")
    n_tables, n_st, n_drones = manifest["n_tables"], manifest["n_states"], manifest["n_drones"]
    if manifest["n_actions"] != N_ACTIONS:
        raise ModelError(
            f"model: {path}: n_actions must be {N_ACTIONS}, got {manifest['n_actions']}"
        )
    if n_drones < 1 or n_st < 1 or n_tables < 1:
        raise ModelError(f"model: {path}: n_drones, n_tables and n_states must be >= 1")
    check_q_size(n_tables, n_st, f"model: {path}")  # before any check that may print them
    if n_tables not in (1, n_drones):
        raise ModelError(f"model: {path}: n_tables must be 1 or n_drones ({n_drones})")
    if not 0 <= manifest["rows_stored"] <= n_tables * n_st:
        raise ModelError(f"model: {path}: rows_stored must be in [0, n_tables x n_states]")
    if not 0 <= manifest["episodes_done"] <= tc.episodes:
        raise ModelError(f"model: {path}: episodes_done must be in [0, train_config.episodes]")
    if not 0 <= manifest["seed"] <= MAX_SEED:
        raise ModelError(f"model: {path}: seed must be an integer in 0..{MAX_SEED}")


def _manifest(
    method: str,
    seed: int,
    cfg: EnvConfig,
    tc: TrainConfig,
    done: int,
    n_tables: int,
    model_file: str,
    file_sha: str,
    arrays: Mapping[str, np.ndarray],
    log_sha: str,
) -> dict[str, Any]:
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "stigmarl_version": __version__,
        "method": method,
        "features": _features(method),
        "n_actions": N_ACTIONS,
        "n_drones": cfg.n_drones,
        "n_tables": n_tables,
        "n_states": n_states(cfg, _features(method)),
        "config": cfg.to_dict(),
        "config_hash": cfg.config_hash(),
        "train_config": tc.to_dict(),
        "seed": seed,
        "episodes_done": done,
        "episodes_total": tc.episodes,
        "rng": {
            "scheme": "per-episode streams: numpy SeedSequence(seed, spawn_key=(stream, e))",
            "train_maps": "stream(seed, 'train_maps', e)",
            "exploration": "stream(seed, 'exploration', e)",
            "tie_breaks": "stream(seed, 'policy', e)",
            "next_episode": done,
        },
        "model_file": model_file,
        "file_sha256": {"model": file_sha},
        "array_sha256": {k: sha256_array(v) for k, v in arrays.items()},
        "log_sha256": log_sha,
        "rows_stored": int(len(arrays["row"])),
    }
    manifest["manifest_sha256"] = manifest_sha256(manifest)
    return manifest


def fault_key_change(
    saved: Mapping[str, Any], config: Mapping[str, Any]
) -> tuple[str, Any, Any] | None:
    """The first fault or sensing key (:data:`~stigmarl.config.FAULT_KEYS`) whose value in
    ``saved`` (a checkpoint's config, as its manifest holds it) is not the one in ``config``
    (:meth:`EnvConfig.to_dict` of the run now), as ``(key, saved value, value now)``, or
    ``None``. The config hash leaves these keys out (a model is evaluated under any of
    them), but a run resumed under other faults would not continue the run it was."""
    # a key at its default is left out of a saved config; tuples compare as the JSON lists
    default = json.loads(EnvConfig().to_json(every_key=True))
    now = json.loads(json.dumps(dict(config)))
    for key in FAULT_KEYS:
        was, is_ = saved.get(key, default[key]), now.get(key, default[key])
        same = sorted(was) == sorted(is_) if key == "failure_schedule" else was == is_
        if not same:  # (a schedule's order is not a change)
            return key, was, is_
    return None


def _check_resume(
    manifest: dict[str, Any],
    method: str,
    seed: int,
    cfg: EnvConfig,
    tc: TrainConfig,
    n_tables: int,
) -> None:
    checks = [
        ("method", manifest["method"], method),
        ("seed", manifest["seed"], seed),
        # (the first key behind a changed hash, where the saved config names it)
        *config_key_changes(manifest["config"], cfg)[:1],
        ("config hash", manifest["config_hash"], cfg.config_hash()),
        ("table count", manifest["n_tables"], n_tables),
        ("state count", manifest["n_states"], n_states(cfg, _features(method))),
    ]
    changed = fault_key_change(manifest["config"], cfg.to_dict())
    if changed is not None:
        checks.append(changed)
    saved = dict(manifest["train_config"])
    now = tc.to_dict()
    for key in now:
        if key != "episodes":
            checks.append((key, saved.get(key), now[key]))
    for what, have, need in checks:
        if have != need:
            raise ModelError(
                f"--resume: {what} differs from the checkpoint (checkpoint {have!r}, now {need!r})"
            )
    if manifest["episodes_done"] > tc.episodes:
        raise ModelError(
            f"--resume: the checkpoint already has {manifest['episodes_done']} "
            f"episodes, more than --episodes {tc.episodes}"
        )


def _read_log_prefix(path: Path, done: int, expected_sha: str) -> list[tuple]:
    if not path.is_file():
        raise ModelError(f"--resume: {path} is missing")
    # bytes first: a damaged (even binary) log fails the hash, never the decoding
    prefix = b"".join(path.read_bytes().splitlines(keepends=True)[: done + 1])
    if hashlib.sha256(prefix).hexdigest() != expected_sha:
        raise ModelError(f"--resume: {path} does not match the checkpoint")
    text = prefix.decode("utf-8")  # what training wrote: ASCII
    rows = []
    for rec in list(csv.reader(io.StringIO(text)))[1:]:
        rows.append((int(rec[0]), float(rec[1]), float(rec[2]), float(rec[3]), float(rec[4])))
    return rows


def _is_run_file(p: Path) -> bool:
    """A file training writes into its folder (the lock, temp files of atomic writes too)."""
    name = p.name
    return (
        name in ("config.json", "train_log.csv", "manifest.json", LOCK_NAME)
        or (name.startswith("model-") and name.endswith(".npz"))
        or (name.startswith(".") and name.endswith(".tmp"))
    )


def _features(method: str) -> str:
    """The feature set of a learned method (its registry row)."""
    from stigmarl.methods import get_method

    return get_method(method).features


def _never_checkpointed(out: Path) -> bool:
    """``out`` holds only what a run writes before its first checkpoint commits: training's
    own files, no model but checkpoint 0's and a log of no episode. (A folder with a later
    model or logged episodes lost its manifest: it is not restarted over, which would delete
    that training.)"""
    for p in out.iterdir():
        if not _is_run_file(p):
            return False
        if p.name.startswith("model-") and p.name != _model_name(0):
            return False
        if p.name == "train_log.csv" and len(p.read_bytes().splitlines()) > 1:
            return False
    return True


def _remove_run_files(out: Path) -> None:
    """Delete what a run left in ``out`` (the manifest first: the folder then holds no
    checkpoint at any moment of the clean-up), keeping the lock and any other file."""
    (out / "manifest.json").unlink(missing_ok=True)
    remove_stale_temps(out)
    for p in [*out.glob("model-*.npz"), out / "train_log.csv"]:
        p.unlink(missing_ok=True)


def _check_saved_config(out: Path, cfg: EnvConfig) -> None:
    """Refuse a ``config.json`` left in ``out`` that is not ``cfg`` (its path to a map file
    aside, as in :meth:`EnvConfig.config_hash`); no file it names is read."""
    path = out / "config.json"
    if not path.is_file():
        return
    try:
        saved = parse_json(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ModelError(f"--resume: {path} is not valid JSON ({exc})") from None
    if not isinstance(saved, dict):
        raise ModelError(f"--resume: {path} is not a config")
    now = json.loads(cfg.to_json())
    for key in sorted(set(saved) | set(now)):
        if key != "map_file" and saved.get(key) != now.get(key):
            raise ModelError(
                f"--resume: {path} names another config ({key}: {saved.get(key)!r:.60} there, "
                f"{now.get(key)!r:.60} now)"
            )


def start_run(
    out: Path,
    method: str,
    seed: int,
    cfg: EnvConfig,
    tc: TrainConfig,
    n_tables: int,
    resume: bool,
    force: bool,
) -> tuple[np.ndarray, np.ndarray, list[tuple]]:
    """Check and tidy ``out`` for a run and return its ``(q, touched, log rows)`` so far.

    Call it under the folder's :func:`~stigmarl.io.folder_lock`. ``resume`` continues the
    checkpoint in ``out``; a folder with no checkpoint yet (a run killed before its first
    one: nothing but ``config.json``, temp files, the lock, or a log or model written
    before the manifest) starts again at episode 0, if its ``config.json`` is ``cfg``.
    ``force`` deletes what an earlier run left (its files only) and starts over. Otherwise
    ``out`` must be empty (its lock aside). Raises :class:`ModelError`.
    """
    n_st = n_states(cfg, _features(method))
    fresh = (
        np.full((n_tables, n_st, N_ACTIONS), tc.q_init),
        np.zeros((n_tables, n_st), dtype=np.bool_),
        [],
    )
    if resume and (out / "manifest.json").is_file():
        manifest = read_manifest(out)
        _check_resume(manifest, method, seed, cfg, tc, n_tables)
        remove_stale_temps(out)  # writes cut short when the run was killed
        model = _load_q(out, manifest)
        for old in out.glob("model-*.npz"):  # a kill between manifest and clean-up
            if old.name != manifest["model_file"]:
                old.unlink()
        rows = _read_log_prefix(
            out / "train_log.csv", manifest["episodes_done"], manifest["log_sha256"]
        )
        return model.q, model.touched, rows
    if resume:
        if not _never_checkpointed(out):
            raise ModelError(f"--resume: {out} has no checkpoint (manifest.json) to resume")
        _check_saved_config(out, cfg)
        _remove_run_files(out)
        return fresh
    if force:
        _remove_run_files(out)
    elif not is_empty_folder(out):
        raise ModelError(
            f"--out: {out} is not empty (use --resume to continue or --force to start over)"
        )
    return fresh


def _checkpoint(
    out: Path,
    method: str,
    seed: int,
    cfg: EnvConfig,
    tc: TrainConfig,
    done: int,
    n_tables: int,
    q: np.ndarray,
    touched: np.ndarray,
    log: str,
) -> None:
    arrays = _compact(q, touched)
    name = _model_name(done)
    # Intermediate checkpoints only guard against a crash: stored uncompressed (writing one
    # is then ~10x cheaper); the final model is compressed (a few MB for the paper config).
    save_npz(out / name, arrays, compress=done == tc.episodes)
    atomic_write_text(out / "train_log.csv", log)
    manifest = _manifest(
        method,
        seed,
        cfg,
        tc,
        done,
        n_tables,
        name,
        sha256_file(out / name),
        arrays,
        hashlib.sha256(log.encode()).hexdigest(),
    )
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    for old in out.glob("model-*.npz"):
        if old.name != name:
            old.unlink()
