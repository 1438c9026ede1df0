"""The shipped examples run, and a method defined outside the package works like a built-in."""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path

import numpy as np

import stigmarl
from stigmarl.evaluation import eval_world, evaluate, run_streams
from stigmarl.methods import get_method, rule_methods
from stigmarl.policies import make_policy
from stigmarl.rollout import run_episode
from stigmarl.seeding import env_streams

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_custom_method_example_writes_its_episodes(tmp_path, capsys):
    example = _load("custom_method")
    assert example.main(["--maps", "3", "--seeds", "2", "--out", str(tmp_path)]) == 0
    with open(tmp_path / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6
    assert {r["method"] for r in rows} == {"victim_scent"}
    assert "victim_scent" in rule_methods()
    assert "victim_scent:" in capsys.readouterr().out
    # the rows are the compiled episodes of the registered method, run by run
    cfg = stigmarl.preset("smoke")
    for r in rows:
        s, k = int(r["run_seed"]), int(r["map_index"])
        streams = run_streams(0, s, k)
        res = run_episode(
            cfg,
            eval_world(cfg, 0, k),
            "victim_scent",
            policy_rng=streams.policy,
            comm_rng=streams.comm,
        )
        assert float(r["coverage_pct"]) == res.metrics["coverage_pct"]


def test_custom_method_policy_object_matches_the_compiled_loop():
    example = _load("custom_method")
    example.register()
    cfg = stigmarl.preset("smoke")
    for comm, dropout in (("global", 0.0), ("local", 0.3)):
        env = stigmarl.parallel_env(cfg, comm=comm, dropout=dropout)
        obs, infos = env.reset(seed=4)
        policy = make_policy("victim_scent", env, np.random.default_rng(9))
        positions = [env.engine.pos.copy()]
        while env.agents:
            obs, _, _, _, infos = env.step(policy.act(obs, infos))
            positions.append(env.engine.pos.copy())
        res = run_episode(
            cfg,
            env.engine.world,
            get_method("victim_scent"),
            policy_rng=np.random.default_rng(9),
            comm_rng=env_streams(4)[1],
            comm=comm,
            dropout=dropout,
            trace=True,
        )
        np.testing.assert_array_equal(np.array(positions), res.positions)
        assert env.metrics()["coverage_pct"] == res.metrics["coverage_pct"]


def test_registered_method_is_evaluated_like_a_builtin():
    _load("custom_method").register()
    cfg = stigmarl.preset("smoke")
    a = evaluate("victim_scent", cfg, maps=2, comm="local", dropout=0.5)
    b = evaluate("victim_scent", cfg, maps=2, comm="local", dropout=0.5)
    assert a.csv_text() == b.csv_text()
    assert {r["comm"] for r in a.records} == {"local"}


def test_a_registered_method_runs_through_reproduce_on_local_workers(tmp_path):
    """The local backend forks its workers, so a method registered before ``reproduce`` is
    known to them: it is evaluated, tabled and reported like a built-in one."""
    from stigmarl.experiments.protocol import resolve_protocol
    from stigmarl.experiments.runner import RunOptions, reproduce

    _load("custom_method").register()
    keys = {"rules": ["random", "victim_scent"], "learned": ["hybrid"], "seeds": 1}
    keys |= {"dropout_methods": ["hybrid"], "dropouts": [0.0], "episodes": 4, "maps": 2}
    protocol, env, tc = resolve_protocol("smoke", None, keys)
    res = reproduce(protocol, env, tc, tmp_path / "run", RunOptions(workers=2))
    assert res.failed == []
    with open(tmp_path / "run" / "episodes.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["method"] == "victim_scent"]
    assert len(rows) == 2 and {r["map_index"] for r in rows} == {"0", "1"}
    table = (tmp_path / "run" / "tables" / "table4.csv").read_text().splitlines()
    assert any(line.startswith("victim_scent,") for line in table)


def test_shipped_scene_is_the_map_it_draws(capsys):
    """``examples/corridor.toml`` (the README's map file example) loads its map beside it:
    the grid, the three drone starts in row-major order and the victims of the text, and
    ``stigmarl run --config`` runs on it."""
    from stigmarl.cli import main
    from stigmarl.config import resolve_config

    cfg = resolve_config("smoke", overrides={"map_file": str(EXAMPLES / "corridor.txt")})
    world = cfg.map_world
    assert (cfg.height, cfg.width, cfg.n_drones) == (12, 20, 3)
    assert world.starts.tolist() == [[1, 1], [1, 2], [1, 3]]
    assert sorted(world.victims.tolist()) == [[1, 18], [7, 13], [9, 16]]
    assert main(["run", "--config", str(EXAMPLES / "corridor.toml"), "--method", "stigmergy"]) == 0
    assert "coverage_pct" in capsys.readouterr().out
