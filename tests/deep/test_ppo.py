"""The PPO loop's minibatches (``stigmarl.deep.ppo.minibatches``): IPPO's samples permuted as
CleanRL's, a state critic's grouped by world-step."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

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
