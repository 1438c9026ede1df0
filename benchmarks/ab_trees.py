"""Interleaved A/B of whole source trees (e.g. an old commit against this one), same run.

Each round starts one worker process per tree (``PYTHONPATH=<tree>/src``), the order rotating
round by round, and each worker times, on the paper config: the compiled episode of ``random``
with the full state and as run (lazy), a local-comm full-state episode (dropout 0.25), a
``large``-preset local-comm ``stigmergy`` episode as run (dropout 0 and 0.25, ``LARGE_MAPS``
maps each), a Q-learning episode of ``hybrid`` (``run_episode`` with learning), ``train`` of
``hybrid`` (per episode, from its progress callback) and the PettingZoo API (per env step:
``env`` the step alone, ``env_infos`` the step and a read of every agent's infos, ``env_state``
the step and then ``state()``, as a centralised trainer or TorchRL's
``PettingZooWrapper(return_state=True)`` calls them) and the vector env (``vector``: per step
of ``VECTOR_WORLDS`` worlds, auto-resets included; ``vector2`` on two threads, a tree that has
them). The summary gives, per tree, the minimum and the median over rounds of each worker's
10th percentile and median (on a busy host the 10th percentile is the steadier figure), and,
with two trees or more, each tree's speed against the first (the first's time over its, from
the 10th percentiles: above 1 is faster); then the vector env's agent-steps/s (and its speed
against each tree's PettingZoo step), the PettingZoo step's, and the PettingZoo step's speed
against issue 13's target (``PZ_TARGET`` times the first tree's, the first being main at
b7e0c20).

The worker runs on the old API too (``stigmarl.sim.episode.run_episode``, commit 557494d),
so a tree exported with ``git archive <commit> src | tar -x -C <dir>`` can be compared.
Run: ``.venv/bin/python benchmarks/ab_trees.py old=<dir> new=. [--rounds N] [--what ...]
[--fresh-caches]``. ``--fresh-caches`` gives each tree a numba cache of its own, compiled in
this run (the first round then compiles): a tree's kernel cache from an earlier session ran
its episodes 5-35 % slower than one compiled in the run in a comparison on 2026-12-25 (cause
not found), so a fair A/B compiles both.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MEASURES = tuple(
    "full lazy local large qlearn train env env_infos env_state vector vector2".split()
)


VECTOR_WORLDS = 64
"""Worlds of the ``vector`` measure (issue 13's B)."""

PZ_TARGET = 1.5
"""Issue 13's target for the PettingZoo step: this speed against main's at b7e0c20."""

LARGE_MAPS = 2
"""Maps per dropout of the ``large`` measure (each episode takes seconds)."""


def _spread(ts: list[float] | np.ndarray) -> list[float]:
    ts = np.asarray(ts)
    return [float(ts.min()), float(np.percentile(ts, 10)), float(np.median(ts))]


def worker(what: list[str]) -> dict:
    """Time the measures of ``what`` in this process (the tree on ``sys.path``)."""
    from stigmarl.config import preset
    from stigmarl.seeding import stream
    from stigmarl.sim.maps import generate_world
    from stigmarl.sim.params import pack

    try:
        from stigmarl.rollout import Learning, run_episode
        from stigmarl.sim.comm import Comm

        new = True
    except ImportError:  # the API of 557494d
        from stigmarl.sim.episode import Learning, run_episode

        new = False
    cfg = preset("paper")
    worlds = [generate_world(cfg, stream(0, "eval_maps", k)) for k in range(20)]

    def packed(comm: str = "global", dropout: float = 0.0):  # noqa: ANN202
        return (
            pack(cfg, "hybrid", Comm(comm, dropout)) if new else pack(cfg, "hybrid", comm, dropout)
        )

    def episodes(
        full: bool, comm: str = "global", dropout: float = 0.0, reps: int = 5, nw: int = 20
    ):  # noqa: ANN202, E501
        params = packed(comm, dropout)
        kw = {"comm": Comm(comm, dropout)} if new else {"comm": comm, "dropout": dropout}
        ts = []
        for rep in range(reps + 1):  # (the first: warm-up)
            for k, world in enumerate(worlds[:nw]):
                gens = {"policy_rng": stream(rep, "policy", k), "comm_rng": stream(rep, "comm", k)}
                t0 = time.perf_counter()
                run_episode(cfg, world, params=params, full_state=full, **gens, **kw)
                if rep:
                    ts.append((time.perf_counter() - t0) * 1e3)
        return _spread(ts)

    out: dict = {}
    if "full" in what:
        out["full ms"] = episodes(True)
    if "lazy" in what:
        out["lazy ms"] = episodes(False)
    if "local" in what:
        out["local ms"] = episodes(True, "local", 0.25, reps=3, nw=8)
    if "large" in what:
        big = preset("large")
        ts = []
        for dropout in (0.0, 0.25):
            params = pack(big, "hybrid", Comm("local", dropout))
            for k in range(-1, LARGE_MAPS):  # (the first: warm-up)
                j = max(k, 0)
                world = generate_world(big, stream(0, "eval_maps", j))
                gens = {"policy_rng": stream(0, "policy", j), "comm_rng": stream(0, "comm", j)}
                t0 = time.perf_counter()
                run_episode(
                    big, world, "stigmergy", comm=Comm("local", dropout), params=params, **gens
                )
                if k >= 0:
                    ts.append((time.perf_counter() - t0) * 1e3)
        out["large ms"] = _spread(ts)
    if "qlearn" in what:
        params = packed()
        q = np.zeros((cfg.n_drones, params.n_states, 5))
        touched = np.zeros(q.shape[:2], dtype=np.bool_)
        ts = []
        for e in range(101):
            learning = Learning(0.5, 0.18, 0.93, stream(0, "exploration", e), touched)
            kw = {"q": q, "learning": learning, "params": params}
            method = {"method": "hybrid"} if new else {"policy": "q", "features": "hybrid"}
            t0 = time.perf_counter()
            run_episode(cfg, worlds[e % 20], policy_rng=stream(0, "policy", e), **method, **kw)
            if e:
                ts.append((time.perf_counter() - t0) * 1e3)
        out["qlearn ms"] = _spread(ts)
    if "train" in what:
        from stigmarl.training import TrainConfig, train

        with tempfile.TemporaryDirectory() as tmp:
            train("hybrid", 0, cfg, TrainConfig(episodes=2), Path(tmp) / "warm")
            stamps: list[float] = []
            train(
                "hybrid",
                0,
                cfg,
                TrainConfig(episodes=300),
                Path(tmp) / "run",
                on_episode=lambda e, row: stamps.append(time.perf_counter()),
            )
        out["train ms/episode"] = _spread(np.diff(stamps) * 1e3)
    for measure in ("env", "env_infos", "env_state"):
        if measure in what:
            out[f"{measure} us/step"] = _spread(_env_steps(cfg, measure))
    if "vector" in what:
        out["vector us/step"] = _spread(_vector_steps(cfg))
    if "vector2" in what:
        from stigmarl.vector import vector_env

        if "threads" in inspect.signature(vector_env).parameters:  # (a tree that has them)
            out["vector2 us/step"] = _spread(_vector_steps(cfg, threads=2))
    return out


def _vector_steps(cfg, threads: int = 1) -> list[float]:  # noqa: ANN001
    """Microseconds per vector env step of ``VECTOR_WORLDS`` worlds (auto-resets included) on
    ``threads`` threads, in blocks of 50 steps of two episodes of random actions."""
    from stigmarl.vector import vector_env

    kwargs = {} if threads == 1 else {"threads": threads}
    env = vector_env(cfg, num_envs=VECTOR_WORLDS, seed=0, **kwargs)
    shape = (2 * cfg.max_steps, VECTOR_WORLDS, cfg.n_drones)
    plan = np.random.default_rng(0).integers(0, 5, size=shape)
    env.reset()
    env.step(plan[0])  # (warm-up)
    env.reset()
    ts = []
    for k in range(0, len(plan), 50):
        t0 = time.perf_counter()
        for acts in plan[k : k + 50]:
            env.step(acts)
        ts.append((time.perf_counter() - t0) / 50 * 1e6)
    return ts


def _env_steps(cfg, measure: str) -> list[float]:  # noqa: ANN001
    """Microseconds per PettingZoo env step (``env``; with a read of every agent's infos after
    it, ``env_infos``; with ``state()`` after it, ``env_state``), in blocks of 50 steps of 12
    episodes of random actions."""
    import stigmarl

    env = stigmarl.parallel_env(cfg)
    plan = np.random.default_rng(0).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    acts = [dict(zip(env.possible_agents, row.tolist(), strict=True)) for row in plan]
    env.reset(seed=0)
    env.step(acts[0])
    env.state()  # (warm-up: compiles or loads the read-out's cache)
    ts = []
    for ep in range(12):
        env.reset(seed=ep)
        for k in range(0, len(acts), 50):
            t0 = time.perf_counter()
            if measure == "env_state":
                for a in acts[k : k + 50]:
                    env.step(a)
                    env.state()
            elif measure == "env_infos":
                for a in acts[k : k + 50]:
                    for info in env.step(a)[4].values():
                        info["state_index"]
            else:
                for a in acts[k : k + 50]:
                    env.step(a)
            ts.append((time.perf_counter() - t0) / 50 * 1e6)
    return ts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trees", nargs="*", help="name=path of a tree holding src/stigmarl")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--what", default=",".join(MEASURES), help="comma-separated measures")
    ap.add_argument(
        "--fresh-caches",
        action="store_true",
        help="a numba cache per tree, compiled in this run (NUMBA_CACHE_DIR)",
    )
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print("RESULT " + json.dumps(worker(args.what.split(","))))
        return
    trees = dict(t.split("=", 1) for t in args.trees)
    names = list(trees)
    results: dict[str, dict[str, list]] = {n: {} for n in names}
    caches = tempfile.TemporaryDirectory(prefix="ab-trees-") if args.fresh_caches else None
    for r in range(args.rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        for name in order:
            env = dict(os.environ, PYTHONPATH=str(Path(trees[name]).resolve() / "src"))
            if caches is not None:
                env["NUMBA_CACHE_DIR"] = str(Path(caches.name) / name)
            cmd = [sys.executable, __file__, "--worker", "--what", args.what]
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if not lines:
                print(f"round {r} {name}: failed\n{proc.stderr[-2000:]}", flush=True)
                continue
            got = json.loads(lines[0][7:])
            print(f"round {r} {name}: {got}", flush=True)
            for k, v in got.items():
                results[name].setdefault(k, []).append(v)
    print(f"\n{'measure':<18} {'tree':<8} {'min':>9} {'p10 (median of rounds)':>24} {'median':>9}")
    for k in results[names[0]]:
        for name in names:
            v = results[name].get(k)
            if v:
                lo = min(x[0] for x in v)
                p10 = statistics.median(x[1] for x in v)
                med = statistics.median(x[2] for x in v)
                print(f"{k:<18} {name:<8} {lo:9.3f} {p10:24.3f} {med:9.3f}")
    base = names[0]
    for name in names[1:]:
        for k, v in results[name].items():
            if results[base].get(k):
                ratio = statistics.median(x[1] for x in results[base][k]) / statistics.median(
                    x[1] for x in v
                )
                print(f"speed of {name} against {base}, {k:<18}: {ratio:6.2f}x")
    _env_summary(results, names)
    if caches is not None:
        caches.cleanup()


def _env_summary(results: dict[str, dict[str, list]], names: list[str]) -> None:
    """Agent-steps/s (from the 10th percentiles) per tree of the vector env and the PettingZoo
    step and, with two trees or more, the PettingZoo step's speed against the first tree's and
    issue 13's target for it."""
    from stigmarl.config import preset

    n = preset("paper").n_drones
    pz = {  # each tree's PettingZoo step, agent-steps/s
        name: n * 1e6 / statistics.median(x[1] for x in results[name]["env us/step"])
        for name in names
        if results[name].get("env us/step")
    }
    for k, threads in (("vector us/step", 1), ("vector2 us/step", 2)):
        for name in names:
            if results[name].get(k):
                us = statistics.median(x[1] for x in results[name][k])
                rate = VECTOR_WORLDS * n * 1e6 / us
                line = f"vector env, B={VECTOR_WORLDS}, {threads} thread(s) {name:<8}: "
                line += f"{rate:11,.0f} agent-steps/s"
                line += "".join(
                    f"; {rate / r:.2f}x the PettingZoo env of {t}" for t, r in pz.items()
                )
                print(line)
    for k in ("env us/step", "env_infos us/step", "env_state us/step"):
        p10 = {
            name: statistics.median(x[1] for x in results[name][k])
            for name in names
            if results[name].get(k)
        }
        if not p10:
            continue
        what = {"env": "step", "env_infos": "step + infos", "env_state": "step + state()"}[
            k.split()[0]
        ]
        for name, us in p10.items():
            print(f"PettingZoo {what:<14} {name:<8}: {n * 1e6 / us:11,.0f} agent-steps/s")
        base = names[0]
        for name in names[1:]:
            if base in p10 and name in p10:
                ratio = p10[base] / p10[name]
                line = f"PettingZoo {what} of {name} against {base}: {ratio:.2f}x"
                if k == "env us/step":  # (the target is for the step)
                    verdict = "met" if ratio >= PZ_TARGET else "NOT met"
                    line += f" (issue 13's target >= {PZ_TARGET:g}x: {verdict})"
                print(line)


if __name__ == "__main__":
    main()
