"""``stream()`` gives exactly numpy's ``Generator(PCG64(SeedSequence(seed, spawn_key)))``.

``stream`` seeds PCG64 from a compiled copy of numpy's SeedSequence mixing (it is built three
times per training episode); these tests hold it to numpy's own on many seeds and keys, and
check that the rest of the SeedSequence interface behaves like numpy's.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from stigmarl.seeding import STREAMS, _StreamSeed, stream


def numpy_stream(seed: int, name: str, *keys: int) -> np.random.Generator:
    ss = np.random.SeedSequence(seed, spawn_key=(STREAMS.index(name), *keys))
    return np.random.Generator(np.random.PCG64(ss))


SEEDS = [0, 1, 2, 5, 99, 4242, 2**16, 2**31 - 1, 2**31, 2**32 - 1]
KEYS = [(), (0,), (1,), (17,), (4999,), (123456,), (2**32 - 1,), (0, 0), (3, 4), (7, 0, 9)]


@pytest.mark.parametrize("seed", SEEDS)
def test_stream_equals_numpy_seedsequence(seed: int) -> None:
    for name in STREAMS:
        for keys in KEYS:
            ours = stream(seed, name, *keys)
            assert isinstance(ours.bit_generator.seed_seq, _StreamSeed)
            assert ours.bit_generator.state == numpy_stream(seed, name, *keys).bit_generator.state


def test_stream_equals_numpy_on_random_inputs() -> None:
    rng = np.random.default_rng(0)
    for _ in range(300):
        seed = int(rng.integers(0, 2**32))
        keys = tuple(int(k) for k in rng.integers(0, 2**32, size=int(rng.integers(0, 4))))
        name = STREAMS[int(rng.integers(len(STREAMS)))]
        assert stream(seed, name, *keys).random(3).tolist() == \
            numpy_stream(seed, name, *keys).random(3).tolist()  # fmt: skip


@pytest.mark.parametrize(("seed", "keys"), [(2**32, (1,)), (2**40 + 3, ()), (5, (2**32,)),
                                            (1, (2**33 + 1, 2))])  # fmt: skip
def test_wide_seeds_and_keys_use_numpy_seedsequence(seed: int, keys: tuple[int, ...]) -> None:
    ours = stream(seed, "policy", *keys)
    assert isinstance(ours.bit_generator.seed_seq, np.random.SeedSequence)
    assert ours.random(4).tolist() == numpy_stream(seed, "policy", *keys).random(4).tolist()


def test_stream_seed_sequence_interface_is_numpys() -> None:
    ours = stream(3, "exploration", 11).bit_generator.seed_seq
    real = np.random.SeedSequence(3, spawn_key=(STREAMS.index("exploration"), 11))
    assert ours.entropy == real.entropy
    assert ours.spawn_key == real.spawn_key
    assert ours.state == real.state
    assert ours.generate_state(6).tolist() == real.generate_state(6).tolist()
    assert ours.generate_state(4, np.uint64).tolist() == real.generate_state(4, np.uint64).tolist()
    assert [c.spawn_key for c in ours.spawn(2)] == [c.spawn_key for c in real.spawn(2)]
    # spawning from the generator gives numpy's children (and counts them like numpy)
    gen, ref = stream(8, "comm", 2), numpy_stream(8, "comm", 2)
    for _ in range(2):
        for a, b in zip(gen.spawn(2), ref.spawn(2), strict=True):
            assert a.random() == b.random()


def test_stream_generators_copy_and_pickle() -> None:
    gen = stream(4, "policy", 9)
    gen.random(3)
    for clone in (copy.deepcopy(gen), pickle.loads(pickle.dumps(gen))):
        assert clone.random(5).tolist() == copy.deepcopy(gen).random(5).tolist()
    assert pickle.loads(pickle.dumps(gen)).bit_generator.seed_seq.spawn_key == (3, 9)


def test_stream_name_must_be_a_known_string() -> None:
    for bad in ("nope", ["env"], 3):
        with pytest.raises(ValueError, match="unknown stream"):
            stream(0, bad)
