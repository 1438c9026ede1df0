"""The vocabulary of the simulator (actions, layers, features, Table 3 factors, reward terms),
the feature sets, and the packing of an :class:`~stigmarl.config.EnvConfig` into the named
parameters the compiled kernels read.

Every table a kernel indexes is named here once: a feature's column is its position in
:data:`FEATURE_NAMES`, a reward term's column its position in :data:`REWARD_TERMS`, a factor's
slot its position in :data:`FACTOR_NAMES`. The kernels use the ``F_*``, ``R_*`` and ``K_*``
constants derived below, so adding a name means editing the table and the one kernel line
that computes it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from stigmarl.config import CHOICES, EnvConfig, local_comm_keys_set, sent_maps_kept
from stigmarl.sim.comm import COMM_MODES, Comm
from stigmarl.sim.metrics import failures_on

__all__ = [
    "ACTION_NAMES",
    "COMM_MODES",
    "FACTOR_NAMES",
    "FEATURE_NAMES",
    "FEATURE_SETS",
    "LAYER_NAMES",
    "PATCH_CHANNELS",
    "REWARD_TERMS",
    "FeatureSet",
    "KernelParams",
    "Params",
    "check_features",
    "feature_columns",
    "n_states",
    "pack",
]

ACTION_NAMES = ("N", "S", "W", "E", "HOVER")
LAYER_NAMES = ("coverage", "victim", "risk", "comm")
COVERAGE, VICTIM, RISK, COMM = (LAYER_NAMES.index(n) for n in LAYER_NAMES)
N_LAYERS = len(LAYER_NAMES)

FEATURE_NAMES = (
    ("tau_c", "tau_v", "tau_r", "tau_m", "b_norm")
    + ("v_N", "v_S", "v_W", "v_E")
    + ("c_N", "c_S", "c_W", "c_E")
    + ("rho_neigh",)
    + ("w_N", "w_S", "w_W", "w_E")
)
"""The continuous features of Eq. (2) / SPEC §5, in order (their column in every array)."""
N_FEATURES = len(FEATURE_NAMES)
F_TAU = FEATURE_NAMES.index("tau_c")  # the four layer values at the drone's cell, in layer order
F_BATTERY = FEATURE_NAMES.index("b_norm")
F_VICTIM_DIR = FEATURE_NAMES.index("v_N")  # victim cone means, N S W E
F_COVER_DIR = FEATURE_NAMES.index("c_N")  # coverage cone means, N S W E
F_DENSITY = FEATURE_NAMES.index("rho_neigh")
F_BLOCKED = FEATURE_NAMES.index("w_N")  # blocked flags, N S W E
PHEROMONE_FEATURES = FEATURE_NAMES[F_TAU : F_TAU + 4] + FEATURE_NAMES[F_VICTIM_DIR:F_DENSITY]
"""Features that read pheromone values (in ``[0, tau_max]``); the others are in ``[0, 1]``."""

FACTOR_NAMES = (
    "tau_c",
    "tau_v",
    "risk",
    "battery",
    "obstacles",
    "victim_dir",
    "coverage_dir",
    "density",
)
"""The discrete factors of Table 3, most significant first."""
K_TAU_C, K_TAU_V, K_RISK, K_BATTERY, K_OBSTACLES, K_VICTIM_DIR, K_COVER_DIR, K_DENSITY = (
    FACTOR_NAMES.index(n) for n in FACTOR_NAMES
)
N_FACTORS = len(FACTOR_NAMES)

REWARD_TERMS = ("victim", "new_cells", "neighbour", "energy", "collision", "hazard")
"""The weighted terms of Eq. (3), in the order they are summed (their column in every array)."""
R_VICTIM, R_CELLS, R_NEIGHBOUR, R_ENERGY, R_COLLISION, R_HAZARD = (
    REWARD_TERMS.index(n) for n in REWARD_TERMS
)
N_REWARD_TERMS = len(REWARD_TERMS)


class FeatureSet(NamedTuple):
    """What a learner observes: continuous feature names and Table 3 factor names; with
    ``patch``, first the raw window of :data:`PATCH_CHANNELS` around the drone
    (:mod:`stigmarl.sim.patch`, radius ``patch_radius``), then the columns."""

    columns: tuple[str, ...]
    factors: tuple[str, ...]
    patch: bool = False


_NO_GRADIENT_DROP = ("v_N", "v_S", "v_W", "v_E", "c_N", "c_S", "c_W", "c_E")
FEATURE_SETS: dict[str, FeatureSet] = {
    "hybrid": FeatureSet(FEATURE_NAMES, FACTOR_NAMES),
    "rl_only": FeatureSet(
        tuple(f for f in FEATURE_NAMES if f not in (*_NO_GRADIENT_DROP, "rho_neigh")),
        ("tau_c", "tau_v", "risk", "battery", "obstacles"),
    ),
    "no_gradient": FeatureSet(
        tuple(f for f in FEATURE_NAMES if f not in _NO_GRADIENT_DROP),
        ("tau_c", "tau_v", "risk", "battery", "obstacles", "density"),
    ),
    "no_density": FeatureSet(
        tuple(f for f in FEATURE_NAMES if f != "rho_neigh"),
        tuple(f for f in FACTOR_NAMES if f != "density"),
    ),
    # for learners that learn their own gradients: the raw window, battery and density (no
    # Table 3 state: its state_index is 0)
    "patch": FeatureSet(("b_norm", "rho_neigh"), (), patch=True),
}
"""Feature set name -> :class:`FeatureSet` (names in the order of the full tables)."""

PATCH_CHANNELS = (*LAYER_NAMES, "obstacle", "hazard")
"""Channels of the ``patch`` window, in order: the four layers (clipped to ``tau_max``), then
the obstacle and hazard masks (1 or 0; a cell off the grid is an obstacle with no
pheromone)."""

LINK_MODEL_NAMES = CHOICES["link_model"]
"""``link_model`` values; a value's code in :class:`KernelParams` is its position."""
LINK_IID, LINK_GILBERT_ELLIOTT, LINK_DISTANCE = (
    LINK_MODEL_NAMES.index(n) for n in LINK_MODEL_NAMES
)

DETECTION_NAMES = CHOICES["detection_model"]
"""``detection_model`` values; a value's code in :class:`KernelParams` is its position."""
DETECT_PERFECT, DETECT_EXPONENTIAL = (DETECTION_NAMES.index(n) for n in DETECTION_NAMES)

KNOWLEDGE_NAMES = CHOICES["frontier_knowledge"]
"""``frontier_knowledge`` values; a value's code in :class:`KernelParams` is its position."""
KNOW_SHARED, KNOW_OWN_SENSED, KNOW_OWN_VISITED = (KNOWLEDGE_NAMES.index(n) for n in KNOWLEDGE_NAMES)

# what the post-move part computes of the observations (KernelParams.observe)
OBSERVE_NONE, OBSERVE_NO_CONES, OBSERVE_ALL = 0, 1, 2


def check_features(features: str) -> None:
    """Raise ``ValueError`` for an unknown feature set name."""
    if features not in FEATURE_SETS:
        raise ValueError(
            f"features: unknown feature set {features!r} (choose from {', '.join(FEATURE_SETS)})"
        )


def feature_columns(features: str) -> tuple[int, ...]:
    """Columns (into :data:`FEATURE_NAMES`) that the feature set observes, in order."""
    check_features(features)
    return tuple(FEATURE_NAMES.index(f) for f in FEATURE_SETS[features].columns)


def _factor_slots(features: str) -> tuple[int, ...]:
    return tuple(FACTOR_NAMES.index(f) for f in FEATURE_SETS[features].factors)


def _radix(config: EnvConfig) -> np.ndarray:
    """Number of values of each Table 3 factor, in :data:`FACTOR_NAMES` order."""
    sizes = {
        "tau_c": len(config.coverage_bin_edges) + 1,
        "tau_v": len(config.victim_bin_edges) + 1,
        "risk": 2,
        "battery": config.battery_bins,
        "obstacles": 16,  # four blocked bits
        "victim_dir": 5,  # N, S, W, E, none
        "coverage_dir": 4,
        "density": len(config.density_bin_edges) + 1,
    }
    return np.array([sizes[f] for f in FACTOR_NAMES], dtype=np.int64)


def n_states(config: EnvConfig, features: str) -> int:
    """Number of Table 3 states of a feature set (paper: 276,480 for hybrid)."""
    check_features(features)
    radix = _radix(config)
    return int(np.prod([radix[f] for f in _factor_slots(features)], dtype=np.int64))


class KernelParams(NamedTuple):
    """The parameters every compiled kernel reads, by name (fixed during an episode)."""

    # deposits and Eq. (1), SPEC §4
    deposit_coverage: float
    deposit_victim: float
    deposit_risk: float
    keep: np.ndarray  # (4,) float64: 1 - rho_k per layer
    diffusion: np.ndarray  # (4,) float64: D_k per layer
    # sensing and communication, SPEC §3, §6
    sensing_radius: int
    comm_radius: float
    local: bool  # one map per drone, links drawn each step
    link_up: float  # probability that a link within comm_radius is up (1 - dropout)
    # observation and Table 3, SPEC §5
    tau_max: float
    risk_threshold: float
    victim_dir_threshold: float
    cone_depth: int
    max_steps: int
    battery_bins: int
    cov_edges: np.ndarray  # float64 tau_c bin edges
    vic_edges: np.ndarray  # float64 tau_v bin edges
    dens_edges: np.ndarray  # int64 neighbour-count bin edges
    weights: np.ndarray  # (N_FACTORS,) int64 place value of each factor (0: not in the set)
    # reward, Eq. (3), SPEC §7
    reward_victim: float
    reward_new_cells: float
    reward_neighbour: float
    reward_energy: float
    energy_move: float
    energy_hover: float
    reward_collision: float
    reward_hazard: float
    # method options (config.METHOD_OPTIONS), read by the methods that name them
    eval_epsilon: float  # learned methods: exploration rate in evaluation (0: greedy)
    frontier_knowledge: int  # frontier: KNOW_* code of what it knows as covered
    random_moves: int  # random walk: draws among the first 5 (with HOVER) or 4 actions
    # fault and sensing models (config.FAULT_KEYS)
    link_model: int  # LINK_* code of link_model (local comm)
    ge_p_bad: float
    ge_p_good: float
    ge_loss_good: float
    ge_loss_bad: float
    link_steepness: float
    link_midpoint: float
    comm_delay: int
    delay_jitter: int  # comm_delay_jitter
    map_corruption: float
    sent_kept: int  # sent maps each drone keeps (config.sent_maps_kept; 0: no delay, no
    # corruption, the plain merge)
    detection: int  # DETECT_* code of detection_model
    pod_at_zero: float
    pod_range: float
    false_alarm_rate: float
    failure_rate: float
    hazard_failure_prob: float
    failure_schedule: np.ndarray  # (S, 2) int64 (step, drone), by step then drone
    failures: bool  # drones can fail (a rate, a hazard probability or a schedule)
    # what the post-move part computes: layers 0 .. live_layers - 1, and OBSERVE_* level
    live_layers: int
    observe: int


@dataclass(frozen=True)
class Params:
    """A config packed for one feature set and one :class:`~stigmarl.sim.comm.Comm`.

    Attributes:
        kernel: what the kernels read (everything computed, as the env needs).
        config: the config it was packed from.
        features: the feature set name; ``comm``: the communication value.
        cols: ``int64`` the observed feature columns; ``factors``: ``int64`` factor slots.
        radix: ``(N_FACTORS,) int64`` number of values of each Table 3 factor.
    """

    kernel: KernelParams
    config: EnvConfig
    features: str
    comm: Comm
    cols: np.ndarray
    factors: np.ndarray
    radix: np.ndarray
    patch_radius: int = -1
    """The radius of the observed window (``patch`` feature set), -1 none."""

    @property
    def obs_size(self) -> int:
        """Length of one drone's observation: the window's ``6 (2r + 1)^2`` values (if any),
        then the columns."""
        side = 2 * self.patch_radius + 1
        return (len(PATCH_CHANNELS) * side * side if self.patch_radius >= 0 else 0) + len(self.cols)

    @functools.cached_property
    def n_states(self) -> int:
        """Number of Table 3 states of the feature set."""
        return int(np.prod(self.radix[self.factors], dtype=np.int64))

    def lazy(self, observes: bool) -> KernelParams:
        """The kernel parameters for the whole-episode path, computing only what a method
        reads: no decision and no metric reads the comm layer; a method that reads no
        observation (``observes=False``) gets none; Q states without the victim and
        coverage directions need no cone. The results are identical."""
        return self._lazy_observing if observes else self._lazy_blind

    # (made once: run_episode asks for one every episode, and making it took about 5 us)
    @functools.cached_property
    def _lazy_blind(self) -> KernelParams:
        return self.kernel._replace(live_layers=COMM, observe=OBSERVE_NONE)

    @functools.cached_property
    def _lazy_observing(self) -> KernelParams:
        cones = K_VICTIM_DIR in self.factors or K_COVER_DIR in self.factors
        return self.kernel._replace(
            live_layers=COMM, observe=OBSERVE_ALL if cones else OBSERVE_NO_CONES
        )


def check_comm_keys(config: EnvConfig, comm: Comm) -> None:
    """Raise ``ValueError`` when the config's link keys cannot apply to ``comm``: a link
    model other than ``iid``, a message delay or map corruption need local comm (global comm
    has no links), and a link model other than ``iid`` no ``dropout`` (the ``iid`` model's
    one parameter)."""
    if not comm.local:
        for key in local_comm_keys_set(config)[:1]:
            raise ValueError(
                f"{key}: {getattr(config, key)!r} needs comm='local' (global comm has no links)"
            )
        return
    if config.link_model != "iid" and comm.dropout != 0.0:
        raise ValueError(
            f"dropout: read by link_model = 'iid' only (link_model is {config.link_model!r})"
        )


def pack(config: EnvConfig, features: str = "hybrid", comm: Comm | str = "global") -> Params:
    """Pack a config, a feature set and a comm value into :class:`Params`."""
    check_features(features)
    comm = Comm.of(comm)
    check_comm_keys(config, comm)
    factors = _factor_slots(features)
    radix = _radix(config)
    place = 1
    weights = np.zeros(N_FACTORS, dtype=np.int64)
    for f in reversed(factors):  # mixed radix, first factor most significant
        weights[f] = place
        place *= int(radix[f])
    kernel = KernelParams(
        deposit_coverage=float(config.deposit_coverage),
        deposit_victim=float(config.deposit_victim),
        deposit_risk=float(config.deposit_risk),
        keep=np.array([1.0 - r for r in config.evaporation], dtype=np.float64),
        diffusion=np.array(config.diffusion, dtype=np.float64),
        sensing_radius=int(config.sensing_radius),
        comm_radius=float(config.comm_radius),
        local=comm.local,
        link_up=1.0 - comm.dropout,
        tau_max=float(config.tau_max),
        risk_threshold=float(config.risk_threshold),
        victim_dir_threshold=float(config.victim_dir_threshold),
        cone_depth=int(config.cone_depth),
        max_steps=int(config.max_steps),
        battery_bins=int(config.battery_bins),
        cov_edges=np.array(config.coverage_bin_edges, dtype=np.float64),
        vic_edges=np.array(config.victim_bin_edges, dtype=np.float64),
        dens_edges=np.array(config.density_bin_edges, dtype=np.int64),
        weights=weights,
        reward_victim=float(config.reward_victim),
        reward_new_cells=float(config.reward_new_cells),
        reward_neighbour=float(config.reward_neighbour),
        reward_energy=float(config.reward_energy),
        energy_move=float(config.energy_move),
        energy_hover=float(config.energy_hover),
        reward_collision=float(config.reward_collision),
        reward_hazard=float(config.reward_hazard),
        eval_epsilon=float(config.eval_epsilon),
        frontier_knowledge=KNOWLEDGE_NAMES.index(config.frontier_knowledge),
        random_moves=5 if config.random_hover else 4,
        link_model=LINK_MODEL_NAMES.index(config.link_model),
        ge_p_bad=float(config.ge_p_bad),
        ge_p_good=float(config.ge_p_good),
        ge_loss_good=float(config.ge_loss_good),
        ge_loss_bad=float(config.ge_loss_bad),
        link_steepness=float(config.link_steepness),
        link_midpoint=float(config.link_midpoint),
        comm_delay=int(config.comm_delay),
        delay_jitter=int(config.comm_delay_jitter),
        map_corruption=float(config.map_corruption),
        sent_kept=sent_maps_kept(config, comm.local),
        detection=DETECTION_NAMES.index(config.detection_model),
        pod_at_zero=float(config.pod_at_zero),
        pod_range=float(config.pod_range),
        false_alarm_rate=float(config.false_alarm_rate),
        failure_rate=float(config.failure_rate),
        hazard_failure_prob=float(config.hazard_failure_prob),
        failure_schedule=np.array(sorted(config.failure_schedule), dtype=np.int64).reshape(-1, 2),
        failures=failures_on(config),
        live_layers=N_LAYERS,
        observe=OBSERVE_ALL,
    )
    return Params(
        kernel=kernel,
        config=config,
        features=features,
        comm=comm,
        cols=np.array(feature_columns(features), dtype=np.int64),
        factors=np.array(factors, dtype=np.int64),
        radix=radix,
        patch_radius=int(config.patch_radius) if FEATURE_SETS[features].patch else -1,
    )
