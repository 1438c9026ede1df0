"""Training and evaluation speed on the paper config, all measured in this run.

Prints the compiled training rate of ``hybrid`` (episodes/s and the projected time of one
5,000-episode run, against the 30 s target), the rate of the same Q-learning loop written in
plain Python over the reference engine (a few episodes) with the ratio, and the evaluation
rate of every method. ``--full`` also times one whole 5,000-episode training run.
Run: ``.venv/bin/python benchmarks/bench_train.py [--episodes N] [--full]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from stigmarl.config import preset
from stigmarl.evaluation import METHODS, evaluate
from stigmarl.seeding import stream
from stigmarl.sim.maps import world_for
from stigmarl.sim.reference import ReferenceEngine
from stigmarl.training import LEARNED_METHODS, TrainConfig, epsilon, load_model, train


def reference_training_episode(cfg, q, e, seed=0, lr=0.18, gamma=0.93):
    """One epsilon-greedy Q-learning episode in plain Python over the reference engine."""
    world = world_for(cfg, stream(seed, "train_maps", e))
    explore, ties = stream(seed, "exploration", e), stream(seed, "policy", e)
    eng = ReferenceEngine(cfg, "hybrid")
    eng.reset(world, stream(seed, "comm", e))
    eps = epsilon(e)
    for t in range(1, cfg.max_steps + 1):
        s = eng.state_index.copy()
        acts = []
        for i in range(cfg.n_drones):
            if explore.random() < eps:
                acts.append(min(int(explore.random() * 5), 4))
            else:
                row = q[i, s[i]]
                best = np.flatnonzero(row == row.max())
                acts.append(int(best[min(int(ties.random() * len(best)), len(best) - 1)]))
        eng.step(acts)
        for i, a in enumerate(acts):
            target = eng.rewards[i]
            if t < cfg.max_steps:
                target += gamma * q[i, eng.state_index[i]].max()
            q[i, s[i], a] += lr * (target - q[i, s[i], a])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=300, help="compiled training episodes")
    ap.add_argument("--reference-episodes", type=int, default=2)
    ap.add_argument("--maps", type=int, default=10, help="evaluation maps per method")
    ap.add_argument("--full", action="store_true", help="also time a full 5,000-episode run")
    args = ap.parse_args()
    cfg = preset("paper")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        train("hybrid", 0, cfg, TrainConfig(episodes=2), tmp / "warm")  # compile / cache load
        t0 = time.perf_counter()
        train("hybrid", 0, cfg, TrainConfig(episodes=args.episodes), tmp / "hybrid")
        wall = time.perf_counter() - t0
        rate = args.episodes / wall
        proj = 5000 / rate
        print(
            f"compiled training, hybrid, paper: {rate:7.1f} episodes/s "
            f"({args.episodes} episodes in {wall:.1f} s); projected 5,000-episode run "
            f"{proj:.1f} s   target <= 30 s: {'met' if proj <= 30 else 'NOT met'}"
        )
        q = np.full((cfg.n_drones, 276_480, 5), 2.0)
        t0 = time.perf_counter()
        for e in range(args.reference_episodes):
            reference_training_episode(cfg, q, e)
        ref_rate = args.reference_episodes / (time.perf_counter() - t0)
        print(
            f"plain-Python training over the reference engine: {ref_rate:7.3f} episodes/s; "
            f"compiled is {rate / ref_rate:.0f}x faster"
        )
        if args.full:
            t0 = time.perf_counter()
            train("hybrid", 1, cfg, TrainConfig(episodes=5000), tmp / "full")
            full = time.perf_counter() - t0
            size = sum(p.stat().st_size for p in (tmp / "full").glob("model-*.npz"))
            print(
                f"full 5,000-episode hybrid run: {full:.1f} s, model file {size / 1e6:.1f} MB"
                f"   target <= 30 s: {'met' if full <= 30 else 'NOT met'}"
            )
        models = {}
        for m in LEARNED_METHODS:
            train(m, 0, cfg, TrainConfig(episodes=20), tmp / f"eval-{m}")
            models[m] = load_model(tmp / f"eval-{m}")
        print(f"\nevaluation ({args.maps} maps, greedy, paper config):")
        for m in METHODS:
            for comm, dropout in (("global", 0.0), ("local", 0.5)):
                evaluate(m, cfg, model=models.get(m), maps=1, comm=comm, dropout=dropout)
                t0 = time.perf_counter()
                evaluate(m, cfg, model=models.get(m), maps=args.maps, comm=comm, dropout=dropout)
                r = args.maps / (time.perf_counter() - t0)
                print(f"  {m:<12} {comm:<6} comm: {r:7.1f} runs/s")


if __name__ == "__main__":
    main()
