"""Every random stream, spawned from one root seed (SPEC §9).

No global random state is used anywhere: each draw comes from a ``numpy.random.Generator``
made here. A stream is identified by its name and optional integer keys (e.g. the map index),
so ``stream(seed, "eval_maps", k)`` is the same generator in every process and on every
backend.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["FAULT_STREAMS", "STREAMS", "EnvStreams", "env_streams", "fault_streams", "stream"]

STREAMS = (
    "train_maps",
    "eval_maps",
    "exploration",
    "policy",
    "comm",
    "env",
    "vector_env",
    "eval_exploration",
    "detection",
    "false_alarms",
    "failures",
    "delay_jitter",
    "map_corruption",
    "deep_init",
    "deep_env",
    "deep_policy",
    "deep_minibatch",
)
"""Names of the independent streams, in spawn-key order (append only: order is the key)."""


def stream(seed: int, name: str, *keys: int) -> np.random.Generator:
    """The generator of stream ``name`` (and sub-stream ``keys``) under root ``seed``:
    ``Generator(PCG64(SeedSequence(seed, spawn_key=(STREAMS.index(name), *keys))))``."""
    index = _INDEX.get(name) if isinstance(name, str) else None
    if index is None:
        raise ValueError(f"stream: unknown stream {name!r} (choose from {', '.join(STREAMS)})")
    seed = int(seed)
    keys = tuple(map(int, keys))
    if seed < 0 or (keys and min(keys) < 0):
        raise ValueError(f"stream: seed and keys must be non-negative, got {seed}, {keys}")
    ss = np.random.SeedSequence(seed, spawn_key=(index, *keys))
    return np.random.Generator(np.random.PCG64(ss))


_INDEX = {name: i for i, name in enumerate(STREAMS)}

FAULT_STREAMS = ("detection", "false_alarms", "failures", "delay_jitter", "map_corruption")
"""The streams of the fault and sensing models that draw (exponential detection, false
alarms, drone failures, message delay jitter, map corruption), one per model, in the order
every engine takes them."""


def fault_streams(seed: int, *keys: int) -> tuple[np.random.Generator, ...]:
    """The :data:`FAULT_STREAMS` generators under root ``seed`` and sub-stream ``keys``
    (``stream(seed, name, *keys)`` for each)."""
    return tuple(stream(seed, name, *keys) for name in FAULT_STREAMS)


class EnvStreams(NamedTuple):
    """The generators of a PettingZoo env episode (:func:`env_streams`)."""

    maps: np.random.Generator
    comm: np.random.Generator
    faults: tuple[np.random.Generator, ...]
    """One per :data:`FAULT_STREAMS` name, in that order."""


def env_streams(seed: int | None) -> EnvStreams:
    """The PettingZoo env's map, comm and fault-model generators for ``reset(seed=...)``:
    the children 0, 1, 2, ... of ``SeedSequence(seed)``.

    ``None`` draws fresh OS entropy, as Gymnasium does.
    """
    maps, comm, *faults = np.random.SeedSequence(seed).spawn(2 + len(FAULT_STREAMS))

    def gen(ss: np.random.SeedSequence) -> np.random.Generator:
        return np.random.Generator(np.random.PCG64(ss))

    return EnvStreams(gen(maps), gen(comm), tuple(gen(f) for f in faults))
