"""The PPO loop's minibatches (``stigmarl.deep.ppo.minibatches``): IPPO's samples permuted as
CleanRL's, a state critic's grouped by world-step; and the deep learners' ranges of values."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from stigmarl.cli import main  # noqa: E402
from stigmarl.config import ConfigError, preset  # noqa: E402
from stigmarl.deep import ppo  # noqa: E402
from stigmarl.deep.ppo import minibatches  # noqa: E402


def test_without_states_the_samples_are_permuted_and_cut_in_equal_slices():
    rng, ref = np.random.default_rng(5), np.random.default_rng(5)
    mbs = minibatches(rng, 10, 4, None)
    perm = ref.permutation(10)
    # ceil(10 / 4) = 3 samples a minibatch, the last one short: CleanRL's slicing
    assert [mb.tolist() for mb in mbs] == [
        perm[0:3].tolist(),
        perm[3:6].tolist(),
        perm[6:9].tolist(),
        perm[9:].tolist(),
    ]


@pytest.mark.parametrize("n_minibatches", [1, 2, 3, 4, 7])
def test_with_states_a_minibatch_holds_whole_world_steps(n_minibatches):
    # 6 world-steps (0..5, step 3 has no drone left flying), 1-3 samples each
    rows = torch.tensor([0, 0, 0, 1, 1, 2, 4, 4, 4, 5, 0, 2])
    mbs = minibatches(np.random.default_rng(1), len(rows), n_minibatches, rows)
    everything = torch.cat(mbs).sort().values
    assert everything.tolist() == list(range(len(rows)))  # every sample once
    steps = [set(rows[mb].tolist()) for mb in mbs]
    for a in range(len(steps)):
        for b in range(a + 1, len(steps)):
            assert not steps[a] & steps[b]  # no world-step split between minibatches
    per_mb = -(-5 // n_minibatches)  # 5 world-steps with samples
    assert all(len(s) <= per_mb for s in steps)
    assert len(mbs) == -(-5 // per_mb)
    for mb in mbs:  # within a minibatch, the samples of a world-step in their own order
        for step in set(rows[mb].tolist()):
            mine = mb[rows[mb] == step]
            assert mine.tolist() == sorted(mine.tolist())


def test_with_states_the_order_is_the_streams():
    rows = torch.arange(20) // 3
    a = minibatches(np.random.default_rng(9), 20, 4, rows)
    b = minibatches(np.random.default_rng(9), 20, 4, rows)
    c = minibatches(np.random.default_rng(10), 20, 4, rows)
    assert [m.tolist() for m in a] == [m.tolist() for m in b]
    assert [m.tolist() for m in a] != [m.tolist() for m in c]


@pytest.mark.parametrize("learner", ["ippo", "mappo"])
def test_rollout_values_are_the_per_step_values(learner):
    # a short rollout of 3 smoke worlds; more steps than a chunk holds, so that chunks of
    # VALUE_CHUNK_STATES // 3 world-steps and the short last one are all used
    from stigmarl.config import preset
    from stigmarl.deep import ippo, mappo
    from stigmarl.deep.ppo import VALUE_CHUNK_STATES, rollout_values
    from stigmarl.vector import vector_env

    config = preset("smoke")
    B, N, T = 3, config.n_drones, 2 * (VALUE_CHUNK_STATES // 3) + 5
    env = vector_env(config, B, "hybrid", seed=0)
    high = env.single_observation_space.high
    if learner == "ippo":
        net = ippo.ActorCritic(high, N, 64, 0)
    else:
        net = mappo.CentralisedActorCritic(high, env.state_space.high[0], N, 64, 16, seed=0)
    ids = torch.arange(N).repeat(B)
    worlds = torch.arange(B).repeat_interleave(N)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    x_buf = torch.zeros((T, B * N, len(high) + N))
    shape = env.state_space.shape[1:]
    state_buf = ppo.StateBuffer(T, B, shape, N) if net.uses_state else None
    per_step = torch.zeros((T, B * N))
    with torch.no_grad():
        for t in range(T):  # (smoke episodes are shorter: the worlds reset themselves)
            x_buf[t] = net.inputs(torch.from_numpy(obs.reshape(B * N, -1)), ids)
            if state_buf is None:
                per_step[t] = net.value(x_buf[t], None, None)
            else:
                states = env.state()
                state_buf.put(t, states)
                per_step[t] = net.value(x_buf[t], torch.from_numpy(states), worlds)
            obs = env.step(rng.integers(0, 5, (B, N))).obs
        batched = torch.full((T, B * N), float("nan"))
        rollout_values(net, x_buf, state_buf, worlds, out=batched)
    assert torch.allclose(batched, per_step, rtol=0, atol=1e-5)  # (batched kernels' rounding)
    assert len(set(batched[-1].tolist())) == B * N  # one value per drone, the last step too


def test_the_state_buffer_gives_back_the_states_bit_for_bit_in_less_memory():
    from stigmarl.env import STATE_CHANNELS
    from stigmarl.vector import vector_env

    config = preset("smoke")
    B, N, T = 2, config.n_drones, 30
    env = vector_env(config, B, "hybrid", seed=0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    buf = ppo.StateBuffer(T, B, env.state_space.shape[1:], N)
    written = []
    for t in range(T):
        written.append(env.state())
        buf.put(t, written[-1])
        env.step(rng.integers(0, 5, (B, N)))
    want = torch.from_numpy(np.stack(written).reshape(T * B, *env.state_space.shape[1:]))
    assert want[:, STATE_CHANNELS.index("drones")].max() > 1  # (counts, not only masks)
    rows = torch.tensor([7, 0, 59, 7, 31])
    got = buf[rows]
    assert got.dtype == torch.float32 and torch.equal(
        got.view(torch.int32), want[rows].view(torch.int32)
    )
    nbytes = buf._floats.nbytes + buf._ints.nbytes
    assert nbytes == T * B * config.height * config.width * (5 * 4 + 6)  # 6 channels a byte
    # more drones than a byte counts: every channel float32, still exact
    many = np.zeros((1, len(STATE_CHANNELS), 2, 2), dtype=np.float32)
    many[0, STATE_CHANNELS.index("drones"), 0, 0] = 300.0
    big = ppo.StateBuffer(1, 1, many.shape[1:], 300)
    big.put(0, many)
    assert torch.equal(big[torch.tensor([0])], torch.from_numpy(many))


@pytest.mark.parametrize(
    ("learner", "key", "value"),
    [
        ("ippo", "learning_rate", 1e300),  # overflowed Adam's first step (exit 1)
        ("ippo", "learning_rate", 2.0),
        ("ippo", "clip_coef", 1e300),  # overflowed the clipped ratio
        ("ippo", "ent_coef", 1e300),  # trained to NaN weights
        ("mappo", "vf_coef", 1e30),
        ("ippo", "max_grad_norm", 1e300),
        ("ippo", "update_epochs", 99_999_999_999),  # ran for ever
        ("iql", "learning_rate", 1e300),
        ("qmix", "learning_rate", 1e300),
        ("iql", "batch_size", 10**9),  # out of memory, naming no key
        ("vdn", "batch_size", 10**6),
    ],
)
def test_values_beyond_what_training_can_carry_are_refused(learner, key, value):
    import importlib

    config = importlib.import_module(f"stigmarl.deep.{learner}").Config
    with pytest.raises(ConfigError, match=rf"^{key}: must be "):
        config(**{key: value})


def test_more_minibatches_than_world_steps_are_refused():
    smoke = preset("smoke")
    tc = ppo.Config(num_envs=2, num_minibatches=10**6)
    with pytest.raises(ConfigError, match=r"^num_minibatches: .* use num_minibatches <= 120$"):
        ppo.check_fits("ippo", smoke, tc)
    ppo.check_fits("ippo", smoke, ppo.Config(num_envs=2, num_minibatches=120))  # (fits)


def test_a_refused_value_leaves_no_folder(tmp_path, capsys):
    out = tmp_path / "run"
    words = f"train --method mappo --preset smoke --set learning_rate=1e300 --out {out}"
    assert main(words.split()) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == ["stigmarl: error: learning_rate: must be in (0, 1], got 1e+300"]
    assert not out.exists()
