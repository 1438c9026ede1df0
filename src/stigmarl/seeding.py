"""Every random stream, spawned from one root seed (SPEC §9).

No global random state is used anywhere: each draw comes from a ``numpy.random.Generator``
made here. A stream is identified by its name and optional integer keys (e.g. the map index),
so ``stream(seed, "eval_maps", k)`` is the same generator in every process and on every
backend.
"""

from __future__ import annotations

import numpy as np

__all__ = ["STREAMS", "env_streams", "stream"]

STREAMS = (
    "train_maps",
    "eval_maps",
    "exploration",
    "policy",
    "comm",
    "env",
    "vector_env",
    "eval_exploration",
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


def env_streams(seed: int | None) -> tuple[np.random.Generator, np.random.Generator]:
    """The PettingZoo env's (map, comm) generators for ``reset(seed=...)``.

    ``None`` draws fresh OS entropy, as Gymnasium does.
    """
    root = np.random.SeedSequence(seed)
    maps, comm = root.spawn(2)
    return np.random.Generator(np.random.PCG64(maps)), np.random.Generator(np.random.PCG64(comm))
