"""Vector env speed against the PettingZoo env, both measured in this run (issue 13, item 1).

Paper config, ``hybrid`` features, global comm, uniformly random actions. Prints the medians
over alternating repeats (all see the same load) of the vector env's agent-steps per second
(wall-clock, and per CPU-second of this process) at ``B`` worlds (default 64; auto-resets
included, the random actions drawn before the timed region) on one thread and on
``--threads`` (default: numba's, i.e. every core), and of the PettingZoo env's (``step`` with
an action dict, resets included), and their ratios, against the issue's targets (>= 2 M
agent-steps/s on one core, >= 4x the PettingZoo env). The threaded figure needs the other
cores free: on a loaded host it can be below the one-thread figure.
Run: ``.venv/bin/python benchmarks/bench_vector.py [--num-envs B] [--steps T] [--repeats R]
[--threads K]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

import stigmarl
from stigmarl.config import preset
from stigmarl.threads import check_threads, max_threads
from stigmarl.vector import vector_env

TARGET_RATE = 2_000_000
TARGET_RATIO = 4.0


class Clock:
    """Wall-clock and CPU time (this process) of a ``with`` block."""

    def __enter__(self) -> Clock:
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.wall
        self.cpu = time.process_time() - self.cpu

    def rates(self, agent_steps: int) -> tuple[float, float]:
        """``agent_steps`` per wall-clock second and per CPU second."""
        return agent_steps / self.wall, agent_steps / self.cpu


def vector_runner(cfg, num_envs: int, steps: int, threads: int = 1):
    """A function timing ``steps`` batched steps of ``num_envs`` worlds on ``threads``
    threads: agent-steps/s (wall-clock, CPU)."""
    env = vector_env(cfg, num_envs=num_envs, seed=0, threads=threads)
    plan = np.random.default_rng(0).integers(0, 5, size=(steps, num_envs, cfg.n_drones))
    env.reset()
    env.step(plan[0])  # warm-up (cache load)

    def run() -> tuple[float, float]:
        env.reset()
        with Clock() as clock:
            for acts in plan:
                env.step(acts)
        return clock.rates(steps * num_envs * cfg.n_drones)

    return run


def pettingzoo_runner(cfg, steps: int):
    """A function timing ``steps`` PettingZoo steps (resets included): agent-steps/s
    (wall-clock, CPU)."""
    env = stigmarl.parallel_env(cfg)
    plan = np.random.default_rng(0).integers(0, 5, size=(steps, cfg.n_drones))
    acts = [dict(zip(env.possible_agents, row.tolist(), strict=True)) for row in plan]
    env.reset(seed=0)
    env.step(acts[0])  # warm-up
    seeds = iter(range(1, 10**6))

    def run() -> tuple[float, float]:
        env.reset(seed=next(seeds))
        with Clock() as clock:
            for a in acts:
                if not env.agents:
                    env.reset()
                env.step(a)
        return clock.rates(steps * cfg.n_drones)

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=64, help="worlds of the vector env")
    ap.add_argument("--steps", type=int, default=1000, help="steps per repeat (both envs)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=max_threads(), help="the threaded run's")
    args = ap.parse_args()
    try:
        threads = check_threads(args.threads)
    except ValueError as exc:
        ap.error(str(exc))
    cfg = preset("paper")
    load = os.getloadavg()[0]
    print(
        f"stigmarl {stigmarl.__version__} | Python {platform.python_version()} | "
        f"{platform.machine()} | {os.cpu_count()} cores"
    )
    print(
        f"paper config: {cfg.height}x{cfg.width}, {cfg.n_drones} drones, {cfg.max_steps} steps,"
        " hybrid features, global comm, random actions\n"
    )
    # they alternate, so that all see the same load of a shared machine
    counts = [1] if threads == 1 else [1, threads]
    runners = [vector_runner(cfg, args.num_envs, args.steps, k) for k in counts]
    runners.append(pettingzoo_runner(cfg, args.steps))
    rates = np.median([[run() for run in runners] for _ in range(args.repeats)], axis=0)
    (pz, pz_cpu) = rates[-1]
    print(f"load average before the run: {load:.2f} ({args.repeats} alternating repeats, medians)")
    print(f"{'agent-steps/s':>42} {'per CPU-second':>16} {'against PettingZoo':>20}")
    for k, (vec, vec_cpu) in zip(counts, rates, strict=False):
        name = f"vector env, B={args.num_envs}, {k} thread{'s' if k > 1 else ''}"
        print(f"{name:<29}: {vec:12,.0f} {vec_cpu:16,.0f} {vec / pz:19.1f}x")
    print(f"{'PettingZoo env':<29}: {pz:12,.0f} {pz_cpu:16,.0f}")
    one = rates[0][0]
    best_k, best = max(zip(counts, rates[:-1, 0], strict=False), key=lambda kv: kv[1])
    print(
        f"target >= {TARGET_RATE:,} agent-steps/s on one core: "
        f"{'met' if one >= TARGET_RATE else 'NOT met'} ({one:,.0f})"
    )
    print(
        f"target >= {TARGET_RATIO:g}x the PettingZoo env: "
        f"{'met' if best / pz >= TARGET_RATIO else 'NOT met'} ({best / pz:.1f}x on {best_k} "
        f"thread{'s' if best_k > 1 else ''})"
    )
    print(
        "(per CPU-second leaves out the time this process waited for a core, not the "
        "slowdown from caches shared with other processes; with threads it adds up all of "
        "them)"
    )


if __name__ == "__main__":
    main()
