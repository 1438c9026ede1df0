"""Vector env speed against the PettingZoo env, both measured in this run (issue 13, item 1).

Paper config, ``hybrid`` features, global comm, uniformly random actions, one core. Prints the
medians over alternating repeats (both see the same load) of the vector env's agent-steps/s at
``B`` worlds (default 64; auto-resets included, the random actions drawn before the timed
region) and of the PettingZoo env's (``step`` with an action dict, resets included), and their
ratio, against the issue's targets (>= 2 M agent-steps/s and >= 4x the PettingZoo env).
Run: ``.venv/bin/python benchmarks/bench_vector.py [--num-envs B] [--steps T] [--repeats R]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

import stigmarl
from stigmarl.config import preset
from stigmarl.vector import vector_env

TARGET_RATE = 2_000_000
TARGET_RATIO = 4.0


def vector_runner(cfg, num_envs: int, steps: int):
    """A function timing ``steps`` batched steps of ``num_envs`` worlds: agent-steps/s."""
    env = vector_env(cfg, num_envs=num_envs, seed=0)
    plan = np.random.default_rng(0).integers(0, 5, size=(steps, num_envs, cfg.n_drones))
    env.reset()
    env.step(plan[0])  # warm-up (cache load)

    def run() -> float:
        env.reset()
        t0 = time.perf_counter()
        for acts in plan:
            env.step(acts)
        return steps * num_envs * cfg.n_drones / (time.perf_counter() - t0)

    return run


def pettingzoo_runner(cfg, steps: int):
    """A function timing ``steps`` PettingZoo steps (resets included): agent-steps/s."""
    env = stigmarl.parallel_env(cfg)
    plan = np.random.default_rng(0).integers(0, 5, size=(steps, cfg.n_drones))
    acts = [dict(zip(env.possible_agents, row.tolist(), strict=True)) for row in plan]
    env.reset(seed=0)
    env.step(acts[0])  # warm-up
    seeds = iter(range(1, 10**6))

    def run() -> float:
        env.reset(seed=next(seeds))
        t0 = time.perf_counter()
        for a in acts:
            if not env.agents:
                env.reset()
            env.step(a)
        return steps * cfg.n_drones / (time.perf_counter() - t0)

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=64, help="worlds of the vector env")
    ap.add_argument("--steps", type=int, default=1000, help="steps per repeat (both envs)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cfg = preset("paper")
    load = os.getloadavg()[0]
    print(
        f"stigmarl {stigmarl.__version__} | Python {platform.python_version()} | "
        f"{platform.machine()} | {os.cpu_count()} cores (single-threaded run)"
    )
    print(
        f"paper config: {cfg.height}x{cfg.width}, {cfg.n_drones} drones, {cfg.max_steps} steps,"
        " hybrid features, global comm, random actions\n"
    )
    # the two alternate, so that both see the same load of a shared machine
    runners = (vector_runner(cfg, args.num_envs, args.steps), pettingzoo_runner(cfg, args.steps))
    rates = np.array([[run() for run in runners] for _ in range(args.repeats)])
    vec, pz = np.median(rates, axis=0)
    ratio = vec / pz
    print(f"load average before the run: {load:.2f} ({args.repeats} alternating repeats, medians)")
    print(
        f"vector env, B={args.num_envs:<4}: {vec:12,.0f} agent-steps/s   "
        f"target >= {TARGET_RATE:,}: {'met' if vec >= TARGET_RATE else 'NOT met'}"
    )
    print(f"PettingZoo env     : {pz:12,.0f} agent-steps/s")
    print(
        f"ratio              : {ratio:12.1f} x               "
        f"target >= {TARGET_RATIO:g}x: {'met' if ratio >= TARGET_RATIO else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
