"""IPPO training speed and memory over the vector env (issue 13, item 3).

Trains :mod:`stigmarl.deep.ippo` (its defaults but ``num_envs`` and the budget) on a preset
into a temp folder and prints the agent-steps per second of the whole loop (rollout,
update and checkpoints; wall-clock, and per CPU-second of this process, which a loaded
machine changes less), the torch thread count, and the process's peak resident memory,
against the issue's targets (>= 50 k agent-steps/s, < 1 GB). One warm-up iteration first
(numba caches, torch's first calls). ``--threads`` overrides the fixed count
(:data:`stigmarl.deep.TORCH_THREADS`) to compare 1 and 2.
Run: ``nice .venv/bin/python benchmarks/bench_ippo.py [--preset smoke] [--num-envs 16]
[--steps 200000] [--threads 1]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import tempfile
import time

import stigmarl.deep as deep
from stigmarl.config import preset

TARGET_RATE = 50_000
TARGET_MEMORY = 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="smoke")
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--threads", type=int, default=deep.TORCH_THREADS)
    args = ap.parse_args()
    deep.TORCH_THREADS = args.threads  # before the learner's import fixes the count
    torch = deep.import_torch()
    from stigmarl.deep import ippo

    cfg = preset(args.preset)
    with tempfile.TemporaryDirectory() as tmp:
        one = cfg.max_steps * args.num_envs * cfg.n_drones
        warm = ippo.Config(num_envs=args.num_envs, total_steps=one)
        ippo.train("ippo", 0, cfg, warm, os.path.join(tmp, "warm"))
        tc = ippo.Config(num_envs=args.num_envs, total_steps=args.steps, checkpoint_every=10)
        wall, cpu = time.perf_counter(), time.process_time()
        res = ippo.train("ippo", 0, cfg, tc, os.path.join(tmp, "run"))
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # (kB on Linux)
    rate = res.agent_steps / wall
    print(
        f"IPPO on '{args.preset}' ({cfg.n_drones} drones, {args.num_envs} worlds, "
        f"{res.iterations} iterations of {one:,} agent-steps), torch {torch.__version__}, "
        f"{torch.get_num_threads()} thread(s), {platform.processor() or platform.machine()}, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    print(
        f"  {rate:,.0f} agent-steps/s wall ({res.agent_steps / cpu:,.0f} per CPU-second; "
        f"target {TARGET_RATE:,}: {'met' if rate >= TARGET_RATE else 'NOT met'})"
    )
    print(
        f"  peak memory {peak / 1e6:.0f} MB (target < {TARGET_MEMORY / 1e9:g} GB: "
        f"{'met' if peak < TARGET_MEMORY else 'NOT met'}); last team return "
        f"{res.final['team_return']:.1f}"
    )


if __name__ == "__main__":
    main()
