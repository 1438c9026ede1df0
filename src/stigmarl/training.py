"""Tabular Q-learning training (SPEC §8–§9) with crash-safe checkpoints and exact resume.

A run is fully determined by (method, seed, env config, train config): every episode ``e``
draws its map from ``stream(seed, "train_maps", e)``, its exploration from
``stream(seed, "exploration", e)``, its greedy tie-breaks from ``stream(seed, "policy", e)``
and, with a fault model on, its fault draws from ``fault_streams(seed, e)``, so a run resumed
from a checkpoint after episode ``E`` continues exactly where an uninterrupted run would be,
and ends with byte-identical tables, log and manifest.

Output folder::

    manifest.json          commit point of the last checkpoint (format, method, config and
                           its hash, seed, episodes done, sha256 of every array and file, and
                           its own sha256)
    model-0005000.npz      Q-tables: only the rows training touched (table, row, values)
    train_log.csv          episode, epsilon, team_return, coverage_pct, victims_pct
    config.json            the resolved env config
    .stigmarl.lock         while a run writes the folder (:func:`stigmarl.io.folder_lock`)

One run writes a folder at a time: :func:`train` holds the folder's lock from its first
check to its last checkpoint, and a second run into it gets
:class:`~stigmarl.io.FolderInUse` and touches nothing.

A checkpoint writes the model under a new name, then the log, then the manifest, each
atomically (temp file, fsync, rename), and only then deletes the previous model: a crash at
any moment leaves the last good checkpoint readable. A new run writes checkpoint 0 (no rows,
the header-only log) before its first episode, so its manifest records the run's settings,
``episodes`` among them, from the start; :func:`resume_config` reads that total back.
The folder's writing and reading (checkpoints, resume checks, :func:`load_model`) is in
:mod:`stigmarl.checkpoints`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from stigmarl.checkpoints import FORMAT as FORMAT
from stigmarl.checkpoints import FORMAT_VERSION as FORMAT_VERSION
from stigmarl.checkpoints import (
    LOG_COLUMNS,
    ModelError,
    QModel,
    _checkpoint,
    _LogText,
    check_q_size,
    load_model,
    read_manifest,
    start_run,
)
from stigmarl.config import MAX_EPISODES, MAX_SEED, ConfigError, EnvConfig
from stigmarl.io import folder_lock
from stigmarl.methods import get_method, learned_methods
from stigmarl.rollout import Learning, run_episode
from stigmarl.seeding import fault_streams, stream
from stigmarl.sim.maps import world_for
from stigmarl.sim.metrics import draws_faults
from stigmarl.sim.params import n_states, pack

__all__ = [
    "LEARNED_METHODS",
    "LOG_COLUMNS",
    "ModelError",
    "QModel",
    "MAX_EPISODES",
    "TrainConfig",
    "epsilon",
    "load_model",
    "resume_config",
    "train",
]

LEARNED_METHODS = ("hybrid", "rl_only", "no_gradient", "no_density")
"""The paper's learned methods (each uses the feature set of the same name, SPEC §5, §8);
:func:`stigmarl.methods.learned_methods` lists every registered one."""


@dataclass(frozen=True)
class TrainConfig:
    """Q-learning hyper-parameters (SPEC §8); defaults are the paper's."""

    episodes: int = 5000
    """Training episodes, each on a new map."""
    learning_rate: float = 0.18
    """Step size alpha."""
    discount: float = 0.93
    """Discount gamma."""
    q_init: float = 2.0
    """Optimistic initial Q value."""
    epsilon_decay: float = 0.9996
    """epsilon_e = max(epsilon_min, epsilon_decay ** e)."""
    epsilon_min: float = 0.05
    """Floor of the exploration rate."""
    q_sharing: str = "independent"
    """``independent``: one Q-table per drone; ``shared``: one table for all drones."""
    checkpoint_every: int = 500
    """Episodes between checkpoints (and one at the end)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "int" and (not isinstance(v, int) or isinstance(v, bool)):
                raise ConfigError(f"{f.name}: expected an integer, got {v!r}")
            if f.type == "str" and not isinstance(v, str):
                raise ConfigError(f"{f.name}: expected a string, got {v!r}")
            if f.type == "float":
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise ConfigError(f"{f.name}: expected a finite number, got {v!r}")
                object.__setattr__(self, f.name, float(v))
        for key in ("episodes", "checkpoint_every"):
            if not 1 <= getattr(self, key) <= MAX_EPISODES:
                raise ConfigError(
                    f"{key}: must be in [1, {MAX_EPISODES}], got {getattr(self, key)}"
                )
        if not 0.0 < self.learning_rate <= 1.0:
            raise ConfigError(f"learning_rate: must be in (0, 1], got {self.learning_rate}")
        if not 0.0 <= self.discount <= 1.0:
            raise ConfigError(f"discount: must be in [0, 1], got {self.discount}")
        if not 0.0 < self.epsilon_decay <= 1.0:
            raise ConfigError(f"epsilon_decay: must be in (0, 1], got {self.epsilon_decay}")
        if not 0.0 <= self.epsilon_min <= 1.0:
            raise ConfigError(f"epsilon_min: must be in [0, 1], got {self.epsilon_min}")
        if self.q_sharing not in ("independent", "shared"):
            raise ConfigError(
                f"q_sharing: must be 'independent' or 'shared', got {self.q_sharing!r}"
            )

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """The config keys this class holds (used to route ``--set`` overrides)."""
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every key."""
        return dataclasses.asdict(self)


def epsilon(episode: int, decay: float = 0.9996, minimum: float = 0.05) -> float:
    """Exploration rate of training episode ``episode`` (0-based): ``max(min, decay ** e)``."""
    return max(minimum, decay**episode)


@dataclass(frozen=True)
class TrainResult:
    """Summary of a finished training run."""

    out: Path
    episodes_done: int
    resumed_from: int
    wall_seconds: float
    final: dict[str, float]
    """Means over the last 100 logged episodes (or all of a shorter run; ``episodes`` says how
    many) of the team return, coverage and victims."""


def resume_config(out: str | Path, values: Mapping[str, Any]) -> TrainConfig:
    """The :class:`TrainConfig` to resume the run in ``out`` with: the keys the caller gave
    (``values``), and for every other key the run's own (its checkpoint's ``train_config``),
    not the default: ``episodes`` not given continues the run's recorded total.

    A folder with no checkpoint (no ``manifest.json``) recorded nothing: the defaults apply.
    :func:`train` reads the checkpoint again, under the folder's lock, and refuses a given
    key that differs from it (``episodes`` aside, which may extend the run).
    """
    if (Path(out) / "manifest.json").is_file():
        values = {**read_manifest(Path(out))["train_config"], **values}
    return TrainConfig(**values)


def train(
    method: str,
    seed: int,
    config: EnvConfig,
    train_config: TrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    on_episode: Callable[[int, tuple], None] | None = None,
) -> TrainResult:
    """Train the Q-tables of ``method`` and checkpoint them into ``out``.

    Args:
        method: a registered learned method (:func:`stigmarl.methods.learned_methods`).
        seed: root seed of the run (non-negative).
        config: env config (training uses ``global`` comm, SPEC §10).
        train_config: hyper-parameters (to resume with the run's own total, build it with
            :func:`resume_config`).
        out: output folder (see the module docstring); locked for the whole run (a second
            run into it gets :class:`~stigmarl.io.FolderInUse`).
        resume: continue from the checkpoint in ``out`` (from episode 0 if the run was
            killed before its first checkpoint, see :func:`stigmarl.checkpoints.start_run`).
        force: start over in a non-empty ``out`` (deleting the earlier run's files).
        on_episode: called with (episode, log row) after each episode (progress bars).
    """
    import time

    if method not in learned_methods():
        raise ConfigError(
            f"method: {method!r} is not a learned method "
            f"(choose from {', '.join(learned_methods())})"
        )
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"seed: must be an integer in 0..{MAX_SEED}, got {seed!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ModelError(f"--out: {out} exists and is not a folder")
    if resume and not out.is_dir():
        raise ModelError(f"--resume: {out} has no checkpoint (manifest.json) to resume")
    features = get_method(method).features
    n = config.n_drones
    n_tables = 1 if train_config.q_sharing == "shared" else n
    check_q_size(n_tables, n_states(config, features), "train")
    params = pack(config, features, "global")
    tc = train_config
    with folder_lock(out):
        q, touched, rows = start_run(out, method, seed, config, tc, n_tables, resume, force)
        start_ep = len(rows)
        config.save_json(out / "config.json")
        log = _LogText()
        if start_ep == 0:  # checkpoint 0: the run's settings are on record from the start
            _checkpoint(out, method, seed, config, tc, 0, n_tables, q, touched, log.upto(rows, 0))
        t0 = time.perf_counter()
        faults = draws_faults(config)  # (making the streams costs ~3 % of an episode)
        for e in range(start_ep, tc.episodes):
            eps = epsilon(e, tc.epsilon_decay, tc.epsilon_min)
            world = world_for(config, stream(seed, "train_maps", e))
            learning = Learning(
                eps, tc.learning_rate, tc.discount, stream(seed, "exploration", e), touched
            )
            res = run_episode(
                config,
                world,
                method,
                policy_rng=stream(seed, "policy", e),
                q=q,
                learning=learning,
                fault_rngs=fault_streams(seed, e) if faults else None,
                params=params,
            )
            m = res.metrics
            row = (e, eps, m["team_return"], m["coverage_pct"], m["victims_pct"])
            rows.append(row)
            if on_episode is not None:
                on_episode(e, row)
            done = e + 1
            if done % tc.checkpoint_every == 0 or done == tc.episodes:
                _checkpoint(
                    out, method, seed, config, tc, done, n_tables, q, touched, log.upto(rows, done)
                )
        wall = time.perf_counter() - t0
    last = rows[-100:]
    final = {
        "team_return": float(np.mean([r[2] for r in last])),
        "coverage_pct": float(np.mean([r[3] for r in last])),
        "victims_pct": float(np.mean([r[4] for r in last])),
        "episodes": len(last),  # (the last 100, or all of a shorter run)
    }
    return TrainResult(
        out=out,
        episodes_done=tc.episodes,
        resumed_from=start_ep,
        wall_seconds=wall,
        final=final,
    )
