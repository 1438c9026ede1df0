"""``stream()`` is numpy's ``Generator(PCG64(SeedSequence(seed, spawn_key)))``, and stays so.

The pinned states below were recorded from the code before ``stream`` went back to building a
plain ``SeedSequence`` (it used a compiled copy of numpy's mixing until then): a change of
any of them means every map, trajectory and result of an older run would change.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from stigmarl.seeding import FAULT_STREAMS, STREAMS, env_streams, fault_streams, stream


def numpy_stream(seed: int, name: str, *keys: int) -> np.random.Generator:
    """The documented construction, written out."""
    ss = np.random.SeedSequence(seed, spawn_key=(STREAMS.index(name), *keys))
    return np.random.Generator(np.random.PCG64(ss))


# (seed, name, keys, PCG64 state, PCG64 inc, first three integers(0, 2**63))
PINNED = [
    (
        0,
        "train_maps",
        (),
        209726722718981422394759158150246685477,
        273096372282096494456322297521699537235,
        [8697063857760222071, 2917695245530671819, 6662434433182091798],
    ),
    (
        1,
        "eval_maps",
        (3,),
        135993557799213135670975341018867203504,
        199006816434791381849385498820036034313,
        [7092600585746957172, 4398271094242789266, 2194247594004511729],
    ),
    (
        42,
        "exploration",
        (7, 11),
        272437336865967352868160456790541069892,
        98339110939002906555221113986520343879,
        [649537417993933497, 3177820530359973499, 3026442654819108541],
    ),
    (
        2**32 - 1,
        "policy",
        (2**32 - 1,),
        111696618047388135172335670407951980971,
        144409999558754884921946455874289189739,
        [4247340941705226275, 3380901664678009811, 325797681621361696],
    ),
    (
        2**40 + 3,
        "comm",
        (),
        271343962072289175570903804605608836854,
        16063462161933851591313567121611861451,
        [7577776612628009846, 3409555473504191974, 6855832068454707259],
    ),
    (
        123456789,
        "env",
        (0, 0, 5),
        175515852984668019722433937038180422131,
        106080749797826772207565985537034509287,
        [8213376364251171410, 601944561288469144, 133612577094168487],
    ),
    (
        7,
        "policy",
        (2**33 + 1,),
        93229882573392053797310881737505312798,
        33270692167830198315485320939891943767,
        [7827720461934245086, 841095374694550242, 4359030561038423570],
    ),
]


@pytest.mark.parametrize(("seed", "name", "keys", "state", "inc", "first"), PINNED)
def test_stream_states_are_pinned(
    seed: int, name: str, keys: tuple[int, ...], state: int, inc: int, first: list[int]
) -> None:
    for gen in (stream(seed, name, *keys), numpy_stream(seed, name, *keys)):
        assert gen.bit_generator.state["state"] == {"state": state, "inc": inc}
        assert gen.integers(0, 2**63, 3).tolist() == first


SEEDS = [0, 1, 5, 4242, 2**31, 2**32 - 1, 2**40 + 3]
KEYS = [(), (0,), (17,), (2**32 - 1,), (3, 4), (7, 0, 9), (2**33 + 1, 2)]


@pytest.mark.parametrize("seed", SEEDS)
def test_stream_is_numpy_seedsequence(seed: int) -> None:
    for name in STREAMS:
        for keys in KEYS:
            ours = stream(seed, name, *keys)
            assert isinstance(ours.bit_generator.seed_seq, np.random.SeedSequence)
            assert ours.bit_generator.seed_seq.spawn_key == (STREAMS.index(name), *keys)
            assert ours.bit_generator.state == numpy_stream(seed, name, *keys).bit_generator.state


def test_streams_are_distinct() -> None:
    firsts = {
        stream(3, name, *keys).integers(0, 2**63)
        for name in STREAMS
        for keys in [(), (0,), (1,), (0, 0)]
    }
    assert len(firsts) == 4 * len(STREAMS)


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


@pytest.mark.parametrize(("seed", "keys"), [(-1, ()), (0, (-1,)), (5, (2, -3))])
def test_stream_seed_and_keys_must_be_non_negative(seed: int, keys: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="non-negative"):
        stream(seed, "env", *keys)


def test_env_streams_spawn_from_the_seed() -> None:
    # maps and comm are children 0 and 1, as before the fault models; their streams follow
    maps, comm, faults = env_streams(11)
    ref_maps, ref_comm, *ref_faults = np.random.SeedSequence(11).spawn(2 + len(FAULT_STREAMS))
    assert maps.bit_generator.state == np.random.PCG64(ref_maps).state
    assert comm.bit_generator.state == np.random.PCG64(ref_comm).state
    assert [f.bit_generator.state for f in faults] == [np.random.PCG64(r).state for r in ref_faults]
    assert len(faults) == len(FAULT_STREAMS) == 5


def test_fault_streams_are_named_streams() -> None:
    got = [g.bit_generator.state for g in fault_streams(4, 2, 7)]
    want = [stream(4, name, 2, 7).bit_generator.state for name in FAULT_STREAMS]
    assert got == want and len({str(s) for s in got}) == len(FAULT_STREAMS)
