"""The kernels' PCG64 (``stigmarl.sim.pcg64``) is numpy's ``Generator.random()`` bit for bit.

The compiled code draws from a ``(4,) uint64`` copy of a generator's state instead of the
Generator itself; these tests hold the draws and the written-back state to numpy's own, and
check that anything but PCG64 is refused with a clear error.
"""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

import stigmarl
from stigmarl.config import preset
from stigmarl.policies import make_policy
from stigmarl.seeding import stream
from stigmarl.sim.episode import run_episode
from stigmarl.sim.maps import generate_world
from stigmarl.sim.pcg64 import next_double, read_state, write_state


@njit
def _draws(st, n):
    out = np.empty(n)
    for i in range(n):
        out[i] = next_double(st)
    return out


@pytest.mark.parametrize("seed", [0, 1, 7, 12345, 2**40 + 3])
def test_draws_and_written_back_state_equal_numpy(seed: int) -> None:
    ours = np.random.default_rng(seed)
    theirs = np.random.default_rng(seed)
    # leave a buffered 32-bit draw in the state: write_state must keep it
    ours.integers(0, 7, dtype=np.int32)
    theirs.integers(0, 7, dtype=np.int32)
    st, saved = read_state(ours)
    assert st.dtype == np.uint64 and st.shape == (4,) and st.flags.writeable
    got = _draws(st, 5000)
    assert got.tobytes() == theirs.random(5000).tobytes()
    write_state(ours, st, saved)
    assert ours.bit_generator.state == theirs.bit_generator.state
    assert ours.integers(0, 2**31, size=8).tolist() == theirs.integers(0, 2**31, size=8).tolist()


def test_many_streams_first_draws_equal_numpy() -> None:
    for k in range(300):
        g = stream(3, "policy", k)
        st, _ = read_state(g)
        assert _draws(st, 3).tobytes() == stream(3, "policy", k).random(3).tobytes()


def test_run_episode_advances_its_generators_as_drawing_directly() -> None:
    """A generator reused across episodes continues where the last episode left it."""
    cfg = preset("smoke")
    world = generate_world(cfg, stream(0, "eval_maps", 0))
    rng = np.random.default_rng(5)
    comm = np.random.default_rng(6)
    run_episode(cfg, world, policy_rng=rng, comm_rng=comm, comm="local", dropout=0.3)
    # random: one draw per drone per step; local links: one draw per pair per step and reset
    n, steps = cfg.n_drones, cfg.max_steps
    ref_policy = np.random.default_rng(5)
    ref_policy.random(n * steps)
    ref_comm = np.random.default_rng(6)
    ref_comm.random(n * (n - 1) // 2 * (steps + 1))
    assert rng.bit_generator.state == ref_policy.bit_generator.state
    assert comm.bit_generator.state == ref_comm.bit_generator.state
    a = run_episode(cfg, world, policy_rng=rng).metrics
    b = run_episode(cfg, world, policy_rng=ref_policy).metrics
    assert a == b


def test_other_bit_generators_are_refused() -> None:
    cfg = preset("smoke")
    world = generate_world(cfg, stream(0, "eval_maps", 0))
    mt = np.random.Generator(np.random.MT19937(0))
    with pytest.raises(ValueError, match="policy_rng: needs a numpy Generator on PCG64.*MT19937"):
        run_episode(cfg, world, policy_rng=mt)
    with pytest.raises(ValueError, match="comm_rng: needs a numpy Generator on PCG64"):
        run_episode(cfg, world, policy_rng=np.random.default_rng(0), comm_rng=mt,
                    comm="local")  # fmt: skip
    env = stigmarl.parallel_env("smoke")
    with pytest.raises(ValueError, match="rng: needs a numpy Generator on PCG64"):
        make_policy("random", env, np.random.Generator(np.random.PCG64DXSM(0)))
    with pytest.raises(ValueError, match="rng: needs a numpy Generator on PCG64"):
        read_state(np.random.RandomState(0))  # type: ignore[arg-type]
