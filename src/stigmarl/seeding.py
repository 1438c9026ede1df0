"""Every random stream, spawned from one root seed (SPEC §9).

No global random state is used anywhere: each draw comes from a ``numpy.random.Generator``
made here. A stream is identified by its name and optional integer keys (e.g. the map index),
so ``stream(seed, "eval_maps", k)`` is the same generator in every process and on every
backend.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.random.bit_generator import ISpawnableSeedSequence

__all__ = ["STREAMS", "env_streams", "stream"]

STREAMS = ("train_maps", "eval_maps", "exploration", "policy", "comm", "env")
"""Names of the independent streams, in spawn-key order (append only: order is the key)."""


def stream(seed: int, name: str, *keys: int) -> np.random.Generator:
    """The generator of stream ``name`` (and sub-stream ``keys``) under root ``seed``.

    It is ``Generator(PCG64(SeedSequence(seed, spawn_key=(STREAMS.index(name), *keys))))``;
    for 32-bit seeds and keys its ``bit_generator.seed_seq`` is a faster stand-in for that
    ``SeedSequence`` (same state, same ``spawn``), not a ``SeedSequence`` instance.
    """
    index = _INDEX.get(name) if isinstance(name, str) else None
    if index is None:
        raise ValueError(f"stream: unknown stream {name!r} (choose from {', '.join(STREAMS)})")
    seed = int(seed)
    keys = tuple(map(int, keys))
    if seed < 0 or (keys and min(keys) < 0):
        raise ValueError(f"stream: seed and keys must be non-negative, got {seed}, {keys}")
    spawn_key = (index, *keys)
    if seed <= _MASK32 and all(k <= _MASK32 for k in keys):
        ss = _StreamSeed(seed, spawn_key)  # the same SeedSequence, ~6x faster to seed with
    else:
        ss = np.random.SeedSequence(seed, spawn_key=spawn_key)
    return np.random.Generator(np.random.PCG64(ss))


_INDEX = {name: i for i, name in enumerate(STREAMS)}
_MASK32 = 0xFFFFFFFF


class _StreamSeed(ISpawnableSeedSequence):
    """``numpy.random.SeedSequence(entropy, spawn_key=spawn_key)`` for 32-bit entropy and keys.

    A training run makes three streams per episode, and building a ``SeedSequence`` is most
    of a stream's cost. This gives ``PCG64`` the very words ``SeedSequence.generate_state(4,
    uint64)`` gives (numpy's mixing algorithm, compiled: :func:`_pcg64_seed_words`; a test
    compares the two), so the generator is the same. Anything else (``spawn``, ``entropy``,
    other ``generate_state`` calls, ...) goes to a real ``SeedSequence``, built when first
    needed.
    """

    def __init__(self, entropy: int, spawn_key: tuple[int, ...]) -> None:
        self._entropy = entropy
        self._spawn_key = spawn_key
        self._real: np.random.SeedSequence | None = None

    def _seq(self) -> np.random.SeedSequence:
        if self._real is None:
            self._real = np.random.SeedSequence(self._entropy, spawn_key=self._spawn_key)
        return self._real

    def generate_state(self, n_words, dtype=np.uint32):  # noqa: ANN001, ANN201 - numpy's API
        if n_words == 4 and np.dtype(dtype) == np.uint64:
            words = np.zeros(4 + len(self._spawn_key), dtype=np.uint32)  # entropy padded to 4
            words[0] = self._entropy
            words[4:] = self._spawn_key
            return _pcg64_seed_words(words)
        return self._seq().generate_state(n_words, dtype)

    def spawn(self, n_children):  # noqa: ANN001, ANN201 - numpy's API
        return self._seq().spawn(n_children)

    def __getattr__(self, name: str):  # noqa: ANN204 - entropy, spawn_key, pool, state, ...
        if name.startswith("__") or name in ("_entropy", "_spawn_key", "_real"):
            raise AttributeError(name)
        return getattr(self._seq(), name)

    def __repr__(self) -> str:
        return repr(self._seq())


_M32 = np.uint64(_MASK32)
_INIT_A, _MULT_A = np.uint64(0x43B0D7E5), np.uint64(0x931E8875)
_INIT_B, _MULT_B = np.uint64(0x8B51F9DD), np.uint64(0x58F38DED)
_MIX_L, _MIX_R = np.uint64(0xCA01F9DD), np.uint64(0x4973F715)
_SHIFT = np.uint64(16)


@njit(cache=True, inline="always")
def _hashmix(value, hash_const):
    value = value ^ hash_const[0]
    hash_const[0] = (hash_const[0] * _MULT_A) & _M32
    value = (value * hash_const[0]) & _M32
    return value ^ (value >> _SHIFT)


@njit(cache=True, inline="always")
def _mix(x, y):
    result = ((_MIX_L * x) - (_MIX_R * y)) & _M32
    return result ^ (result >> _SHIFT)


@njit(cache=True)
def _pcg64_seed_words(entropy: np.ndarray) -> np.ndarray:
    """``SeedSequence.generate_state(4, uint64)`` of the assembled 32-bit ``entropy`` words
    (numpy's algorithm: 4-word pool, ``mix_entropy``, then 8 hashed 32-bit words paired
    little-endian), in uint64 arithmetic masked to 32 bits."""
    pool = np.zeros(4, dtype=np.uint64)
    hash_const = np.full(1, _INIT_A, dtype=np.uint64)
    n = entropy.shape[0]
    for i in range(4):
        pool[i] = _hashmix(np.uint64(entropy[i]) if i < n else np.uint64(0), hash_const)
    for src in range(4):
        for dst in range(4):
            if src != dst:
                pool[dst] = _mix(pool[dst], _hashmix(pool[src], hash_const))
    for src in range(4, n):
        for dst in range(4):
            pool[dst] = _mix(pool[dst], _hashmix(np.uint64(entropy[src]), hash_const))
    out = np.zeros(4, dtype=np.uint64)
    mult = _INIT_B
    for i in range(8):
        value = pool[i % 4] ^ mult
        mult = (mult * _MULT_B) & _M32
        value = (value * mult) & _M32
        value = value ^ (value >> _SHIFT)
        out[i // 2] |= value << np.uint64(32 * (i % 2))
    return out


def env_streams(seed: int | None) -> tuple[np.random.Generator, np.random.Generator]:
    """The PettingZoo env's (map, comm) generators for ``reset(seed=...)``.

    ``None`` draws fresh OS entropy, as Gymnasium does.
    """
    root = np.random.SeedSequence(seed)
    maps, comm = root.spawn(2)
    return np.random.Generator(np.random.PCG64(maps)), np.random.Generator(np.random.PCG64(comm))
