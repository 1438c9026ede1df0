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
from stigmarl.policies.kernels import random_actions
from stigmarl.rollout import run_episode
from stigmarl.seeding import stream
from stigmarl.sim.engine import Engine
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


def test_one_generator_passed_as_two_streams_draws_as_one() -> None:
    """policy_rng is comm_rng: the draws interleave in the generator as the kernel makes them
    (n_pairs at reset, then per step n random actions and n_pairs link draws)."""
    cfg = preset("smoke")
    world = generate_world(cfg, stream(0, "eval_maps", 0))
    g = np.random.default_rng(5)
    run_episode(cfg, world, policy_rng=g, comm_rng=g, comm="local", dropout=0.3)
    n, steps = cfg.n_drones, cfg.max_steps
    ref = np.random.default_rng(5)
    ref.random(n * (n - 1) // 2 + steps * (n + n * (n - 1) // 2))
    assert g.bit_generator.state == ref.bit_generator.state
    # the same episode stepped by the Engine, which draws its links from the generator
    # itself, with the random actions drawn from it in between
    h = np.random.default_rng(5)
    fast = run_episode(cfg, world, policy_rng=h, comm_rng=h, comm="local", dropout=0.3, trace=True)
    g2 = np.random.default_rng(5)
    eng = Engine(cfg, comm="local", dropout=0.3)
    eng.reset(world, g2)
    actions = np.zeros(n, dtype=np.int64)
    for t in range(steps):
        st, saved = read_state(g2)
        random_actions(n, st, actions)
        write_state(g2, st, saved)
        assert actions.tolist() == fast.actions[t].tolist(), f"step {t}"
        eng.step(actions)
    assert eng.metrics()["coverage_pct"] == fast.metrics["coverage_pct"]
    assert g2.bit_generator.state == h.bit_generator.state


def test_other_bit_generators_are_refused() -> None:
    cfg = preset("smoke")
    world = generate_world(cfg, stream(0, "eval_maps", 0))
    mt = np.random.Generator(np.random.MT19937(0))
    with pytest.raises(ValueError, match="policy_rng: needs a numpy Generator on PCG64.*MT19937"):
        run_episode(cfg, world, policy_rng=mt)
    with pytest.raises(ValueError, match="comm_rng: needs a numpy Generator on PCG64"):
        run_episode(cfg, world, policy_rng=np.random.default_rng(0), comm_rng=mt, comm="local")
    env = stigmarl.parallel_env("smoke")
    with pytest.raises(ValueError, match="rng: needs a numpy Generator on PCG64"):
        make_policy("random", env, np.random.Generator(np.random.PCG64DXSM(0)))
    with pytest.raises(ValueError, match="rng: needs a numpy Generator on PCG64"):
        read_state(np.random.RandomState(0))  # type: ignore[arg-type]
