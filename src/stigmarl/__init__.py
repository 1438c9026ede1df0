"""stigmarl: decentralised swarm-drone search and rescue with virtual pheromones and MARL."""

from __future__ import annotations

from stigmarl.config import ConfigError, EnvConfig, preset, resolve_config
from stigmarl.env import StigmergyEnv, parallel_env

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "EnvConfig",
    "StigmergyEnv",
    "__version__",
    "env",
    "parallel_env",
    "preset",
    "resolve_config",
]


def env(**kwargs):  # noqa: ANN003, ANN201 - mirrors parallel_env's arguments
    """The AEC version of :func:`parallel_env` (PettingZoo's ``parallel_to_aec``)."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(parallel_env(**kwargs))
