"""A/B of three kernel fast paths against their plain forms, all measured in this run.

Each fast path (A) is timed against a plain form (B) written here, interleaved round by round
(the order rotates), after asserting that both give bit-identical outputs:

a. observation cones: ``features.observe`` (``_interior_cones`` / ``_edge_cones``) against a
   copy that calls the plain ``cone_means`` per direction; per call (10 drones, paper config,
   global comm) and per episode of the learned method ``hybrid`` (zero Q table, global comm).
b. Eq. (1) strips: ``fields.diffuse`` (the ``_simd.py`` strips) against the per-cell form
   (``_edge_cell`` on every cell); per 4-layer call (1 map and 10 maps) and per ``stigmergy``
   episode (global and local comm).
c. merge: ``fields.merge_max`` (drones with the same neighbourhood merged once, passes
   alternating between the map and a work array) against the plain per-pair loop; per call
   (10 maps, real link patterns) and per local-comm ``stigmergy`` episode, dropout 0.25.

For whole episodes, ``run_episode`` runs a rebuilt loop: ``step.post_move``,
``step.transition``, ``episode.reset``, ``episode.tracked_step`` and ``rollout._rollout`` are
re-jitted (same options, not cached) with only the one kernel swapped; A is rebuilt the same
way, so both are compiled alike. A fixed pure-Python loop timed at the start and at the end
probes the host's load. Compiling the variants takes a few minutes.

Run: ``PYTHONPATH=src .venv/bin/python benchmarks/ab_fast_paths.py [--rounds N]``.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import time
import types

import numpy as np
from numba import njit

import stigmarl
from stigmarl import rollout as rollout_mod
from stigmarl.config import preset
from stigmarl.rollout import run_episode
from stigmarl.seeding import stream
from stigmarl.sim import episode, step
from stigmarl.sim import params as sp
from stigmarl.sim.comm import Comm
from stigmarl.sim.engine import Engine
from stigmarl.sim.features import _clip, _state_index, blocked, cone_means, observe
from stigmarl.sim.fields import _edge_cell, diffuse, merge_max
from stigmarl.sim.maps import generate_world
from stigmarl.sim.params import pack
from stigmarl.sim.state import I_NEIGH, State

# ------------------------------------------------------------------------- B variants


@njit(error_model="numpy", inline="always")
def observe_plain(st, p, t):
    """``features.observe`` with the cones from ``cone_means``, one direction at a time."""
    fields = st.bufs[st.cur[0]]
    pos = st.pos
    n = pos.shape[0]
    h = fields.shape[2]
    w = fields.shape[3]
    flat = fields.reshape(fields.size)
    b_norm = (p.max_steps - t) / p.max_steps
    f = st.feats
    for i in range(n):
        m = i if p.local else 0
        r = pos[i, 0]
        c = pos[i, 1]
        cell = (m * sp.N_LAYERS * h + r) * w + c
        for k in range(sp.N_LAYERS):
            f[i, sp.F_TAU + k] = _clip(flat[np.uint64(cell + k * h * w)], p.tau_max)
        f[i, sp.F_BATTERY] = b_norm
        if p.observe == sp.OBSERVE_ALL:
            for d in range(4):
                v, cv = cone_means(fields, m, r, c, d, p.cone_depth, p.tau_max)
                f[i, sp.F_VICTIM_DIR + d] = _clip(v, p.tau_max)
                f[i, sp.F_COVER_DIR + d] = _clip(cv, p.tau_max)
        n_neigh = st.ints[i, I_NEIGH]
        f[i, sp.F_DENSITY] = n_neigh / (n - 1) if n > 1 else 0.0
        for d in range(4):
            f[i, sp.F_BLOCKED + d] = 1.0 if blocked(st.kinds, r, c, d) else 0.0
        limits = (p.risk_threshold, p.victim_dir_threshold, p.battery_bins)
        st.state_index[i] = _state_index(
            f, i, n_neigh, limits, p.weights, p.cov_edges, p.vic_edges, p.dens_edges
        )


@njit
def diffuse_per_cell(src, dst, keep, diff, live=4):
    """``fields.diffuse`` with its narrow-grid path (``_edge_cell`` per cell) on every grid."""
    n_maps, n_layers, h, w = src.shape
    hw = h * w
    flat_src = src.reshape(src.size)
    flat_dst = dst.reshape(dst.size)
    for q in range(n_maps * n_layers):
        if q % n_layers >= live:
            continue
        s = flat_src[q * hw : (q + 1) * hw]
        o = flat_dst[q * hw : (q + 1) * hw]
        for r in range(h):
            for c in range(w):
                _edge_cell(s, o, r, c, h, w, keep[q % n_layers], diff[q % n_layers])


@njit
def merge_plain(maps, spare, links, live, work, ids):
    """The plain per-pair max-merge (``work`` and ``ids`` unused): every linked drone's map
    against every neighbour's pre-merge map, in place."""
    n = maps.shape[0]
    flat = maps.reshape(n, maps[0].size)
    before = spare.reshape(n, maps[0].size)
    size = live * maps.shape[2] * maps.shape[3]
    for i in range(n):
        for j in range(n):
            if links[i, j]:
                for q in range(size):
                    before[i, q] = flat[i, q]
                break
    for i in range(n):
        mine = flat[i]
        for j in range(n):
            if j != i and links[i, j]:
                theirs = before[j]
                for q in range(size):
                    x = mine[q]
                    y = theirs[q]
                    mine[q] = y if y > x else x


# ------------------------------------------------------------------------- rebuilding


def _rebound(func, overrides):
    """A copy of the Python function ``func`` whose globals have ``overrides``."""
    glb = {**func.__globals__, **overrides}
    new = types.FunctionType(func.__code__, glb, func.__name__, func.__defaults__, func.__closure__)
    new.__kwdefaults__ = func.__kwdefaults__
    return new


def _rejit(dispatcher, *signature, **overrides):
    """``dispatcher`` compiled anew (same options, not cached) with ``overrides`` globals.

    Always with numba's runtime (``_nrt`` dropped): the B variants may allocate (the former
    merge does), so A and B are compiled alike, both with reference counting."""
    skip = ("nopython", "_nrt")
    options = {k: v for k, v in dispatcher.targetoptions.items() if k not in skip}
    return njit(*signature, **options)(_rebound(dispatcher.py_func, overrides))


def episode_runner(**kernels):
    """``run_episode`` whose compiled loop uses ``kernels`` (e.g. ``diffuse=...``) in
    ``post_move``; the rest is the package's code, compiled anew (eagerly: the loop has
    its fixed signature)."""
    post_move = _rejit(step.post_move, **kernels)
    transition = _rejit(step.transition, post_move=post_move)
    reset = _rejit(episode.reset, post_move=post_move)
    tracked = _rejit(episode.tracked_step, transition=transition)
    steps = _rejit(rollout_mod._steps, reset=reset, tracked_step=tracked)
    loop = _rejit(rollout_mod._rollout, rollout_mod._ROLLOUT_SIGNATURE, _steps=steps)
    run = _rebound(rollout_mod._run, {"_rollout": loop})
    return _rebound(run_episode, {"_run": run})


def call_loop(kernel, shape):
    """A compiled ``reps`` x inputs loop of ``kernel`` (``shape``: which call it is)."""

    def observe_loop(reps, states, p, t_k):
        for _ in range(reps):
            for k in range(len(states)):
                kernel(states[k], p, t_k[k])

    def diffuse_loop(reps, fields_k, dst, keep, diff, live):
        for _ in range(reps):
            for k in range(fields_k.shape[0]):
                kernel(fields_k[k], dst, keep, diff, live)

    def merge_loop(reps, maps, spare, links_k, live):
        work = np.zeros(maps[0].size)
        ids = np.zeros((2, maps.shape[0]), dtype=np.int64)
        for _ in range(reps):
            for k in range(links_k.shape[0]):
                kernel(maps, spare, links_k[k], live, work, ids)

    return njit({"observe": observe_loop, "diffuse": diffuse_loop, "merge": merge_loop}[shape])


# ------------------------------------------------------------------------- timing


def host_probe(when: str) -> str:
    """The host's load: ms for a fixed pure-Python loop (best of 3), and the load average."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        s = 0
        for i in range(1_000_000):
            s += i * i
        best = min(best, time.perf_counter() - t0)
    load = " / ".join(f"{x:.2f}" for x in os.getloadavg())
    return f"host load at {when}: fixed pure-Python loop {best * 1e3:.1f} ms, load average {load}"


def interleaved(variants: dict, rounds: int) -> dict[str, list[float]]:
    """Each variant's per-unit times over ``rounds`` rounds, the order rotating each round
    (and reversed every other cycle). ``variants`` maps a name to ``(run, units, *setup)``:
    ``run()`` is timed and counts as ``units`` calls or episodes; ``setup()`` runs untimed
    before it."""
    names = list(variants)
    times: dict[str, list[float]] = {k: [] for k in names}
    for r in range(rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        if (r // len(names)) % 2:
            order.reverse()
        for k in order:
            run, units, *setup = variants[k]
            for s in setup:
                s()
            t0 = time.perf_counter()
            run()
            times[k].append((time.perf_counter() - t0) / units)
    return times


def time_loops(named: dict, tail: tuple, per_rep: int, rounds: int, sample_ms: float):
    """:func:`interleaved` times of compiled loops ``loop(reps, *tail)``, ``reps`` chosen so
    that a sample takes about ``sample_ms`` (the same ``reps`` for every loop)."""
    one = []
    for loop in named.values():
        t0 = time.perf_counter()
        loop(1, *tail)
        one.append(max(time.perf_counter() - t0, 1e-7))
    reps = max(1, int(sample_ms * 1e-3 / max(one)))
    runs = {k: (functools.partial(loop, reps, *tail), reps * per_rep) for k, loop in named.items()}
    return interleaved(runs, rounds)


HEADER = (
    f"{'measure':<34} {'A median (min .. max)':>26} {'B median (min .. max)':>26}"
    f"  {'A/B - 1: median (rounds)':>26}"
)


def report(what: str, unit: str, times: dict[str, list[float]]) -> None:
    """Print one A/B row: each variant's median (min .. max), and the per-round ratio A/B
    (the two samples of a round are adjacent in time): its median and its spread."""
    scale = {"us": 1e6, "ms": 1e3}[unit]
    a, b = (np.array(times[k]) * scale for k in ("A", "B"))
    ratio = (a / b - 1) * 100
    cols = [f"{np.median(x):7.2f} {unit} ({x.min():.2f} .. {x.max():.2f})" for x in (a, b)]
    spread = f"{np.median(ratio):+6.1f} % ({ratio.min():+.1f} .. {ratio.max():+.1f})"
    print(f"{what:<34} {cols[0]:>26} {cols[1]:>26}  {spread:>26}", flush=True)


# ------------------------------------------------------------------------- inputs


def _copy_state(st: State) -> State:
    return State(*(np.copy(a) for a in st))


def snapshots(cfg, world, method, comm, k, q=None):
    """``k`` copies of the full :class:`State` (every layer and observation) after evenly
    spaced steps of a real episode: ``run_episode`` traced, replayed in the :class:`Engine`."""
    gens = {"policy_rng": stream(1, "policy", 0), "comm_rng": stream(1, "comm", 0)}
    res = run_episode(cfg, world, method, **gens, comm=comm, q=q, trace=True)
    eng = Engine(cfg, "hybrid", comm)
    eng.reset(world, stream(1, "comm", 0))
    when = set(np.linspace(1, cfg.max_steps, k).astype(int).tolist())
    out = []
    for t in range(1, cfg.max_steps + 1):
        eng.step(res.actions[t - 1])
        assert np.array_equal(eng.pos, res.positions[t])
        if t in when:
            out.append((_copy_state(eng.state), t))
    return out


def episode_batch(run, cfg, worlds, method, comm, params, q):
    """``(go, units, prepare)`` for :func:`interleaved`: one episode per world, from the same
    fresh generators every time (made by ``prepare``, untimed)."""
    gens: list = []

    def prepare():
        gens[:] = [(stream(0, "policy", k), stream(0, "comm", k)) for k in range(len(worlds))]

    def go():
        for world, (prng, crng) in zip(worlds, gens, strict=True):
            run(cfg, world, method, policy_rng=prng, comm_rng=crng, comm=comm, params=params, q=q)

    return go, len(worlds), prepare


def assert_same_episodes(runs: dict, cfg, worlds, method, comm, params, q) -> None:
    """Every runner gives the same metrics, curves, trajectories and generator states."""
    ref = None
    for name, run in runs.items():
        got = []
        for k, world in enumerate(worlds):
            prng, crng = stream(0, "policy", k), stream(0, "comm", k)
            kw = {"comm": comm, "q": q, "params": params, "trace": True}
            res = run(cfg, world, method, policy_rng=prng, comm_rng=crng, **kw)
            arrays = (res.coverage_curve, res.positions, res.actions)
            gen_states = [g.bit_generator.state["state"] for g in (prng, crng)]
            got.append((res.metrics, [a.tobytes() for a in arrays], gen_states))
        if ref is None:
            ref = got
        assert got == ref, f"{name}: episodes differ from A's ({method}, {comm})"


def call_inputs(cfg, world, q0, k, kp, obs, dif, mer):
    """Per-call inputs, the full states of real episodes, and the check that A and B agree on
    them: ``(obs_snaps, t_k, interior, g_fields_k, l_fields_k, links_k)``."""
    obs_snaps = snapshots(cfg, world, "hybrid", Comm("global"), k, q0)
    loc_snaps = snapshots(cfg, world, "stigmergy", Comm("local", 0.25), k)
    ns = len(obs_snaps)
    t_k = np.array([t for _, t in obs_snaps], dtype=np.int64)
    t_pos = np.concatenate([s.pos for s, _ in obs_snaps])
    outs = []
    for loop in obs:
        states = tuple(_copy_state(s) for s, _ in obs_snaps)
        for s in states:
            s.feats[:] = np.nan
            s.state_index[:] = -1
        loop(1, states, kp, t_k)
        outs.append([(s.feats.tobytes(), s.state_index.tobytes()) for s in states])
    outs.append([(s.feats.tobytes(), s.state_index.tobytes()) for s, _ in obs_snaps])
    assert outs[0] == outs[1] == outs[2], "observe: the plain cones differ"
    d = cfg.cone_depth
    interior = sum(d <= r < cfg.height - d and d <= c < cfg.width - d for r, c in t_pos)
    g_fields_k, l_fields_k = (
        np.ascontiguousarray(np.stack([s.bufs[s.cur[0]] for s, _ in snaps]))
        for snaps in (obs_snaps, loc_snaps)
    )
    for src_k in (g_fields_k, l_fields_k):
        for k in range(ns):
            da, db = np.full(src_k[k].shape, np.nan), np.full(src_k[k].shape, np.nan)
            dif[0](1, src_k[k : k + 1], da, kp.keep, kp.diffusion, 4)
            dif[1](1, src_k[k : k + 1], db, kp.keep, kp.diffusion, 4)
            assert da.tobytes() == db.tobytes(), "diffuse: the per-cell form differs"
    # merge inputs: the maps after step t with the links of the next snapshot's step (so the
    # link pattern is not the one the maps were last merged with)
    links_k = np.ascontiguousarray(np.stack([loc_snaps[(k + 1) % ns][0].links for k in range(ns)]))
    for k in range(ns):
        got = []
        for loop in mer:
            maps, spare = l_fields_k[k].copy(), np.zeros_like(l_fields_k[k])
            loop(1, maps, spare, links_k[k : k + 1], 4)
            got.append(maps.tobytes())
        assert got[0] == got[1], "merge: the plain form differs"
    return obs_snaps, t_k, interior, g_fields_k, l_fields_k, links_k


# ------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=12, help="interleaved rounds per figure")
    ap.add_argument("--episodes", type=int, default=8, help="episodes per timed sample")
    ap.add_argument("--snapshots", type=int, default=10, help="episode states per call sample")
    ap.add_argument("--sample-ms", type=float, default=60.0, help="target ms per call sample")
    args = ap.parse_args()
    cfg = preset("paper")
    n = cfg.n_drones
    print(
        f"stigmarl {stigmarl.__version__} | Python {platform.python_version()} | "
        f"{platform.machine()} | {os.cpu_count()} cores | paper config {cfg.height}x{cfg.width},"
        f" {n} drones, {cfg.max_steps} steps"
    )
    print(host_probe("start"), flush=True)
    t_compile = time.perf_counter()
    print("compiling the variants and checking they agree ...", flush=True)
    runners = {
        "A": episode_runner(),
        "cones": episode_runner(observe=observe_plain),
        "cells": episode_runner(diffuse=diffuse_per_cell),
        "plain": episode_runner(merge_max=merge_plain),
    }
    obs = call_loop(observe, "observe"), call_loop(observe_plain, "observe")
    dif = call_loop(diffuse, "diffuse"), call_loop(diffuse_per_cell, "diffuse")
    mer = call_loop(merge_max, "merge"), call_loop(merge_plain, "merge")
    worlds = [generate_world(cfg, stream(0, "eval_maps", k)) for k in range(args.episodes)]
    g_comm, l_comm = Comm("global"), Comm("local", 0.25)
    g_params, l_params = pack(cfg, "hybrid", g_comm), pack(cfg, "hybrid", l_comm)
    q0 = np.zeros((1, g_params.n_states, 5))
    kp = g_params.kernel  # everything computed: every layer and observation
    settings = {  # episode figure -> (method, comm, params, q, runner B)
        "cones": ("hybrid", g_comm, g_params, q0, "cones"),
        "cells_g": ("stigmergy", g_comm, g_params, None, "cells"),
        "cells_l": ("stigmergy", l_comm, l_params, None, "cells"),
        "merge": ("stigmergy", l_comm, l_params, None, "plain"),
    }
    for method, comm, params, q, b in settings.values():
        pair = {"A": runners["A"], b: runners[b]}
        assert_same_episodes(pair, cfg, worlds[:3], method, comm, params, q)
    obs_snaps, t_k, interior, g_fields_k, l_fields_k, links_k = call_inputs(
        cfg, worlds[0], q0, args.snapshots, kp, obs, dif, mer
    )
    ns = len(obs_snaps)
    print(
        f"compiled and checked in {time.perf_counter() - t_compile:.0f} s: A and every B give "
        "bit-identical episodes (metrics, curves, trajectories, generator states) and "
        "per-call outputs\n",
        flush=True,
    )

    rounds = args.rounds

    def calls(a_loop, b_loop, tail):
        return time_loops({"A": a_loop, "B": b_loop}, tail, ns, rounds, args.sample_ms)

    def episodes(key):
        method, comm, params, q, b = settings[key]
        pair = {"A": runners["A"], "B": runners[b]}
        return interleaved(
            {k: episode_batch(r, cfg, worlds, method, comm, params, q) for k, r in pair.items()},
            rounds,
        )

    print(
        f"{rounds} interleaved rounds per row; A = the package's kernel, B = the variant; "
        "A/B - 1 < 0: A is faster (ratio of the two samples of each round)\n" + HEADER
    )
    print(
        f"a. observation cones (global comm; {ns} states of a zero-Q 'hybrid' episode, "
        f"{interior} of {ns * n} drone positions interior), B: cone_means per direction"
    )
    states = tuple(_copy_state(s) for s, _ in obs_snaps)
    report(f"observe, per call ({n} drones)", "us", calls(*obs, (states, kp, t_k)))
    report("'hybrid' episode, global, zero Q", "ms", episodes("cones"))
    print("b. Eq. (1) in diffuse (4 layers), B: _edge_cell on every cell")
    for src_k, what in ((g_fields_k, "1 map"), (l_fields_k, f"{n} maps")):
        tail = (src_k, np.zeros(src_k[0].shape), kp.keep, kp.diffusion, 4)
        report(f"diffuse, per call, {what}", "us", calls(*dif, tail))
    report("'stigmergy' episode, global", "ms", episodes("cells_g"))
    report("'stigmergy' episode, local 0.25", "ms", episodes("cells_l"))
    up = links_k.sum((1, 2)) // 2
    print(
        f"c. merge_max, B: the plain per-pair loop ({ns} states of a local 'stigmergy' "
        f"episode, dropout 0.25, {up.min()}..{up.max()} links up)"
    )
    maps, spare = l_fields_k[0].copy(), np.zeros_like(l_fields_k[0])
    report(f"merge_max, per call ({n} maps)", "us", calls(*mer, (maps, spare, links_k, 4)))
    report("'stigmergy' episode, local 0.25", "ms", episodes("merge"))

    print("\n" + host_probe("end"))


if __name__ == "__main__":
    main()
