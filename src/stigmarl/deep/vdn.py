"""VDN: IQL's shared Q-network trained on the team reward through the sum of the drones'
values, ``Q_tot = sum_i Q_i`` (Sunehag et al. 2018; issue 13, item 3).

The loop, the buffer of joint transitions, the failed-drone masks, checkpoints and exact
resume are QMIX's (:mod:`stigmarl.deep.qmix`, whose docstring describes them): VDN is that
learner with :class:`~stigmarl.deep.qmix.VDNMixer` for a mixer, which has no weights and
reads no global state (so its buffer stores none). This module only gives the registry row
``vdn`` a learner whose ``Config`` is its own, without the QMIX mixer's sizes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from stigmarl.config import EnvConfig
from stigmarl.deep.qmix import (
    LOG_COLUMNS,
    FactorisedConfig,
    QMixNetwork,
    TrainResult,
    build_factorised,
    check_fits,
    train_factorised,
)

__all__ = ["LOG_COLUMNS", "Config", "TrainResult", "build_network", "check_fits", "train"]
# check_fits: QMIX's, which reads the mixer off the config (VDN's replay holds no states)


@dataclass(frozen=True)
class Config(FactorisedConfig):
    """VDN hyper-parameters: the ones QMIX shares (:class:`~stigmarl.deep.qmix.
    FactorisedConfig`; EPyMARL's ``vdn.yaml`` has QMIX's values but the mixer)."""

    mixer: ClassVar[str] = "vdn"


def build_network(manifest: dict[str, Any]) -> QMixNetwork:
    """The VDN network of a checkpoint's manifest (weights as at initialisation)."""
    return build_factorised(Config, manifest)


def train(
    method: str,
    seed: int,
    config: EnvConfig,
    train_config: Config,
    out: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    on_iteration: Callable[[int, int, tuple], None] | None = None,
) -> TrainResult:
    """Train VDN for ``method`` into ``out`` (arguments as
    :func:`stigmarl.deep.qmix.train_factorised`)."""
    return train_factorised(
        __name__,
        method,
        seed,
        config,
        train_config,
        out,
        resume=resume,
        force=force,
        on_iteration=on_iteration,
    )
