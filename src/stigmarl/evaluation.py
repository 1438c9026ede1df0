"""The evaluation protocol of SPEC §9–§10: greedy policies on the fixed evaluation maps.

Evaluation map ``k`` is ``world_for(config, stream(eval_seed, "eval_maps", k))``: the same maps
for every method and run seed (paired comparison), from a stream disjoint from the training
maps'. Run ``(run_seed s, map_index k)`` draws its policy tie-breaks / noise from
``stream(eval_seed, "policy", s, k)``, its link failures from ``stream(eval_seed, "comm",
s, k)`` and, for a learned method with ``eval_epsilon > 0``, its exploration from
``stream(eval_seed, "eval_exploration", s, k)``. For a learned method the run seed ``s`` is
the model's training seed; for a rule-based one it is a policy seed (``0 .. seeds - 1``).
A deep method (:mod:`stigmarl.deep`) runs on the same maps and streams, its policy sampling
from the run's ``policy`` stream (:mod:`stigmarl.deep.rollout`).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from stigmarl.config import ConfigError, EnvConfig
from stigmarl.io import atomic_write_text, save_npz
from stigmarl.methods import get_method, method_names
from stigmarl.rollout import run_episode
from stigmarl.seeding import fault_streams, stream
from stigmarl.sim.comm import Comm
from stigmarl.sim.maps import world_for
from stigmarl.sim.metrics import FAULT_METRICS, METRIC_NAMES
from stigmarl.sim.params import pack
from stigmarl.training import LEARNED_METHODS, QModel

if TYPE_CHECKING:
    from stigmarl.deep.checkpoints import DeepModel

__all__ = [
    "METHODS",
    "OLD_COLUMNS",
    "RECORD_COLUMNS",
    "RULE_METHODS",
    "EvalResult",
    "RunStreams",
    "eval_world",
    "evaluate",
    "record_columns",
    "run_streams",
]

RULE_METHODS = ("random", "frontier", "stigmergy")
"""The paper's methods that need no trained model (SPEC §8); the registry
(:mod:`stigmarl.methods`) lists every registered method."""
METHODS = RULE_METHODS + LEARNED_METHODS
"""The paper's methods."""
RECORD_COLUMNS = ("method", "run_seed", "map_index", "comm", "dropout", *METRIC_NAMES)
"""Columns of ``episodes.csv``, one row per run (SPEC §10), before the fault-model metrics of
a run that has them (:func:`record_columns`). ``run_seed`` and ``map_index`` were
named ``train_seed`` and ``map_seed`` in earlier files (:data:`OLD_COLUMNS`)."""
OLD_COLUMNS = {"train_seed": "run_seed", "map_seed": "map_index"}
"""Earlier names of renamed ``episodes.csv`` columns (old name -> current name)."""


def record_columns(records: Sequence[dict]) -> tuple[str, ...]:
    """The columns of ``episodes.csv`` for ``records``: :data:`RECORD_COLUMNS`, then the
    fault-model metrics (:data:`~stigmarl.sim.metrics.FAULT_METRICS`) that any record has."""
    extra = [k for k in FAULT_METRICS if any(k in r for r in records)]
    return (*RECORD_COLUMNS, *extra)


def eval_world(config: EnvConfig, eval_seed: int, k: int):
    """Evaluation map ``k`` under ``eval_seed``."""
    return world_for(config, stream(eval_seed, "eval_maps", k))


class RunStreams(NamedTuple):
    """The generators of one evaluation run."""

    policy: np.random.Generator
    comm: np.random.Generator
    exploration: np.random.Generator
    faults: tuple[np.random.Generator, ...]
    """One per :data:`~stigmarl.seeding.FAULT_STREAMS` name."""


def run_streams(eval_seed: int, run_seed: int, map_index: int) -> RunStreams:
    """The generators of evaluation run ``(run_seed, map_index)``: the one place
    ``evaluate``, ``run`` and ``replay`` get a run's streams from."""
    return RunStreams(
        stream(eval_seed, "policy", run_seed, map_index),
        stream(eval_seed, "comm", run_seed, map_index),
        stream(eval_seed, "eval_exploration", run_seed, map_index),
        fault_streams(eval_seed, run_seed, map_index),
    )


@dataclass
class EvalResult:
    """Records of evaluation runs.

    Attributes:
        records: one dict per run with the :data:`RECORD_COLUMNS` (DataFrame-ready:
            ``pandas.DataFrame(result.records)``).
        curves: ``(runs, max_steps) float64`` coverage % after every step, row-aligned.
    """

    records: list[dict]
    curves: np.ndarray

    def extend(self, other: EvalResult) -> None:
        """Append another result's runs."""
        self.records.extend(other.records)
        self.curves = (
            np.concatenate([self.curves, other.curves]) if len(self.curves) else other.curves
        )

    def csv_text(self) -> str:
        """``episodes.csv`` content (floats written exactly, with ``repr``; None empty)."""
        columns = record_columns(self.records)
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(columns)
        for rec in self.records:
            writer.writerow(
                [repr(v) if isinstance(v, float) else v for v in (rec[c] for c in columns)]
            )
        return buf.getvalue()

    def save(self, out: str | Path) -> list[Path]:
        """Write ``episodes.csv`` and ``curves.npz`` (``coverage`` ``(runs, steps)``)."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        return [
            atomic_write_text(out / "episodes.csv", self.csv_text()),
            save_npz(out / "curves.npz", {"coverage": self.curves}),
        ]


def evaluate(
    method: str,
    config: EnvConfig,
    *,
    model: QModel | DeepModel | None = None,
    maps: int = 30,
    eval_seed: int = 0,
    seeds: Sequence[int] | None = None,
    comm: Comm | str = "global",
    dropout: float | None = None,
    on_run: Callable[[dict], None] | None = None,
) -> EvalResult:
    """Run ``method`` on evaluation maps ``0 .. maps - 1`` (a learned method greedily, or
    epsilon-greedily with the config's ``eval_epsilon``).

    Args:
        method: a registered method (:func:`stigmarl.methods.method_names`); a learned
            or deep method needs ``model`` (a :class:`QModel` or a
            :class:`~stigmarl.deep.checkpoints.DeepModel`).
        config: env config (must match the model's).
        maps: number of evaluation maps.
        eval_seed: root seed of the evaluation maps and run streams.
        seeds: the run seeds (policy seeds) of a rule-based method (default ``[0]``); ignored
            for a learned one, whose run seed is the model's training seed.
        comm: the comm setting of the evaluation (SPEC §6), a
            :class:`~stigmarl.sim.comm.Comm` or a mode name with ``dropout`` (default 0).
        on_run: called with each record as it finishes (progress bars).
    """
    if method not in method_names():
        raise ConfigError(
            f"method: unknown method {method!r} (choose from {', '.join(method_names())})"
        )
    row = get_method(method)
    if maps < 1:
        raise ConfigError(f"maps: must be >= 1, got {maps}")
    try:
        comm_value = Comm.of(comm, dropout)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if eval_seed < 0:
        raise ConfigError(f"seed: must be non-negative, got {eval_seed}")
    if row.trained:
        if model is None:
            raise ConfigError(f"model: method {method!r} needs a trained model (--model DIR)")
        model.check_for(method, config)
        run_seeds: Iterable[int] = [model.run_seed]
        features, q = row.features, getattr(model, "q", None)
    else:
        if model is not None:
            raise ConfigError(f"model: method {method!r} takes no model")
        run_seeds = [0] if seeds is None else list(seeds)
        if any(s < 0 for s in run_seeds):
            raise ConfigError("seeds: policy seeds must be non-negative")
        features, q = "hybrid", None
    params = pack(config, features, comm_value)
    records: list[dict] = []
    curves = []
    for s in run_seeds:
        for k in range(maps):
            streams = run_streams(eval_seed, s, k)
            world = eval_world(config, eval_seed, k)
            if row.deep:
                from stigmarl.deep.rollout import run_episode as run_deep

                res = run_deep(
                    model,
                    config,
                    world,
                    policy_rng=streams.policy,
                    comm_rng=streams.comm,
                    fault_rngs=streams.faults,
                    comm=comm_value,
                )
            else:
                res = run_episode(
                    config,
                    world,
                    row,
                    policy_rng=streams.policy,
                    comm_rng=streams.comm,
                    explore_rng=streams.exploration,
                    fault_rngs=streams.faults,
                    comm=comm_value,
                    q=q,
                    params=params,
                )
            rec = {
                "method": method,
                "run_seed": s,
                "map_index": k,
                **comm_value.as_dict(),
                **res.metrics,
            }
            records.append(rec)
            curves.append(res.coverage_curve)
            if on_run is not None:
                on_run(rec)
    return EvalResult(records=records, curves=np.stack(curves))
