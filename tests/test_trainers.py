"""Bring your own trainer: the PettingZoo env, unchanged, in TorchRL and in SuperSuit + SB3.

The README's two recipes ("Bring your own trainer"), run as written there. They need the
``trainers`` extra (``make test`` installs it); without it they skip.
"""

from __future__ import annotations

import numpy as np
import pytest

import stigmarl
from stigmarl.sim.params import REWARD_TERMS


# TorchRL's own notes at import and wrapping: its deprecated updater classes, and the
# PettingZoo release it was tested with
@pytest.mark.filterwarnings("ignore:Creating .*WeightUpdater:DeprecationWarning")
@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")
@pytest.mark.slow
def test_torchrl_wraps_the_env_unchanged_and_collects():
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchrl")
    from torchrl.collectors import Collector
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    torch.set_num_threads(1)  # a small MLP's work: more threads only contend for the cores
    env = PettingZooWrapper(stigmarl.parallel_env("smoke"), return_state=True, seed=0)
    assert env.group_map == {"drone": ["drone_0", "drone_1", "drone_2"]}
    check_env_specs(env)
    collector = Collector(env, policy=None, frames_per_batch=60, total_frames=180)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 3
    for batch in batches:
        assert batch["drone", "observation"].shape == (60, 3, 18)
        assert batch["drone", "info", "reward_terms"].shape == (60, 3, len(REWARD_TERMS))
        assert batch["state"].shape == (60, 11, 12, 12)
        # each step's reward is the sum of its terms (float32 in TorchRL's tensors)
        terms = batch["next", "drone", "info", "reward_terms"].sum(-1, keepdim=True)
        torch.testing.assert_close(terms, batch["next", "drone", "reward"])
    # the batches are the episode of the seeded env: 60 steps of a 60-step episode, then reset
    assert batches[0]["next", "done"][-1].all() and not batches[0]["next", "done"][:-1].any()


@pytest.mark.slow
def test_supersuit_and_sb3_train_a_parameter_shared_ppo_reproducibly(tmp_path, monkeypatch):
    torch = pytest.importorskip("torch")
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("supersuit")
    import supersuit as ss
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    torch.set_num_threads(1)
    # SB3's logger makes a folder for each learn() (in the system's temp folder by default)
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3_logs"))

    def make() -> PPO:
        venv = ss.pettingzoo_env_to_vec_env_v1(stigmarl.parallel_env("smoke"))
        venv = ss.concat_vec_envs_v1(venv, 2, num_cpus=0, base_class="stable_baselines3")
        venv.venv.reset(seed=0)  # SuperSuit's ConcatVecEnv has no seed(): world k gets 0 + k
        set_random_seed(0)  # what PPO(seed=0) seeds, without its call of venv.seed()
        return PPO("MlpPolicy", venv, n_steps=256, batch_size=384, n_epochs=2, device="cpu")

    def train() -> PPO:
        return make().learn(total_timesteps=3000)

    a, b = train(), train()
    assert a.num_timesteps == 3072  # 2 rollouts of 256 steps of 2 worlds x 3 drones
    for x, y in zip(a.policy.state_dict().values(), b.policy.state_dict().values(), strict=True):
        assert torch.equal(x, y)  # the same seeds, the same weights
    obs = a.get_env().reset()
    actions, _ = a.predict(obs, deterministic=True)
    assert obs.shape == (6, 18) and actions.shape == (6,)
    assert np.isin(actions, np.arange(5)).all()
    # the weights kept as plain arrays (no pickle) and read back into a new model
    path = tmp_path / "ppo_weights.npz"
    np.savez(path, **{k: v.numpy() for k, v in a.policy.state_dict().items()})
    with np.load(path, allow_pickle=False) as f:
        weights = {k: torch.from_numpy(f[k]) for k in f.files}
    c = make()
    c.policy.load_state_dict(weights)
    assert np.array_equal(c.predict(obs, deterministic=True)[0], actions)
