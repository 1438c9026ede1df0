"""Simulator speed on the paper config with random actions, all measured in this run.

Prints the compiled whole-episode rate (global and local comm), the plain-Python reference's
rate and the ratio, and the PettingZoo-API step rate, each against the issue's target; then
the ``large`` preset (100 x 100, 50 drones, 1,000 steps): a ``stigmergy`` episode as run, in
global comm and in local comm (one map per drone), and their ratio; each fault model's local
episode against the local iid one (``bench_faults.py``, the issue's target: within 2x); with
``--against DIR`` (a tree exported by ``git archive c3c77ff src | tar -x -C DIR``), the local
episode of that tree and of this one in interleaved worker processes (``ab_trees.py``'s
``large`` measure) and the speed-up (the issue's target: >= 4x against c3c77ff).
Run: ``.venv/bin/python benchmarks/bench_sim.py [--episodes N] [--large-episodes N]
[--against DIR [--rounds-against R]]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import stigmarl
from stigmarl.config import preset
from stigmarl.rollout import run_episode
from stigmarl.seeding import stream
from stigmarl.sim.comm import Comm
from stigmarl.sim.maps import generate_world
from stigmarl.sim.params import pack
from stigmarl.sim.reference import ReferenceEngine

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_faults import fault_costs, print_costs  # noqa: E402


def _worlds(cfg, n):
    return [generate_world(cfg, stream(0, "eval_maps", k)) for k in range(n)]


def bench_compiled(cfg, worlds, comm, dropout, repeats, full_state=False, method="random"):
    comm = Comm(comm, dropout)
    params = pack(cfg, "hybrid", comm)
    run_episode(
        cfg,
        worlds[0],
        method,
        policy_rng=stream(0, "policy", 0),
        comm_rng=stream(0, "comm", 0),
        comm=comm,
        params=params,
        full_state=full_state,
    )  # warm-up (cache load)
    times = []
    for rep in range(repeats):
        for k, world in enumerate(worlds):
            t0 = time.perf_counter()
            run_episode(
                cfg,
                world,
                method,
                policy_rng=stream(rep, "policy", k),
                comm_rng=stream(rep, "comm", k),
                comm=comm,
                params=params,
                full_state=full_state,
            )
            times.append(time.perf_counter() - t0)
    return np.array(times)


def bench_reference(cfg, worlds):
    times = []
    for k, world in enumerate(worlds):
        eng = ReferenceEngine(cfg)
        rng = stream(0, "policy", k)
        t0 = time.perf_counter()
        eng.reset(world, stream(0, "comm", k))
        for _ in range(cfg.max_steps):
            eng.step(np.minimum((rng.random(cfg.n_drones) * 5).astype(np.int64), 4))
        times.append(time.perf_counter() - t0)
    return np.array(times)


def bench_env(cfg, episodes):
    env = stigmarl.parallel_env(cfg)
    rng = np.random.default_rng(0)
    plan = rng.integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    acts = [dict(zip(env.possible_agents, row.tolist(), strict=True)) for row in plan]
    env.reset(seed=0)
    env.step(acts[0])  # warm-up
    steps = 0
    t0 = time.perf_counter()
    for ep in range(episodes):
        env.reset(seed=ep)
        for a in acts:
            env.step(a)
            steps += 1
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20, help="compiled episodes per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--reference-episodes", type=int, default=3)
    ap.add_argument("--env-episodes", type=int, default=6)
    ap.add_argument("--large-episodes", type=int, default=3, help="large-preset episodes")
    ap.add_argument("--fault-rounds", type=int, default=2, help="large fault-model rounds")
    ap.add_argument("--against", help="a source tree (DIR/src/stigmarl) to compare with")
    ap.add_argument("--rounds-against", type=int, default=3)
    args = ap.parse_args()
    cfg = preset("paper")
    worlds = _worlds(cfg, args.episodes)
    agent_steps = cfg.max_steps * cfg.n_drones
    print(
        f"stigmarl {stigmarl.__version__} | Python {platform.python_version()} | "
        f"{platform.machine()} | {os.cpu_count()} cores (single-threaded run)"
    )
    print(
        f"paper config: {cfg.height}x{cfg.width}, {cfg.n_drones} drones, {cfg.max_steps} steps,"
        " random actions\n"
    )

    full = bench_compiled(cfg, worlds, "global", 0.0, args.repeats, full_state=True)
    fmed = float(np.median(full))
    print(
        f"compiled episode, global comm : median {fmed * 1e3:7.2f} ms  (min "
        f"{full.min() * 1e3:.2f})  {1 / fmed:8.1f} episodes/s  {agent_steps / fmed:12,.0f} "
        f"agent-steps/s   target <= 5 ms: {'met' if fmed <= 5e-3 else 'NOT met'}"
    )
    print(
        "    (full state: all four layers and every drone's observation and Table 3 state, "
        "every step)"
    )
    lazy = bench_compiled(cfg, worlds, "global", 0.0, max(1, args.repeats // 2))
    lmed_g = float(np.median(lazy))
    print(
        f"  as run for method 'random'  : median {lmed_g * 1e3:7.2f} ms  {1 / lmed_g:8.1f} "
        "episodes/s  (computes only what the method reads: no comm layer, no "
        "observations)"
    )
    loc = bench_compiled(
        cfg, worlds[: max(2, args.episodes // 4)], "local", 0.25, 1, full_state=True
    )
    lmed = float(np.median(loc))
    print(
        f"compiled episode, local comm  : median {lmed * 1e3:7.2f} ms  "
        f"{1 / lmed:8.1f} episodes/s  (dropout 0.25, one map per drone, full state)"
    )
    ref = bench_reference(cfg, worlds[: args.reference_episodes])
    rmed = float(np.median(ref))
    ratio = rmed / fmed
    print(
        f"reference episode, global     : median {rmed * 1e3:7.1f} ms  "
        f"{1 / rmed:8.2f} episodes/s   speed-up of the full-state compiled episode "
        f"{ratio:5.0f}x   target >= 100x: {'met' if ratio >= 100 else 'NOT met'}"
    )
    rate = bench_env(cfg, args.env_episodes)
    verdict = "met" if rate >= 20_000 else "NOT met"
    print(
        f"PettingZoo parallel API       : {rate:10,.0f} env steps/s "
        f"({rate * cfg.n_drones:,.0f} agent-steps/s)   target >= 20,000: {verdict}"
    )
    bench_large(args.large_episodes)
    print("\nlarge preset, local comm, each fault model against local iid (dropout 0.25):")
    print_costs(fault_costs("large", 1, args.fault_rounds))
    if args.against:
        bench_against(Path(args.against), args.rounds_against)


def bench_large(episodes: int) -> None:
    """The ``large`` preset: a ``stigmergy`` episode as run, global and local comm."""
    cfg = preset("large")
    worlds = _worlds(cfg, episodes)
    print(
        f"\nlarge preset: {cfg.height}x{cfg.width}, {cfg.n_drones} drones, {cfg.max_steps:,} "
        "steps, method 'stigmergy' as run (three layers, no observations)"
    )
    glob = float(np.median(bench_compiled(cfg, worlds, "global", 0.0, 1, method="stigmergy")))
    print(f"compiled episode, global comm : median {glob * 1e3:8.1f} ms")
    for dropout in (0.0, 0.25):
        loc = float(np.median(bench_compiled(cfg, worlds, "local", dropout, 1, method="stigmergy")))
        print(
            f"compiled episode, local {dropout:.2f} : median {loc * 1e3:8.1f} ms   "
            f"{loc / glob:5.1f}x the global episode (one map per drone, dropout {dropout})"
        )


def bench_against(tree: Path, rounds: int) -> None:
    """The local ``large`` episode of ``tree`` and of this tree, in worker processes of
    ``ab_trees.py`` (its ``large`` measure), interleaved round by round."""
    here = Path(__file__).resolve().parent
    trees = {"baseline": tree.resolve(), "this tree": here.parent}
    tool = str(here / "ab_trees.py")
    medians: dict[str, list[float]] = {name: [] for name in trees}
    for r in range(rounds):
        for name in list(trees)[r % 2 :] + list(trees)[: r % 2]:
            env = dict(os.environ, PYTHONPATH=str(trees[name] / "src"))
            cmd = [sys.executable, tool, "--worker", "--what", "large"]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            line = next(ln for ln in out.stdout.splitlines() if ln.startswith("RESULT "))
            medians[name].append(json.loads(line[7:])["large ms"][2] / 1e3)
    base, now = (statistics.median(medians[name]) for name in trees)
    print(
        f"\nlocal large episode (dropout 0 and 0.25), {rounds} interleaved rounds, median: "
        f"{tree} {base:.2f} s, this tree {now:.2f} s, speed-up {base / now:.2f}x   "
        f"target >= 4x: {'met' if base / now >= 4.0 else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
