"""MAPPO: one actor shared by every drone, a centralised critic on the global state (issue 13,
item 3).

The actor is IPPO's (:mod:`stigmarl.deep.ippo`): each drone acts on its own observation (the
method's feature set, scaled to ``[0, 1]``) plus a one-hot of its drone id, so the trained
policy runs on local observations only. The critic is used in training only and sees more:
the world's global state, :meth:`stigmarl.vector.VectorEnv.state` (``(11, H, W)``, the four
pheromone layers, obstacles, hazards, coverage, victims found and not, drone counts and
battery, each channel scaled by its upper bound), through a small conv net, and then, with
the drone's own actor inputs, one value per drone:

    state (11, H, W) -> conv 3x3 stride 2 (16) -> ReLU -> conv 3x3 stride 2 (32) -> ReLU
                     -> flatten -> linear (64) -> tanh = z
    [z, obs / obs_high, one_hot(drone id)] -> 64 -> 64 -> value (tanh)

This is the centralised value function ``V(s)`` of MAPPO (Yu et al. 2022, "The Surprising
Effectiveness of PPO in Cooperative Multi-Agent Games"), with their advice to give the value
function both the global and the agent-specific features (their agent-specific global
state); JaxMARL's MAPPO baselines (``baselines/MAPPO``) likewise give every agent a value of
its own on a world state of its own. One value per drone keeps the per-drone rewards, GAE and
samples of IPPO: MAPPO differs from it only by what the critic sees. The convolutions follow
CleanRL's Atari PPO (ReLU, orthogonal weights of gain sqrt(2)); stride 2 twice keeps the
critic small (a 12 x 12 smoke grid becomes 3 x 3, the paper's 40 x 40 becomes 10 x 10).

Actor and critic are trained together, by one Adam on the summed PPO loss (CleanRL; JaxMARL
and the MAPPO authors' code keep two optimisers), on the shared PPO loop
(:func:`stigmarl.deep.ppo.train_learner`: rollouts, named streams, checkpoints and exact
resume as IPPO's), which records every step's global state for the critic; a rollout's
states must fit :data:`stigmarl.deep.ppo.STATE_BUFFER_LIMIT`. Not here: value normalisation
(PopArt, which Yu et al. use), recurrent networks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stigmarl.config import ConfigError, EnvConfig
from stigmarl.deep import ppo
from stigmarl.deep.ppo import (
    LOG_COLUMNS,
    PatchEncoder,
    SharedActor,
    TrainResult,
    check_state_buffer,
    head,
    init_generator,
    layer,
    manifest_train_config,
    train_learner,
    value_mlp,
)

torch = ppo.torch
nn = torch.nn

__all__ = [
    "LOG_COLUMNS",
    "CentralisedActorCritic",
    "Config",
    "TrainResult",
    "build_network",
    "check_fits",
    "train",
]


@dataclass(frozen=True)
class Config(ppo.Config):
    """MAPPO hyper-parameters: the PPO ones (:class:`stigmarl.deep.ppo.Config`, whose
    defaults JaxMARL's MAPPO configs share but for their step size, 2e-3 on MPE) and the
    critic's conv net."""

    critic_channels: int = 16
    """Channels of the critic's first conv layer; the second has twice as many (CleanRL's
    Atari PPO: 32 and 64 on 84 x 84 frames; half of that here, on grids of 12 x 12 to
    40 x 40)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.critic_channels > 1024:
            raise ConfigError(f"critic_channels: must be <= 1024, got {self.critic_channels}")


def state_conv(n_in: int, n_out: int, gen: torch.Generator) -> nn.Conv2d:
    """A 3 x 3 convolution of stride 2 and padding 1 (``ceil(H / 2)`` x ``ceil(W / 2)`` out),
    orthogonal weights of gain sqrt(2), zero bias (CleanRL's Atari PPO)."""
    conv = nn.Conv2d(n_in, n_out, kernel_size=3, stride=2, padding=1)
    nn.init.orthogonal_(conv.weight, math.sqrt(2), generator=gen)
    nn.init.zeros_(conv.bias)
    return conv


class CentralisedActorCritic(SharedActor):
    """IPPO's shared actor and a critic on the global state and the drone's actor inputs
    (module docstring).

    Attributes:
        obs_high: ``(F,) float32`` buffer, the observation space's upper bounds.
        state_high: ``(11, 1, 1) float32`` buffer, the global state's upper bound per channel.
        actor: MLP to ``(5,)`` action logits.
        state_net: the conv net of a global state to its ``(hidden,)`` features.
        value_head: MLP of ``[state features, actor inputs]`` to ``(1,)`` the value (with
            ``state_net``, the critic).
        input_net: for the ``patch`` observation (``patch_radius >= 0``), the critic's own
            conv net of the actor inputs' window (:class:`~stigmarl.deep.ppo.PatchEncoder`),
            whose output the value head reads in their place; else None. The actor has its
            own (:func:`~stigmarl.deep.ppo.head`).
    """

    uses_state = True

    def __init__(
        self,
        obs_high: np.ndarray,
        state_high: np.ndarray,
        n_drones: int,
        hidden: int,
        channels: int,
        seed: int,
        patch_radius: int = -1,
    ) -> None:
        super().__init__(obs_high, n_drones)
        gen = init_generator(seed)
        c, h, w = state_high.shape
        per_channel = np.ascontiguousarray(state_high[:, :1, :1], dtype=np.float32)
        self.register_buffer("state_high", torch.from_numpy(per_channel))
        flat = 2 * channels * -(-h // 4) * -(-w // 4)
        self.state_net = nn.Sequential(
            state_conv(c, channels, gen),
            nn.ReLU(inplace=True),
            state_conv(channels, 2 * channels, gen),
            nn.ReLU(inplace=True),
            nn.Flatten(),
            layer(flat, hidden, math.sqrt(2), gen),
            nn.Tanh(),
        )
        self.input_net = None
        n_x = self.n_inputs
        if patch_radius >= 0:
            self.input_net = PatchEncoder(patch_radius, self.n_inputs, hidden, gen)
            n_x = self.input_net.n_out
        self.value_head = value_mlp(hidden + n_x, hidden, gen)
        self.actor = head("policy", self.n_inputs, hidden, gen, patch_radius)

    def value(
        self, x: torch.Tensor, states: torch.Tensor, state_rows: torch.Tensor
    ) -> torch.Tensor:
        """``(M,)`` the values of the rows ``x (M, F + N)``, row ``m`` a drone of the world
        in state ``states[state_rows[m]]`` (``states`` a ``(S, 11, H, W)`` tensor or the
        rollout's :class:`~stigmarl.deep.ppo.StateBuffer`). The conv net runs once per
        distinct state of the rows, not once per drone."""
        distinct, row_of = torch.unique(state_rows, return_inverse=True)
        z = self.state_net(states[distinct].div_(self.state_high))  # (scaled in its copy)
        if self.input_net is not None:
            x = self.input_net(x)
        return self.value_head(torch.cat([z[row_of], x], dim=-1))[:, 0]


def check_fits(method: str, config: EnvConfig, train_config: Config) -> None:
    """One-line :class:`ConfigError` unless a run of ``train_config`` on ``config`` fits the
    memory limits (its rollout, :func:`~stigmarl.deep.ppo.check_fits`, and the rollout's
    global states, :func:`~stigmarl.deep.ppo.check_state_buffer`); what a protocol or study
    checks before it plans any job."""
    check_state_buffer(config, train_config)  # (first: it names a world too large for any)
    ppo.check_fits(method, config, train_config)


def build_network(manifest: dict[str, Any]) -> CentralisedActorCritic:
    """The network of a checkpoint's manifest (weights as at initialisation)."""
    from stigmarl.vector import vector_env

    cfg = EnvConfig.from_dict(manifest["config"])
    tc = manifest_train_config(Config, manifest)
    env = vector_env(cfg, 1, manifest["features"])
    return CentralisedActorCritic(
        env.single_observation_space.high,
        env.state_space.high[0],
        cfg.n_drones,
        tc.hidden,
        tc.critic_channels,
        manifest["seed"],
        env.params.patch_radius,
    )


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
    """Train MAPPO for ``method`` (a deep registry row with this learner) into ``out``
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
