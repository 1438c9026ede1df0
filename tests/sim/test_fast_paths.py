"""The kernels' fast paths agree bit for bit with their plain forms.

Interior cones (one pass, eight sums) against :func:`cone_means` ring by ring; the grouped,
ping-pong max-merge against a direct numpy one-hop merge; the vectorised field edges against
the per-cell form on many grid shapes.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from stigmarl.config import EnvConfig, preset
from stigmarl.rollout import run_episode
from stigmarl.seeding import stream
from stigmarl.sim.comm import Comm
from stigmarl.sim.engine import Engine
from stigmarl.sim.features import cone_means, observe
from stigmarl.sim.fields import _edge_cell, diffuse, merge_max
from stigmarl.sim.maps import OBSTACLE, World, generate_world
from stigmarl.sim.params import (
    COMM,
    OBSERVE_ALL,
    OBSERVE_NO_CONES,
    OBSERVE_NONE,
    KernelParams,
    pack,
)
from stigmarl.sim.reference import ReferenceEngine
from stigmarl.sim.state import I_COLLIDED, I_ENTERED, I_NEIGH, current_fields, new_state
from stigmarl.sim.step import _lone_windows


def _naive_merge(maps, links, live):
    before = maps.copy()
    out = maps.copy()
    for i in range(maps.shape[0]):
        for j in range(maps.shape[0]):
            if j != i and links[i, j]:
                out[i, :live] = np.maximum(out[i, :live], before[j, :live])
    return out


@pytest.mark.parametrize("n", [2, 5, 10, 70])
@pytest.mark.parametrize("kind", ["random", "clique", "two_cliques", "none"])
def test_merge_max_matches_direct_one_hop_merge(n, kind):
    rng = np.random.default_rng(n)
    maps = rng.random((n, 4, 7, 9)) * rng.integers(0, 2, size=(n, 4, 7, 9))  # ties at 0.0
    if kind == "random":
        links = rng.random((n, n)) < 0.4
        links = links | links.T
    elif kind == "clique":
        links = np.ones((n, n), dtype=bool)
    elif kind == "two_cliques":
        half = np.arange(n) < n // 2
        links = half[:, None] == half[None, :]
    else:
        links = np.zeros((n, n), dtype=bool)
    np.fill_diagonal(links, False)
    for live in (3, 4):
        got = maps.copy()
        work, ids = np.full(maps[0].size, np.nan), np.full((2, n), 7, dtype=np.int64)
        merge_max(got, np.zeros_like(maps), links, live, work, ids)
        want = _naive_merge(maps, links, live)
        assert got.tobytes() == want.tobytes()


def _naive_diffuse(src, keep, diff):
    out = np.empty_like(src)
    _, _, h, w = src.shape
    for m in range(src.shape[0]):
        for k in range(src.shape[1]):
            s = src[m, k].ravel()
            o = out[m, k].reshape(-1)
            for r in range(h):
                for c in range(w):
                    _edge_cell.py_func(s, o, r, c, h, w, keep[k], diff[k])
    return out


@pytest.mark.parametrize(
    "shape",
    [
        (1, 1),
        (1, 5),
        (2, 2),
        (3, 2),
        (3, 3),
        (9, 4),
        (2, 5),
        (2, 6),
        (4, 7),
        (5, 8),
        (3, 9),
        (5, 10),
        (12, 12),
        (6, 14),
        (13, 17),
        (40, 40),
        (30, 45),
        (7, 100),
    ],
)
def test_diffuse_matches_per_cell_form(shape):
    """The vector strips (``w >= 5``: one strip, overlapping strips, many strips) and the
    per-cell path for narrow grids, byte for byte against the literal per-cell update."""
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    src = rng.random((2, 4, *shape)) * rng.integers(0, 2, size=(2, 4, *shape))
    keep = np.array([0.95, 0.98, 0.97, 0.96])
    diff = np.array([0.08, 0.05, 0.06, 0.07])
    got = np.zeros_like(src)
    diffuse(src, got, keep, diff, 4)
    assert got.tobytes() == _naive_diffuse(src, keep, diff).tobytes()


@pytest.mark.parametrize("shape", [(2, 5), (7, 6), (9, 13), (40, 40)])
def test_diffuse_reads_and_writes_only_its_arrays(shape):
    """The vector loads and stores stay inside the arrays: with ``src`` and ``dst`` views
    into buffers padded with NaN (a read of the padding would spread a NaN into the output)
    and a sentinel (a write would change it), the output is the literal update and the
    padding is untouched."""
    rng = np.random.default_rng(shape[0] * 7 + shape[1])
    size = 2 * 4 * shape[0] * shape[1]
    pad = 16
    src_buf = np.full(size + 2 * pad, np.nan)
    dst_buf = np.full(size + 2 * pad, -123.0)
    src = src_buf[pad:-pad].reshape(2, 4, *shape)
    src[:] = rng.random(src.shape)
    dst = dst_buf[pad:-pad].reshape(2, 4, *shape)
    keep = np.array([0.95, 0.98, 0.97, 0.96])
    diff = np.array([0.08, 0.05, 0.06, 0.07])
    diffuse(src, dst, keep, diff, 4)
    assert dst.tobytes() == _naive_diffuse(src, keep, diff).tobytes()
    assert (dst_buf[:pad] == -123.0).all() and (dst_buf[-pad:] == -123.0).all()


def test_interior_cones_equal_ring_by_ring_cones():
    """Every drone position on a 12 x 15 grid (edge and interior), depth 1..4."""
    cfg = preset("smoke")
    params = pack(cfg, "hybrid")
    rng = np.random.default_rng(7)
    h, w = 12, 15
    fields = rng.random((1, 4, h, w)) * 3.0
    fields[0, :, 4:7, 5:8] = 0.5  # equal values: ties between directions
    kinds = np.zeros((h, w), dtype=np.int8)
    kinds[rng.random((h, w)) < 0.1] = OBSTACLE
    cells = np.array([(r, c) for r in range(h) for c in range(w)], dtype=np.int64)
    no_victims = np.zeros((0, 2), dtype=np.int64)
    for depth in (1, 2, 3, 4):
        kp = params.kernel._replace(cone_depth=depth, observe=OBSERVE_ALL)
        for start in range(0, len(cells), 9):
            pos = cells[start : start + 9]
            n = len(pos)
            st = new_state(kp, World(kinds, no_victims, pos), np.zeros(4, np.uint64))
            current_fields(st)[:] = fields
            st.ints[:, I_NEIGH] = 0
            observe(st, kp, 3)
            feats = st.feats
            assert feats.shape == (n, 18)
            for i, (r, c) in enumerate(pos):
                for d in range(4):
                    v, cm = cone_means(fields, 0, r, c, d, depth, cfg.tau_max)
                    assert feats[i, 5 + d] == min(v, cfg.tau_max)
                    assert feats[i, 9 + d] == min(cm, cfg.tau_max)


def test_lone_windows_are_those_no_other_window_overlaps():
    # radius 2: windows of drones 4 rows apart share a row; 5 apart do not
    pos = np.array([[10, 10], [14, 10], [19, 10], [30, 30], [34, 34], [0, 0]], dtype=np.int64)
    assert _lone_windows(pos, 2, False).tolist() == [False, False, True, False, False, True]
    assert _lone_windows(pos, 2, True).all()  # local comm: every drone writes its own map
    same_cell = np.array([[5, 5], [5, 5]], dtype=np.int64)
    assert not _lone_windows(same_cell, 0, False).any()


@pytest.mark.parametrize("radius", [0, 1, 2, 3])
@pytest.mark.parametrize("comm", ["global", "local"])
def test_crowded_deposits_equal_the_reference_exactly(radius, comm):
    """Ten drones on a 9 x 11 grid with many victims and hazards: windows overlap on most
    cells and drones share cells, so most deposits are totals of several drones (collected,
    then added once). Fields must equal the reference's literal delta sums bit for bit."""
    cfg = EnvConfig(
        height=9,
        width=11,
        n_drones=10,
        n_victims=25,
        n_hazards=20,
        n_obstacles=4,
        sensing_radius=radius,
        exclusion_size=5,
        start_size=5,
        max_steps=30,
    )
    for seed in range(3):
        world = generate_world(cfg, stream(seed, "eval_maps", 0))
        dropout = 0.3 if comm == "local" else 0.0
        fast = Engine(cfg, comm=comm, dropout=dropout)
        ref = ReferenceEngine(cfg, comm=comm, dropout=dropout)
        fast.reset(world, stream(seed, "comm", 0))
        ref.reset(world, stream(seed, "comm", 0))
        actions = stream(seed, "policy", 0).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
        for t in range(cfg.max_steps + 1):
            assert fast.fields.tobytes() == ref.fields.tobytes(), f"step {t}"
            assert (fast.pos == ref.pos).all()
            if t < cfg.max_steps:
                fast.step(actions[t])
                ref.step(actions[t])


@pytest.mark.parametrize("which", ["victims", "starts"])
@pytest.mark.parametrize("cell", [(0, 12), (12, 0), (-1, 2), (3, -1)])
def test_run_episode_and_engine_refuse_cells_off_the_grid(which, cell):
    """run_episode leaves the range test to the kernel (which returns before touching any
    array); the Engine uses check_world's own test. Both name the offending array."""
    cfg = preset("smoke")  # 12 x 12
    w = generate_world(cfg, stream(0, "eval_maps", 0))
    if which == "victims":
        world = World(w.kinds, np.vstack([w.victims[:-1], [cell]]), w.starts)
    else:
        world = World(w.kinds, w.victims, np.vstack([w.starts[:-1], [cell]]))
    with pytest.raises(ValueError, match=f"{which} has a cell off the 12 x 12 grid"):
        run_episode(cfg, world, policy_rng=stream(0, "policy", 0))
    with pytest.raises(ValueError, match=f"{which} has a cell off the 12 x 12 grid"):
        Engine(cfg).reset(world, stream(0, "comm", 0))


def _kinds_int64(w: World) -> World:
    return World(w.kinds.astype(np.int64), w.victims, w.starts)


def _kinds_flat(w: World) -> World:
    return World(w.kinds.ravel(), w.victims, w.starts)


def _all_obstacles(w: World) -> World:
    return World(np.full_like(w.kinds, OBSTACLE), w.victims, w.starts)


@pytest.mark.parametrize(
    ("malformed", "message"),
    [
        (_kinds_int64, "kinds must be an (H, W) int8 array of cell kinds, got int64 (12, 12)"),
        (_kinds_flat, "kinds must be an (H, W) int8 array of cell kinds, got int8 (144,)"),
        (_all_obstacles, "a drone starts on an obstacle at {start}"),
    ],
)
def test_run_episode_and_engine_refuse_a_malformed_world(malformed, message):
    """Kinds of another type crashed the Engine with numba's empty NotImplementedError, and
    a world of obstacles divided by its zero free cells; a refused reset changes nothing."""
    cfg = preset("smoke")
    good = generate_world(cfg, stream(0, "eval_maps", 0))
    world = malformed(good)
    text = "world: " + message.format(start=tuple(good.starts[0].tolist()))
    with pytest.raises(ValueError, match=f"^{re.escape(text)}$"):
        run_episode(cfg, world, "random", policy_rng=stream(0, "policy", 0))
    eng = Engine(cfg)
    eng.reset(good, stream(0, "comm", 0))
    before = eng.state
    with pytest.raises(ValueError, match=f"^{re.escape(text)}$"):
        eng.reset(world, stream(0, "comm", 0))
    assert eng.state is before and eng.world is good
    eng.step(np.full(cfg.n_drones, 4))
    assert eng.t == 1


def test_whole_float_starts_run_as_their_integers():
    """A world's starts are cast to int64 for the kernels; the obstacle check takes them so."""
    cfg = preset("smoke")
    w = generate_world(cfg, stream(0, "eval_maps", 0))
    as_floats = World(w.kinds, w.victims, w.starts.astype(np.float64))
    runs = [
        run_episode(cfg, world, "random", policy_rng=stream(0, "policy", 0)).metrics
        for world in (w, as_floats)
    ]
    assert runs[0] == runs[1]


VIEWS = {  # Engine view -> the State array it shows
    "pos": lambda st: st.pos,
    "fields": current_fields,
    "feature_values": lambda st: st.feats,
    "state_index": lambda st: st.state_index,
    "rewards": lambda st: st.rewards,
    "reward_terms": lambda st: st.terms,
    "links": lambda st: st.links,
    "step_flag_ints": lambda st: st.ints[:, I_COLLIDED : I_ENTERED + 1],
    "working": lambda st: st.working,
    "ages": lambda st: st.ages,
}


@pytest.mark.parametrize("name", list(VIEWS))
def test_the_engine_views_are_read_only_and_follow_the_steps(name):
    """A drone moved by hand through ``eng.pos`` (off the grid) sent the compiled step out
    of its arrays; every view is read-only now (``eng.state`` stays the writable state)."""
    cfg = preset("smoke").replace(comm_delay=1)  # (ages: a view only with message delay)
    eng = Engine(cfg, comm=Comm("local", 0.0))
    eng.reset(generate_world(cfg, stream(0, "eval_maps", 0)), stream(0, "comm", 0))
    view = getattr(eng, name)
    with pytest.raises(ValueError, match="read-only"):
        view[...] = 0
    for a in stream(0, "policy", 0).integers(0, 4, size=(5, cfg.n_drones)):
        eng.step(a)
    if name == "fields":  # (a ring of buffers: the current one is a view per call)
        view = eng.fields
    assert np.shares_memory(view, VIEWS[name](eng.state))
    assert np.array_equal(view, VIEWS[name](eng.state))


def test_lazy_follows_the_kernel_params_it_is_built_from():
    """``lazy`` changes only what the post-move part computes (no comm layer; the
    observation level the method needs) and reads everything else from ``params.kernel``:
    kernel params edited before the call (a new cone depth) or in place (an array) follow."""
    params = pack(preset("smoke"), "hybrid")
    first = params.lazy(True)
    assert params.lazy(True) == first  # deterministic
    assert (first.live_layers, first.observe) == (COMM, OBSERVE_ALL)
    assert (params.kernel.live_layers, params.kernel.observe) == (4, OBSERVE_ALL)  # untouched
    for name in KernelParams._fields:
        if name not in ("live_layers", "observe"):
            assert getattr(first, name) is getattr(params.kernel, name), name
    edited = dataclasses.replace(
        params, kernel=params.kernel._replace(cone_depth=params.kernel.cone_depth + 1)
    )
    again = edited.lazy(True)
    assert again.cone_depth == edited.kernel.cone_depth == params.kernel.cone_depth + 1
    params.kernel.keep[0] = 0.5  # an in-place edit of a kernel array is seen by lazy
    assert params.lazy(True).keep[0] == 0.5
    assert params.lazy(False).observe == OBSERVE_NONE
    # Q states without the victim and coverage directions need no cones
    assert pack(preset("smoke"), "rl_only").lazy(True).observe == OBSERVE_NO_CONES
    assert pack(preset("smoke"), "no_gradient").lazy(True).observe == OBSERVE_NO_CONES
    assert pack(preset("smoke"), "no_density").lazy(True).observe == OBSERVE_ALL


def test_run_episode_refuses_params_packed_for_another_run():
    from stigmarl.sim.comm import Comm

    cfg = preset("smoke")
    world = generate_world(cfg, stream(0, "eval_maps", 0))
    params = pack(cfg, "hybrid", Comm("local", 0.25))
    with pytest.raises(ValueError, match="params: packed for"):
        run_episode(cfg, world, "random", policy_rng=stream(0, "policy", 0), params=params)
    q = np.zeros((1, pack(cfg, "rl_only").n_states, 5))
    with pytest.raises(ValueError, match="params: packed for"):
        run_episode(
            cfg,
            world,
            "rl_only",
            policy_rng=stream(0, "policy", 0),
            q=q,
            params=pack(cfg, "hybrid"),
        )


@pytest.mark.parametrize("trace", [False, True])
def test_run_episode_refuses_params_packed_from_another_config(trace):
    """The loop runs ``params``' max_steps while the trace is sized from the config's: params
    of a longer episode wrote past the trace (a segfault), and any other key ran silently."""
    cfg = preset("smoke")
    world = generate_world(cfg, stream(0, "eval_maps", 0))
    other = pack(cfg.replace(max_steps=cfg.max_steps * 50, tau_max=9.0), "hybrid")
    with pytest.raises(
        ValueError,
        match=r"^params: packed from another config \(keys that "
        r"differ: max_steps, tau_max\)$",
    ):
        run_episode(
            cfg, world, "random", policy_rng=stream(0, "policy", 0), params=other, trace=trace
        )
    same = pack(preset("smoke"), "hybrid")  # an equal config, not the same object: accepted
    res = run_episode(cfg, world, "random", policy_rng=stream(0, "policy", 0), params=same)
    assert res.coverage_curve.shape == (cfg.max_steps,)


def test_post_move_leaves_the_new_fields_current():
    """post_move writes the next fields into the spare buffer and flips ``cur`` itself: the
    caller swaps nothing, and the current fields are the updated ones."""
    from stigmarl.sim.step import post_move

    cfg = preset("smoke")
    world = generate_world(cfg, stream(0, "eval_maps", 0))
    kp = pack(cfg, "hybrid").kernel
    st = new_state(kp, world, np.zeros(4, dtype=np.uint64))
    before = current_fields(st).copy()
    post_move(st, kp, 0)
    assert st.cur[0] == 1
    after = current_fields(st)
    assert after is not None and not np.array_equal(after, before)
    assert np.array_equal(st.bufs[0], before)  # (global comm: the old buffer is not written)
    post_move(st, kp, 0)
    assert st.cur[0] == 0
