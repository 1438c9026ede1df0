"""Model folders of the deep learners: safetensors checkpoints, a verified manifest, resume.

Output folder of ``stigmarl train --method ippo`` (or ``mappo``, ``iql``, ``qmix``, ``vdn``)::

    manifest.json                commit point of the last checkpoint: format, method and its
                                 learner module, env config and its hash, seed, train config
                                 (the architecture's sizes among it), iterations and
                                 agent-steps done, the machine (torch version, threads, CPU
                                 kernels: :func:`stigmarl.deep.machine_fields`), the sha256
                                 of the model file and of the log, and its own sha256
                                 (``manifest_sha256``)
    model-0000012.safetensors    the network's weights (``net.*``), the Adam state
                                 (``adam.<k>.exp_avg``, ``.exp_avg_sq``, ``.step``) and a
                                 learner's other training state (``train.*``: IQL's, QMIX's
                                 and VDN's target network and replay buffer)
    train_log.csv                one row per iteration (:data:`stigmarl.deep.ppo.LOG_COLUMNS`,
                                 :data:`stigmarl.deep.iql.LOG_COLUMNS`: IQL's, QMIX's, VDN's)
    config.json                  the resolved env config
    .stigmarl.lock               while a run writes the folder

A checkpoint writes the model under a new name, then the log, then the manifest, each
atomically (temp file, fsync, rename; :mod:`stigmarl.io`), then deletes the previous model:
a crash at any moment leaves the last good checkpoint readable. Checkpoint 0 (the initial
weights) is written before the first iteration.

Nothing is ever read with pickle: tensors come from safetensors only (its format is a JSON
header and raw bytes), parsed from the very bytes whose sha256 was checked against the
manifest, and the manifest is trusted only after its own sha256 verifies. A ``.pt`` file,
a pickle, or anything that is not such a folder is refused with one line
(:class:`~stigmarl.checkpoints.ModelError`, exit 2 on the command line).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from stigmarl import __version__
from stigmarl.checkpoints import (
    ModelError,
    _check_saved_config,
    check_field_types,
    config_difference,
    config_key_changes,
    fault_key_change,
    manifest_sha256,
    verified_manifest,
)
from stigmarl.config import MAX_SEED, ConfigError, EnvConfig
from stigmarl.io import (
    LOCK_NAME,
    atomic_write_named,
    atomic_write_text,
    is_empty_folder,
    remove_stale_temps,
    sha256_file,
)

if TYPE_CHECKING:
    import torch

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "DeepModel",
    "load_model",
    "read_manifest",
    "save_checkpoint",
    "start_run",
]

FORMAT = "stigmarl-deep"
FORMAT_VERSION = 1
N_ACTIONS = 5
_MODEL_NAME = re.compile(r"model-\d{7}\.safetensors")

_MANIFEST_TYPES: dict[str, type] = {
    "method": str,
    "learner": str,
    "features": str,
    "n_drones": int,
    "n_features": int,
    "n_actions": int,
    "config": dict,
    "config_hash": str,
    "seed": int,
    "train_config": dict,
    "iterations_done": int,
    "agent_steps_done": int,
    "model_file": str,
    "file_sha256": dict,
    "log_sha256": str,
}


@dataclass
class DeepModel:
    """A trained deep model, verified.

    Attributes:
        method: the method it was trained for (its registry row names the learner).
        network: the learner's network (``torch.nn.Module``, eval mode) with the weights.
        manifest: the verified manifest it was loaded from.
    """

    method: str
    network: Any
    manifest: dict[str, Any]

    @property
    def run_seed(self) -> int:
        """Root seed of the training run (the run seed of the model's evaluation runs)."""
        return int(self.manifest["seed"])

    def env_config(self) -> EnvConfig:
        """The env config the model was trained with (raises :class:`ModelError`)."""
        try:
            return EnvConfig.from_dict(self.manifest["config"])
        except (ConfigError, TypeError) as exc:
            raise ModelError(f"model: its manifest's config is not valid: {exc}") from None

    def check_for(self, method: str, config: EnvConfig) -> None:
        """Raise :class:`ModelError` unless the model was trained for ``method`` on ``config``."""
        m = self.manifest
        checks = [
            ("method", m["method"], method),
            ("drone count", m["n_drones"], config.n_drones),
            ("config hash", m["config_hash"], config.config_hash()),
        ]
        for what, have, need in checks:
            if have != need:
                raise ModelError(
                    f"model: {what} differs: the model has {have!r}, the env needs {need!r}"
                    + (config_difference(m.get("config"), config) if what == "config hash" else "")
                )


# ---------------------------------------------------------------------- writing
def save_checkpoint(
    out: Path,
    fields: dict[str, Any],
    network: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    log_text: str,
    train_state: dict[str, torch.Tensor] | None = None,
) -> dict[str, Any]:
    """Write checkpoint ``fields["iterations_done"]`` into ``out`` (model, log, manifest, in
    that order, each atomic; then delete the older model) and return its manifest.

    ``fields`` holds every manifest field but the file names and hashes; ``train_state``,
    the learner's other training state (saved as ``train.<name>``, see :func:`restore`).
    """
    name = f"model-{fields['iterations_done']:07d}.safetensors"
    tensors = _tensors(network, optimizer)
    for k, v in (train_state or {}).items():
        tensors[f"train.{k}"] = v.detach().contiguous()
    atomic_write_named(out / name, lambda tmp: _save_file(tensors, tmp))
    atomic_write_text(out / "train_log.csv", log_text)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "stigmarl_version": __version__,
        **fields,
        "model_file": name,
        "file_sha256": {"model": sha256_file(out / name)},
        "log_sha256": hashlib.sha256(log_text.encode()).hexdigest(),
    }
    manifest["manifest_sha256"] = manifest_sha256(manifest)
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    for old in out.glob("model-*.safetensors"):
        if old.name != name:
            old.unlink()
    return manifest


def _save_file(tensors: dict[str, torch.Tensor], path: Path) -> None:
    """The safetensors file of ``tensors`` at ``path``, written from the tensors' memory.

    ``save_file`` makes the same bytes as ``save()``, which builds the whole file in memory
    first: with it (and the hash of those bytes) QMIX on the paper grid, whose checkpoints
    hold 113 MB of replay states, peaked at 942 against 689 MB. Its I/O errors (a full
    disk) come as a ``SafetensorError`` naming the OS error; they are raised as that
    ``OSError``, which the command line reports in one line.
    """
    from safetensors import SafetensorError
    from safetensors.torch import save_file

    try:
        save_file(tensors, path, metadata={"format": FORMAT})
    except SafetensorError as exc:
        found = re.search(r"os error (\d+)", str(exc))
        code = int(found.group(1)) if found else errno.EIO
        raise OSError(code, os.strerror(code), str(path)) from None


def _tensors(network: torch.nn.Module, optimizer: torch.optim.Optimizer) -> dict:
    """The flat ``name -> tensor`` dict of a checkpoint: ``net.<state dict key>`` and, per
    parameter ``k`` (in ``network.parameters()`` order), its Adam ``step`` (a tensor in
    torch 2), ``exp_avg`` and ``exp_avg_sq``."""
    tensors = {f"net.{k}": v.detach().contiguous() for k, v in network.state_dict().items()}
    for k, state in optimizer.state_dict()["state"].items():
        for key, value in state.items():
            tensors[f"adam.{k}.{key}"] = value.detach().contiguous()
    return tensors


# ---------------------------------------------------------------------- reading
def read_manifest(folder: Path) -> dict[str, Any]:
    """The manifest of ``folder``, verified (format, version, its sha256, then its values)."""
    folder = Path(folder)
    if folder.is_file():
        raise ModelError(
            f"model: {folder} is a file, not a model folder (models are folders of a "
            "manifest and safetensors; pickle files such as .pt are never read)"
        )
    path = folder / "manifest.json"
    manifest = verified_manifest(folder, FORMAT, FORMAT_VERSION, "deep-model")
    check_field_types(path, manifest, _MANIFEST_TYPES)
    if not _MODEL_NAME.fullmatch(manifest["model_file"]):
        raise ModelError(f"model: {path}: model_file {manifest['model_file']!r:.60} is not a model")
    if not isinstance(manifest["file_sha256"].get("model"), str):
        raise ModelError(f"model: {path}: file_sha256 lacks 'model'")
    if not 0 <= manifest["seed"] <= MAX_SEED:
        raise ModelError(f"model: {path}: seed must be an integer in 0..{MAX_SEED}")
    for key in ("iterations_done", "agent_steps_done"):
        if manifest[key] < 0:
            raise ModelError(f"model: {path}: {key} must be non-negative")
    return manifest


def read_tensors(folder: Path, manifest: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The checkpoint's tensors, parsed by safetensors from the bytes whose sha256 matched
    the manifest (never pickle)."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    path = Path(folder) / manifest["model_file"]
    if not path.is_file():
        raise ModelError(f"model: {path} is missing")
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != manifest["file_sha256"]["model"]:
        raise ModelError(f"model: {path} does not match its manifest (corrupted or replaced)")
    try:
        return load(data)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise ModelError(f"model: {path} is not a valid safetensors file ({exc})") from None


def restore(
    tensors: dict[str, torch.Tensor],
    network: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    where: str = "model",
    train_state: dict[str, torch.Tensor] | None = None,
    bounds: Mapping[str, tuple[int, int]] | None = None,
) -> None:
    """Load a checkpoint's tensors into ``network`` (and ``optimizer``, and the tensors of
    ``train_state`` in place, from ``train.<name>``): every name, shape and dtype must be
    exactly what they hold, and every value one a run can write (:func:`_check_values`:
    finite floats, Adam's step a count, ``bounds[name]`` the inclusive range of the integer
    tensor ``train.<name>``), else :class:`ModelError`. The file's sha256 only shows that it
    is the file the manifest names, and anyone can write both.

    A checkpoint holds either the whole Adam state or none (checkpoint 0, before the first
    update: a fresh optimizer is then exactly the saved one). Without an ``optimizer`` (a
    model loaded to act) the training state, Adam's and ``train.*``, is not read.
    """
    want = {f"net.{k}": v for k, v in network.state_dict().items()}
    for k, v in (train_state or {}).items():
        want[f"train.{k}"] = v
    has_adam = any(k.startswith("adam.") for k in tensors)
    if optimizer is not None and has_adam:
        for k, p in enumerate(network.parameters()):
            want[f"adam.{k}.step"] = None  # a 0-d float tensor, whatever its dtype
            want[f"adam.{k}.exp_avg"] = p
            want[f"adam.{k}.exp_avg_sq"] = p
    training = ("adam.", "train.")
    extra = sorted(
        k for k in set(tensors) - set(want) if optimizer is not None or not k.startswith(training)
    )
    missing = sorted(k for k in want if k not in tensors)
    if extra or missing:
        raise ModelError(
            f"{where}: the checkpoint's tensors do not fit the network "
            f"(missing {missing[:3]}, unexpected {extra[:3]})"
        )
    for name, ref in want.items():
        have = tensors[name]
        if ref is None:
            ok = have.dim() == 0 and have.is_floating_point()
        else:
            ok = have.shape == ref.shape and have.dtype == ref.dtype
        if not ok:
            need = "a 0-d float" if ref is None else f"{ref.dtype} {tuple(ref.shape)}"
            raise ModelError(
                f"{where}: tensor {name} is {have.dtype} {tuple(have.shape)}, the network "
                f"needs {need}"
            )
    _check_values({k: tensors[k] for k in want}, where, bounds or {})
    network.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
    for k, v in (train_state or {}).items():
        v.copy_(tensors[f"train.{k}"])
    if optimizer is not None and has_adam:
        keys = ("step", "exp_avg", "exp_avg_sq")
        n_params = len(list(network.parameters()))
        state = {k: {key: tensors[f"adam.{k}.{key}"] for key in keys} for k in range(n_params)}
        groups = optimizer.state_dict()["param_groups"]
        optimizer.load_state_dict({"state": state, "param_groups": groups})


def _check_values(
    tensors: Mapping[str, torch.Tensor], where: str, bounds: Mapping[str, tuple[int, int]]
) -> None:
    """:class:`ModelError` naming the first tensor with a value no run writes: a NaN or an
    infinity, a negative or fractional Adam ``step``, a negative ``exp_avg_sq`` (its square
    root is taken), or an integer of ``train.<name>`` outside ``bounds[name]``."""
    import torch

    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ModelError(f"{where}: tensor {name} holds a NaN or an infinity")
        if name.endswith(".step") and not (bool((t >= 0).all()) and bool((t == t.round()).all())):
            raise ModelError(f"{where}: tensor {name} is {t.item()!r}, not a count of steps")
        if name.endswith(".exp_avg_sq") and bool((t < 0).any()):
            raise ModelError(f"{where}: tensor {name} holds a negative value")
    for name, (lo, hi) in bounds.items():
        t = tensors[f"train.{name}"]
        out = t[(t < lo) | (t > hi)]
        if out.numel():
            raise ModelError(
                f"{where}: tensor train.{name} holds {int(out[0])}, outside {lo}..{hi}"
            )


def load_model(folder: str | Path) -> DeepModel:
    """Load and verify a deep model folder: the manifest (format, version, its own sha256,
    its values), the model file's sha256, then its tensors (safetensors) against the network
    the learner builds from the manifest. Raises :class:`ModelError`."""
    from stigmarl.methods import get_method

    folder = Path(folder)
    manifest = read_manifest(folder)
    try:
        row = get_method(manifest["method"])
    except ValueError:
        raise ModelError(f"model: method {manifest['method']!r} is not registered") from None
    if not row.deep or row.learner != manifest["learner"]:
        raise ModelError(f"model: method {row.name!r} is not the deep learner of this model")
    tensors = read_tensors(folder, manifest)
    network = row.learner_module().build_network(manifest)
    restore(tensors, network)
    network.eval()
    return DeepModel(method=row.name, network=network, manifest=manifest)


# ---------------------------------------------------------------------- resume
def _is_run_file(p: Path) -> bool:
    name = p.name
    return (
        name in ("config.json", "train_log.csv", "manifest.json", LOCK_NAME)
        or (name.startswith("model-") and name.endswith(".safetensors"))
        or (name.startswith(".") and name.endswith(".tmp"))
    )


def _remove_run_files(out: Path) -> None:
    (out / "manifest.json").unlink(missing_ok=True)  # first: no checkpoint at any moment
    remove_stale_temps(out)
    for p in [*out.glob("model-*.safetensors"), out / "train_log.csv"]:
        p.unlink(missing_ok=True)


def start_run(
    out: Path,
    fields: dict[str, Any],
    resume: bool,
    force: bool,
) -> tuple[dict[str, Any] | None, str]:
    """Check and tidy ``out`` for a run described by ``fields`` (its method, learner, seed,
    config, config hash and train config); return the manifest to resume from (None: start
    at iteration 0) and the log text up to it.

    Call it under the folder's lock. ``resume`` continues the checkpoint in ``out`` (every
    field must match it); a folder a run left before its first checkpoint (training's own
    files only, no model) starts again. ``force`` deletes an earlier run's files. Otherwise
    ``out`` must be empty. Raises :class:`ModelError`.
    """
    if resume and (out / "manifest.json").is_file():
        manifest = read_manifest(out)
        for key, was, now in _differences(manifest, fields):  # the first one is refused
            raise ModelError(
                f"--resume: {key} differs from the checkpoint (checkpoint {was!r:.80}, "
                f"now {now!r:.80})"
            )
        remove_stale_temps(out)
        for old in out.glob("model-*.safetensors"):  # a kill between manifest and clean-up
            if old.name != manifest["model_file"]:
                old.unlink()
        return manifest, _log_prefix(out / "train_log.csv", manifest)
    if resume:
        if not all(_is_run_file(p) for p in out.iterdir()) or any(out.glob("model-*")):
            raise ModelError(f"--resume: {out} has no checkpoint (manifest.json) to resume")
        cfg = EnvConfig.from_dict(fields["config"])
        _check_saved_config(out, cfg)
        _remove_run_files(out)
        return None, ""
    if force:
        _remove_run_files(out)
    elif not is_empty_folder(out):
        raise ModelError(
            f"--out: {out} is not empty (use --resume to continue or --force to start over)"
        )
    return None, ""


def _differences(manifest: dict[str, Any], fields: dict[str, Any]):  # noqa: ANN202
    """``(key, checkpoint value, value now)`` of each field of a run that differs from its
    checkpoint's: the method, learner, sizes (features, drones, inputs, actions), seed,
    config hash, the first train-config key, and the first fault key (which the config hash
    leaves out)."""
    keys = ("method", "learner", "features", "n_drones", "n_features", "n_actions", "seed")
    for key in (*keys, "config_hash", "train_config"):
        was, now = manifest[key], fields[key]
        if key == "train_config" and was != now:  # name the first key that differs
            key = next(k for k in sorted({*was, *now}) if was.get(k) != now.get(k))
            was, now = was.get(key), now.get(key)
        if key == "config_hash" and was != now:  # the first key behind it, where named
            yield from config_key_changes(
                manifest["config"], EnvConfig.from_dict(fields["config"])
            )[:1]
        if was != now:
            yield key, was, now
    changed = fault_key_change(manifest["config"], fields["config"])
    if changed is not None:
        yield changed


def _log_prefix(path: Path, manifest: dict[str, Any]) -> str:
    """The log's header and first ``iterations_done`` rows, checked against the manifest."""
    if not path.is_file():
        raise ModelError(f"--resume: {path} is missing")
    lines = path.read_bytes().splitlines(keepends=True)[: manifest["iterations_done"] + 1]
    prefix = b"".join(lines)
    if hashlib.sha256(prefix).hexdigest() != manifest["log_sha256"]:
        raise ModelError(f"--resume: {path} does not match the checkpoint")
    return prefix.decode("ascii")
