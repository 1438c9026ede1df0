"""The methods of SPEC §8: Python policy objects against the compiled episode loop, and the
compiled decision kernels on hand-built scenes with exact expected actions."""

from __future__ import annotations

import subprocess
import sys
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from stigmarl.config import EnvConfig, preset, resolve_config
from stigmarl.env import StigmergyEnv
from stigmarl.methods import (
    deep_methods,
    get_method,
    learned_methods,
    method_names,
    rule_methods,
)
from stigmarl.policies import Policy, make_policy
from stigmarl.policies.kernels import (
    epsilon_greedy_actions,
    frontier_actions,
    greedy_actions,
    label_components,
    q_update,
    random_actions,
    stigmergy_actions,
)
from stigmarl.rollout import run_episode
from stigmarl.seeding import env_streams
from stigmarl.sim.maps import FREE, HAZARD, OBSTACLE
from stigmarl.sim.params import n_states
from stigmarl.sim.pcg64 import read_state, write_state

SMOKE = preset("smoke")
PAPER = EnvConfig()
N, S, W, E, HOVER = 0, 1, 2, 3, 4
COVERAGE, VICTIM, RISK = 0, 1, 2
COMMS = [pytest.param("global", 0.0, id="global"), pytest.param("local", 0.3, id="local")]
LR, DISCOUNT = 0.18, 0.93


def call(kernel, *args):
    """Call a policy kernel with each Generator replaced by its PCG64 state array, as
    run_episode and the policy objects do, and the state written back after."""
    swapped = [(a, *read_state(a)) if isinstance(a, np.random.Generator) else None for a in args]
    kernel(*[a if sw is None else sw[1] for a, sw in zip(args, swapped, strict=True)])
    for sw in swapped:
        if sw is not None:
            write_state(*sw)


# ---------------------------------------------------------------------- helpers
def q_tables(config: EnvConfig, features: str, n_tables: int, seed: int = 11) -> np.ndarray:
    """``(T, S, 5)`` random values rounded to one decimal: many exact ties in every row."""
    shape = (n_tables, n_states(config, features), 5)
    return np.round(np.random.default_rng(seed).random(shape), 1)


def drive(env: StigmergyEnv, policy: Policy, obs: dict, infos: dict) -> tuple[np.ndarray, ...]:
    """Run the env to the end with ``policy``: ``(T + 1, N, 2)`` positions, ``(T, N)`` actions."""
    positions = [env.engine.pos.copy()]
    actions = []
    while env.agents:
        acts = policy.act(obs, infos)
        assert list(acts) == env.agents
        assert all(type(a) is int for a in acts.values())
        actions.append([acts[a] for a in env.possible_agents])
        obs, _, _, _, infos = env.step(acts)
        positions.append(env.engine.pos.copy())
    assert policy.act(obs, infos) == {}  # over: nothing to do, and no draw
    return np.array(positions), np.array(actions, dtype=np.int64)


def assert_same_episode(
    env: StigmergyEnv, result, positions: np.ndarray, actions: np.ndarray
) -> None:
    """The env-driven episode equals the compiled one step by step and in its metrics."""
    for t in range(positions.shape[0]):
        np.testing.assert_array_equal(positions[t], result.positions[t], err_msg=f"step {t}")
    np.testing.assert_array_equal(actions, result.actions)
    metrics = env.metrics()
    curve = metrics.pop("coverage_curve")
    assert metrics == result.metrics
    assert curve.tobytes() == result.coverage_curve.tobytes()
    assert (actions != HOVER).any()  # the drones did something: not a vacuous match


def compare_with_compiled(
    config: EnvConfig,
    name: str,
    comm: str,
    dropout: float,
    seeds: Sequence[int] = (5,),
    policy_seed: int = 21,
    q: np.ndarray | None = None,
) -> None:
    """One policy object and one policy stream over successive ``reset(seed=s)`` episodes,
    against ``run_episode`` on the same worlds with the same (continued) policy stream; the
    env observes the method's feature set (a learned method's), else the default one."""
    features = get_method(name).features or "hybrid"
    env = StigmergyEnv(config, features=features, comm=comm, dropout=dropout)
    policy_rng = np.random.default_rng(policy_seed)
    compiled = []
    for s in seeds:
        env.reset(seed=s)
        compiled.append(
            run_episode(
                config,
                env.engine.world,
                name,
                policy_rng=policy_rng,
                comm_rng=env_streams(s)[1],
                comm=comm,
                dropout=dropout,
                q=q,
                trace=True,
            )
        )
    policy = make_policy(name, env, np.random.default_rng(policy_seed), q=q)
    assert policy.name == name
    for s, result in zip(seeds, compiled, strict=True):
        obs, infos = env.reset(seed=s)
        assert_same_episode(env, result, *drive(env, policy, obs, infos))


# ---------------------------------------------------------------------- Python path = compiled path
@pytest.mark.parametrize(("comm", "dropout"), COMMS)
@pytest.mark.parametrize("name", ["random", "frontier", "stigmergy"])
def test_rule_based_policy_equals_compiled_loop_smoke(name: str, comm: str, dropout: float) -> None:
    compare_with_compiled(SMOKE, name, comm, dropout, seeds=(5, 6, 7))


@pytest.mark.parametrize(("comm", "dropout"), COMMS)
@pytest.mark.parametrize("name", ["frontier", "stigmergy"])
def test_rule_based_policy_equals_compiled_loop_paper(name: str, comm: str, dropout: float) -> None:
    compare_with_compiled(PAPER, name, comm, dropout, seeds=(3, 4))


@pytest.mark.parametrize(("comm", "dropout"), COMMS)
@pytest.mark.parametrize(
    ("features", "shared"),
    [("hybrid", False), ("rl_only", True), ("no_gradient", False)],
    ids=["hybrid-per-drone", "rl_only-shared", "no_gradient-per-drone"],
)
def test_q_policy_equals_compiled_loop(
    features: str, shared: bool, comm: str, dropout: float
) -> None:
    q = q_tables(SMOKE, features, 1 if shared else SMOKE.n_drones)
    # the learned method of a feature set is named after it (old policy="q", features=F)
    compare_with_compiled(SMOKE, features, comm, dropout, seeds=(5, 6), q=q)


@pytest.mark.parametrize(("comm", "dropout"), COMMS)
@pytest.mark.parametrize("name", ["frontier", "stigmergy", "hybrid"])
def test_policy_equals_compiled_loop_on_a_reused_map_world(
    tmp_path: Path, name: str, comm: str, dropout: float
) -> None:
    # A map-file config gives the very same World object every episode and reset() without a
    # seed continues the comm stream: the policy must still see each new episode (step 0).
    (tmp_path / "scene.txt").write_text(
        "..........\n.#..V...#.\n.#......#.\n....D.....\n"
        "..~.D..V..\n....D.....\n.#......#.\n..........\n"
    )
    config = resolve_config(
        SMOKE, overrides={"map_file": str(tmp_path / "scene.txt"), "max_steps": 40}
    )
    q = q_tables(config, "hybrid", 1) if name == "hybrid" else None
    env = StigmergyEnv(config, comm=comm, dropout=dropout)
    comm_rng = env_streams(8)[1]
    policy_rng = np.random.default_rng(2)
    compiled = [
        run_episode(
            config,
            config.map_world,
            name,
            policy_rng=policy_rng,
            comm_rng=comm_rng,
            comm=comm,
            dropout=dropout,
            q=q,
            trace=True,
        )
        for _ in range(3)
    ]
    policy = make_policy(name, env, np.random.default_rng(2), q=q)
    obs, infos = env.reset(seed=8)
    for episode, result in enumerate(compiled):
        if episode:
            obs, infos = env.reset()
        assert env.engine.world is config.map_world
        assert_same_episode(env, result, *drive(env, policy, obs, infos))


def test_a_policy_first_called_after_a_step_reads_that_episode(tmp_path: Path) -> None:
    # A map-file world is the same object every episode: after env.reset() and an env.step()
    # without act(), the policy kept the last episode's memory and state (stigmergy read the
    # old fields, silently); a new episode is told by the engine's new State.
    (tmp_path / "scene.txt").write_text(
        "..........\n.#..V...#.\n.#......#.\n....D.....\n"
        "..~.D..V..\n....D.....\n.#......#.\n..........\n"
    )
    config = resolve_config(
        SMOKE, overrides={"map_file": str(tmp_path / "scene.txt"), "max_steps": 40}
    )
    env = StigmergyEnv(config)
    policy = make_policy("stigmergy", env, np.random.default_rng(2))
    frontier = make_policy("frontier", env, np.random.default_rng(2))
    obs, infos = env.reset(seed=8)
    for _ in range(12):  # an episode under way: pheromone laid where the drones went
        acts = policy.act(obs, infos)
        frontier.act(obs, infos)
        obs, _, _, _, infos = env.step(acts)
    env.reset()
    obs, _, _, _, infos = env.step(dict.fromkeys(env.agents, 0))
    fresh = make_policy("stigmergy", env, np.random.default_rng())
    fresh.rng.bit_generator.state = policy.rng.bit_generator.state
    assert policy.act(obs, infos) == fresh.act(obs, infos)
    with pytest.raises(RuntimeError, match=r"first call of an episode at step 1;"):
        frontier.act(obs, infos)  # its memory needs every step from the reset


def test_local_frontier_records_without_links_are_each_drones_own_windows() -> None:
    # dropout 1: no link is ever up, so drone i knows exactly the windows it has sensed
    env = StigmergyEnv(SMOKE, comm="local", dropout=1.0)
    obs, infos = env.reset(seed=3)
    policy = make_policy("frontier", env, np.random.default_rng(0))
    assert isinstance(policy, Policy) and policy.method is get_method("frontier")
    rs = SMOKE.sensing_radius
    seen = np.zeros((SMOKE.n_drones, SMOKE.height, SMOKE.width), dtype=bool)
    for _ in range(25):
        acts = policy.act(obs, infos)
        for i, (r, c) in enumerate(env.engine.pos):
            seen[i, max(0, r - rs) : r + rs + 1, max(0, c - rs) : c + rs + 1] = True
        np.testing.assert_array_equal(policy.memory.known, seen)
        obs, _, _, _, infos = env.step(acts)
    assert not (policy.memory.known == policy.memory.known[0]).all()  # the drones' records differ


def test_global_frontier_knows_the_ground_truth() -> None:
    env = StigmergyEnv(SMOKE)
    obs, infos = env.reset(seed=3)
    policy = make_policy("frontier", env, np.random.default_rng(0))
    # the one shared record is the ground truth, refreshed at every decision (not a lagging
    # record of its own): each act() decides on the cells covered at that step
    for _ in range(5):
        acts = policy.act(obs, infos)
        assert policy.memory.known.shape == (1, SMOKE.height, SMOKE.width)
        np.testing.assert_array_equal(policy.memory.known, env.engine.covered[None])
        obs, _, _, _, infos = env.step(acts)
    policy.act(obs, infos)
    np.testing.assert_array_equal(policy.memory.known, env.engine.covered[None])


# ---------------------------------------------------------------------- policy API
def test_policy_names_match_the_compiled_loop() -> None:
    # one registry names the methods of both paths: every name makes a policy object, and
    # the compiled loop refuses the same unknown names
    names = method_names()
    assert names == (
        "random",
        "frontier",
        "stigmergy",
        "hybrid",
        "rl_only",
        "no_gradient",
        "no_density",
        "ippo",
        "mappo",
        "iql",
        "qmix",
        "vdn",
        "mappo_rl_only",
        "mappo_patch",
    )
    assert names == rule_methods() + learned_methods() + deep_methods()
    for name in rule_methods() + learned_methods():  # (a deep one needs its model: tests/deep)
        method = get_method(name)
        assert method.name == name
        features = method.features or "hybrid"
        env = StigmergyEnv(SMOKE, features=features)
        q = q_tables(SMOKE, features, 1) if method.learned else None
        policy = make_policy(name, env, np.random.default_rng(0), q=q)
        assert policy.name == name and policy.method is method
    env = StigmergyEnv(SMOKE)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown method 'q'"):
        run_episode(SMOKE, env.engine.world, "q", policy_rng=np.random.default_rng(0))


def test_unknown_policy_name_lists_the_names() -> None:
    env = StigmergyEnv(SMOKE)
    with pytest.raises(ValueError, match="unknown method 'greedy'") as info:
        make_policy("greedy", env, np.random.default_rng(0))
    for name in method_names():
        assert name in str(info.value)


def test_q_policy_needs_tables_of_the_env_feature_set() -> None:
    env = StigmergyEnv(SMOKE, features="rl_only")
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="needs Q-tables"):
        make_policy("rl_only", env, rng)
    hybrid = np.zeros((1, n_states(SMOKE, "hybrid"), 5))
    with pytest.raises(
        ValueError,
        match=r"q: method 'rl_only' .*needs Q-tables of shape "
        r"\(1 or 3, 4608, 5\)",
    ):
        make_policy("rl_only", env, rng, q=hybrid)
    with pytest.raises(ValueError, match="shape"):
        make_policy("rl_only", env, rng, q=np.zeros((2, 4608, 5)))  # neither shared nor per drone
    assert make_policy("rl_only", env, rng, q=np.zeros((3, 4608, 5))).q.shape == (3, 4608, 5)
    # a learned method on an env of another feature set is refused, whatever the tables
    with pytest.raises(ValueError, match="features: method 'hybrid'"):
        make_policy("hybrid", env, rng, q=hybrid)
    # the compiled loop refuses the same shapes with the same message
    env.reset(seed=0)
    with pytest.raises(
        ValueError,
        match=r"q: method 'rl_only' needs Q-tables of shape "
        r"\(1 or 3, 4608, 5\), got \(1, \d+, 5\)",
    ):
        run_episode(SMOKE, env.engine.world, "rl_only", policy_rng=rng, q=hybrid)


def test_policy_needs_a_generator_and_a_reset_env() -> None:
    env = StigmergyEnv(SMOKE)
    with pytest.raises(TypeError, match="Generator"):
        make_policy("random", env, 0)
    policy = make_policy("random", env, np.random.default_rng(0))
    with pytest.raises(RuntimeError, match="before env.reset"):
        policy.act({}, {})


def test_local_frontier_refuses_calls_out_of_step() -> None:
    env = StigmergyEnv(SMOKE, comm="local", dropout=0.3)
    obs, infos = env.reset(seed=1)
    policy = make_policy("frontier", env, np.random.default_rng(0))
    obs, _, _, _, infos = env.step(policy.act(obs, infos))
    acts = policy.act(obs, infos)
    with pytest.raises(RuntimeError, match="twice in step 1"):
        policy.act(obs, infos)
    obs, _, _, _, infos = env.step(acts)
    env.step(acts)  # a step the policy did not see
    with pytest.raises(RuntimeError, match="last called at step 1, now at step 3"):
        policy.act(obs, infos)
    late = make_policy("frontier", env, np.random.default_rng(0))
    with pytest.raises(RuntimeError, match="first call of an episode at step 3"):
        late.act(obs, infos)
    obs, infos = env.reset(seed=1)  # a new episode starts the records again
    rng = np.random.default_rng(0)
    rng.random(6)  # the refused calls drew nothing: the stream is 6 draws (two acts) in
    assert policy.act(obs, infos) == make_policy("frontier", env, rng).act(obs, infos)


@pytest.mark.slow
def test_policies_import_without_the_env() -> None:
    # the env imports sim, which imports the kernels, which runs stigmarl/policies/__init__.py:
    # importing the env there would be circular
    code = "import stigmarl.policies as p; print(p.make_policy.__name__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "make_policy"


# ---------------------------------------------------------------------- kernel scenes: frontier
def frontier_scene(rows: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kinds, known ``(1, H, W)`` and drone positions from rows: ``.`` covered free cell,
    ``u`` uncovered free cell, ``#`` obstacle, ``D`` a drone (covered), row-major order."""
    kinds = np.array(
        [[OBSTACLE if ch == "#" else FREE for ch in row] for row in rows], dtype=np.int8
    )
    known = np.array([[ch != "u" for ch in row] for row in rows], dtype=np.bool_)[None]
    pos = np.array(
        [(r, c) for r, row in enumerate(rows) for c, ch in enumerate(row) if ch == "D"],
        dtype=np.int64,
    )
    return kinds, known, pos


def frontier(
    kinds: np.ndarray, known: np.ndarray, pos: np.ndarray, rng: np.random.Generator | None = None
) -> list[int]:
    """``frontier_actions`` with fresh work space."""
    h, w = kinds.shape
    actions = np.full(pos.shape[0], -1, dtype=np.int64)
    call(
        frontier_actions,
        kinds,
        label_components(kinds),
        known,
        pos,
        rng or np.random.default_rng(0),
        np.zeros((3, h * w), dtype=np.int64),
        np.zeros(1, dtype=np.int64),
        actions,
    )
    return actions.tolist()


def seed_with_first_draw_in(lo: float, hi: float) -> int:
    """A seed whose generator's first ``random()`` lies in ``[lo, hi)``."""
    return next(s for s in range(1000) if lo <= np.random.default_rng(s).random() < hi)


@pytest.mark.parametrize(
    ("rows", "expected"),
    [
        # target east behind a wall open both ends: both detours are 6 steps; BFS expands N
        # before S, so the north detour reaches the target's side first -> N
        pytest.param([".....", "..#..", ".D#u.", "..#..", "....."], N, id="detour-north"),
        # the wall reaches the top row: only the south detour exists -> S
        pytest.param(["..#..", "..#..", ".D#u.", "..#..", "....."], S, id="detour-south"),
        # target west behind a wall, open only at the bottom -> S, never E
        pytest.param([".#...", ".#...", "u#.D.", ".#...", "....."], S, id="west-via-south"),
        # everything covered -> hover
        pytest.param(["...", ".D.", "..."], HOVER, id="all-covered"),
        # the only uncovered cells are walled in -> hover
        pytest.param(["...#u", ".D.#u", "...##"], HOVER, id="uncovered-walled-in"),
        # a nearer uncovered cell (distance 3) is walled in; go W to the reachable one (6)
        pytest.param(["........##", "u.....D.#u", "........##"], W, id="ignore-unreachable"),
        # the same scene with the wall opened: the nearer cell is reachable -> E
        pytest.param(["........##", "u.....D..u", "........##"], E, id="control-reachable"),
        # drone on the grid edge, target straight north two rows up
        pytest.param(["u..", "...", "D.."], N, id="edge-north"),
    ],
)
def test_frontier_scene(rows: list[str], expected: int) -> None:
    kinds, known, pos = frontier_scene(rows)
    assert frontier(kinds, known, pos) == [expected]


@pytest.mark.parametrize(
    ("rows", "firsts"),
    [
        # two targets at distance 2, row-major: (0, 2) then (2, 4)
        pytest.param([".....", "..u..", "..D.u", ".....", "....."], None, id="never-tie"),
        pytest.param(["..u..", ".....", "..D.u", ".....", "....."], [N, E], id="two"),
        pytest.param(["..u..", ".....", "u.D..", ".....", "....."], [N, W], id="two-west"),
        pytest.param(["..u..", ".....", "..D.u", ".....", "..u.."], [N, E, S], id="three"),
    ],
)
def test_frontier_tie_break_is_floor_u_k_in_row_major_order(
    rows: list[str], firsts: list[int] | None
) -> None:
    kinds, known, pos = frontier_scene(rows)
    if firsts is None:  # (1, 2) at distance 1 is nearer than (2, 4): no tie, whatever u
        for lo in (0.0, 0.5):
            rng = np.random.default_rng(seed_with_first_draw_in(lo, lo + 0.5))
            assert frontier(kinds, known, pos, rng) == [N]
        return
    k = len(firsts)
    for j, expected in enumerate(firsts):
        seed = seed_with_first_draw_in(j / k, (j + 1) / k)
        assert frontier(kinds, known, pos, np.random.default_rng(seed)) == [expected]


def test_frontier_draws_once_per_drone_and_reads_its_own_record() -> None:
    kinds, _, pos = frontier_scene(["u.D.D.D.u"])
    known = np.ones((3, 1, 9), dtype=np.bool_)
    known[0, 0, 0] = False  # drone 0 only knows of (0, 0), west
    known[1, 0, 8] = False  # drone 1 only knows of (0, 8), east
    rng = np.random.default_rng(4)  # drone 2 knows everything: hovers
    assert frontier(kinds, known, pos, rng) == [W, E, HOVER]
    assert rng.random() == np.random.default_rng(4).random(4)[3]
    shared = known[:1]  # M = 1: every drone reads record 0
    assert frontier(kinds, shared, pos) == [W, W, W]


# an independent, plain-Python frontier: full BFS with a dict of parents
def reference_frontier(
    kinds: np.ndarray, known: np.ndarray, pos: np.ndarray, rng: np.random.Generator
) -> tuple[list[int], list[int]]:
    """Actions and the number of tied nearest candidates (0: none) of every drone."""
    h, w = kinds.shape
    steps = {(-1, 0): N, (1, 0): S, (0, -1): W, (0, 1): E}
    actions, ties = [], []
    for i, (r0, c0) in enumerate(pos.tolist()):
        record = known[i if known.shape[0] > 1 else 0]
        u = rng.random()
        parent: dict[tuple[int, int], tuple[int, int] | None] = {(r0, c0): None}
        queue = deque([(r0, c0)])
        while queue:
            r, c = queue.popleft()
            for dr, dc in steps:
                nxt = (r + dr, c + dc)
                if (
                    0 <= nxt[0] < h
                    and 0 <= nxt[1] < w
                    and kinds[nxt] != OBSTACLE
                    and nxt not in parent
                ):
                    parent[nxt] = (r, c)
                    queue.append(nxt)
        candidates = [cell for cell in parent if not record[cell]]
        if not candidates:
            actions.append(HOVER)
            ties.append(0)
            continue
        nearest = min(abs(r - r0) + abs(c - c0) for r, c in candidates)
        tied = sorted(
            cell for cell in candidates if abs(cell[0] - r0) + abs(cell[1] - c0) == nearest
        )
        cell = tied[min(int(u * len(tied)), len(tied) - 1)]
        while parent[cell] != (r0, c0):
            cell = parent[cell]
        actions.append(steps[(cell[0] - r0, cell[1] - c0)])
        ties.append(len(tied))
    return actions, ties


def test_frontier_kernel_equals_a_plain_python_frontier_on_random_scenes() -> None:
    gen = np.random.default_rng(2024)
    n_scenes = n_hover = n_ties = 0
    while n_scenes < 400:
        h, w = (int(x) for x in gen.integers(2, 9, size=2))
        kinds = np.where(gen.random((h, w)) < 0.25, OBSTACLE, FREE).astype(np.int8)
        free = np.flatnonzero(kinds.ravel() != OBSTACLE)
        if free.size < 3:
            continue
        n_scenes += 1
        cells = gen.choice(free, size=3, replace=False)
        pos = np.stack(np.divmod(cells, w), axis=1).astype(np.int64)
        n_maps = 1 if n_scenes % 2 else 3
        known = gen.random((n_maps, h, w)) < gen.random()
        for i, (r, c) in enumerate(pos):
            known[i if n_maps > 1 else 0, r, c] = True
        seed = int(gen.integers(1 << 31))
        expected, ties = reference_frontier(kinds, known, pos, np.random.default_rng(seed))
        got = frontier(kinds, known, pos, np.random.default_rng(seed))
        assert got == expected, (kinds, known, pos, seed)
        n_hover += expected.count(HOVER)
        n_ties += sum(k > 1 for k in ties)
    assert n_hover > 50 and n_ties > 100  # both the hover and the tie-break paths were exercised


# ---------------------------------------------------------------------- kernel scenes: stigmergy
def stigmergy(
    kinds: np.ndarray,
    fields: np.ndarray,
    pos: Sequence[tuple[int, int]],
    rng: np.random.Generator | None = None,
) -> list[int]:
    """``stigmergy_actions`` on hand-set fields."""
    actions = np.full(len(pos), -1, dtype=np.int64)
    call(
        stigmergy_actions,
        kinds,
        fields,
        np.array(pos, dtype=np.int64),
        rng or np.random.default_rng(0),
        actions,
    )
    return actions.tolist()


def open_fields(h: int = 3, w: int = 3, maps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """An all-free ``(h, w)`` kinds array and zero ``(maps, 4, h, w)`` fields."""
    return np.zeros((h, w), dtype=np.int8), np.zeros((maps, 4, h, w))


@pytest.mark.parametrize("seed", range(5))
def test_stigmergy_prefers_victim_pheromone(seed: int) -> None:
    kinds, fields = open_fields()
    fields[0, VICTIM, 1, 0] = 0.5  # W: 1.5 beats every other move's 0 +- 0.05
    assert stigmergy(kinds, fields, [(1, 1)], np.random.default_rng(seed)) == [W]
    fields[0, VICTIM, 2, 1] = 1.0  # S: 3.0
    fields[0, VICTIM, 0, 1] = 1.0
    fields[0, COVERAGE, 0, 1] = 1.0  # N: 3 - 2 = 1.0
    assert stigmergy(kinds, fields, [(1, 1)], np.random.default_rng(seed)) == [S]


@pytest.mark.parametrize("seed", range(5))
def test_stigmergy_avoids_risk_coverage_and_crowd(seed: int) -> None:
    # each penalised move also carries victim pheromone, so it wins unless penalised in full
    kinds, fields = open_fields()
    kinds[0, 1] = HAZARD
    fields[0, VICTIM] = 0.5
    fields[0, VICTIM, 0, 1] = 0.4
    fields[0, RISK, 0, 1] = 1.0  # N: a hazard cell with risk pheromone, 1.2 - 1.5 = -0.3
    fields[0, COVERAGE, 1, 0] = 1.0  # W: covered, 1.5 - 2 = -0.5
    # E: another drone there, 1.5 - 2 = -0.5
    fields[0, VICTIM, 2, 1] = 0.0  # S: clean, 0
    assert stigmergy(kinds, fields, [(1, 1), (1, 2)], np.random.default_rng(seed))[0] == S
    fields[0, RISK, 0, 1] = 0.0  # the rule reads pheromones only: a hazard with no risk
    assert stigmergy(kinds, fields, [(1, 1), (1, 2)], np.random.default_rng(seed))[0] == N


@pytest.mark.parametrize("seed", range(5))
def test_stigmergy_avoids_crowded_cells(seed: int) -> None:
    kinds, fields = open_fields()
    fields[0, VICTIM] = 0.5  # 1.5 on every move, -2 per drone on the target cell
    fields[0, VICTIM, 1, 0] = 0.0
    drones = [(1, 1), (0, 1), (2, 1), (1, 2)]  # drone 0 boxed in by others, except W (0)
    assert stigmergy(kinds, fields, drones, np.random.default_rng(seed))[0] == W
    # crowd counts drones: two on N give 3 - 4 = -1 (not 3 - 2 = 1), below W's 0.75
    drones = [(1, 1), (0, 1), (0, 1), (2, 1), (1, 2)]
    fields[0, VICTIM, 0, 1] = 1.0
    fields[0, VICTIM, 1, 0] = 0.25
    assert stigmergy(kinds, fields, drones, np.random.default_rng(seed))[0] == W


def test_stigmergy_hovers_when_blocked_and_still_draws_four_times() -> None:
    kinds = np.array([[OBSTACLE, FREE, OBSTACLE], [FREE, OBSTACLE, FREE]], dtype=np.int8)
    fields = np.zeros((1, 4, 2, 3))
    fields[0, VICTIM] = 5.0
    rng = np.random.default_rng(9)
    assert stigmergy(kinds, fields, [(0, 1)], rng) == [HOVER]  # N edge, S W E obstacles
    assert rng.random() == np.random.default_rng(9).random(5)[4]
    one = np.zeros((1, 1), dtype=np.int8)
    assert stigmergy(one, np.zeros((1, 4, 1, 1)), [(0, 0)]) == [HOVER]


def test_stigmergy_reads_each_drones_own_map_in_local_comm() -> None:
    kinds, fields = open_fields(3, 5, maps=2)
    fields[0, VICTIM, 1, 2] = 1.0  # drone 0's map: victim to its E
    fields[1, VICTIM, 1, 0] = 1.0  # drone 1's map: victim at drone 0's W (drone 1 is far)
    fields[1, VICTIM, 0, 4] = 1.0  # and at drone 1's N
    assert stigmergy(kinds, fields, [(1, 1), (1, 4)]) == [E, N]
    assert stigmergy(kinds, fields[1:], [(1, 1), (1, 4)]) == [W, N]  # M = 1: one shared map


# ---------------------------------------------------------------------- kernel scenes: Q-tables
def test_random_actions_are_floor_5u() -> None:
    actions = np.zeros(6, dtype=np.int64)
    call(random_actions, 6, np.random.default_rng(3), actions)
    assert actions.tolist() == np.floor(5 * np.random.default_rng(3).random(6)).astype(int).tolist()


def test_greedy_takes_the_argmax_and_breaks_ties_by_floor_u_k() -> None:
    q = np.zeros((1, 3, 5))
    q[0, 0] = [0.0, 1.0, 3.0, 3.0, 2.0]  # tie between 2 and 3
    q[0, 1] = [5.0, 1.0, 1.0, 1.0, 1.0]  # unique argmax 0
    q[0, 2] = 2.0  # all five tied
    for seed in range(20):
        u = np.random.default_rng(seed).random(3)
        actions = np.full(3, -1, dtype=np.int64)
        call(greedy_actions, q, np.array([0, 1, 2]), np.random.default_rng(seed), actions)
        assert actions.tolist() == [(2, 3)[int(2 * u[0])], 0, int(5 * u[2])]


def test_greedy_uses_table_i_per_drone_or_table_0_shared() -> None:
    q = np.zeros((2, 1, 5))
    q[0, 0, HOVER] = 1.0
    q[1, 0, N] = 1.0
    actions = np.zeros(2, dtype=np.int64)
    call(greedy_actions, q, np.array([0, 0]), np.random.default_rng(0), actions)
    assert actions.tolist() == [HOVER, N]
    call(greedy_actions, q[:1], np.array([0, 0]), np.random.default_rng(0), actions)
    assert actions.tolist() == [HOVER, HOVER]


def test_epsilon_zero_is_greedy_and_draws_once_per_drone_for_exploration() -> None:
    q = np.round(np.random.default_rng(1).random((1, 4, 5)), 1)
    q[0, :, 1] = q[0].max(axis=1)  # every row has a tie at least
    state = np.array([0, 1, 2, 3])
    greedy = np.zeros(4, dtype=np.int64)
    call(greedy_actions, q, state, np.random.default_rng(5), greedy)
    explore, policy = np.random.default_rng(7), np.random.default_rng(5)
    actions = np.zeros(4, dtype=np.int64)
    call(epsilon_greedy_actions, q, state, 0.0, explore, policy, actions)
    assert actions.tolist() == greedy.tolist()
    assert explore.random() == np.random.default_rng(7).random(5)[4]
    assert policy.random() == np.random.default_rng(5).random(5)[4]


def test_epsilon_one_takes_floor_5u_of_the_second_exploration_draw() -> None:
    q = np.zeros((1, 1, 5))
    q[0, 0, N] = 9.0  # greedy would always say N
    explore, policy = np.random.default_rng(3), np.random.default_rng(5)
    actions = np.zeros(3, dtype=np.int64)
    call(epsilon_greedy_actions, q, np.zeros(3, dtype=np.int64), 1.0, explore, policy, actions)
    u = np.random.default_rng(3).random(6)
    assert actions.tolist() == [int(5 * u[1]), int(5 * u[3]), int(5 * u[5])]
    assert policy.random() == np.random.default_rng(5).random()  # the policy stream untouched


def test_epsilon_greedy_draws_in_the_documented_order() -> None:
    q = np.zeros((1, 1, 5))  # all tied: the greedy action is floor(5 u) of the policy draw
    for seed in range(10):
        explore, policy = np.random.default_rng(seed), np.random.default_rng(seed + 100)
        actions = np.zeros(8, dtype=np.int64)
        call(epsilon_greedy_actions, q, np.zeros(8, dtype=np.int64), 0.5, explore, policy, actions)
        e, p = np.random.default_rng(seed), np.random.default_rng(seed + 100)
        expected = [
            int(5 * e.random()) if e.random() < 0.5 else int(5 * p.random()) for _ in range(8)
        ]
        assert actions.tolist() == expected
        assert explore.random() == e.random() and policy.random() == p.random()


def update(
    q: np.ndarray,
    prev_state: list[int],
    actions: list[int],
    rewards: list[float],
    state: list[int],
    last: bool = False,
    working: list[bool] | None = None,
) -> np.ndarray:
    """``q_update`` in place; returns the touched marks."""
    touched = np.zeros(q.shape[:2], dtype=np.bool_)
    q_update(
        q,
        touched,
        np.array(prev_state),
        np.array(actions),
        np.array(rewards),
        np.array(state),
        np.array([True] * len(state) if working is None else working),
        last,
        LR,
        DISCOUNT,
    )
    return touched


def test_q_update_hand_example() -> None:
    q = np.zeros((1, 3, 5))
    q[0, 0, E] = 2.0
    q[0, 1] = [0.0, 3.0, 1.0, 2.0, -1.0]  # max Q(s') = 3.0
    before = q.copy()
    touched = update(q, [0], [E], [1.0], [1])
    assert q[0, 0, E] == 2.0 + 0.18 * (1.0 + 0.93 * 3.0 - 2.0)
    assert q[0, 0, E] == pytest.approx(2.3222)
    changed = q != before
    assert changed.sum() == 1 and changed[0, 0, E]
    assert touched.tolist() == [[True, False, False]]
    q[0, 0, E] = 2.0
    update(q, [0], [E], [1.0], [1], last=True)  # last step: the target is r alone
    assert q[0, 0, E] == 2.0 + 0.18 * (1.0 - 2.0)


def test_shared_q_update_goes_in_drone_order() -> None:
    # both drones update Q(0, N) and bootstrap from row 0 itself: drone 1 sees drone 0's update
    q = np.zeros((1, 1, 5))
    q[0, 0] = [2.0, 0.0, 0.0, 0.0, 0.0]
    update(q, [0, 0], [N, N], [1.0, -1.0], [0, 0])
    first = 2.0 + LR * (1.0 + DISCOUNT * 2.0 - 2.0)
    second = first + LR * (-1.0 + DISCOUNT * first - first)
    assert q[0, 0, N] == second
    other = 2.0 + LR * (-1.0 + DISCOUNT * 2.0 - 2.0)
    assert second != other + LR * (1.0 + DISCOUNT * other - other)  # the order matters


def test_per_drone_q_update_touches_only_each_drones_table() -> None:
    q = np.full((2, 2, 5), 2.0)
    touched = update(q, [1, 0], [S, HOVER], [1.0, 0.0], [0, 1])
    assert q[0, 1, S] == 2.0 + LR * (1.0 + DISCOUNT * 2.0 - 2.0)
    assert q[1, 0, HOVER] == 2.0 + LR * (0.0 + DISCOUNT * 2.0 - 2.0)
    assert (q != 2.0).sum() == 2
    assert touched.tolist() == [[False, True], [True, False]]


def test_q_update_with_failures_ends_a_failing_drone_and_skips_a_failed_one() -> None:
    # drone 0 fails in this step (working after it: False): its target is r alone; drone 1
    # had failed before (prev_state -1): nothing of it is updated; drone 2 bootstraps as usual
    q = np.full((3, 2, 5), 2.0)
    touched = update(
        q, [0, -1, 1], [E, N, S], [0.0, 5.0, 1.0], [1, 0, 0], working=[False, False, True]
    )
    assert q[0, 0, E] == 2.0 + LR * (0.0 - 2.0)
    assert q[2, 1, S] == 2.0 + LR * (1.0 + DISCOUNT * 2.0 - 2.0)
    assert (q != 2.0).sum() == 2
    assert touched.tolist() == [[True, False], [False, False], [False, True]]


# ---------------------------------------------------------------------- epsilon schedule (§8)
def test_training_epsilon_schedule() -> None:
    from stigmarl import training

    assert training.epsilon(0, 0.9996, 0.05) == 1.0
    assert round(training.epsilon(5000, 0.9996, 0.05), 4) == 0.1353
    assert training.epsilon(10_000, 0.9996, 0.05) == 0.05
    assert min(training.epsilon(e, 0.9996, 0.05) for e in range(0, 20_001, 7)) == 0.05


# ---------------------------------------------------------------------- method options (§8)
def test_random_without_hover_is_floor_4u_and_never_hovers() -> None:
    actions = np.zeros(400, dtype=np.int64)
    call(random_actions, 400, np.random.default_rng(3), actions, 4)
    want = np.floor(4 * np.random.default_rng(3).random(400)).astype(int)
    assert actions.tolist() == want.tolist()
    assert set(actions.tolist()) == {N, S, W, E}


@pytest.mark.parametrize("hover", [True, False])
def test_random_hover_option_reaches_the_compiled_loop(hover: bool) -> None:
    config = SMOKE.replace(random_hover=hover)
    env = StigmergyEnv(config)
    env.reset(seed=2)
    res = run_episode(
        config, env.engine.world, "random", policy_rng=np.random.default_rng(4), trace=True
    )
    u = np.random.default_rng(4).random(res.actions.size).reshape(res.actions.shape)
    np.testing.assert_array_equal(res.actions, np.floor((5 if hover else 4) * u).astype(int))
    compare_with_compiled(config, "random", "local", 0.3, seeds=(5, 6))


def _frontier_records(config: EnvConfig, comm: str, steps: int = 25):
    """Drive ``frontier`` over the env, yielding the env's engine and the policy's records
    after each act()."""
    env = StigmergyEnv(config, comm=comm, dropout=0.0 if comm == "global" else 0.2)
    obs, infos = env.reset(seed=3)
    policy = make_policy("frontier", env, np.random.default_rng(0))
    for _ in range(steps):
        acts = policy.act(obs, infos)
        yield env.engine, policy.memory.known
        obs, _, _, _, infos = env.step(acts)


@pytest.mark.parametrize("comm", ["global", "local"])
def test_frontier_own_visited_knows_exactly_the_cells_each_drone_stood_on(comm: str) -> None:
    config = SMOKE.replace(frontier_knowledge="own_visited")
    visited = np.zeros((SMOKE.n_drones, SMOKE.height, SMOKE.width), dtype=bool)
    for engine, known in _frontier_records(config, comm):
        visited[np.arange(SMOKE.n_drones), engine.pos[:, 0], engine.pos[:, 1]] = True
        np.testing.assert_array_equal(known, visited)
    assert visited.sum() > 2 * SMOKE.n_drones  # they moved


@pytest.mark.parametrize("comm", ["global", "local"])
def test_frontier_own_sensed_knows_exactly_each_drones_own_windows(comm: str) -> None:
    # links are up (global comm; local with dropout 0.2), and still no record is shared
    config = SMOKE.replace(frontier_knowledge="own_sensed")
    rs = SMOKE.sensing_radius
    seen = np.zeros((SMOKE.n_drones, SMOKE.height, SMOKE.width), dtype=bool)
    for engine, known in _frontier_records(config, comm):
        for i, (r, c) in enumerate(engine.pos):
            seen[i, max(0, r - rs) : r + rs + 1, max(0, c - rs) : c + rs + 1] = True
        np.testing.assert_array_equal(known, seen)
    assert not (known == known[0]).all()


@pytest.mark.parametrize("knowledge", ["own_sensed", "own_visited"])
@pytest.mark.parametrize(("comm", "dropout"), COMMS)
def test_frontier_knowledge_policy_equals_compiled_loop(
    knowledge: str, comm: str, dropout: float
) -> None:
    config = SMOKE.replace(frontier_knowledge=knowledge)
    compare_with_compiled(config, "frontier", comm, dropout, seeds=(5, 6))


def test_frontier_knowledge_changes_the_episode() -> None:
    # the three readings are three different policies on the same world and streams
    env = StigmergyEnv(PAPER)
    env.reset(seed=1)
    curves = []
    for knowledge in ("shared", "own_sensed", "own_visited"):
        res = run_episode(
            PAPER.replace(frontier_knowledge=knowledge),
            env.engine.world,
            "frontier",
            policy_rng=np.random.default_rng(0),
        )
        curves.append(res.coverage_curve.tobytes())
    assert len(set(curves)) == 3


def _eval_run(config: EnvConfig, q: np.ndarray, explore_rng):
    env = StigmergyEnv(config)
    env.reset(seed=4)
    return run_episode(
        config,
        env.engine.world,
        "hybrid",
        policy_rng=np.random.default_rng(1),
        q=q,
        explore_rng=explore_rng,
        trace=True,
    )


def test_eval_epsilon_one_takes_floor_5u_of_every_second_exploration_draw() -> None:
    config = SMOKE.replace(eval_epsilon=1.0)
    q = q_tables(SMOKE, "hybrid", 1)
    res = _eval_run(config, q, np.random.default_rng(9))
    u = np.random.default_rng(9).random(2 * res.actions.size).reshape(*res.actions.shape, 2)
    np.testing.assert_array_equal(res.actions, np.floor(5 * u[..., 1]).astype(int))


def test_eval_epsilon_zero_is_greedy_and_never_draws_exploration() -> None:
    q = q_tables(SMOKE, "hybrid", 1)
    explore = np.random.default_rng(9)
    before = explore.bit_generator.state
    greedy = _eval_run(SMOKE, q, explore)
    assert explore.bit_generator.state == before
    assert greedy.actions.tobytes() == _eval_run(SMOKE, q, None).actions.tobytes()
    some = _eval_run(SMOKE.replace(eval_epsilon=0.3), q, np.random.default_rng(9))
    assert some.actions.tobytes() != greedy.actions.tobytes()


def test_eval_epsilon_needs_an_exploration_stream() -> None:
    q = q_tables(SMOKE, "hybrid", 1)
    with pytest.raises(ValueError, match="explore_rng: eval_epsilon > 0"):
        _eval_run(SMOKE.replace(eval_epsilon=0.1), q, None)
    env = StigmergyEnv(SMOKE.replace(eval_epsilon=0.1))
    with pytest.raises(ValueError, match="explore_rng"):
        make_policy("hybrid", env, np.random.default_rng(0), q=q)


@pytest.mark.parametrize(("comm", "dropout"), COMMS)
def test_eval_epsilon_policy_equals_compiled_loop(comm: str, dropout: float) -> None:
    config = SMOKE.replace(eval_epsilon=0.3)
    q = q_tables(SMOKE, "hybrid", SMOKE.n_drones)
    env = StigmergyEnv(config, comm=comm, dropout=dropout)
    env.reset(seed=5)
    result = run_episode(
        config,
        env.engine.world,
        "hybrid",
        policy_rng=np.random.default_rng(21),
        comm_rng=env_streams(5)[1],
        comm=comm,
        dropout=dropout,
        q=q,
        explore_rng=np.random.default_rng(8),
        trace=True,
    )
    policy = make_policy(
        "hybrid", env, np.random.default_rng(21), q=q, explore_rng=np.random.default_rng(8)
    )
    obs, infos = env.reset(seed=5)
    assert_same_episode(env, result, *drive(env, policy, obs, infos))


def test_each_option_is_read_by_the_methods_that_name_it() -> None:
    assert get_method("random").options == ("random_hover",)
    assert get_method("frontier").options == ("frontier_knowledge",)
    assert get_method("stigmergy").options == ()
    for name in learned_methods():
        assert get_method(name).options == ("eval_epsilon",)
