"""The batched vector env: B worlds that are B PettingZoo envs, step for step, in arrays."""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest
from gymnasium import spaces

import stigmarl
from stigmarl.config import EnvConfig, preset
from stigmarl.env import REWARD_TERMS, STATE_CHANNELS
from stigmarl.seeding import stream
from stigmarl.sim.comm import Comm
from stigmarl.sim.maps import HAZARD, OBSTACLE, generate_world
from stigmarl.sim.params import FEATURE_SETS
from stigmarl.threads import max_threads
from stigmarl.vector import VectorEnv, vector_env, world_seeds

COMMS = [Comm("global"), Comm("local", 0.35)]
COMM_IDS = ["global", "local"]
ISSUE_GRID = {
    "height": 2000,
    "width": 2000,
    "n_drones": 441,
    "start_size": 21,
    "exclusion_size": 21,
}


def _plan(seed, steps, num_envs, n_drones):
    return np.random.default_rng(seed).integers(0, 5, size=(steps, num_envs, n_drones))


def _pz_step(env, row):
    """One PettingZoo step with the (N,) action row: obs (N, F), rewards, terms, states."""
    obs, rewards, terms, truncs, infos = env.step(
        dict(zip(env.possible_agents, row.tolist(), strict=True))
    )
    agents = env.possible_agents
    return (
        np.stack([obs[a] for a in agents]),
        np.array([rewards[a] for a in agents]),
        np.stack([infos[a]["reward_terms"] for a in agents]),
        np.array([infos[a]["state_index"] for a in agents]),
        np.array([[infos[a]["collided"], infos[a]["entered_hazard"]] for a in agents]),
        all(terms.values()),
        any(truncs.values()),
    )


def _stack_obs(obs, agents):
    return np.stack([obs[a] for a in agents])


def _assert_worlds_are_pettingzoo_envs(vec, steps, plan_seed):
    """Drive ``vec`` and one PettingZoo env per world (reset with the world's seed, and
    reset again at each episode end) with the same random actions for ``steps`` steps;
    every observation, reward, reward term, state index, flag and global state agrees."""
    cfg, n_envs = vec.config, vec.num_envs
    pzs = [stigmarl.parallel_env(cfg, features=vec.features, comm=vec.comm) for _ in range(n_envs)]
    obs, info = vec.reset()
    for b, env in enumerate(pzs):
        o, i = env.reset(seed=int(vec.world_seeds[b]))
        assert np.array_equal(obs[b], _stack_obs(o, env.possible_agents))
        assert info["state_index"][b].tolist() == [i[a]["state_index"] for a in env.agents]
    assert np.array_equal(vec.state(), np.stack([env.state() for env in pzs]))
    for t, acts in enumerate(_plan(plan_seed, steps, n_envs, cfg.n_drones), start=1):
        res = vec.step(acts)
        last = t % cfg.max_steps == 0
        assert res.terminated.tolist() == [last] * n_envs and not res.truncated.any()
        assert ("final_obs" in res.info) is last and ("final_state_index" in res.info) is last
        for b, env in enumerate(pzs):
            o, rew, terms, states, flags, done, trunc = _pz_step(env, acts[b])
            assert done is last and not trunc
            got_obs = res.info["final_obs"] if last else res.obs
            got_states = res.info["final_state_index"] if last else res.info["state_index"]
            assert np.array_equal(got_obs[b], o), (t, b)
            assert np.array_equal(res.rewards[b], rew), (t, b)
            assert np.array_equal(res.info["reward_terms"][b], terms), (t, b)
            assert np.array_equal(got_states[b], states), (t, b)
            assert np.array_equal(res.info["collided"][b], flags[:, 0])
            assert np.array_equal(res.info["entered_hazard"][b], flags[:, 1])
            if last:  # the vector world has started its next episode: so does the env
                o, i = env.reset()
                assert np.array_equal(res.obs[b], _stack_obs(o, env.possible_agents)), (t, b)
                assert res.info["state_index"][b].tolist() == [
                    i[a]["state_index"] for a in env.agents
                ]
        if t % 20 == 0 or last:
            assert np.array_equal(vec.state(), np.stack([env.state() for env in pzs])), t
    assert vec.episode == steps // cfg.max_steps and vec.t == steps % cfg.max_steps


@pytest.mark.parametrize("comm", COMMS, ids=COMM_IDS)
@pytest.mark.parametrize("features", list(FEATURE_SETS))
def test_each_world_is_a_pettingzoo_env_step_for_step_across_an_auto_reset(features, comm):
    cfg = preset("smoke")
    vec = vector_env(cfg, num_envs=3, features=features, comm=comm, seed=7)
    _assert_worlds_are_pettingzoo_envs(vec, 2 * cfg.max_steps + 3, plan_seed=1)  # 2 resets


@pytest.mark.parametrize("comm", COMMS, ids=COMM_IDS)
def test_paper_config_worlds_are_pettingzoo_envs_over_an_episode_end(comm):
    cfg = preset("paper")
    vec = vector_env(cfg, num_envs=2, comm=comm, seed=3)
    _assert_worlds_are_pettingzoo_envs(vec, cfg.max_steps + 2, plan_seed=2)


def test_a_map_file_config_gives_every_world_that_map_and_its_own_link_draws(tmp_path):
    smoke = preset("smoke")
    world = generate_world(smoke, stream(0, "eval_maps", 0))
    path = tmp_path / "scene.txt"
    path.write_text(world.to_text())
    cfg = EnvConfig.from_map_file(path, max_steps=25)
    vec = vector_env(cfg, num_envs=2, comm="local", dropout=0.5, seed=2)
    _assert_worlds_are_pettingzoo_envs(vec, 2 * cfg.max_steps + 1, plan_seed=4)
    obstacle, hazard = STATE_CHANNELS.index("obstacle"), STATE_CHANNELS.index("hazard")
    vec.reset(seed=2)
    for b in range(2):
        assert np.array_equal(vec.state()[b, obstacle], world.kinds == OBSTACLE)
        assert np.array_equal(vec.state()[b, hazard], world.kinds == HAZARD)
    same = np.repeat(_plan(5, cfg.max_steps, 1, cfg.n_drones), 2, axis=1)  # both worlds
    differ = [not np.array_equal(res.obs[0], res.obs[1]) for res in map(vec.step, same)]
    assert any(differ)  # the same map and actions, other link draws


def test_world_b_runs_the_same_episodes_whatever_num_envs():
    cfg = preset("smoke")
    small = vector_env(cfg, num_envs=2, comm="local", dropout=0.5, seed=4)
    big = vector_env(cfg, num_envs=5, comm="local", dropout=0.5, seed=4)
    assert np.array_equal(big.world_seeds[:2], small.world_seeds)
    o_small, _ = small.reset()
    o_big, _ = big.reset()
    assert np.array_equal(o_big[:2], o_small)
    plan = _plan(3, cfg.max_steps + 10, 5, cfg.n_drones)
    for acts in plan:
        a = small.step(acts[:2])
        b = big.step(acts)
        assert np.array_equal(b.obs[:2], a.obs)
        assert np.array_equal(b.rewards[:2], a.rewards)
    assert np.array_equal(big.state()[:2], small.state())


def test_world_seeds_come_from_the_vector_env_stream():
    seeds = world_seeds(12, 3)
    assert seeds.dtype == np.int64 and len(set(seeds.tolist())) == 3
    for b in range(3):
        assert seeds[b] == stream(12, "vector_env", b).integers(0, 2**63 - 1, endpoint=True)
    assert world_seeds(12, 5)[:3].tolist() == seeds.tolist()
    assert world_seeds(13, 3).tolist() != seeds.tolist()


def _trajectory(env, plan, reset=True):
    """Everything the env returns over ``plan`` (after a reset, unless ``reset=False``)."""
    out = [env.reset()[0]] if reset else []
    for acts in plan:
        res = env.step(acts)
        out += [res.obs, res.rewards, res.info["reward_terms"], res.info["state_index"]]
    return out + [env.state()]


@pytest.mark.parametrize("comm", COMMS, ids=COMM_IDS)
def test_same_seed_is_bit_identical_and_another_seed_differs(comm):
    cfg = preset("smoke")
    plan = _plan(5, cfg.max_steps + 5, 2, cfg.n_drones)
    a = _trajectory(vector_env(cfg, num_envs=2, comm=comm, seed=9), plan)
    b = _trajectory(vector_env(cfg, num_envs=2, comm=comm, seed=9), plan)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    c = _trajectory(vector_env(cfg, num_envs=2, comm=comm, seed=10), plan)
    assert not np.array_equal(a[0], c[0])


def test_reset_seed_restarts_and_reset_without_seed_starts_the_next_episodes():
    cfg = preset("smoke")
    env = vector_env(cfg, num_envs=2, seed=5)
    first, _ = env.reset()
    second, _ = env.reset()  # the streams continue: the worlds' next maps
    assert env.episode == 1 and not np.array_equal(first, second)
    again, _ = env.reset(seed=5)
    assert env.episode == 0 and np.array_equal(again, first)
    other = vector_env(cfg, num_envs=2, seed=6)
    obs6, _ = env.reset(seed=6)
    assert env.seed == 6 and np.array_equal(env.world_seeds, other.world_seeds)
    assert np.array_equal(obs6, other.reset()[0])
    # an auto-reset starts the same next episodes as reset() does
    env.reset(seed=5)
    for acts in _plan(0, cfg.max_steps, 2, cfg.n_drones):
        res = env.step(acts)
    assert res.terminated.all() and np.array_equal(res.obs, second)


def test_shapes_dtypes_and_spaces():
    cfg = preset("smoke")
    env = vector_env(cfg, num_envs=4, features="no_gradient")
    b, n, f = 4, cfg.n_drones, 10
    assert (env.num_envs, env.n_drones, env.n_features) == (b, n, f)
    obs, info = env.reset()
    assert obs.shape == (b, n, f) and obs.dtype == np.float32
    assert info["state_index"].shape == (b, n) and info["state_index"].dtype == np.int64
    assert env.observation_space.contains(obs)
    assert env.single_observation_space.shape == (f,) and env.single_action_space.n == 5
    res = env.step(env.action_space.sample())
    assert env.observation_space.contains(res.obs)
    assert res.rewards.shape == (b, n) and res.rewards.dtype == np.float64
    assert res.terminated.shape == res.truncated.shape == (b,)
    assert res.terminated.dtype == res.truncated.dtype == np.bool_
    assert res.info["reward_terms"].shape == (b, n, len(REWARD_TERMS))
    assert np.allclose(res.info["reward_terms"].sum(axis=2), res.rewards)
    assert res.info["collided"].shape == (b, n) and res.info["collided"].dtype == np.bool_
    state = env.state()
    assert state.shape == (b, len(STATE_CHANNELS), cfg.height, cfg.width)
    assert state.dtype == np.float32 and env.state_space.contains(state)


@pytest.mark.parametrize("features", list(FEATURE_SETS))
def test_observation_spaces_are_the_pettingzoo_envs(features):
    cfg = preset("smoke")
    env = vector_env(cfg, num_envs=2, features=features)
    pz = stigmarl.parallel_env(cfg, features=features)
    space = pz.observation_space(pz.possible_agents[0])
    assert env.single_observation_space == space
    assert space.shape == (env.n_features,)
    assert env.observation_space.contains(env.reset()[0])
    if features == "patch":  # the window's four layers up to tau_max, its masks up to 1
        cells = (2 * cfg.patch_radius + 1) ** 2
        high = env.single_observation_space.high
        assert high[: 4 * cells].tolist() == [np.float32(cfg.tau_max)] * (4 * cells)
        assert high[4 * cells :].tolist() == [1.0] * (2 * cells + 2)


def test_returned_arrays_are_not_overwritten_by_later_steps():
    cfg = preset("smoke")
    env = vector_env(cfg, num_envs=2)
    obs, info = env.reset()
    kept = [obs.copy(), info["state_index"].copy()]
    res = env.step(np.full((2, cfg.n_drones), 1))
    kept_res = [res.obs.copy(), res.rewards.copy(), res.info["reward_terms"].copy()]
    for acts in _plan(6, 5, 2, cfg.n_drones):
        env.step(acts)
    assert np.array_equal(obs, kept[0]) and np.array_equal(info["state_index"], kept[1])
    assert all(
        np.array_equal(x, y)
        for x, y in zip([res.obs, res.rewards, res.info["reward_terms"]], kept_res, strict=True)
    )


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"num_envs": 0}, "num_envs"),
        ({"num_envs": -3}, "num_envs"),
        ({"num_envs": True}, "num_envs"),
        ({"num_envs": 2.0}, "num_envs"),
        # beyond the memory limit (the smoke world's size: "about 0.0 MB" until it said kB)
        ({"num_envs": 10**7, "comm": "local"}, r"num_envs: 10,000,000 worlds of about [1-9]\d* kB"),
        ({"num_envs": 10**7}, r"num_envs: 10,000,000 worlds of about [1-9]\d* kB each"),
        # one world alone over the limit in local comm (global comm fits): its own key named
        (
            {"config": EnvConfig(**ISSUE_GRID), "comm": "local"},
            r"^n_drones: local comm on a 2000 x 2000 grid with 441 drones needs about",
        ),
        ({"features": "raw"}, "features"),
        ({"seed": -1}, "seed"),
        ({"seed": True}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"comm": "mesh"}, "comm"),
        ({"dropout": 0.2}, "dropout"),  # global comm has no links
        ({"comm": "local", "dropout": 1.5}, "dropout"),
        ({"config": 3}, "config"),
        ({"threads": 0}, r"threads: expected an integer in 1\.\.\d+"),
        ({"threads": 2.0}, "threads"),
        ({"threads": True}, "threads"),
        ({"threads": 10**6}, "threads"),
    ],
)
def test_bad_arguments_are_refused_naming_the_argument(kwargs, message):
    kwargs = {"config": "smoke", **kwargs}
    with pytest.raises(ValueError, match=message):
        vector_env(**kwargs)


@pytest.mark.parametrize(
    "actions,message",
    [
        (np.zeros((2, 2), dtype=np.int64), r"expected shape \(2, 3\)"),
        (np.zeros((3, 2), dtype=np.int64), r"expected shape \(2, 3\)"),
        (np.zeros(6, dtype=np.int64), r"expected shape \(2, 3\)"),
        (np.zeros((2, 3)), "dtype float64"),
        (np.zeros((2, 3), dtype=bool), "dtype bool"),
        ([[0, 1, 2], [3, 4, 5]], r"actions\[1, 2\].*got 5"),
        (np.array([[0, -1, 0], [0, 0, 0]], dtype=np.int8), r"actions\[0, 1\].*got -1"),
        (np.full((2, 3), 2**40, dtype=np.uint64), r"actions\[0, 0\]"),
    ],
)
@pytest.mark.parametrize("comm", COMMS, ids=COMM_IDS)
def test_a_refused_step_changes_nothing(comm, actions, message):
    cfg = preset("smoke")
    plan = _plan(8, 4, 2, cfg.n_drones)
    fresh = _trajectory(vector_env(cfg, num_envs=2, comm=comm, seed=1), plan)
    env = vector_env(cfg, num_envs=2, comm=comm, seed=1)
    obs, _ = env.reset()
    with pytest.raises(ValueError, match=message):
        env.step(actions)
    assert env.t == 0
    got = [obs, *_trajectory(env, plan, reset=False)]
    assert all(np.array_equal(x, y) for x, y in zip(got, fresh, strict=True))


def test_step_and_state_before_reset_raise():
    env = vector_env("smoke", num_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 3), dtype=np.int64))
    with pytest.raises(ValueError, match="reset"):  # (a NoLiveEpisode: both)
        env.state()


def test_vector_env_takes_a_comm_value_and_a_config():
    cfg = preset("smoke")
    env = vector_env(cfg, num_envs=1, comm=Comm("local", 0.25))
    assert isinstance(env, VectorEnv) and env.comm == Comm("local", 0.25)
    assert env.config is cfg and env.features == "hybrid"
    assert vector_env("smoke").num_envs == 1


# ---------------------------------------------------------------------- threads
two_threads = pytest.mark.skipif(max_threads() < 2, reason="one numba thread here")


@two_threads
@pytest.mark.parametrize("comm", COMMS, ids=COMM_IDS)
def test_worlds_stepped_on_two_threads_are_pettingzoo_envs(comm):
    cfg = preset("smoke")
    vec = vector_env(cfg, num_envs=5, comm=comm, seed=7, threads=2)
    assert vec.threads == 2
    _assert_worlds_are_pettingzoo_envs(vec, cfg.max_steps + 3, plan_seed=1)


@two_threads
@pytest.mark.parametrize("features", ["hybrid", "patch"])
def test_two_threads_give_the_bits_of_one_with_every_fault_model(features):
    cfg = preset("smoke").replace(
        comm_delay=1,
        comm_delay_jitter=1,
        map_corruption=0.02,
        detection_model="exponential",
        false_alarm_rate=0.02,
        failure_rate=0.01,
    )
    plan = _plan(6, cfg.max_steps + 4, 7, cfg.n_drones)
    runs = [
        _trajectory(vector_env(cfg, 7, features, "local", 0.3, seed=2, threads=k), plan)
        for k in (1, 2)
    ]
    assert all(np.array_equal(x, y) for x, y in zip(*runs, strict=True))


def _threaded_run(_):  # (module level: a pool's worker imports it)
    cfg = preset("smoke")
    return _trajectory(vector_env(cfg, 3, seed=5, threads=2), _plan(4, 12, 3, cfg.n_drones))


@two_threads
def test_threads_run_in_a_forked_worker_after_the_parent_used_them():
    import multiprocessing

    mine = _threaded_run(None)  # (the parent's threads are up before the fork)
    with multiprocessing.get_context("fork").Pool(1) as pool:
        theirs = pool.map(_threaded_run, [None])[0]
    assert all(np.array_equal(x, y) for x, y in zip(mine, theirs, strict=True))


# ---------------------------------------------------------------------- fault models
@pytest.mark.parametrize("comm", COMMS, ids=COMM_IDS)
def test_worlds_with_detection_and_false_alarm_models_are_pettingzoo_envs(comm):
    cfg = preset("smoke").replace(
        detection_model="exponential", pod_range=1.5, false_alarm_rate=0.05
    )
    vec = vector_env(cfg, num_envs=2, comm=comm, seed=4)
    _assert_worlds_are_pettingzoo_envs(vec, cfg.max_steps + 2, plan_seed=3)


def test_worlds_with_message_delay_and_map_corruption_are_pettingzoo_envs():
    cfg = preset("smoke").replace(comm_delay=2, comm_delay_jitter=2, map_corruption=0.05)
    vec = vector_env(cfg, num_envs=2, comm="local", dropout=0.2, seed=4)
    _assert_worlds_are_pettingzoo_envs(vec, cfg.max_steps + 2, plan_seed=3)


def test_failed_drones_are_terminated_per_drone_like_the_pettingzoo_env():
    cfg = preset("smoke").replace(failure_rate=0.02, failure_schedule=[[5, 0]])
    vec = vector_env(cfg, num_envs=2, seed=9)
    pzs = [stigmarl.parallel_env(cfg) for _ in range(2)]
    vec.reset()
    for b, env in enumerate(pzs):
        env.reset(seed=int(vec.world_seeds[b]))
    for t, acts in enumerate(_plan(5, cfg.max_steps, 2, cfg.n_drones), start=1):
        res = vec.step(acts)
        assert res.terminated.shape == res.truncated.shape == (2, cfg.n_drones)
        for b, env in enumerate(pzs):
            if not env.agents:
                continue
            live = list(env.agents)
            _, rewards, terms, _, _ = env.step({a: int(acts[b, int(a[6:])]) for a in live})
            for a in live:
                i = int(a[6:])
                assert res.terminated[b, i] == terms[a], (t, b, a)
                assert res.rewards[b, i] == rewards[a], (t, b, a)
        if t == 5:
            assert res.terminated[:, 0].all()  # the scheduled failure, in every world
    assert res.terminated.all()  # the episode's end


def test_state_and_action_spaces_bound_every_channel_and_action():
    cfg = preset("smoke")
    env = vector_env(cfg, num_envs=2)
    assert env.action_space == spaces.MultiDiscrete(np.full((2, cfg.n_drones), 5))
    high = env.state_space.high
    assert high.shape == (2, len(STATE_CHANNELS), cfg.height, cfg.width)
    assert not env.state_space.low.any()
    channels = [np.unique(high[:, k]).tolist() for k in range(len(STATE_CHANNELS))]
    assert channels == [[cfg.tau_max]] * 4 + [[1.0]] * 5 + [[cfg.n_drones], [1.0]]


@pytest.mark.parametrize(
    "convert",
    [
        lambda a: a.astype(np.int32),
        lambda a: a.astype(np.uint8),
        np.asfortranarray,
        lambda a: np.ascontiguousarray(a[:, ::-1])[:, ::-1],
        lambda a: a.tolist(),
    ],
    ids=["int32", "uint8", "fortran", "strided", "list"],
)
def test_actions_of_any_integer_dtype_or_layout_step_as_int64_ones_do(convert):
    cfg = preset("smoke")
    plan = _plan(7, 6, 2, cfg.n_drones)
    want = _trajectory(vector_env(cfg, num_envs=2, comm="local", seed=3), plan)
    got = _trajectory(vector_env(cfg, num_envs=2, comm="local", seed=3), map(convert, plan))
    assert all(np.array_equal(x, y) for x, y in zip(got, want, strict=True))


@pytest.mark.parametrize("seed", [-1, 2**63, True, 1.5, "3"])
def test_reset_refuses_a_bad_seed_and_keeps_its_streams(seed):
    env = vector_env("smoke", num_envs=2, seed=5)
    with pytest.raises(ValueError, match=r"^seed: expected an integer in 0\.\.9223372036854775807"):
        env.reset(seed=seed)
    assert env.seed == 5 and env.world_seeds.tolist() == world_seeds(5, 2).tolist()
    assert np.array_equal(env.reset()[0], vector_env("smoke", num_envs=2, seed=5).reset()[0])


def test_drones_still_flying_at_the_episode_end_are_terminated_with_it():
    cfg = preset("smoke").replace(failure_schedule=[[5, 0]])  # drone 0 alone ever fails
    vec = vector_env(cfg, num_envs=2, seed=9)
    vec.reset()
    for t, acts in enumerate(_plan(5, cfg.max_steps, 2, cfg.n_drones), start=1):
        res = vec.step(acts)
        last = t == cfg.max_steps
        assert res.terminated.tolist() == [[t >= 5, last, last]] * 2, t
        assert res.truncated.tolist() == [[False] * 3] * 2


def test_compile_apart_hands_its_child_what_builds_the_same_env(monkeypatch, tmp_path):
    """The child's call (its JSON arguments, as they travel) builds an env of these settings
    and steps it; its name tells the settings apart that compile other kernels."""
    calls = []
    monkeypatch.setattr(
        "stigmarl._jitcache.compile_apart", lambda *call: calls.append(call) or True
    )
    cfg = preset("smoke").replace(failure_rate=0.01)
    for state in (False, True):
        assert vector_env(cfg, 3, "patch", comm="local", dropout=0.4).compile_apart(state=state)
    names = [name for name, _, _ in calls]
    assert names == ["vector-patch-local-threads1-state0", "vector-patch-local-threads1-state1"]
    _, target, args = calls[1]
    assert target == "stigmarl.vector:compile_kernels"
    args = json.loads(json.dumps(args))
    assert EnvConfig.from_dict(args["config"]) == cfg
    assert (args["features"], args["comm"], args["dropout"]) == ("patch", "local", 0.4)
    module, function = target.split(":")
    made = []
    monkeypatch.setattr(VectorEnv, "state", lambda env: made.append(env) or None)
    getattr(importlib.import_module(module), function)(**args)
    assert made[0].config == cfg and made[0].features == "patch"
    assert made[0].comm == Comm("local", 0.4) and made[0].t == 1  # reset, one step, state


class _Stop(Exception):
    pass


@pytest.mark.parametrize(
    ("method", "state"),
    [
        ("ippo", False),
        ("mappo", True),
        ("mappo_patch", True),
        ("iql", False),
        ("qmix", True),
        ("vdn", False),
    ],
)
def test_each_learner_compiles_its_envs_kernels_apart_before_its_first_reset(
    monkeypatch, tmp_path, method, state
):
    pytest.importorskip("torch")
    from stigmarl.methods import get_method

    seen = []

    def compile_apart(env, state=False):
        seen.append((state, env._ctxs is None))
        raise _Stop

    monkeypatch.setattr(VectorEnv, "compile_apart", compile_apart)
    learner = get_method(method).learner_module()
    with pytest.raises(_Stop):
        learner.train(method, 0, preset("smoke"), learner.Config(), tmp_path / "run")
    assert seen == [(state, True)]


def test_a_resume_of_a_finished_run_compiles_nothing(monkeypatch, tmp_path):
    pytest.importorskip("torch")
    from stigmarl.deep import ippo

    smoke = preset("smoke")
    tc = ippo.Config(total_steps=1)  # (one iteration)
    ippo.train("ippo", 0, smoke, tc, tmp_path / "run")

    def compile_apart(env, state=False):
        raise _Stop

    monkeypatch.setattr(VectorEnv, "compile_apart", compile_apart)
    res = ippo.train("ippo", 0, smoke, tc, tmp_path / "run", resume=True)
    assert res.resumed_from == res.iterations == 1
