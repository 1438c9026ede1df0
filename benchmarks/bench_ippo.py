"""Deep learners' training speed and memory over the vector env (issue 13, item 3): IPPO,
MAPPO, IQL, QMIX and VDN.

Trains each ``--learner`` (:mod:`stigmarl.deep.ippo`, :mod:`stigmarl.deep.mappo`,
:mod:`stigmarl.deep.iql`, :mod:`stigmarl.deep.qmix`, :mod:`stigmarl.deep.vdn`; their
defaults but ``num_envs`` and the budget) on a preset into a temp folder, each in a process
of its own (so each peak memory is its own), one after the other, and prints the agent-steps
per second of the whole loop (rollout, update and checkpoints; wall-clock, and per
CPU-second of the process, which a loaded machine changes less), the torch thread count, and
the process's peak resident memory, against the issue's targets (>= 50 k agent-steps/s,
< 1 GB). One warm-up iteration first (numba caches, torch's first calls; for the
Q-learners, before their first update: updates start after ``learning_starts``).
``--threads`` overrides the fixed count (:data:`stigmarl.deep.TORCH_THREADS`) to compare 1
and 2. Without ``--num-envs`` each learner runs its default worlds; as in ``stigmarl train``,
a memory-bound default that does not fit the world (MAPPO's worlds, QMIX's replay buffer on
``paper``) is lowered to the largest that fits and said so. Run: ``nice .venv/bin/python
benchmarks/bench_ippo.py [--learner ippo,mappo,iql,qmix,vdn] [--preset smoke] [--num-envs
N] [--steps 200000] [--threads 1]``.
The issue's IPPO figure is on the paper world at the learners' default budget:
``--learner ippo --preset paper --steps 2000000`` (MAPPO there takes at most 4 worlds,
``ppo.STATE_BUFFER_LIMIT``, and is lowered to them).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import stigmarl.deep as deep
from stigmarl.config import ConfigError, preset

TARGET_RATE = 50_000
TARGET_MEMORY = 1e9
LEARNERS = ("ippo", "mappo", "iql", "qmix", "vdn")
"""The learners benchmarked, each the method of its name."""


def bench(learner: str, preset_name: str, num_envs: int | None, steps: int) -> None:
    """Train ``learner`` in this process and print its figures (``num_envs`` None: the
    learner's default; a memory-bound default that does not fit is lowered as ``train``
    lowers it, :func:`stigmarl.deep.fit_memory_defaults`)."""
    import importlib

    torch = deep.import_torch()
    module = importlib.import_module(f"stigmarl.deep.{learner}")
    cfg = preset(preset_name)
    given = {"total_steps": steps, "checkpoint_every": 10}
    if num_envs is not None:
        given["num_envs"] = num_envs
    try:
        tc, lowered = deep.fit_memory_defaults(
            module, learner, cfg, module.Config(**given), set(given)
        )
        module.check_fits(learner, cfg, tc)
    except ConfigError as exc:
        sys.exit(f"bench_ippo.py: error: {learner}: {exc}")
    for key, default, value in lowered:
        print(f"{learner}: {key} lowered from its default {default} to {value} (as train does)")
    num_envs = tc.num_envs
    with tempfile.TemporaryDirectory() as tmp:
        one = cfg.max_steps * num_envs * cfg.n_drones
        warm = dataclasses.replace(tc, total_steps=one)
        module.train(learner, 0, cfg, warm, os.path.join(tmp, "warm"))
        wall, cpu = time.perf_counter(), time.process_time()
        res = module.train(learner, 0, cfg, tc, os.path.join(tmp, "run"))
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # (kB on Linux)
    rate = res.agent_steps / wall
    print(
        f"{learner.upper()} on '{preset_name}' ({cfg.n_drones} drones, {num_envs} worlds, "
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
        f"{res.final['team_return']:.1f}",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--learner", default=",".join(LEARNERS), help="comma-separated learners")
    ap.add_argument("--preset", default="smoke")
    ap.add_argument(
        "--num-envs", type=int, default=None, help="worlds a rollout (default: the learner's)"
    )
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--threads", type=int, default=deep.TORCH_THREADS)
    args = ap.parse_args()
    learners = args.learner.split(",")
    bad = [name for name in learners if name not in LEARNERS]
    if bad:
        ap.error(f"--learner: unknown learner {bad[0]!r} (choose from {', '.join(LEARNERS)})")
    if len(learners) == 1:
        deep.TORCH_THREADS = args.threads  # before the learner's import fixes the count
        bench(learners[0], args.preset, args.num_envs, args.steps)
        return
    for name in learners:  # each in a fresh process: its own peak memory and torch state
        argv = [sys.executable, __file__, "--learner", name, "--preset", args.preset]
        argv += ["--steps", str(args.steps), "--threads", str(args.threads)]
        if args.num_envs is not None:
            argv += ["--num-envs", str(args.num_envs)]
        if subprocess.run(argv).returncode != 0:
            sys.exit(1)  # (its error is printed)


if __name__ == "__main__":
    main()
