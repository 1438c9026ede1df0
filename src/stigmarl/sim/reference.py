"""Slow, obviously-correct reference engine (the oracle), written straight from SPEC §1–§7, §11.

:class:`ReferenceEngine` simulates one episode of the grid world with plain Python loops and
a little numpy (only the whole-grid field update of Eq. (1) and the max-merge of §6 use array
arithmetic). It exists to be read and trusted, and to test the fast engine against, so every
floating-point expression is written in a fixed, documented order:

* Link draws (local mode only): one ``comm_rng.random()`` per pair ``(i, j)``, ``i < j``,
  i-major, at reset and at every step, whether or not the pair is within ``r_c``; the link is
  up iff the pair is within ``r_c`` and ``u < 1 - dropout`` (``link_model = "iid"``), or
  ``u < 1 / (1 + math.exp(link_steepness * (d / comm_radius - link_midpoint)))`` with
  ``d = math.sqrt(dr*dr + dc*dc)`` (``"distance"``). ``"gilbert_elliott"``: two draws per
  pair, the chain's ``u`` then the loss draw ``v``; the pair's chain starts bad iff
  ``u < ge_p_bad / (ge_p_bad + ge_p_good)`` (at reset), and at a step a good chain turns bad
  iff ``u < ge_p_bad``, a bad one good iff ``u < ge_p_good``; the link is up iff the pair is
  within ``r_c`` and ``v < 1 - loss``, ``loss`` being ``ge_loss_bad`` or ``ge_loss_good``.
* Within ``r_c``: ``math.sqrt(dr*dr + dc*dc) <= comm_radius`` with integer ``dr, dc``.
* Deposits are added with ``+=`` into a zero ``delta`` per map: first, for drone ``i = 0..N-1``,
  its coverage deposits, then its victim deposits, then its risk deposits; then, in a second
  pass over the drones, each drone's comm deposit on its own cell.
* Field update per map and layer: ``lap`` starts at 0.0 and gets the in-grid neighbour
  differences ``tau[n] - tau[cell]`` added in the order north, south, west, east; then
  ``new = (1 - rho_k) * tau + D_k * lap + delta``, left to right, all from the old ``tau``.
* Cone means: in-grid cells summed from 0.0, ring ``k = 1..cone_depth``, within a ring by the
  perpendicular offset ``-(k-1) .. k-1`` ascending; ``mean = sum / count``, then clipped.
* Reward: the six weighted terms of §7 added left to right
  (victim, new cells, neighbour, energy, collision, hazard).

Fault and sensing models (README, "Fault and sensing models"), each from its own stream of
``fault_rngs`` (:data:`~stigmarl.seeding.FAULT_STREAMS` order), every draw ``rng.random()``:

* Failures, after the moves and collisions of a step (a drone failed before takes no part:
  it does not move, collide or count as another drone on a cell): for each drone ``i`` in
  order that was working at the start of the step, one ``failures`` draw when
  ``failure_rate > 0`` (fails if ``u < failure_rate``), then, if it entered a hazard this
  step and ``hazard_failure_prob > 0``, one more (fails if ``u < hazard_failure_prob``); a
  ``failure_schedule`` entry ``[t, i]`` fails it too. A drone that fails in step ``t`` keeps
  that step's move and flags (they count in the collisions and hazard entries) and nothing
  after: from step ``t`` on it does not sense, deposit, link, count as a neighbour, or earn
  reward (every term 0).
* Exponential detection: for each working drone in order, its window cells row-major, for a
  victim not detected at the start of the step, one ``detection`` draw; detected iff
  ``u < pod_at_zero * exp(-d / pod_range)``, ``d`` the Chebyshev distance (computed as
  ``pod_at_zero * math.exp(-d / pod_range)``).
* Message delay and map corruption (local comm): after the field update each drone's map
  is kept as the message it sent at step ``t``. In the merge, drone ``i`` (in order) merges
  for each ``j`` linked to it (in order) the message ``j`` sent at step ``t - age``, ``age =
  comm_delay + int(u * (comm_delay_jitter + 1))`` with one ``delay_jitter`` draw ``u`` when
  the jitter is on (``age = comm_delay`` otherwise); before step 0 the message is the empty
  (zero) map. With ``map_corruption = p > 0`` the message's cells, flat in (layer, row, col)
  order, are corrupted at the positions a geometric process gives: from ``pos = 0``, one
  ``map_corruption`` draw ``u``, ``q = pos + int(math.log(1.0 - u) / math.log1p(-p))``
  (``q = pos`` when ``p = 1``); stop if ``q`` is past the last cell, else one more draw ``v``
  sets cell ``q`` to ``v * top[layer]`` (``top``: the layer's maximum in the sent map,
  before any cell is corrupted) and ``pos = q + 1``. So each cell is corrupted
  independently with probability ``p``, at one or two draws per corrupted cell.
* False alarms: for each working drone in order, its window cells row-major, for a free cell
  (not an obstacle or a hazard) without a victim, one ``false_alarms`` draw; an alarm iff
  ``u < false_alarm_rate``: the drone deposits ``deposit_victim`` on that cell (with its
  victim deposits) and the run's ``false_alarms`` count grows; no reward.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from stigmarl.errors import NoLiveEpisode
from stigmarl.sim.comm import Comm
from stigmarl.sim.maps import FREE, HAZARD, OBSTACLE, World
from stigmarl.sim.metrics import draws_faults, metric_names
from stigmarl.sim.params import check_comm_keys

if TYPE_CHECKING:
    from stigmarl.config import EnvConfig

__all__ = ["FEATURE_COLUMNS", "FEATURE_SETS", "ReferenceEngine"]

# Layer indices (SPEC §4).
COVERAGE, VICTIM, RISK, COMM = 0, 1, 2, 3

# Actions (SPEC §2) and their (d_row, d_col); index 4 is HOVER.
N_ACTIONS = 5
HOVER = 4
MOVES: tuple[tuple[int, int], ...] = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))

# Observation columns of each feature set, as indices into the 18-feature hybrid vector (§5).
FEATURE_COLUMNS: dict[str, tuple[int, ...]] = {
    "hybrid": tuple(range(18)),
    "rl_only": (0, 1, 2, 3, 4, 14, 15, 16, 17),
    "no_gradient": (0, 1, 2, 3, 4, 13, 14, 15, 16, 17),
    "no_density": tuple(i for i in range(18) if i != 13),
    "patch": (4, 13),  # after the window (_patch): b_norm, rho_neigh
}

# Table-3 factors of each feature set, in the table's order (first is most significant).
_FACTORS_ALL = (
    "tau_c",
    "tau_v",
    "risk",
    "battery",
    "obstacles",
    "victim_dir",
    "coverage_dir",
    "density",
)
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "hybrid": _FACTORS_ALL,
    "rl_only": ("tau_c", "tau_v", "risk", "battery", "obstacles"),
    "no_gradient": ("tau_c", "tau_v", "risk", "battery", "obstacles", "density"),
    "no_density": _FACTORS_ALL[:-1],
    "patch": (),  # no Table 3 state: index 0
}

COMM_MODES = ("global", "local")


def _clip(value: float, tau_max: float) -> float:
    """``value`` clipped to ``[0, tau_max]``."""
    return min(max(value, 0.0), tau_max)


def _count_edges_le(edges: Sequence[float], value: float) -> int:
    """Number of bin edges ``<= value`` (a value equal to an edge goes into the higher bin)."""
    n = 0
    for e in edges:
        if e <= value:
            n += 1
    return n


def field_update(tau: np.ndarray, delta: np.ndarray, rho: float, diff: float) -> np.ndarray:
    """One Eq. (1) update of a single ``(H, W)`` layer; returns a new array.

    ``lap`` starts at zero and gets the in-grid neighbour differences ``tau[n] - tau[cell]``
    added in the order north, south, west, east (closed edge: an off-grid neighbour adds
    nothing). Then ``new = (1 - rho) * tau + diff * lap + delta``, left to right, with the old
    ``tau`` throughout. Elementwise float64 numpy arithmetic rounds exactly like the per-cell
    scalar expression.
    """
    lap = np.zeros_like(tau)
    lap[1:, :] += tau[:-1, :] - tau[1:, :]  # north neighbour (row - 1)
    lap[:-1, :] += tau[1:, :] - tau[:-1, :]  # south neighbour (row + 1)
    lap[:, 1:] += tau[:, :-1] - tau[:, 1:]  # west neighbour (col - 1)
    lap[:, :-1] += tau[:, 1:] - tau[:, :-1]  # east neighbour (col + 1)
    keep = 1.0 - rho  # a Python float, computed first
    return keep * tau + diff * lap + delta


def _exp(x: float) -> float:
    """``math.exp`` that overflows to ``inf`` as the compiled engine's does (a steep
    distance link then has probability 0) instead of raising ``OverflowError``."""
    try:
        return math.exp(x)
    except OverflowError:
        return math.inf


class ReferenceEngine:
    """Reference simulator of one episode (SPEC §1–§7, step order §11).

    Args:
        config: the world / field / observation / reward parameters.
        features: feature set, one of ``hybrid``, ``rl_only``, ``no_gradient``, ``no_density``.
        comm: ``global`` (one shared map) or ``local`` (one map per drone, merged over links).
        dropout: probability that a link within ``r_c`` is down (local mode), in ``[0, 1]``.

    After :meth:`reset` and after each :meth:`step` these attributes hold fresh numpy arrays:
    ``t``, ``battery``, ``pos``, ``covered``, ``detected``, ``fields`` ``(M, 4, H, W)``,
    ``features`` ``(N, 18) float64``, ``obs`` ``(N, F) float32``, ``state_index``,
    ``rewards``, ``reward_terms`` ``(N, 6)``, ``collided``, ``entered_hazard``, ``new_cells``,
    ``new_victims``, ``links`` ``(N, N) bool``.
    """

    def __init__(
        self,
        config: EnvConfig,
        features: str = "hybrid",
        comm: str = "global",
        dropout: float = 0.0,
    ) -> None:
        if features not in FEATURE_COLUMNS:
            raise ValueError(
                f"features: unknown feature set {features!r} "
                f"(choose from {', '.join(FEATURE_COLUMNS)})"
            )
        if comm not in COMM_MODES:
            raise ValueError(f"comm: unknown mode {comm!r} (choose from {', '.join(COMM_MODES)})")
        try:
            dropout = float(dropout)
        except (TypeError, ValueError):
            raise ValueError(f"dropout: expected a number in [0, 1], got {dropout!r}") from None
        if not 0.0 <= dropout <= 1.0:
            raise ValueError(f"dropout: must satisfy 0 <= dropout <= 1, got {dropout!r}")

        check_comm_keys(config, Comm(comm, dropout))
        self.config = config
        self.features = features
        self.comm = comm
        self.dropout = dropout
        self.columns = list(FEATURE_COLUMNS[features])

        # Table-3 radices of every factor, then the ones this feature set uses.
        radix = {
            "tau_c": len(config.coverage_bin_edges) + 1,
            "tau_v": len(config.victim_bin_edges) + 1,
            "risk": 2,
            "battery": config.battery_bins,
            "obstacles": 16,
            "victim_dir": 5,
            "coverage_dir": 4,
            "density": len(config.density_bin_edges) + 1,
        }
        self.factors = FEATURE_SETS[features]
        self.radices = [radix[f] for f in self.factors]
        self.n_states = math.prod(self.radices)

        self._ready = False
        self.world: World | None = None

    # ------------------------------------------------------------------ small helpers
    @property
    def n_drones(self) -> int:
        """Number of drones ``N``."""
        return self.config.n_drones

    def _in_grid(self, r: int, c: int) -> bool:
        return 0 <= r < self.height and 0 <= c < self.width

    def _window(self, r: int, c: int) -> list[tuple[int, int]]:
        """In-grid cells with Chebyshev distance ``<= r_s`` from ``(r, c)``, row-major."""
        rs = self.config.sensing_radius
        cells = []
        for rr in range(r - rs, r + rs + 1):
            for cc in range(c - rs, c + rs + 1):
                if self._in_grid(rr, cc):
                    cells.append((rr, cc))
        return cells

    def _within_rc(self, a: tuple[int, int], b: tuple[int, int]) -> bool:
        dr = a[0] - b[0]
        dc = a[1] - b[1]
        return math.sqrt(dr * dr + dc * dc) <= self.config.comm_radius

    def _map_of(self, i: int) -> int:
        """Index of the map drone ``i`` reads and writes (0 in global mode, ``i`` in local)."""
        return 0 if self.comm == "global" else i

    # ------------------------------------------------------------------ public interface
    def reset(
        self,
        world: World,
        comm_rng: np.random.Generator,
        fault_rngs: Sequence[np.random.Generator] | None = None,
    ) -> None:
        """Start an episode on ``world`` (SPEC §3 reset): run the post-move part of a step.

        Positions are the world's starts, ``t = 0``, nothing covered or detected, zero fields;
        then sensing and credit, marking, link draws, deposits, field update, comm merge and
        observations. No reward is given and the battery is full. ``fault_rngs``: the
        streams of the fault models (:data:`~stigmarl.seeding.FAULT_STREAMS` order), needed
        when one that draws is on.
        """
        cfg = self.config
        if fault_rngs is None and draws_faults(cfg):
            raise ValueError("fault_rngs: the config's fault models need their streams")
        (self._detect_rng, self._alarm_rng, self._fail_rng, self._jitter_rng, self._corrupt_rng) = (
            fault_rngs or (None,) * 5
        )
        kinds = np.asarray(world.kinds)
        if kinds.shape != (cfg.height, cfg.width):
            raise ValueError(
                f"world: kinds has shape {kinds.shape}, config expects ({cfg.height}, {cfg.width})"
            )
        starts = np.asarray(world.starts, dtype=np.int64).reshape(-1, 2)
        if starts.shape[0] != cfg.n_drones:
            raise ValueError(
                f"world: {starts.shape[0]} drone starts, config expects {cfg.n_drones} drones"
            )
        self.world = world
        self.comm_rng = comm_rng
        self.height, self.width = int(kinds.shape[0]), int(kinds.shape[1])
        # Plain Python copies of the static layout.
        self.kind = [[int(kinds[r, c]) for c in range(self.width)] for r in range(self.height)]
        for r, c in starts.tolist():
            if not self._in_grid(r, c) or self.kind[r][c] == OBSTACLE:
                raise ValueError(f"world: drone start {(r, c)} is off the grid or an obstacle")
        self.victim_cells = [
            (int(r), int(c)) for r, c in np.asarray(world.victims).reshape(-1, 2).tolist()
        ]
        self.n_free = sum(
            1 for r in range(self.height) for c in range(self.width) if self.kind[r][c] != OBSTACLE
        )
        n = cfg.n_drones
        m = 1 if self.comm == "global" else n

        self._pos = [(int(r), int(c)) for r, c in starts.tolist()]
        self.t = 0
        self._covered = [[False] * self.width for _ in range(self.height)]
        self._detected = [False] * len(self.victim_cells)
        self._fields = np.zeros((m, 4, self.height, self.width), dtype=np.float64)

        # Episode counters for metrics().
        self._collisions = 0
        self._hazard_entries = 0
        self._team_return = 0.0
        self._coverage_curve: list[float] = []
        self._first_victim_step: int | None = None
        self._steps_to_90: int | None = None
        self._working = [True] * n
        self._false_alarms = 0
        self._first_failure_coverage: float | None = None
        self._schedule = {(int(t), int(i)) for t, i in cfg.failure_schedule}
        self.alarms: list[tuple[int, int]] = []
        self._bad: dict[tuple[int, int], bool] = {}  # Gilbert-Elliott chains, per pair
        self._sent: dict[int, np.ndarray] = {}  # step -> the maps sent then (delay, corruption)
        self.ages = np.full((n, n), -1, dtype=np.int64)
        self._ready = True

        collided = [False] * n
        entered = [False] * n
        energy = [0.0] * n  # unused at reset: no reward
        self._post_move(collided, entered, energy, give_reward=False)

    def step(self, actions: Any) -> None:
        """Advance one step with one action per drone (SPEC §11 order)."""
        if not self._ready:
            raise NoLiveEpisode("step() called before reset()")
        cfg = self.config
        if self.t >= cfg.max_steps:
            raise NoLiveEpisode(
                f"episode is over: {self.t} steps done, max_steps = {cfg.max_steps}"
            )
        acts = self._check_actions(actions)
        n = cfg.n_drones

        # 1. Moves (simultaneous); failed moves stay. Battery drops with t. A drone that has
        # failed (before this step) stays and takes no part.
        working = list(self._working)
        failed = [False] * n
        moved = [False] * n
        new_pos = []
        for i in range(n):
            r, c = self._pos[i]
            dr, dc = MOVES[acts[i]]
            if acts[i] == HOVER or not working[i]:
                new_pos.append((r, c))
                continue
            rr, cc = r + dr, c + dc
            if self._in_grid(rr, cc) and self.kind[rr][cc] != OBSTACLE:
                new_pos.append((rr, cc))
                moved[i] = True
            else:
                new_pos.append((r, c))
                failed[i] = True
        self._pos = new_pos
        self.t += 1

        # 2. Collisions: failed move, or sharing the cell with any other drone after the move.
        collided = [False] * n
        for i in range(n):
            shared = any(j != i and working[j] and self._pos[j] == self._pos[i] for j in range(n))
            collided[i] = working[i] and (failed[i] or shared)
        entered = [
            moved[i] and self.kind[self._pos[i][0]][self._pos[i][1]] == HAZARD for i in range(n)
        ]
        energy = [cfg.energy_hover if acts[i] == HOVER else cfg.energy_move for i in range(n)]

        # 1b. Failures of the drones working at the start of the step.
        for i in range(n):
            if not working[i]:
                continue
            fails = False
            if cfg.failure_rate > 0 and self._fail_rng.random() < cfg.failure_rate:
                fails = True
            if (
                entered[i]
                and cfg.hazard_failure_prob > 0
                and self._fail_rng.random() < cfg.hazard_failure_prob
            ):
                fails = True
            if (self.t, i) in self._schedule:
                fails = True
            if fails:
                self._working[i] = False

        self._post_move(collided, entered, energy, give_reward=True)
        if self._first_failure_coverage is None and not all(self._working):
            self._first_failure_coverage = self._coverage_pct()

        # Episode bookkeeping.
        self._collisions += sum(1 for x in collided if x)
        self._hazard_entries += sum(1 for x in entered if x)
        step_total = 0.0
        for i in range(n):
            step_total += float(self.rewards[i])
        self._team_return += step_total
        cov = self._coverage_pct()
        self._coverage_curve.append(cov)

    def metrics(self) -> dict:
        """Per-run metrics so far (SPEC §10)."""
        if not self._ready:
            raise NoLiveEpisode("metrics() called before reset()")
        ms = self.config.max_steps
        n_v = len(self.victim_cells)
        n_det = sum(1 for d in self._detected if d)
        out = {
            "coverage_pct": self._coverage_pct(),
            "victims_pct": (n_det / n_v * 100) if n_v > 0 else 0.0,
            "first_victim_step": (
                ms if self._first_victim_step is None else self._first_victim_step
            ),
            "first_victim_found": self._first_victim_step is not None,
            "steps_to_90_coverage": ms if self._steps_to_90 is None else self._steps_to_90,
            "collisions": int(self._collisions),
            "hazard_entries": int(self._hazard_entries),
            "team_return": float(self._team_return),
            "false_alarms": int(self._false_alarms),
            "drones_lost": sum(1 for w in self._working if not w),
            "coverage_at_first_failure": self._first_failure_coverage,
        }
        record = {k: out[k] for k in metric_names(self.config)}
        record["coverage_curve"] = np.array(self._coverage_curve, dtype=np.float64)
        return record

    # ------------------------------------------------------------------ internals
    def _check_actions(self, actions: Any) -> list[int]:
        n = self.config.n_drones
        try:
            seq = list(actions)
        except TypeError:
            raise ValueError(f"actions: expected a sequence of {n} ints, got {actions!r}") from None
        if len(seq) != n:
            raise ValueError(f"actions: expected {n} actions (one per drone), got {len(seq)}")
        out = []
        for i, a in enumerate(seq):
            try:
                v = operator.index(a)
            except TypeError:
                raise ValueError(f"actions[{i}]: expected an int in 0..4, got {a!r}") from None
            if not 0 <= v < N_ACTIONS:
                raise ValueError(f"actions[{i}]: must be in 0..4, got {v}")
            out.append(int(v))
        return out

    def _coverage_pct(self) -> float:
        n_cov = sum(1 for r in range(self.height) for c in range(self.width) if self._covered[r][c])
        return n_cov / self.n_free * 100

    def _post_move(
        self,
        collided: list[bool],
        entered: list[bool],
        energy: list[float],
        give_reward: bool,
    ) -> None:
        """§11 steps 3–9 at the current positions (shared by reset and step)."""
        cfg = self.config
        n = cfg.n_drones
        pos = self._pos

        # 3. Sensing and credit against the state at the start of the step, then marking; a
        # failed drone senses nothing. Detection draws and false alarms (module docstring).
        working = self._working
        windows = [self._window(r, c) if working[i] else [] for i, (r, c) in enumerate(pos)]
        victim_of = {cell: v for v, cell in enumerate(self.victim_cells)}
        new_cells = [0] * n
        new_victims: list[list[int]] = [[] for _ in range(n)]
        alarms: list[list[tuple[int, int]]] = [[] for _ in range(n)]
        for i in range(n):
            for rr, cc in windows[i]:
                if self.kind[rr][cc] != OBSTACLE and not self._covered[rr][cc]:
                    new_cells[i] += 1
            for rr, cc in windows[i]:
                v = victim_of.get((rr, cc))
                if v is not None and not self._detected[v]:
                    if cfg.detection_model == "exponential":
                        d = max(abs(rr - pos[i][0]), abs(cc - pos[i][1]))
                        pod = cfg.pod_at_zero * math.exp(-d / cfg.pod_range)
                        if not self._detect_rng.random() < pod:
                            continue
                    new_victims[i].append(v)
                elif v is None and cfg.false_alarm_rate > 0 and self.kind[rr][cc] == FREE:
                    if self._alarm_rng.random() < cfg.false_alarm_rate:
                        alarms[i].append((rr, cc))
        self._false_alarms += sum(len(a) for a in alarms)
        self.alarms = [cell for a in alarms for cell in a]
        for i in range(n):
            for rr, cc in windows[i]:
                if self.kind[rr][cc] != OBSTACLE:
                    self._covered[rr][cc] = True
            for v in new_victims[i]:
                self._detected[v] = True

        # 4. Links: neighbours by physical position; in local mode one draw per pair.
        within = [[False] * n for _ in range(n)]
        for i in range(n):
            for j in range(n):
                if i != j and working[i] and working[j]:
                    within[i][j] = self._within_rc(pos[i], pos[j])
        links = [[False] * n for _ in range(n)]
        if self.comm == "global":
            for i in range(n):
                for j in range(n):
                    links[i][j] = within[i][j]
        else:
            for i in range(n):
                for j in range(i + 1, n):
                    up = self._link_up(i, j, within[i][j])
                    links[i][j] = up
                    links[j][i] = up
        n_neigh = [sum(1 for j in range(n) if within[i][j]) for i in range(n)]
        n_links = [sum(1 for j in range(n) if links[i][j]) for i in range(n)]

        # 5. Deposits into the delta of the map each drone writes to.
        m = self._fields.shape[0]
        delta = np.zeros((m, 4, self.height, self.width), dtype=np.float64)
        for i in range(n):
            k = self._map_of(i)
            for rr, cc in windows[i]:
                delta[k, COVERAGE, rr, cc] += cfg.deposit_coverage
            for v in new_victims[i]:
                vr, vc = self.victim_cells[v]
                delta[k, VICTIM, vr, vc] += cfg.deposit_victim
            for rr, cc in alarms[i]:
                delta[k, VICTIM, rr, cc] += cfg.deposit_victim
            for rr, cc in windows[i]:
                if self.kind[rr][cc] == HAZARD:
                    delta[k, RISK, rr, cc] += cfg.deposit_risk
        for i in range(n):
            if not working[i]:
                continue
            k = self._map_of(i)
            share = n_links[i] / (n - 1) if n > 1 else 0.0
            delta[k, COMM, pos[i][0], pos[i][1]] += share

        # 6. Rewards (none at reset).
        terms = np.zeros((n, 6), dtype=np.float64)
        rewards = np.zeros(n, dtype=np.float64)
        if give_reward:
            rs = cfg.sensing_radius
            for i in range(n):
                if not working[i]:
                    continue  # a failed drone earns nothing (every term 0)
                t_victim = cfg.reward_victim * len(new_victims[i])
                t_cells = cfg.reward_new_cells * new_cells[i] / (2 * rs + 1)
                t_neigh = cfg.reward_neighbour * (1.0 if n_neigh[i] > 0 else 0.0)
                t_energy = -cfg.reward_energy * energy[i]
                t_coll = -cfg.reward_collision * (1.0 if collided[i] else 0.0)
                t_haz = -cfg.reward_hazard * (1.0 if entered[i] else 0.0)
                row = (t_victim, t_cells, t_neigh, t_energy, t_coll, t_haz)
                terms[i] = row
                rewards[i] = t_victim + t_cells + t_neigh + t_energy + t_coll + t_haz

        # 7. Field update, Eq. (1), every map and layer.
        new_fields = np.empty_like(self._fields)
        for k in range(m):
            for layer in range(4):
                new_fields[k, layer] = field_update(
                    self._fields[k, layer],
                    delta[k, layer],
                    cfg.evaporation[layer],
                    cfg.diffusion[layer],
                )

        # 8. Local mode: synchronous max-merge over the links that are up (one hop), of the
        # messages: the maps sent now, or comm_delay (+ jitter) steps ago, maybe corrupted.
        if self.comm == "local":
            before = new_fields
            self._sent[self.t] = before.copy()
            self._sent.pop(self.t - cfg.comm_delay - cfg.comm_delay_jitter - 1, None)
            merged = before.copy()
            for i in range(n):
                for j in range(n):
                    self.ages[i, j] = -1
                    if links[i][j]:
                        merged[i] = np.maximum(merged[i], self._message(i, j))
            new_fields = merged
        self._fields = new_fields

        # 9. Observations from the updated map(s), new positions and battery.
        feats = np.zeros((n, 18), dtype=np.float64)
        states = np.zeros(n, dtype=np.int64)
        for i in range(n):
            row = self._feature_vector(i, n_neigh[i])
            feats[i] = row
            states[i] = self._state_index(row, n_neigh[i])

        # Publish fresh arrays.
        self.battery = cfg.max_steps - self.t
        self.pos = np.array(pos, dtype=np.int64).reshape(n, 2)
        self.covered = np.array(self._covered, dtype=bool).reshape(self.height, self.width)
        self.detected = np.array(self._detected, dtype=bool).reshape(len(self.victim_cells))
        self.fields = self._fields.copy()
        self.feature_values = feats
        self.obs = feats[:, self.columns].astype(np.float32)
        if self.features == "patch":
            windows = [self._patch(i).reshape(-1) for i in range(n)]
            self.obs = np.concatenate([np.array(windows, dtype=np.float32), self.obs], axis=1)
        self.state_index = states
        self.rewards = rewards
        self.reward_terms = terms
        self.collided = np.array(collided, dtype=bool)
        self.entered_hazard = np.array(entered, dtype=bool)
        self.new_cells = np.array(new_cells, dtype=np.int64)
        self.new_victims = np.array([len(v) for v in new_victims], dtype=np.int64)
        self.links = np.array(links, dtype=bool).reshape(n, n)
        self.working = np.array(working, dtype=bool)

        # Milestones (t = 0 at reset).
        if self._first_victim_step is None and any(self._detected):
            self._first_victim_step = self.t
        if self._steps_to_90 is None and self._coverage_pct() >= 90:
            self._steps_to_90 = self.t

    def _message(self, i: int, j: int) -> np.ndarray:
        """The map drone ``i`` receives from drone ``j`` over their link this step: the map
        ``j`` sent ``age`` steps ago (the empty map before the start), each cell corrupted
        with probability ``map_corruption`` (module docstring)."""
        cfg = self.config
        age = cfg.comm_delay
        if cfg.comm_delay_jitter > 0:
            age += int(self._jitter_rng.random() * (cfg.comm_delay_jitter + 1))
        self.ages[i, j] = age
        sent = self._sent.get(self.t - age)
        msg = np.zeros((4, self.height, self.width)) if sent is None else sent[j].copy()
        p = cfg.map_corruption
        if p > 0:
            top = [float(msg[k].max()) for k in range(4)]
            cells = msg.reshape(-1)
            pos = 0
            while True:  # geometric gaps between the corrupted cells
                u = self._corrupt_rng.random()
                q = pos + (int(math.log(1.0 - u) / math.log1p(-p)) if p < 1 else 0)
                if q >= cells.size:
                    break
                cells[q] = self._corrupt_rng.random() * top[q // (self.height * self.width)]
                pos = q + 1
        return msg

    def _patch(self, i: int) -> np.ndarray:
        """Drone ``i``'s ``(6, 2r + 1, 2r + 1)`` window of the map it reads: the four layers
        clipped to ``[0, tau_max]``, the obstacle and hazard masks; a cell off the grid is an
        obstacle with no pheromone (``patch_radius`` r)."""
        cfg = self.config
        rad = cfg.patch_radius
        side = 2 * rad + 1
        out = np.zeros((6, side, side), dtype=np.float64)
        fields = self._fields[self._map_of(i)]
        r0, c0 = self._pos[i][0] - rad, self._pos[i][1] - rad
        for dr in range(side):
            for dc in range(side):
                r, c = r0 + dr, c0 + dc
                if not self._in_grid(r, c):
                    out[4, dr, dc] = 1.0
                    continue
                for k in range(4):
                    out[k, dr, dc] = _clip(float(fields[k, r, c]), cfg.tau_max)
                out[4, dr, dc] = 1.0 if self.kind[r][c] == OBSTACLE else 0.0
                out[5, dr, dc] = 1.0 if self.kind[r][c] == HAZARD else 0.0
        return out

    def _link_up(self, i: int, j: int, within: bool) -> bool:
        """Local comm: the draws of pair ``(i, j)`` this step (whether or not it is in range)
        and whether its link is up, by the link model (module docstring)."""
        cfg = self.config
        u = self.comm_rng.random()
        if cfg.link_model == "iid":
            return within and u < 1.0 - self.dropout
        if cfg.link_model == "distance":
            if not within:
                return False
            dr = self._pos[i][0] - self._pos[j][0]
            dc = self._pos[i][1] - self._pos[j][1]
            d = math.sqrt(dr * dr + dc * dc)
            ratio = d / cfg.comm_radius if cfg.comm_radius > 0.0 else 0.0
            return u < 1.0 / (1.0 + _exp(cfg.link_steepness * (ratio - cfg.link_midpoint)))
        v = self.comm_rng.random()  # Gilbert-Elliott: the chain's draw u, the loss draw v
        bad = self._bad.get((i, j), False)
        if self.t == 0:  # the reset: the stationary start
            bad = u < cfg.ge_p_bad / (cfg.ge_p_bad + cfg.ge_p_good)
        elif bad:
            bad = not u < cfg.ge_p_good
        else:
            bad = u < cfg.ge_p_bad
        self._bad[(i, j)] = bad
        loss = cfg.ge_loss_bad if bad else cfg.ge_loss_good
        return within and v < 1.0 - loss

    def _cone_mean(self, tau: np.ndarray, r: int, c: int, d: int, empty: float) -> float:
        """Mean of layer ``tau`` over the in-grid cells of the depth-``cone_depth`` cone in
        direction ``d`` (0 N, 1 S, 2 W, 3 E) from ``(r, c)``; ``empty`` if it has none.
        Clipped to ``[0, tau_max]``."""
        total = 0.0
        count = 0
        dr, dc = MOVES[d]
        for k in range(1, self.config.cone_depth + 1):
            for off in range(-(k - 1), k):
                if d in (0, 1):  # N / S: ring at row r + k*dr, column offset varies
                    rr, cc = r + k * dr, c + off
                else:  # W / E: ring at column c + k*dc, row offset varies
                    rr, cc = r + off, c + k * dc
                if self._in_grid(rr, cc):
                    total += float(tau[rr, cc])
                    count += 1
        mean = total / count if count > 0 else empty
        return _clip(mean, self.config.tau_max)

    def _feature_vector(self, i: int, n_neigh: int) -> list[float]:
        """The 18 hybrid features of drone ``i`` (§5), as Python floats, clipped."""
        cfg = self.config
        n = cfg.n_drones
        r, c = self._pos[i]
        fmap = self._fields[self._map_of(i)]
        tau_max = cfg.tau_max
        out = [_clip(float(fmap[layer, r, c]), tau_max) for layer in range(4)]
        out.append((cfg.max_steps - self.t) / cfg.max_steps)
        out.extend(self._cone_mean(fmap[VICTIM], r, c, d, 0.0) for d in range(4))
        out.extend(self._cone_mean(fmap[COVERAGE], r, c, d, tau_max) for d in range(4))
        out.append(n_neigh / (n - 1) if n > 1 else 0.0)
        for d in range(4):
            dr, dc = MOVES[d]
            rr, cc = r + dr, c + dc
            blocked = not self._in_grid(rr, cc) or self.kind[rr][cc] == OBSTACLE
            out.append(1.0 if blocked else 0.0)
        return out

    def _state_index(self, f: Sequence[float], n_neigh: int) -> int:
        """Table-3 mixed-radix state index of one feature vector ``f`` (18 hybrid features)."""
        cfg = self.config
        tau_c, tau_v, tau_r, b_norm = f[0], f[1], f[2], f[4]
        v = list(f[5:9])
        cdir = list(f[9:13])
        w = [int(x) for x in f[14:18]]

        v_best = 0
        for d in range(1, 4):
            if v[d] > v[v_best]:
                v_best = d
        c_best = 0
        for d in range(1, 4):
            if cdir[d] < cdir[c_best]:
                c_best = d
        value = {
            "tau_c": _count_edges_le(cfg.coverage_bin_edges, tau_c),
            "tau_v": _count_edges_le(cfg.victim_bin_edges, tau_v),
            "risk": 1 if tau_r > cfg.risk_threshold else 0,
            "battery": min(cfg.battery_bins - 1, math.floor(cfg.battery_bins * b_norm)),
            "obstacles": w[0] + 2 * w[1] + 4 * w[2] + 8 * w[3],
            "victim_dir": v_best if v[v_best] > cfg.victim_dir_threshold else 4,
            "coverage_dir": c_best,
            "density": _count_edges_le(cfg.density_bin_edges, n_neigh),
        }
        index = 0
        for name, radix in zip(self.factors, self.radices, strict=True):
            index = index * radix + value[name]
        return index
