"""Model folders of :func:`stigmarl.training.train`: checkpoint writing, resume checks, and
loading and verifying a trained model (:func:`load_model`, :class:`QModel`, :class:`ModelError`).

The folder layout and the crash-safe write order are described in :mod:`stigmarl.training`.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from stigmarl import __version__
from stigmarl.config import ConfigError, EnvConfig
from stigmarl.io import atomic_write_text, load_npz, save_npz, sha256_array, sha256_file
from stigmarl.sim.params import n_states

if TYPE_CHECKING:
    from stigmarl.training import TrainConfig

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "LOG_COLUMNS",
    "N_ACTIONS",
    "ModelError",
    "QModel",
    "load_model",
    "prepare_out",
]

FORMAT = "stigmarl-qtable"
FORMAT_VERSION = 1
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
                )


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


def load_model(folder: str | Path) -> QModel:
    """Load and verify a model folder written by :func:`train`.

    Checks the manifest's format and version, the model file's sha256 and every array's
    sha256, and reads the arrays with ``allow_pickle=False``. Raises :class:`ModelError`.
    """
    folder = Path(folder)
    manifest = _read_manifest(folder)
    fname = manifest.get("model_file")
    if not isinstance(fname, str) or "/" in fname or not fname.endswith(".npz"):
        raise ModelError(f"model: {folder}/manifest.json names no valid model file")
    path = folder / fname
    if not path.is_file():
        raise ModelError(f"model: {path} is missing")
    if sha256_file(path) != manifest["file_sha256"]["model"]:
        raise ModelError(f"model: {path} does not match its manifest (corrupted or replaced)")
    try:
        arrays = load_npz(path)
    except ValueError as exc:
        raise ModelError(f"model: {exc}") from None
    for name in ("table", "row", "values"):
        if name not in arrays:
            raise ModelError(f"model: {path} has no array {name!r}")
        if sha256_array(arrays[name]) != manifest["array_sha256"].get(name):
            raise ModelError(f"model: array {name!r} of {path} does not match its sha256")
    n_tables, n_st = int(manifest["n_tables"]), int(manifest["n_states"])
    table, row, values = arrays["table"], arrays["row"], arrays["values"]
    if (
        values.shape != (len(row), N_ACTIONS)
        or len(table) != len(row)
        or table.dtype.kind != "i"
        or row.dtype.kind != "i"
        or values.dtype.kind != "f"
        or (
            len(row)
            and (table.min() < 0 or row.min() < 0 or table.max() >= n_tables or row.max() >= n_st)
        )
    ):
        raise ModelError(f"model: {path} arrays do not fit {n_tables} tables of {n_st} states")
    q = np.full((n_tables, n_st, N_ACTIONS), float(manifest["train_config"]["q_init"]))
    touched = np.zeros((n_tables, n_st), dtype=np.bool_)
    q[table, row] = values
    touched[table, row] = True
    return QModel(method=str(manifest["method"]), q=q, touched=touched, manifest=manifest)


def _read_manifest(folder: Path) -> dict[str, Any]:
    path = folder / "manifest.json"
    if not path.is_file():
        raise ModelError(f"model: {folder} has no manifest.json (not a trained model folder)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ModelError(f"model: {path} is not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ModelError(f"model: {path} is not a stigmarl Q-table manifest")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ModelError(
            f"model: format version {manifest.get('format_version')!r} is not "
            f"supported (this stigmarl reads version {FORMAT_VERSION})"
        )
    missing = [k for k in _MANIFEST_TYPES if k not in manifest]
    if missing:
        raise ModelError(f"model: {path} lacks {', '.join(missing)}")
    for key, typ in _MANIFEST_TYPES.items():
        v = manifest[key]
        if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
            raise ModelError(f"model: {path}: {key} must be a {typ.__name__}, got {v!r:.60}")
    for key, sub in (("file_sha256", "model"), ("train_config", "q_init")):
        if sub not in manifest[key]:
            raise ModelError(f"model: {path}: {key} lacks {sub!r}")
    q_init = manifest["train_config"]["q_init"]
    if isinstance(q_init, bool) or not isinstance(q_init, int | float):
        raise ModelError(f"model: {path}: train_config.q_init must be a number")
    if manifest["n_tables"] < 1 or manifest["n_states"] < 1:
        raise ModelError(f"model: {path}: n_tables and n_states must be >= 1")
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
}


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
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "stigmarl_version": __version__,
        "method": method,
        "features": method,
        "n_actions": N_ACTIONS,
        "n_drones": cfg.n_drones,
        "n_tables": n_tables,
        "n_states": n_states(cfg, method),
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


def _check_resume(
    manifest: dict[str, Any], method: str, seed: int, cfg: EnvConfig, tc: TrainConfig
) -> None:
    checks = [
        ("method", manifest["method"], method),
        ("seed", manifest["seed"], seed),
        ("config hash", manifest["config_hash"], cfg.config_hash()),
    ]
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
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    text = "".join(lines[: done + 1])
    if hashlib.sha256(text.encode()).hexdigest() != expected_sha:
        raise ModelError(f"--resume: {path} does not match the checkpoint")
    rows = []
    for rec in list(csv.reader(io.StringIO(text)))[1:]:
        rows.append((int(rec[0]), float(rec[1]), float(rec[2]), float(rec[3]), float(rec[4])))
    return rows


def prepare_out(out: Path, resume: bool, force: bool) -> None:
    """Refuse a non-empty ``out`` unless resuming or forced (raises ``ModelError``)."""
    if out.exists() and not out.is_dir():
        raise ModelError(f"--out: {out} exists and is not a folder")
    if resume:
        if not (out / "manifest.json").is_file():
            raise ModelError(f"--resume: {out} has no checkpoint (manifest.json) to resume")
        return
    if out.is_dir() and any(out.iterdir()) and not force:
        raise ModelError(
            f"--out: {out} is not empty (use --resume to continue or --force to start over)"
        )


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
