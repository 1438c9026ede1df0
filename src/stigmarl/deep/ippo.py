"""IPPO: independent PPO with one actor-critic shared by every drone (issue 13, item 3).

Each drone acts on its own observation (the method's feature set from the vector env,
scaled to ``[0, 1]``) plus a one-hot of its drone id; one actor and one critic MLP are
shared by all drones, and every drone's transitions are PPO samples of their own (de Witt et
al. 2020, "Is independent learning all you need in the StarCraft multi-agent challenge?";
JaxMARL's and EPyMARL's IPPO share parameters the same way). The critic sees what the actor
sees: the drone's observation and id.

The training loop, its rollouts, streams, checkpoints and exact resume are the PPO loop the
deep learners share (:func:`stigmarl.deep.ppo.train_learner`); this module gives its network.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from stigmarl.config import EnvConfig
from stigmarl.deep.ppo import (
    LOG_COLUMNS,
    Config,
    SharedActor,
    TrainResult,
    check_fits,
    head,
    init_generator,
    manifest_train_config,
    train_learner,
)

if TYPE_CHECKING:
    import torch

__all__ = [
    "LOG_COLUMNS",
    "ActorCritic",
    "Config",
    "TrainResult",
    "build_network",
    "check_fits",
    "train",
]
# check_fits: the PPO loop's (the rollout's memory; IPPO keeps no global states)

# IPPO's hyper-parameters and log are the shared PPO ones: Config, LOG_COLUMNS


class ActorCritic(SharedActor):
    """The shared actor and critic: ``[obs / obs_high, one_hot(drone id)]`` -> 64 -> 64 -> out
    (for the ``patch`` observation, ``patch_radius >= 0``, each behind a conv net of its own:
    :func:`~stigmarl.deep.ppo.head`).

    Attributes:
        obs_high: ``(F,) float32`` buffer, the observation space's upper bounds.
        actor: to ``(5,)`` action logits; critic: to ``(1,)`` the value.
    """

    def __init__(
        self, obs_high: np.ndarray, n_drones: int, hidden: int, seed: int, patch_radius: int = -1
    ) -> None:
        super().__init__(obs_high, n_drones)
        gen = init_generator(seed)
        self.critic = head("value", self.n_inputs, hidden, gen, patch_radius)
        self.actor = head("policy", self.n_inputs, hidden, gen, patch_radius)

    def value(self, x: torch.Tensor, states: None, state_rows: None) -> torch.Tensor:
        """``(M,)`` the values of the actor inputs ``x (M, F + N)`` (no global state: IPPO's
        critic sees what its actor sees)."""
        return self.critic(x)[:, 0]


def build_network(manifest: dict[str, Any]) -> ActorCritic:
    """The network of a checkpoint's manifest (weights as at initialisation)."""
    from stigmarl.vector import vector_env

    cfg = EnvConfig.from_dict(manifest["config"])
    tc = manifest_train_config(Config, manifest)
    env = vector_env(cfg, 1, manifest["features"])
    high = env.single_observation_space.high
    return ActorCritic(high, cfg.n_drones, tc.hidden, manifest["seed"], env.params.patch_radius)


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
    """Train IPPO for ``method`` (a deep registry row with this learner) into ``out``
    (arguments as :func:`stigmarl.deep.ppo.train_learner`)."""
    return train_learner(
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
