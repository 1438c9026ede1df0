"""Cost of each fault and sensing model against the plain local-comm episode, in one run.

Runs whole compiled episodes (the ``stigmergy`` rule by default, local comm; the baseline is
the independent link model with dropout 0.25) on the same maps with each model switched on alone, in
interleaved rounds so that the host's drift hits every variant alike, and prints each
variant's median and its ratio to the baseline measured in the same rounds (the target:
within 2x). A model that fails drones makes an episode cheaper (a failed drone does nothing).
Run: ``.venv/bin/python benchmarks/bench_faults.py [--preset paper|large] [--episodes N]
[--rounds R] [--variants "delay 5 steps,corruption 0.01"]`` (``--variants``: some of them,
the baseline always).
"""

from __future__ import annotations

import argparse
import os
import platform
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--episodes", type=int, default=4, help="episodes per variant per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--method", default="stigmergy")
    ap.add_argument("--variants", help="comma-separated variant names (default: all)")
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
    print_costs(fault_costs(args.preset, args.episodes, args.rounds, args.method, names))


if __name__ == "__main__":
    main()
