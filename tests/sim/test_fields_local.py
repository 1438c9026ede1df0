"""The local-comm field update (a merge group's maps updated once, Eq. (1) row by row beyond the
cache, the merge chunk by chunk) gives every bit of the plain map-by-map one.

The plain form is the ReferenceEngine (whole-map Eq. (1), deposits, then the one-hop merge
of maps copied before the merge), whose local-comm maps, features and rewards are compared
byte for byte here (the fast path must not change a last bit: direction ties in Table 3
depend on it). The scenes make the fast path's special cases happen: drones merged into one
group (their next update shared), maps beyond the cache (updated row by row), narrow grids
(the per-cell path), more than 63 drones (no grouping), every dropout from none to all, and
the lazy whole-episode path (three layers) of several methods.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stigmarl.config import EnvConfig
from stigmarl.methods import get_method
from stigmarl.rollout import Learning, run_episode
from stigmarl.sim.comm import Comm
from stigmarl.sim.engine import Engine
from stigmarl.sim.fields import (
    IN_CACHE_CELLS,
    diffuse,
    diffuse_shared,
    merge_local,
    merge_max,
)
from stigmarl.sim.maps import generate_world
from stigmarl.sim.params import pack
from stigmarl.sim.reference import ReferenceEngine

PAPER = EnvConfig()
# r_c = 8 links most drones early on: many merge groups, hence shared updates
CROWDED = dataclasses.replace(
    PAPER, height=23, width=29, n_drones=14, max_steps=60, comm_radius=8.0
)
NARROW = dataclasses.replace(
    PAPER,
    height=30,
    width=4,
    n_obstacles=4,
    n_hazards=6,
    n_victims=3,
    n_drones=6,
    exclusion_size=3,
    start_size=3,
    max_steps=40,
)
MANY = dataclasses.replace(
    PAPER,
    height=30,
    width=30,
    n_obstacles=20,
    n_drones=70,
    start_size=9,
    exclusion_size=11,
    max_steps=15,
)
# beyond the cache (the update row by row), with merge groups
BIG = dataclasses.replace(
    PAPER, n_drones=30, max_steps=30, comm_radius=8.0, start_size=7, exclusion_size=9
)
FIELDS = ("fields", "feature_values", "rewards", "reward_terms", "state_index", "links", "pos")


@pytest.mark.parametrize("live", [3, 4])
def test_diffuse_shared_by_rows_equals_diffuse(live):
    """Maps beyond ``IN_CACHE_CELLS`` are updated row by row and a group's maps once: byte for
    byte the strips of :func:`diffuse` (itself tested against the literal per-cell update)."""
    rng = np.random.default_rng(8)
    shape = (6, 4, 61, 67)
    assert 6 * 3 * 61 * 67 > IN_CACHE_CELLS
    src = rng.random(shape) * rng.integers(0, 2, size=shape)
    src[2] = src[0]
    src[3] = src[0]
    src[5] = src[4]
    same = np.array([-1, -1, 0, 0, -1, 4])
    want = np.full(shape, 9.0)
    got = want.copy()
    keep = np.array([0.95, 0.98, 0.97, 0.96])
    diff = np.array([0.08, 0.05, 0.06, 0.07])
    diffuse(src, want, keep, diff, live)
    diffuse_shared(src, got, keep, diff, live, same, np.zeros(2 * shape[3]))
    assert got.tobytes() == want.tobytes()
    mine = src.copy()  # in place: the same bits in the live layers, the others untouched
    mine[:, live:] = want[:, live:] = 9.0
    diffuse_shared(mine, mine, keep, diff, live, same, np.zeros(2 * shape[3]))
    assert mine.tobytes() == want.tobytes()


def _engines(cfg: EnvConfig, dropout: float, seed: int, features: str = "hybrid"):
    world = generate_world(cfg, np.random.default_rng(seed))
    fast = Engine(cfg, features=features, comm="local", dropout=dropout)
    ref = ReferenceEngine(cfg, features=features, comm="local", dropout=dropout)
    fast.reset(world, np.random.default_rng(seed + 1))
    ref.reset(world, np.random.default_rng(seed + 1))
    return world, fast, ref


def _assert_bytes_equal(fast: Engine, ref: ReferenceEngine, t: int) -> None:
    for name in FIELDS:
        got, want = np.asarray(getattr(fast, name)), np.asarray(getattr(ref, name))
        assert got.shape == want.shape, (name, t)
        assert got.tobytes() == want.tobytes(), f"{name} differs at step {t}"


@pytest.mark.parametrize(
    ("cfg", "dropout", "seed"),
    [
        (CROWDED, 0.0, 0),
        (CROWDED, 0.3, 1),
        (CROWDED, 0.9, 2),
        (CROWDED, 1.0, 3),
        (NARROW, 0.0, 4),
        (MANY, 0.2, 5),
        (BIG, 0.0, 6),
        (BIG, 0.1, 7),
    ],
)
def test_engine_steps_equal_the_reference_byte_for_byte(cfg, dropout, seed):
    """Every step of random actions: maps, features, rewards, states and links."""
    _, fast, ref = _engines(cfg, dropout, seed)
    _assert_bytes_equal(fast, ref, 0)
    actions = np.random.default_rng(seed + 2).integers(0, 5, size=(cfg.max_steps, cfg.n_drones))
    shared = 0
    for t in range(cfg.max_steps):
        fast.step(actions[t])
        ref.step(actions[t])
        _assert_bytes_equal(fast, ref, t + 1)
        shared += int((fast.state.merge_ids[1] >= 0).sum())
    if cfg in (CROWDED, BIG) and dropout < 0.5:
        assert shared > 0  # the shared-update path ran
    if cfg is MANY or dropout == 1.0:
        assert shared == 0  # no grouping beyond 63 drones; no link at all


@pytest.mark.parametrize(
    ("method", "dropout", "base"),
    [
        ("stigmergy", 0.0, CROWDED),
        ("stigmergy", 0.5, CROWDED),
        ("frontier", 0.2, CROWDED),
        ("random", 0.7, CROWDED),
        ("hybrid", 0.1, CROWDED),
        ("stigmergy", 0.0, BIG),
        ("hybrid", 0.2, BIG),
    ],
)
def test_whole_episode_equals_the_reference(method, dropout, base):
    """``run_episode`` (the lazy path: three layers, no observation for a rule method) of a
    local-comm episode: its positions and actions replayed on the ReferenceEngine give every
    position, the metrics and the coverage curve; the maps after the episode agree byte for
    byte with the reference's, and with the full-state Engine's."""
    cfg = dataclasses.replace(base, max_steps=80 if base is CROWDED else 40)
    m = get_method(method)
    world = generate_world(cfg, np.random.default_rng(21))
    kw = {}
    if m.learned:
        n_states = pack(cfg, m.features, Comm("local", dropout)).n_states
        kw["q"] = np.random.default_rng(3).random((cfg.n_drones, n_states, 5))
    res = run_episode(
        cfg,
        world,
        method,
        policy_rng=np.random.default_rng(22),
        comm_rng=np.random.default_rng(23),
        comm="local",
        dropout=dropout,
        trace=True,
        **kw,
    )
    ref = ReferenceEngine(cfg, comm="local", dropout=dropout)
    fast = Engine(cfg, comm="local", dropout=dropout)
    ref.reset(world, np.random.default_rng(23))
    fast.reset(world, np.random.default_rng(23))
    for t in range(cfg.max_steps):
        ref.step(res.actions[t])
        fast.step(res.actions[t])
        np.testing.assert_array_equal(ref.pos, res.positions[t + 1], err_msg=f"step {t + 1}")
    assert ref.fields.tobytes() == fast.fields.tobytes()
    want = ref.metrics()
    assert want.pop("coverage_curve").tobytes() == res.coverage_curve.tobytes()
    assert want == res.metrics


def test_learning_episode_is_the_same_with_and_without_the_full_state():
    """A Q-learning local episode (lazy path) updates the tables exactly as the full-state
    path (every layer and observation computed) does."""
    cfg = dataclasses.replace(CROWDED, max_steps=50)
    world = generate_world(cfg, np.random.default_rng(31))
    comm = Comm("local", 0.25)
    n_states = pack(cfg, "hybrid", comm).n_states
    tables = []
    for full in (False, True):
        q = np.zeros((cfg.n_drones, n_states, 5))
        touched = np.zeros(q.shape[:2], dtype=bool)
        learning = Learning(0.4, 0.2, 0.9, np.random.default_rng(32), touched)
        res = run_episode(
            cfg,
            world,
            "hybrid",
            policy_rng=np.random.default_rng(33),
            comm_rng=np.random.default_rng(34),
            comm=comm,
            q=q,
            learning=learning,
            full_state=full,
        )
        tables.append((q.tobytes(), touched.tobytes(), res.coverage_curve.tobytes()))
    assert tables[0] == tables[1]


def _naive_merge(maps, links, live):
    out = maps.copy()
    for i in range(maps.shape[0]):
        for j in range(maps.shape[0]):
            if j != i and links[i, j]:
                out[i, :live] = np.maximum(out[i, :live], maps[j, :live])
    return out


@pytest.mark.parametrize("work_cells", [None, 200])
def test_merge_max_over_many_chunks(work_cells):
    """Maps larger than a chunk, and a work space small enough that each group's chunk is
    only a few cells: the chunks cover every cell once."""
    rng = np.random.default_rng(4)
    n = 12
    maps = rng.random((n, 4, 41, 43)) * rng.integers(0, 2, size=(n, 4, 41, 43))
    links = rng.random((n, n)) < 0.3
    links = links | links.T
    links[:4, :4] = True  # one group of four, linked to no other drone
    links[:4, 4:] = False
    links[4:, :4] = False
    np.fill_diagonal(links, False)
    work = np.full(maps[0].size if work_cells is None else work_cells, np.nan)
    ids = np.full((2, n), 5, dtype=np.int64)
    got = maps.copy()
    merge_max(got, np.zeros_like(maps), links, 3, work, ids)
    assert got.tobytes() == _naive_merge(maps, links, 3).tobytes()
    assert ids[1, :4].tolist() == [-1, 0, 0, 0]  # drones 1-3: the same map as drone 0


@pytest.mark.parametrize(("density", "seed"), [(0.15, 0), (0.4, 1), (0.8, 2), (1.0, 3)])
def test_merge_local_equals_the_plain_merge(density, seed):
    """Maps of a class equal outside their drones' windows (edge and overlapping windows
    too), random links: byte for byte the plain merge, and the groups of :func:`merge_max`."""
    rng = np.random.default_rng(seed)
    n, h, w, rs = 12, 31, 37, 2
    same = np.array([-1, 0, 0, -1, 3, -1, 5, 5, 5, -1, -1, 9])
    maps = rng.random((n, 4, h, w))
    for m in range(n):
        if same[m] >= 0:
            maps[m] = maps[same[m]]
    pos = rng.integers(0, [h, w], size=(n, 2))
    pos[0] = (0, 0)
    pos[1] = (h - 1, w - 2)
    pos[2] = pos[1] + (0, 1)
    for i, (r, c) in enumerate(pos):
        rows = slice(max(0, r - rs), r + rs + 1)
        cols = slice(max(0, c - rs), c + rs + 1)
        maps[i, :3, rows, cols] += rng.random(maps[i, :3, rows, cols].shape)
    links = rng.random((n, n)) < density
    links = links | links.T
    np.fill_diagonal(links, False)
    work = np.full(maps[0].size, np.nan)
    want_ids = np.stack([np.zeros(n, dtype=np.int64), same])
    merge_max(maps.copy(), maps, links, 3, work, want_ids)
    got = maps.copy()
    ids = np.stack([np.zeros(n, dtype=np.int64), same])
    merge_local(got, np.full_like(maps, np.nan), links, (pos, rs, 3), work, ids)
    assert got.tobytes() == _naive_merge(maps, links, 3).tobytes()
    assert ids[1].tolist() == want_ids[1].tolist()
