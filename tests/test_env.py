"""The PettingZoo environment: API conformance, spaces, seeding, determinism, extras."""

from __future__ import annotations

import copy
import importlib
import json
import pickle
import threading
import time
import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test
from pettingzoo.utils.conversions import parallel_to_aec

import stigmarl
from stigmarl.config import preset
from stigmarl.env import REWARD_TERMS, STATE_CHANNELS
from stigmarl.rollout import run_episode
from stigmarl.seeding import env_streams
from stigmarl.sim.maps import HAZARD, OBSTACLE
from stigmarl.sim.params import FEATURE_SETS

env_module = importlib.import_module("stigmarl.env")  # (`stigmarl.env` is also a function)
FEATURES = list(FEATURE_SETS)
OBS_LEN = {"hybrid": 18, "rl_only": 9, "no_gradient": 10, "no_density": 17, "patch": 6 * 7 * 7 + 2}


def _random_actions(env, rng):
    return {a: int(rng.integers(5)) for a in env.agents}


def _seeded(env):
    """``env`` with the draws of PettingZoo's API tests fixed: they sample actions from the
    (shared) action space and ``api_test`` resets without a seed (the streams then continue)."""
    env.reset(seed=0)
    env.action_space(env.possible_agents[0]).seed(0)
    return env


@pytest.mark.parametrize("features", FEATURES)
@pytest.mark.parametrize("cfg", ["smoke", "paper"])
def test_pettingzoo_api_tests_pass_without_warnings(cfg, features):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(_seeded(stigmarl.parallel_env(cfg, features=features)), num_cycles=70)
        api_test(
            _seeded(parallel_to_aec(stigmarl.parallel_env(cfg, features=features))), num_cycles=70
        )


def test_aec_helper_is_pettingzoo_conversion():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        api_test(_seeded(stigmarl.env(config="smoke")), num_cycles=20)


@pytest.mark.parametrize("features", FEATURES)
def test_spaces(features):
    env = stigmarl.parallel_env("paper", features=features)
    assert env.possible_agents == [f"drone_{i}" for i in range(10)]
    space = env.observation_space("drone_3")
    assert space is env.observation_space("drone_3")  # cached, same object
    assert space.shape == (OBS_LEN[features],)
    assert space.dtype == np.float32
    assert np.all(np.isfinite(space.high)) and np.all(space.low == 0)
    assert env.action_space("drone_0").n == 5


@pytest.mark.parametrize("comm,dropout", [("global", 0.0), ("local", 0.4)])
def test_every_observation_in_space_and_termination_at_last_step(comm, dropout):
    env = stigmarl.parallel_env("smoke", comm=comm, dropout=dropout)
    rng = np.random.default_rng(0)
    obs, infos = env.reset(seed=3)
    max_steps = env.config.max_steps
    for t in range(1, max_steps + 1):
        for a, o in obs.items():
            assert env.observation_space(a).contains(o), (t, a, o)
        obs, rewards, terms, truncs, infos = env.step(_random_actions(env, rng))
        assert set(rewards) == set(env.possible_agents)
        assert all(v is (t == max_steps) for v in terms.values())
        assert not any(truncs.values())
    assert env.agents == []
    for a, o in obs.items():
        assert env.observation_space(a).contains(o)
    with pytest.raises(RuntimeError):
        env.step({a: 4 for a in env.possible_agents})


def test_infos_are_flat_and_typed():
    env = stigmarl.parallel_env("smoke")
    _, infos = env.reset(seed=1)
    keys = {"state_index", "reward_terms", "collided", "entered_hazard"}
    for a in env.possible_agents:
        assert set(infos[a]) == keys and not infos[a]["reward_terms"].any()
    obs, rewards, _, _, infos = env.step({a: 0 for a in env.agents})
    for k, a in enumerate(env.possible_agents):
        info = infos[a]
        assert set(info) == keys
        terms = info["reward_terms"]
        assert terms.shape == (len(REWARD_TERMS),) and terms.dtype == np.float64
        # the terms sum to the reward in REWARD_TERMS order, as the step sums them
        assert sum(terms.tolist()) == rewards[a]
        assert np.array_equal(terms, env.engine.reward_terms[k])
        assert type(info["state_index"]) is int and 0 <= info["state_index"] < 276_480
        assert type(info["collided"]) is bool and type(info["entered_hazard"]) is bool
        assert terms[REWARD_TERMS.index("energy")] == pytest.approx(-0.1)  # every drone moved
    kept = {a: infos[a]["reward_terms"].copy() for a in env.possible_agents}
    env.step({a: 4 for a in env.agents})  # a later step leaves the returned infos alone
    assert all(np.array_equal(infos[a]["reward_terms"], kept[a]) for a in kept)


def _stepped_infos(seed=1):
    """A fresh step's infos, not read yet (the paper config after one step)."""
    env = stigmarl.parallel_env("paper")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    return env.step(_random_actions(env, rng))[4]


_OTHER = {"drone_0": 0}
# every way to read or change a dict, on a step's infos before their first read: the same
# result and the same entries after it as on the plain dict those infos build
INFO_OPERATIONS = {
    "item": lambda d: d["drone_3"],
    "missing item": lambda d: d.get("nobody", "none"),
    "get": lambda d: d.get("drone_9"),
    "len": len,
    "bool": bool,
    "iter": list,
    "reversed": lambda d: list(reversed(d)),
    "in": lambda d: ("drone_3" in d, "nobody" in d),
    "keys": lambda d: list(d.keys()),
    "values": lambda d: list(d.values()),
    "items": lambda d: list(d.items()),
    "repr": repr,
    "str": str,
    "f-string": lambda d: f"{d}",
    "==": lambda d: (d == _stepped_infos_plain(), d == _OTHER),
    "== reflected": lambda d: (_stepped_infos_plain() == d, _OTHER == d),
    "!=": lambda d: (d != _stepped_infos_plain(), _OTHER != d),
    "dict()": dict,
    "**": lambda d: {**d},
    "|": lambda d: d | _OTHER,
    "| reflected": lambda d: _OTHER | d,
    "update another": lambda d: {**_OTHER}.update(d),
    "copy": lambda d: (d.copy(), type(d.copy())),
    "copy.copy": lambda d: (copy.copy(d), type(copy.copy(d))),
    "deepcopy": lambda d: (copy.deepcopy(d), type(copy.deepcopy(d))),
    "pickle": lambda d: (pickle.loads(pickle.dumps(d)), type(pickle.loads(pickle.dumps(d)))),
    "json keys": lambda d: json.dumps({k: v["state_index"] for k, v in d.items()}),
    "json.dumps": lambda d: json.dumps(d, default=lambda a: a.tolist()),
    "json.dumps inside": lambda d: json.dumps({"infos": d}, default=lambda a: a.tolist()),
    "== pending": lambda d: d == _stepped_infos(),
    "type()": lambda d: type(d)(extra=1),
    "setitem": lambda d: d.__setitem__("extra", 1),
    "delitem": lambda d: d.__delitem__("drone_2"),
    "|=": lambda d: d.__ior__(_OTHER),
    "pop": lambda d: d.pop("drone_0"),
    "popitem": lambda d: d.popitem(),
    "setdefault": lambda d: (d.setdefault("drone_1"), d.setdefault("extra", 2)),
    "update": lambda d: d.update(extra=3),
    "clear": lambda d: d.clear(),
}


def _stepped_infos_plain():
    """The same step's infos as a plain dict (read once)."""
    return copy.deepcopy(_stepped_infos())


def _outcome(op, infos):
    """What ``op`` gives on ``infos`` and the entries after it, or the error it raises (``==``
    on dicts of arrays raises, on the plain dict too), as text."""
    try:
        return repr((op(infos), infos))
    except Exception as e:  # noqa: BLE001 (the error is the outcome compared)
        return f"{type(e).__name__}: {e}"


@pytest.mark.parametrize("name", list(INFO_OPERATIONS))
def test_infos_built_on_first_read_act_as_a_dict(name):
    op = INFO_OPERATIONS[name]
    infos, plain = _stepped_infos(), _stepped_infos_plain()
    assert type(plain) is dict and len(plain) == 10
    assert _outcome(op, infos) == _outcome(op, plain)
    assert isinstance(infos, dict)


def test_a_read_past_the_dict_methods_sees_every_agent_and_a_placeholder():
    infos = _stepped_infos()
    assert list(dict.keys(infos)) == [f"drone_{i}" for i in range(10)]
    assert "not built yet" in repr(dict.get(infos, "drone_0"))
    assert isinstance(dict.get(infos, "drone_0"), type(env_module._NOT_BUILT))
    assert isinstance(infos["drone_0"]["state_index"], int)  # (built now)
    assert dict.get(infos, "drone_0") is infos["drone_0"]


def test_two_threads_first_reads_build_the_infos_once(monkeypatch):
    infos = _stepped_infos()
    started = threading.Event()

    class SlowBool(tuple):  # (the build's flag lookups: the other thread reads meanwhile)
        def __getitem__(self, i):
            started.set()
            time.sleep(0.002)
            return tuple.__getitem__(self, i)

    monkeypatch.setattr(env_module, "_BOOL", SlowBool((False, True)))
    seen = {}
    first = threading.Thread(target=lambda: seen.update(a=infos["drone_0"]))
    first.start()
    started.wait()
    seen["b"] = infos["drone_0"]
    first.join()
    assert seen["a"] is seen["b"] is infos["drone_0"]


def test_a_read_that_began_before_the_infos_were_built_ends_on_the_built_dict():
    # (another thread's read: it took the pending infos' method, then this one built them)
    infos = _stepped_infos()
    length, get = type(infos).__len__, type(infos).get
    assert infos["drone_0"]["state_index"] >= 0  # (built now)
    assert length(infos) == 10 and get(infos, "drone_9") is infos["drone_9"]


def test_infos_read_late_are_those_of_their_step():
    env = stigmarl.parallel_env("paper")
    eng, rng = env.engine, np.random.default_rng(4)

    def now():
        return eng.state_index.tolist(), eng.reward_terms.copy(), eng.step_flags.copy()

    kept, expected = [env.reset(seed=4)[1]], [now()]
    for _ in range(6):
        kept.append(env.step(_random_actions(env, rng))[4])
        expected.append(now())
    for infos, (states, terms, flags) in zip(kept, expected, strict=True):  # read only now
        assert list(infos) == env.possible_agents
        for k, agent in enumerate(env.possible_agents):
            info = infos[agent]
            assert info["state_index"] == states[k]
            assert np.array_equal(info["reward_terms"], terms[k])
            assert (info["collided"], info["entered_hazard"]) == tuple(flags[k].tolist())


def _episode_trace(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [np.stack([obs[a] for a in env.possible_agents])]
    rewards = []
    for row in actions:
        obs, rew, _, _, _ = env.step(dict(zip(env.possible_agents, row.tolist(), strict=True)))
        out.append(np.stack([obs[a] for a in env.possible_agents]))
        rewards.append([rew[a] for a in env.possible_agents])
    return np.stack(out), np.array(rewards), env.fields.copy(), env.metrics()


@pytest.mark.parametrize("comm,dropout", [("global", 0.0), ("local", 0.5)])
def test_full_episode_is_bit_identical_for_the_same_seed(comm, dropout):
    plan = np.random.default_rng(9).integers(0, 5, size=(60, 3))
    a = _episode_trace(stigmarl.parallel_env("smoke", comm=comm, dropout=dropout), 5, plan)
    b = _episode_trace(stigmarl.parallel_env("smoke", comm=comm, dropout=dropout), 5, plan)
    for x, y in zip(a[:3], b[:3], strict=True):
        assert np.array_equal(x, y)
    assert a[3]["coverage_pct"] == b[3]["coverage_pct"]
    assert np.array_equal(a[3]["coverage_curve"], b[3]["coverage_curve"])
    c = _episode_trace(stigmarl.parallel_env("smoke", comm=comm, dropout=dropout), 6, plan)
    assert not np.array_equal(a[0], c[0])  # another seed, another map


def test_reset_seed_contract():
    env = stigmarl.parallel_env("smoke")
    env.reset(seed=11)
    first = env.engine.world.to_text()
    env.reset()  # continues the stream: a new map
    second = env.engine.world.to_text()
    env.reset(seed=11)  # re-seeding repeats the first map
    assert env.engine.world.to_text() == first
    assert second != first


@pytest.mark.parametrize("comm,dropout", [("global", 0.0), ("local", 0.3)])
def test_env_and_compiled_episode_give_the_same_trajectory(comm, dropout):
    cfg = preset("smoke")
    env = stigmarl.parallel_env(cfg, comm=comm, dropout=dropout)
    env.reset(seed=21)
    world = env.engine.world
    comm_rng = env_streams(21).comm
    res = run_episode(
        cfg,
        world,
        "random",
        policy_rng=np.random.default_rng(4),
        comm_rng=comm_rng,
        comm=comm,
        dropout=dropout,
        trace=True,
    )
    env.reset(seed=21)
    assert np.array_equal(env.engine.pos, res.positions[0])
    for t, row in enumerate(res.actions, start=1):
        env.step(dict(zip(env.possible_agents, row.tolist(), strict=True)))
        assert np.array_equal(env.engine.pos, res.positions[t]), t
    m = env.metrics()
    for key, value in res.metrics.items():
        assert m[key] == value, key
    assert np.array_equal(m["coverage_curve"], res.coverage_curve)


def _numpy_state(env):
    """The global state written out in numpy, channel by channel (STATE_CHANNELS)."""
    eng, world, cfg = env.engine, env.engine.world, env.config
    out = np.zeros(env.state_space.shape, dtype=np.float32)
    out[:4] = np.clip(eng.fields.max(axis=0), 0.0, cfg.tau_max)
    out[4] = world.kinds == OBSTACLE
    out[5] = world.kinds == HAZARD
    out[6] = eng.covered
    vr, vc = world.victims[:, 0], world.victims[:, 1]
    out[7, vr, vc] = ~eng.detected
    out[8, vr, vc] = eng.detected
    np.add.at(out[9], (eng.pos[:, 0], eng.pos[:, 1]), 1.0)
    out[10] = (cfg.max_steps - eng.t) / cfg.max_steps
    return out


def test_state_is_global_and_bounded():
    env = stigmarl.parallel_env("smoke", comm="local", dropout=0.2)
    env.reset(seed=2)
    env.step({a: 3 for a in env.agents})
    s = env.state()
    assert s.shape == (len(STATE_CHANNELS), 12, 12) and s.dtype == np.float32
    assert env.state_space.contains(s)
    eng = env.engine
    assert s[STATE_CHANNELS.index("drones")].sum() == 3
    assert np.array_equal(s[STATE_CHANNELS.index("covered")] == 1, eng.covered)
    assert np.allclose(s[:4], np.clip(eng.fields.max(axis=0), 0, 100).astype(np.float32))
    assert s[STATE_CHANNELS.index("battery")][0, 0] == pytest.approx(59 / 60)


@pytest.mark.parametrize("comm,dropout", [("global", 0.0), ("local", 0.4)])
def test_state_equals_the_numpy_state_every_step_and_across_resets(comm, dropout):
    env = stigmarl.parallel_env("smoke", comm=comm, dropout=dropout)
    rng = np.random.default_rng(5)
    with pytest.raises(RuntimeError, match="before reset"):
        env.state()
    for seed in (3, None):  # a new episode, a new State: state() follows it
        env.reset(seed=seed)
        assert np.array_equal(env.state(), _numpy_state(env))
        first = env.state()
        while env.agents:
            env.step(_random_actions(env, rng))
            assert np.array_equal(env.state(), _numpy_state(env)), env.engine.t
        assert not np.array_equal(first, env.state())  # a new array each call: first kept


def test_state_writes_every_entry_of_its_uninitialised_array(monkeypatch):
    """state() takes its array from np.empty: the read-out writes every entry, whatever the
    memory held (here NaN), in both envs."""
    real_empty = np.empty

    def nan_empty(shape, dtype=float):  # noqa: ANN001, ANN202
        out = real_empty(shape, dtype=dtype)
        out.fill(np.nan)
        return out

    env = stigmarl.parallel_env("smoke", comm="local", dropout=0.4)
    vec = stigmarl.vector_env("smoke", num_envs=2, comm="local", dropout=0.4)
    env.reset(seed=3)
    vec.reset()
    rng = np.random.default_rng(1)
    for _ in range(3):
        env.step(_random_actions(env, rng))
        vec.step(rng.integers(0, 5, size=(2, vec.n_drones)))
    want_vec = np.stack([vec.state()[b] for b in range(2)])
    with monkeypatch.context() as m:
        m.setattr(np, "empty", nan_empty)
        got, got_vec = env.state(), vec.state()
    assert np.array_equal(got, _numpy_state(env))
    assert np.array_equal(got_vec, want_vec)


def test_fields_are_read_only_views():
    env = stigmarl.parallel_env("smoke")
    env.reset(seed=0)
    f = env.fields
    assert f.shape == (4, 12, 12)
    with pytest.raises(ValueError):
        f[0, 0, 0] = 1.0
    local = stigmarl.parallel_env("smoke", comm="local")
    local.reset(seed=0)
    assert local.fields.shape == (3, 4, 12, 12)


def test_render_modes():
    env = stigmarl.parallel_env("smoke", render_mode="ansi")
    env.reset(seed=0)
    text = env.render()
    rows = text.splitlines()
    assert all(len(r) == 12 for r in rows[:12])
    env = stigmarl.parallel_env("smoke", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert stigmarl.parallel_env("smoke").render() is None
    with pytest.raises(ValueError, match="render_mode"):
        stigmarl.parallel_env("smoke", render_mode="human-ish")


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="features"):
        stigmarl.parallel_env("smoke", features="everything")
    with pytest.raises(ValueError, match="comm"):
        stigmarl.parallel_env("smoke", comm="radio")
    with pytest.raises(ValueError, match="dropout"):
        stigmarl.parallel_env("smoke", comm="local", dropout=1.5)
    with pytest.raises(ValueError, match="dropout"):
        stigmarl.parallel_env("smoke", comm="global", dropout=0.5)
    with pytest.raises(stigmarl.ConfigError):
        stigmarl.parallel_env("tiny")
    env = stigmarl.parallel_env("smoke")
    env.reset(seed=0)
    for missing_agent in (KeyError, ValueError):  # (a ValueError as every bad env call)
        with pytest.raises(missing_agent, match="drone_2") as info:
            env.step({"drone_0": 0, "drone_1": 0})
        assert str(info.value) == "actions: no action for drone_2"  # one plain line
    with pytest.raises(ValueError, match="0..4"):
        env.step({a: 7 for a in env.agents})
    assert env.engine.t == 0  # the refused step changed nothing


@pytest.mark.parametrize("comm,dropout", [("global", 0.0), ("local", 0.5)])
def test_refused_step_leaves_the_episode_unchanged(comm, dropout):
    plan = np.random.default_rng(1).integers(0, 5, size=(20, 3))
    clean = _episode_trace(stigmarl.parallel_env("smoke", comm=comm, dropout=dropout), 8, plan)
    env = stigmarl.parallel_env("smoke", comm=comm, dropout=dropout)
    obs, _ = env.reset(seed=8)
    trace = [np.stack([obs[a] for a in env.possible_agents])]
    for row in plan:
        with pytest.raises(ValueError):
            env.step({a: -1 for a in env.agents})
        obs, *_ = env.step(dict(zip(env.possible_agents, row.tolist(), strict=True)))
        trace.append(np.stack([obs[a] for a in env.possible_agents]))
    assert np.array_equal(np.stack(trace), clean[0])


@pytest.mark.parametrize("seed", [True, False, -1, 1.5, "3", 2**63, np.float64(1.0), [1]])
def test_reset_refuses_a_seed_that_is_not_a_non_negative_integer(seed):
    env = stigmarl.parallel_env("smoke")
    with pytest.raises(ValueError, match="^seed: expected None or an integer in 0.."):
        env.reset(seed=seed)


def test_calls_without_a_live_episode_are_value_errors_too():
    env = stigmarl.parallel_env("smoke", render_mode="ansi")
    for call in (lambda: env.step({}), env.state, env.render):
        with pytest.raises(stigmarl.NoLiveEpisode, match="reset") as info:
            call()
        assert isinstance(info.value, ValueError) and isinstance(info.value, RuntimeError)


@pytest.mark.parametrize("seed", [np.int64(11), np.uint32(11), np.int8(11)])
def test_reset_takes_numpy_integer_seeds(seed):
    env = stigmarl.parallel_env("smoke")
    env.reset(seed=11)
    first = env.engine.world.to_text()
    env.reset(seed=seed)
    assert env.engine.world.to_text() == first


BAD_ACTIONS = [
    # (action of drone_1, shown as)
    pytest.param(True, "True", id="True"),
    pytest.param(False, "False", id="False"),
    pytest.param(np.True_, "np.True_", id="numpy-bool"),
    pytest.param(1.0, "1.0", id="float"),
    pytest.param(np.float64(2.0), "np.float64(2.0)", id="numpy-float"),
    pytest.param(5, "5", id="above-range"),
    pytest.param(-1, "-1", id="below-range"),
    pytest.param(np.int64(7), "np.int64(7)", id="numpy-int-above-range"),
    pytest.param(2**70, repr(2**70), id="beyond-int64"),
    pytest.param("1", "'1'", id="str"),
    pytest.param(None, "None", id="None"),
    pytest.param([1], "[1]", id="list"),
]


@pytest.mark.parametrize(("action", "shown"), BAD_ACTIONS)
@pytest.mark.parametrize("comm", ["global", "local"])
def test_step_refuses_an_action_that_is_not_an_integer_in_range(comm, action, shown):
    env = stigmarl.parallel_env("smoke", comm=comm)
    env.reset(seed=0)
    with pytest.raises(ValueError) as exc:
        env.step({"drone_0": 0, "drone_1": action, "drone_2": 4})
    assert str(exc.value) == (
        f"actions['drone_1']: must be an integer in 0..4 (N, S, W, E, HOVER), got {shown}"
    )
    assert env.engine.t == 0


BAD_KEYS = [
    pytest.param({"drone_3": 0}, "'drone_3'", id="unknown-name"),
    pytest.param({0: 0}, "0", id="int-key"),
    pytest.param({("drone_0",): 0}, "('drone_0',)", id="tuple-key"),
    pytest.param({b"drone_0": 0}, "b'drone_0'", id="bytes-key"),
]


@pytest.mark.parametrize(("extra", "shown"), BAD_KEYS)
def test_step_refuses_a_key_that_is_not_an_agent(extra, shown):
    env = stigmarl.parallel_env("smoke")
    env.reset(seed=0)
    actions = {a: 0 for a in env.agents}
    for acts in ({**actions, **extra}, {"drone_0": 0, "drone_1": 0, **extra}):  # extra, instead
        with pytest.raises(ValueError) as exc:
            env.step(acts)
        assert str(exc.value) == (
            f"actions: unknown agent {shown} (the agents are drone_0 .. drone_2)"
        )
    with pytest.raises(ValueError, match="^actions: expected a dict"):
        env.step([0, 0, 0])
    assert env.engine.t == 0


def test_step_takes_numpy_integer_actions():
    plan = np.random.default_rng(3).integers(0, 5, size=(30, 3))
    plain = _episode_trace(stigmarl.parallel_env("smoke"), 4, plan)
    env = stigmarl.parallel_env("smoke")
    obs, _ = env.reset(seed=4)
    for k, row in enumerate(plan):
        kind = (np.int64, np.uint8, np.int32)[k % 3]
        obs, *_ = env.step({a: kind(v) for a, v in zip(env.possible_agents, row, strict=True)})
    assert np.array_equal(env.fields, plain[2])


def test_local_comm_beyond_the_memory_limit_is_refused_before_allocating():
    cfg = stigmarl.EnvConfig(
        height=2000, width=2000, n_drones=441, start_size=21, exclusion_size=21
    )
    with pytest.raises(stigmarl.ConfigError, match="^n_drones: local comm on a 2000 x 2000"):
        stigmarl.parallel_env(cfg, comm="local")


# ---------------------------------------------------------------------- fault models
FAULTY = {
    "detection_model": "exponential",
    "pod_range": 1.5,
    "false_alarm_rate": 0.02,
    "failure_rate": 0.02,
    "hazard_failure_prob": 0.5,
}


@pytest.mark.parametrize("comm", ["global", "local"])
def test_pettingzoo_api_tests_pass_with_drone_failures(comm):
    cfg = preset("smoke").replace(**FAULTY)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(_seeded(stigmarl.parallel_env(cfg, comm=comm)), num_cycles=70)
        api_test(_seeded(parallel_to_aec(stigmarl.parallel_env(cfg, comm=comm))), num_cycles=70)


def test_pettingzoo_api_tests_pass_with_message_delay_and_map_corruption():
    cfg = preset("smoke").replace(comm_delay=3, comm_delay_jitter=1, map_corruption=0.02)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(_seeded(stigmarl.parallel_env(cfg, comm="local")), num_cycles=70)
        api_test(_seeded(parallel_to_aec(stigmarl.parallel_env(cfg, comm="local"))), num_cycles=70)
    with pytest.raises(ValueError, match="comm_delay: 3 needs comm='local'"):
        stigmarl.parallel_env(cfg)


def test_a_failed_drone_terminates_and_leaves_the_agents():
    cfg = preset("smoke").replace(failure_schedule=[[4, 1]])
    env = stigmarl.parallel_env(cfg)
    env.reset(seed=3)
    for t in range(1, 7):
        live = list(env.agents)
        obs, rewards, terms, truncs, infos = env.step(dict.fromkeys(live, 4))
        assert set(obs) == set(rewards) == set(terms) == set(truncs) == set(infos) == set(live)
        assert terms["drone_1"] == (t == 4) if "drone_1" in live else True
        if t == 4:
            assert rewards["drone_1"] == 0.0
    assert env.agents == ["drone_0", "drone_2"]
    with pytest.raises(ValueError, match="drone_1 has failed"):
        env.step({"drone_0": 4, "drone_1": 4, "drone_2": 4})
    assert env.metrics()["drones_lost"] == 1


def test_a_drone_lost_in_a_hazard_alone_terminates_and_leaves_the_agents():
    # hazard failures only (no failure rate, no schedule): the env must still drop agents
    cfg = preset("smoke").replace(hazard_failure_prob=1.0)
    env = stigmarl.parallel_env(cfg)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    lost = []
    while env.agents and not lost:
        live = list(env.agents)
        _, _, terms, _, infos = env.step({a: int(rng.integers(5)) for a in live})
        lost = [a for a in live if terms[a]]
    assert lost and env.engine.t < cfg.max_steps  # (a drone entered a hazard and failed)
    for agent in lost:
        assert infos[agent]["entered_hazard"] and agent not in env.agents
        assert not env.engine.working[env.possible_agents.index(agent)]


@pytest.mark.parametrize("bad", [True, 7, 2.0, "1"])
def test_a_bad_action_is_refused_by_agent_with_failures_on(bad):
    cfg = preset("smoke").replace(failure_schedule=[[30, 1]])
    env = stigmarl.parallel_env(cfg)
    env.reset(seed=0)
    pos = env.engine.pos.copy()
    with pytest.raises(ValueError, match=r"^actions\['drone_0'\]: must be an integer in 0\.\.4"):
        env.step({"drone_0": bad, "drone_1": 4, "drone_2": 4})
    assert env.engine.t == 0 and np.array_equal(env.engine.pos, pos)


def test_env_with_every_fault_model_equals_the_compiled_episode():
    cfg = preset("smoke").replace(**FAULTY, failure_schedule=[[9, 0]])
    env = stigmarl.parallel_env(cfg)
    env.reset(seed=8)
    res = run_episode(
        cfg,
        env.engine.world,
        "random",
        policy_rng=np.random.default_rng(4),
        fault_rngs=env_streams(8).faults,
        trace=True,
    )
    env.reset(seed=8)
    for t, row in enumerate(res.actions, start=1):
        if not env.agents:
            break
        env.step({a: int(row[env.possible_agents.index(a)]) for a in env.agents})
        assert np.array_equal(env.engine.pos, res.positions[t]), t
    m = env.metrics()
    curve = m.pop("coverage_curve")
    assert m == res.metrics and m["drones_lost"] >= 1 and m["false_alarms"] > 0
    assert curve.tobytes() == res.coverage_curve.tobytes()


def test_when_every_drone_fails_the_episode_ends_and_the_curve_is_whole():
    cfg = preset("smoke").replace(failure_schedule=[[5, 0], [5, 1], [6, 2]])
    env = stigmarl.parallel_env(cfg)
    env.reset(seed=1)
    steps = 0
    while env.agents:
        env.step(dict.fromkeys(env.agents, 3))
        steps += 1
    assert steps == 6
    curve = env.metrics()["coverage_curve"]
    assert curve.shape == (cfg.max_steps,) and (curve[6:] == curve[5]).all()
