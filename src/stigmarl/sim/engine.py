"""Step-at-a-time driver of the compiled transition, for the PettingZoo env and for tests.

:class:`Engine` owns the episode state arrays and calls the same compiled
:func:`~stigmarl.sim.step.transition` that the whole-episode path uses, so the same world, seeds
and actions give the same trajectory through either. Its attributes follow the interface of
:class:`~stigmarl.sim.reference.ReferenceEngine`, which tests compare it against.
"""

from __future__ import annotations

import numpy as np

from stigmarl.config import EnvConfig
from stigmarl.sim.episode import (
    N_STATS,
    check_world,
    metrics_from_stats,
    track_reset,
    tracked_step,
)
from stigmarl.sim.maps import OBSTACLE, World
from stigmarl.sim.params import pack
from stigmarl.sim.step import (
    C_COVERED,
    C_DETECTED,
    I_COLLIDED,
    I_ENTERED,
    I_NEW_CELLS,
    I_NEW_VICTIMS,
    N_INTS,
    post_move,
)

__all__ = ["Engine"]


class Engine:
    """Episode state and the compiled step (SPEC §2–§7, §11).

    Attributes after :meth:`reset` and each :meth:`step` (views; copy to keep):
        t: steps done; ``pos (N, 2)``; ``covered (H, W) bool``; ``detected (V,) bool``;
        ``fields (M, 4, H, W)``; ``features (N, 18) float64``; ``obs (N, F) float32``;
        ``state_index (N,)``; ``rewards (N,)``; ``reward_terms (N, 6)``; ``links (N, N)``.
    """

    def __init__(self, config: EnvConfig, features: str = "hybrid", comm: str = "global",
                 dropout: float = 0.0) -> None:  # fmt: skip
        self.config = config
        self.feature_set = features
        self.comm = comm
        self.dropout = float(dropout)
        self.params = pack(config, features, comm, self.dropout)
        self._args = self.params.kernel_args()
        n, h, w = config.n_drones, config.height, config.width
        n_maps = n if comm == "local" else 1
        self._bufs = [np.zeros((n_maps, 4, h, w)), np.zeros((n_maps, 4, h, w))]
        self._cur = 0
        self._delta = np.zeros((n_maps, 4, h, w))
        self.links = np.zeros((n, n), dtype=np.bool_)
        self._ints = np.zeros((n, N_INTS), dtype=np.int64)
        self.reward_terms = np.zeros((n, 6))
        self.rewards = np.zeros(n)
        self.features = np.zeros((n, 18))
        self.state_index = np.zeros(n, dtype=np.int64)
        self._link_u = np.zeros(n * (n - 1) // 2)
        self._counters = np.zeros(2, dtype=np.int64)
        self._stats = np.zeros(N_STATS)
        self._curve = np.zeros(config.max_steps)
        self._actions = np.zeros(n, dtype=np.int64)
        self._cols = self.params.cols
        self._all_cols = len(self._cols) == 18
        self.t = 0
        self.world: World | None = None

    # ------------------------------------------------------------------ episode
    def reset(self, world: World, comm_rng: np.random.Generator) -> None:
        """Place the drones on ``world.starts`` and run the post-move part of a step (§3)."""
        check_world(self.config, world)
        self.world = world
        self._comm_rng = comm_rng
        self._kinds = np.ascontiguousarray(world.kinds)
        self._victim_at = world.victim_index()
        self._n_free = int((world.kinds != OBSTACLE).sum())
        self.pos = np.array(world.starts, dtype=np.int64)
        self._cover_step = np.full(world.shape, -1, dtype=np.int64)
        self._detect_step = np.full(len(world.victims), -1, dtype=np.int64)
        self.t = 0
        for buf in (*self._bufs, self._delta):
            buf.fill(0.0)
        self._cur = 0
        self._ints.fill(0)
        self.reward_terms.fill(0.0)
        self.rewards.fill(0.0)
        self._counters.fill(0)
        self._curve.fill(0.0)
        self._draw_links()
        fields, scratch = self._bufs[self._cur], self._bufs[1 - self._cur]
        if post_move(self._kinds, self._victim_at, self.pos, 0, self._cover_step,
                     self._detect_step, self._counters, fields, scratch, self._delta,
                     self._link_u, self.links, self._ints, self.features, self.state_index,
                     *self._args):  # fmt: skip
            self._cur = 1 - self._cur
        track_reset(self._counters, self._n_free, self._stats)

    def step(self, actions: np.ndarray) -> None:
        """Advance one step with ``actions`` ``(N,)`` in ``0..4`` (N, S, W, E, HOVER)."""
        if self.world is None:
            raise RuntimeError("step() before reset()")
        if self.t >= self.config.max_steps:
            raise RuntimeError(f"episode is over: all {self.config.max_steps} steps are done")
        acts = np.asarray(actions)
        if acts.shape != self._actions.shape or acts.dtype.kind not in "iub":
            raise ValueError(f"actions: expected {self.config.n_drones} integers in 0..4, "
                             f"got {actions!r}")  # fmt: skip
        acts = np.ascontiguousarray(acts, dtype=np.int64)  # no copy for a list of ints
        if self.comm == "local" and (acts.min() < 0 or acts.max() > 4):
            # checked before the link draws so a refused step leaves the comm stream alone
            raise ValueError("actions: every action must be in 0..4 (N, S, W, E, HOVER)")
        self._draw_links()
        fields, scratch = self._bufs[self._cur], self._bufs[1 - self._cur]
        # the kernel checks the action range before it changes anything
        if tracked_step(self._kinds, self._victim_at, self.pos, acts, self.t + 1,
                        self._cover_step, self._detect_step, self._counters, fields, scratch,
                        self._delta, self._link_u, self.links, self._ints, self.reward_terms,
                        self.rewards, self.features, self.state_index, *self._args, self._n_free,
                        self._stats, self._curve):  # fmt: skip
            self._cur = 1 - self._cur
        self.t += 1

    def _draw_links(self) -> None:
        # local comm: one U[0, 1) draw per drone pair (i < j) per step, in pair order (§6, §11)
        if self.comm == "local" and self._link_u.size:
            self._link_u[:] = self._comm_rng.random(self._link_u.size)

    # ------------------------------------------------------------------ views
    @property
    def fields(self) -> np.ndarray:
        """``(M, 4, H, W)`` current pheromone map(s)."""
        return self._bufs[self._cur]

    @property
    def obs(self) -> np.ndarray:
        """``(N, F) float32`` observations of the feature set (a new array)."""
        if self._all_cols:
            return self.features.astype(np.float32)
        return self.features.take(self._cols, axis=1).astype(np.float32)

    @property
    def covered(self) -> np.ndarray:
        """``(H, W) bool`` cells covered so far (a new array)."""
        return self._cover_step >= 0

    @property
    def detected(self) -> np.ndarray:
        """``(V,) bool`` victims detected so far (a new array)."""
        return self._detect_step >= 0

    @property
    def step_flags(self) -> np.ndarray:
        """``(N, 2) bool`` (collided, entered_hazard) of the last step."""
        return self._ints[:, :2].astype(bool)

    @property
    def step_flag_ints(self) -> np.ndarray:
        """``(N, 2) int64`` the same flags as 0/1 (a view: read it before the next step)."""
        return self._ints[:, :2]

    @property
    def collided(self) -> np.ndarray:
        """``(N,) bool`` collisions of the last step."""
        return self._ints[:, I_COLLIDED].astype(bool)

    @property
    def entered_hazard(self) -> np.ndarray:
        """``(N,) bool`` hazard entries of the last step."""
        return self._ints[:, I_ENTERED].astype(bool)

    @property
    def new_cells(self) -> np.ndarray:
        """``(N,)`` cells credited to each drone in the last step (or at reset)."""
        return self._ints[:, I_NEW_CELLS].copy()

    @property
    def new_victims(self) -> np.ndarray:
        """``(N,)`` victims credited to each drone in the last step (or at reset)."""
        return self._ints[:, I_NEW_VICTIMS].copy()

    @property
    def n_covered(self) -> int:
        """Covered non-obstacle cells."""
        return int(self._counters[C_COVERED])

    @property
    def n_detected(self) -> int:
        """Detected victims."""
        return int(self._counters[C_DETECTED])

    def metrics(self) -> dict:
        """The §10 per-run record so far, with ``coverage_curve`` up to step ``t``."""
        if self.world is None:
            raise RuntimeError("metrics() before reset()")
        out = metrics_from_stats(self._stats, self._counters, self._n_free,
                                 len(self.world.victims), self.config.max_steps)  # fmt: skip
        out["coverage_curve"] = self._curve[: self.t].copy()
        return out

