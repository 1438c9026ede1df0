"""Cost of each fault and sensing model against the plain local-comm episode, in one run.

Runs whole compiled episodes (the ``stigmergy`` rule by default, local comm; the baseline is
the independent link model with dropout 0.25) on the same maps with each model switched on alone, in
interleaved rounds so that the host's drift hits every variant alike, and prints each
variant's median and its ratio to the baseline measured in the same rounds (the target:
within 2x). A model that fails drones makes an episode cheaper (a failed drone does nothing).
Run: ``.venv/bin/python benchmarks/bench_faults.py [--preset paper|large] [--episodes N]
[--rounds R] [--variants "delay 5 steps,corruption 0.01"]`` (``--variants``: some of them,
the baseline always). ``--memory`` prints instead the peak resident memory of a ``stigmarl
run`` process of the preset in local comm without and with ``comm_delay = 5`` (the issue's
bound: 1 GB a worker on ``large``), each in a fresh process after one that compiles.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time

import numpy as np

import stigmarl
from stigmarl.config import preset
from stigmarl.rollout import run_episode
from stigmarl.seeding import fault_streams, stream
from stigmarl.sim.comm import Comm
from stigmarl.sim.maps import generate_world
from stigmarl.sim.params import pack

BASELINE = "local iid (baseline)"
VARIANTS = {
    BASELINE: {},
    "gilbert-elliott links": {"link_model": "gilbert_elliott"},
    "distance links": {"link_model": "distance"},
    "detection exponential": {"detection_model": "exponential", "pod_range": 1.5},
    "false alarms 0.01": {"false_alarm_rate": 0.01},
    "failures 0.001/step": {"failure_rate": 0.001, "hazard_failure_prob": 0.2},
    "delay 5 steps": {"comm_delay": 5},
    "delay 2 + jitter 3": {"comm_delay": 2, "comm_delay_jitter": 3},
    "corruption 0.01": {"map_corruption": 0.01},
    "every model": {
        "link_model": "gilbert_elliott",
        "detection_model": "exponential",
        "pod_range": 1.5,
        "false_alarm_rate": 0.01,
        "failure_rate": 0.001,
        "hazard_failure_prob": 0.2,
        "comm_delay": 2,
        "comm_delay_jitter": 3,
        "map_corruption": 0.01,
    },
}


def fault_costs(
    preset_name: str,
    episodes: int,
    rounds: int,
    method: str = "stigmergy",
    names: tuple[str, ...] = tuple(VARIANTS),
) -> dict[str, float]:
    """Median seconds of an episode of each of the ``VARIANTS`` ``names`` (``episodes``
    maps, ``rounds`` interleaved rounds, after a warm-up episode of each)."""
    base = preset(preset_name)
    comm = Comm("local", 0.25)
    plain = Comm("local", 0.0)  # (another link model than iid takes no dropout)
    worlds = [generate_world(base, stream(0, "eval_maps", k)) for k in range(episodes)]
    configs = {name: base.replace(**VARIANTS[name]) for name in names}
    comms = {name: comm if cfg.link_model == "iid" else plain for name, cfg in configs.items()}
    params = {name: pack(cfg, "hybrid", comms[name]) for name, cfg in configs.items()}

    def episode(name: str, k: int) -> float:
        t0 = time.perf_counter()
        run_episode(
            configs[name],
            worlds[k],
            method,
            policy_rng=stream(0, "policy", k),
            comm_rng=stream(0, "comm", k),
            comm=comms[name],
            fault_rngs=fault_streams(0, k),
            params=params[name],
        )
        return time.perf_counter() - t0

    for name in names:  # warm-up (compile or load the cache)
        episode(name, 0)
    times: dict[str, list[float]] = {name: [] for name in names}
    for _ in range(rounds):
        for k in range(episodes):
            for name in names:
                times[name].append(episode(name, k))
    return {name: float(np.median(t)) for name, t in times.items()}


def print_costs(med: dict[str, float]) -> None:
    """Each variant's median and its ratio to the local iid baseline, against the 2x target."""
    ref = med[BASELINE]
    for name, m in med.items():
        ratio = m / ref
        verdict = (
            "" if name == BASELINE else (f"   target <= 2x: {'met' if ratio <= 2.0 else 'NOT met'}")
        )
        print(f"{name:24s}: median {m * 1e3:9.2f} ms   x{ratio:5.2f}{verdict}")


MEMORY_TARGET = 10**9
"""Bytes a worker may take with ``comm_delay = 5`` on ``large`` (the issue's 1 GB)."""


_PEAK = (
    "import resource, sys; from stigmarl.cli import main; code = main(sys.argv[1:]); "
    "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, code)"
)
"""A ``stigmarl`` command in a process that prints its own peak resident memory (KiB on
Linux) and exit code after it."""


def print_memory(preset_name: str, method: str) -> None:
    """The peak resident memory of one ``stigmarl run`` of ``preset_name`` in local comm,
    without and with ``comm_delay = 5``, each a fresh process (its kernels compiled by a
    first, unmeasured run)."""
    run = ["run", "--preset", preset_name, "--method", method, "--comm", "local"]
    run += ["--dropout", "0.25", "--json"]
    subprocess.run(
        [sys.executable, "-c", _PEAK, *run], check=True, capture_output=True
    )  # (compiles)
    for label, extra in (("local iid", []), ("comm_delay = 5", ["--set", "comm_delay=5"])):
        cmd = [sys.executable, "-c", _PEAK, *run, *extra]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        kib, code = out.split()[-2:]
        peak = int(kib) * 1024
        verdict = "met" if peak < MEMORY_TARGET else "NOT met"
        print(
            f"  {label:15s}: peak {peak / 1e6:5.0f} MB (target < {MEMORY_TARGET / 1e9:g} GB: "
            f"{verdict}){'' if code == '0' else f', exit {code}'}",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--episodes", type=int, default=4, help="episodes per variant per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--method", default="stigmergy")
    ap.add_argument("--variants", help="comma-separated variant names (default: all)")
    ap.add_argument("--memory", action="store_true", help="peak memory with comm_delay = 5")
    args = ap.parse_args()
    names = tuple(VARIANTS)
    if args.variants:
        asked = set(args.variants.split(","))
        if asked - set(VARIANTS):
            unknown = ", ".join(sorted(asked - set(VARIANTS)))
            ap.error(f"--variants: unknown {unknown}; known: {', '.join(VARIANTS)}")
        names = (BASELINE, *(v for v in VARIANTS if v in asked and v != BASELINE))
    base = preset(args.preset)
    print(
        f"stigmarl {stigmarl.__version__} | Python {platform.python_version()} | "
        f"{platform.machine()} | {os.cpu_count()} cores | preset {args.preset} "
        f"({base.height}x{base.width}, {base.n_drones} drones, {base.max_steps} steps), "
        f"{args.method}, {Comm('local', 0.25)}"
    )
    if args.memory:
        print_memory(args.preset, args.method)
        return
    print_costs(fault_costs(args.preset, args.episodes, args.rounds, args.method, names))


if __name__ == "__main__":
    main()
