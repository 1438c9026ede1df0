"""stigmarl: decentralised swarm-drone search and rescue with virtual pheromones and MARL."""

from __future__ import annotations

__version__ = "0.1.0"

from stigmarl import _jitcache  # noqa: E402

_jitcache.configure()  # before any kernel module is imported

from stigmarl.config import ConfigError, EnvConfig, preset, resolve_config  # noqa: E402
from stigmarl.env import StigmergyEnv, parallel_env  # noqa: E402
from stigmarl.errors import NoLiveEpisode  # noqa: E402
from stigmarl.vector import VectorEnv, vector_env  # noqa: E402

__all__ = [
    "ConfigError",
    "EnvConfig",
    "NoLiveEpisode",
    "StigmergyEnv",
    "VectorEnv",
    "__version__",
    "env",
    "parallel_env",
    "preset",
    "resolve_config",
    "vector_env",
]


def env(**kwargs):  # noqa: ANN003, ANN201 - mirrors parallel_env's arguments
    """The AEC version of :func:`parallel_env` (PettingZoo's ``parallel_to_aec``)."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(parallel_env(**kwargs))
