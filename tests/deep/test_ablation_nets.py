"""The deep ablation's networks: the ``patch`` observation's conv net (the window reshaped
channel, row, column as the observation lays it out; the other inputs passed on), MAPPO on
``rl_only`` and ``patch`` trained, saved, loaded and evaluated like any deep method."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from stigmarl.config import preset  # noqa: E402
from stigmarl.deep import ippo, load_model, mappo, ppo  # noqa: E402
from stigmarl.evaluation import evaluate  # noqa: E402
from stigmarl.methods import get_method  # noqa: E402
from stigmarl.vector import vector_env  # noqa: E402

SMOKE = preset("smoke")


def test_the_encoder_reads_the_window_as_the_observation_lays_it_out():
    gen = ppo.init_generator(0)
    radius, n_drones = 1, 3
    n_inputs = 6 * 9 + 2 + n_drones  # window, battery and density, one-hot id
    enc = ppo.PatchEncoder(radius, n_inputs, 8, gen)
    assert enc.n_out == 8 + 2 + n_drones
    x = torch.arange(2 * n_inputs, dtype=torch.float32).reshape(2, n_inputs) / 100
    out = enc(x)
    assert out.shape == (2, enc.n_out)
    window = x[:, :54].reshape(2, 6, 3, 3)  # channel, row, column
    assert torch.equal(out[:, :8], enc.net(window))
    assert torch.equal(out[:, 8:], x[:, 54:])  # the rest as it is
    # a change in one window cell moves the features; one in the rest only its column
    y = x.clone()
    y[0, 54 + 1] += 1.0
    assert torch.equal(enc(y)[:, :8], out[:, :8])


def test_vector_observations_keep_the_plain_mlps():
    net = ippo.ActorCritic(vector_env(SMOKE, 1, "hybrid").single_observation_space.high, 3, 64, 0)
    assert not any(isinstance(m, torch.nn.Conv2d) for m in net.modules())
    patch_high = vector_env(SMOKE, 1, "patch").single_observation_space.high
    net = ippo.ActorCritic(patch_high, 3, 64, 0, patch_radius=SMOKE.patch_radius)
    convs = [n for n, m in net.named_modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs == ["critic.0.net.0", "critic.0.net.2", "actor.0.net.0", "actor.0.net.2"]


@pytest.mark.parametrize(
    ("method", "features"), [("mappo_rl_only", "rl_only"), ("mappo_patch", "patch")]
)
def test_mappo_on_other_observations_trains_and_evaluates(tmp_path, method, features):
    row = get_method(method)
    assert row.deep and row.features == features and row.learner_module() is mappo
    envs = vector_env(SMOKE, 16, features)
    batch = SMOKE.max_steps * 16 * SMOKE.n_drones
    tc = mappo.Config(total_steps=2 * batch, checkpoint_every=1)
    res = mappo.train(method, 0, SMOKE, tc, tmp_path / "run")
    assert res.iterations == 2
    model = load_model(tmp_path / "run")
    assert model.manifest["features"] == features
    assert model.manifest["n_features"] == envs.n_features
    convs = sum(isinstance(m, torch.nn.Conv2d) for m in model.network.actor.modules())
    assert convs == (2 if features == "patch" else 0)
    obs = torch.from_numpy(envs.reset()[0].reshape(-1, envs.n_features))
    probs = model.network.action_probs(obs, torch.arange(SMOKE.n_drones).repeat(16))
    assert probs.shape == (16 * SMOKE.n_drones, 5)
    assert torch.allclose(probs.sum(-1), torch.ones(len(probs)))
    a = evaluate(method, SMOKE, model=model, maps=2)
    assert [r["method"] for r in a.records] == [method] * 2
    assert a.records == evaluate(method, SMOKE, model=model, maps=2).records
