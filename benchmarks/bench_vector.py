"""Vector env speed against the PettingZoo env, both measured in this run (issue 13, item 1).

Paper config, ``hybrid`` features, global comm, uniformly random actions, one core. Prints the
medians over alternating repeats (both see the same load) of the vector env's agent-steps per
second (wall-clock, and per CPU-second of this process) at ``B`` worlds (default 64; auto-resets
included, the random actions drawn before the timed region) and of the PettingZoo env's
(``step`` with an action dict, resets included), and their ratio, against the issue's targets
(>= 2 M agent-steps/s and >= 4x the PettingZoo env).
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


def vector_runner(cfg, num_envs: int, steps: int):
    """A function timing ``steps`` batched steps of ``num_envs`` worlds: agent-steps/s
    (wall-clock, CPU)."""
    env = vector_env(cfg, num_envs=num_envs, seed=0)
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
    (vec, vec_cpu), (pz, pz_cpu) = np.median(rates, axis=0)
    print(f"load average before the run: {load:.2f} ({args.repeats} alternating repeats, medians)")
    print(f"{'agent-steps/s':>33} {'per CPU-second':>16}")
    print(f"vector env, B={args.num_envs:<4}: {vec:14,.0f} {vec_cpu:16,.0f}")
    print(f"PettingZoo env     : {pz:14,.0f} {pz_cpu:16,.0f}")
    print(f"ratio              : {vec / pz:13.1f}x {vec_cpu / pz_cpu:15.1f}x")
    for what, wall, cpu, target in (
        (f">= {TARGET_RATE:,} agent-steps/s", vec, vec_cpu, TARGET_RATE),
        (f">= {TARGET_RATIO:g}x the PettingZoo env", vec / pz, vec_cpu / pz_cpu, TARGET_RATIO),
    ):
        print(
            f"target {what}: wall-clock {'met' if wall >= target else 'NOT met'}, "
            f"per CPU-second {'met' if cpu >= target else 'NOT met'}"
        )
    print(
        "(per CPU-second leaves out the time this process waited for a core, not the "
        "slowdown from caches shared with other processes)"
    )


if __name__ == "__main__":
    main()
