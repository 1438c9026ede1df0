"""Tabular Q-learning training (SPEC §8–§9) with crash-safe checkpoints and exact resume.

A run is fully determined by (method, seed, env config, train config): every episode ``e``
draws its map from ``stream(seed, "train_maps", e)``, its exploration from
``stream(seed, "exploration", e)`` and its greedy tie-breaks from ``stream(seed, "policy", e)``,
so a run resumed from a checkpoint after episode ``E`` continues exactly where an uninterrupted
run would be, and ends with byte-identical tables, log and manifest.

Output folder::

    manifest.json          commit point of the last checkpoint (format, method, config and
                           its hash, seed, episodes done, sha256 of every array and file)
    model-0005000.npz      Q-tables: only the rows training touched (table, row, values)
    train_log.csv          episode, epsilon, team_return, coverage_pct, victims_pct
    config.json            the resolved env config

A checkpoint writes the model under a new name, then the log, then the manifest, each
atomically (temp file, fsync, rename), and only then deletes the previous model: a crash at
any moment leaves the last good checkpoint readable.
The folder's writing and reading (checkpoints, resume checks, :func:`load_model`) is in
:mod:`stigmarl.checkpoints`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from stigmarl.checkpoints import FORMAT as FORMAT
from stigmarl.checkpoints import FORMAT_VERSION as FORMAT_VERSION
from stigmarl.checkpoints import (
    LOG_COLUMNS,
    N_ACTIONS,
    ModelError,
    QModel,
    _check_resume,
    _checkpoint,
    _LogText,
    _read_log_prefix,
    _read_manifest,
    load_model,
    prepare_out,
)
from stigmarl.config import ConfigError, EnvConfig
from stigmarl.io import remove_stale_temps
from stigmarl.methods import get_method, learned_methods
from stigmarl.rollout import Learning, run_episode
from stigmarl.seeding import stream
from stigmarl.sim.maps import world_for
from stigmarl.sim.params import n_states, pack

__all__ = [
    "LEARNED_METHODS",
    "LOG_COLUMNS",
    "ModelError",
    "QModel",
    "TrainConfig",
    "epsilon",
    "load_model",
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
            if f.type == "float":
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise ConfigError(f"{f.name}: expected a finite number, got {v!r}")
                object.__setattr__(self, f.name, float(v))
        if self.episodes < 1:
            raise ConfigError(f"episodes: must be >= 1, got {self.episodes}")
        if self.checkpoint_every < 1:
            raise ConfigError(f"checkpoint_every: must be >= 1, got {self.checkpoint_every}")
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
        train_config: hyper-parameters.
        out: output folder (see the module docstring).
        resume: continue from the checkpoint in ``out``.
        force: start over in a non-empty ``out``.
        on_episode: called with (episode, log row) after each episode (progress bars).
    """
    import time

    if method not in learned_methods():
        raise ConfigError(
            f"method: {method!r} is not a learned method "
            f"(choose from {', '.join(learned_methods())})"
        )
    if seed < 0:
        raise ConfigError(f"seed: must be non-negative, got {seed}")
    out = Path(out)
    prepare_out(out, resume, force)
    features = get_method(method).features
    params = pack(config, features, "global")
    n = config.n_drones
    n_tables = 1 if train_config.q_sharing == "shared" else n
    n_st = n_states(config, features)
    start_ep = 0
    rows: list[tuple] = []
    if resume:
        remove_stale_temps(out)  # writes cut short when the run was killed
        manifest = _read_manifest(out)
        _check_resume(manifest, method, seed, config, train_config)
        model = load_model(out)
        for old in out.glob("model-*.npz"):  # a kill between manifest and clean-up
            if old.name != manifest["model_file"]:
                old.unlink()
        q, touched = model.q, model.touched
        start_ep = int(manifest["episodes_done"])
        rows = _read_log_prefix(out / "train_log.csv", start_ep, manifest["log_sha256"])
    else:
        q = np.full((n_tables, n_st, N_ACTIONS), train_config.q_init)
        touched = np.zeros((n_tables, n_st), dtype=np.bool_)
        out.mkdir(parents=True, exist_ok=True)
    config.save_json(out / "config.json")
    log = _LogText()
    t0 = time.perf_counter()
    tc = train_config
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
    last = rows[-100:]
    final = {
        "team_return": float(np.mean([r[2] for r in last])),
        "coverage_pct": float(np.mean([r[3] for r in last])),
        "victims_pct": float(np.mean([r[4] for r in last])),
    }
    return TrainResult(
        out=out,
        episodes_done=tc.episodes,
        resumed_from=start_ep,
        wall_seconds=time.perf_counter() - t0,
        final=final,
    )
