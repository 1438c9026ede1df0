"""Feature sets and the packing of an :class:`~stigmarl.config.EnvConfig` into kernel arrays.

The compiled kernels take plain arrays, not objects; :class:`Params` holds them, built once per
(config, feature set, comm mode, dropout).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from stigmarl.config import EnvConfig

__all__ = [
    "ACTION_NAMES",
    "FACTOR_NAMES",
    "FEATURE_NAMES",
    "FEATURE_SETS",
    "COMM_MODES",
    "Params",
    "check_mode",
    "feature_columns",
    "n_states",
    "pack",
]

ACTION_NAMES = ("N", "S", "W", "E", "HOVER")
COVERAGE, VICTIM, RISK, COMM = 0, 1, 2, 3
LAYER_NAMES = ("coverage", "victim", "risk", "comm")

FEATURE_NAMES = (
    "tau_c", "tau_v", "tau_r", "tau_m", "b_norm",
    "v_N", "v_S", "v_W", "v_E",
    "c_N", "c_S", "c_W", "c_E",
    "rho_neigh",
    "w_N", "w_S", "w_W", "w_E",
)  # fmt: skip
"""The 18 continuous features of Eq. (2) / SPEC §5, in order."""

FACTOR_NAMES = (
    "tau_c", "tau_v", "risk", "battery", "obstacles", "victim_dir", "coverage_dir", "density",
)  # fmt: skip
"""The discrete factors of Table 3, most significant first."""

# feature set -> (continuous columns, Table 3 factors)
FEATURE_SETS: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {
    "hybrid": (tuple(range(18)), tuple(range(8))),
    "rl_only": ((0, 1, 2, 3, 4, 14, 15, 16, 17), (0, 1, 2, 3, 4)),
    "no_gradient": ((0, 1, 2, 3, 4, 13, 14, 15, 16, 17), (0, 1, 2, 3, 4, 7)),
    "no_density": (tuple(c for c in range(18) if c != 13), tuple(range(7))),
}
COMM_MODES = ("global", "local")

# indices into Params.fp
FP_DEP_COV, FP_DEP_VIC, FP_DEP_RISK = 0, 1, 2
FP_COMM_RADIUS, FP_TAU_MAX, FP_RISK_THR, FP_VDIR_THR, FP_DROPOUT = 3, 4, 5, 6, 7
FP_W_VICTIM, FP_W_CELLS, FP_W_NEIGH, FP_W_ENERGY = 8, 9, 10, 11
FP_E_MOVE, FP_E_HOVER, FP_W_COLL, FP_W_HAZ = 12, 13, 14, 15
N_FP = 16
# indices into Params.ip
IP_RS, IP_CONE, IP_MAX_STEPS, IP_BATT_BINS, IP_LOCAL, IP_LIVE_LAYERS = 0, 1, 2, 3, 4, 5
IP_OBSERVE = 6
N_IP = 7
# IP_OBSERVE levels: what the post-move part computes of the observations
OBSERVE_NONE, OBSERVE_NO_CONES, OBSERVE_ALL = 0, 1, 2


def check_mode(features: str, comm: str, dropout: float) -> None:
    """Raise ``ValueError`` for an unknown feature set or comm mode, or a bad dropout."""
    if features not in FEATURE_SETS:
        raise ValueError(
            f"features: unknown feature set {features!r} (choose from {', '.join(FEATURE_SETS)})"
        )
    if comm not in COMM_MODES:
        raise ValueError(f"comm: unknown comm mode {comm!r} (choose from global, local)")
    if not 0.0 <= float(dropout) <= 1.0:
        raise ValueError(f"dropout: must be in [0, 1], got {dropout}")
    if comm == "global" and dropout != 0.0:
        raise ValueError("dropout: link dropout needs comm='local' (global comm has no links)")


def feature_columns(features: str) -> tuple[int, ...]:
    """Columns of the 18-feature vector that the feature set observes."""
    return FEATURE_SETS[features][0]


def _radix(config: EnvConfig) -> np.ndarray:
    return np.array(
        [
            len(config.coverage_bin_edges) + 1,
            len(config.victim_bin_edges) + 1,
            2,
            config.battery_bins,
            16,
            5,
            4,
            len(config.density_bin_edges) + 1,
        ],
        dtype=np.int64,
    )


def n_states(config: EnvConfig, features: str) -> int:
    """Number of Table 3 states of a feature set (paper: 276,480 for hybrid)."""
    radix = _radix(config)
    return int(np.prod([radix[f] for f in FEATURE_SETS[features][1]], dtype=np.int64))


@dataclass(frozen=True)
class Params:
    """Kernel-ready arrays of one (config, feature set, comm mode, dropout).

    Attributes:
        fp: ``(N_FP,) float64`` scalar parameters (see the ``FP_*`` indices).
        ip: ``(N_IP,) int64`` integer parameters (see the ``IP_*`` indices).
        keep: ``(4,) float64`` ``1 - rho_k`` per layer (Eq. 1).
        diff: ``(4,) float64`` ``D_k`` per layer.
        cov_edges, vic_edges: ``float64`` bin edges of tau_c and tau_v (Table 3).
        dens_edges: ``int64`` neighbour-count bin edges.
        radix: ``(8,) int64`` number of values of each Table 3 factor.
        factors: ``int64`` the factors of the feature set, most significant first.
        weights: ``(8,) int64`` place value of each factor in the state index (0 if absent).
        cols: ``int64`` the continuous feature columns of the feature set.
    """

    fp: np.ndarray
    ip: np.ndarray
    keep: np.ndarray
    diff: np.ndarray
    cov_edges: np.ndarray
    vic_edges: np.ndarray
    dens_edges: np.ndarray
    radix: np.ndarray
    factors: np.ndarray
    weights: np.ndarray
    cols: np.ndarray

    @functools.cached_property
    def n_states(self) -> int:
        """Number of Table 3 states of the feature set."""
        return int(np.prod(self.radix[self.factors], dtype=np.int64))

    def lazy_ip(self, q_policy: bool) -> np.ndarray:
        """``ip`` for the whole-episode path, computing only what the method reads: no
        decision and no metric reads the comm layer; rule-based methods read no observation;
        Q states without the victim and coverage directions need no cone."""
        key = "_lazy_ip_q" if q_policy else "_lazy_ip_rules"
        cached = self.__dict__.get(key)
        source = self.ip.tobytes()  # (re-derived if someone edited ``ip`` in place)
        if cached is not None and cached[0] == source:
            return cached[1]
        ip = self.ip.copy()
        ip[IP_LIVE_LAYERS] = 3
        if not q_policy:
            ip[IP_OBSERVE] = OBSERVE_NONE
        elif 5 not in self.factors and 6 not in self.factors:
            ip[IP_OBSERVE] = OBSERVE_NO_CONES
        self.__dict__[key] = (source, ip)  # (writable: a read-only array would compile anew)
        return ip

    def kernel_args(self) -> tuple[np.ndarray, ...]:
        """The arrays in the order the kernels take them."""
        return (
            self.fp, self.ip, self.keep, self.diff, self.cov_edges, self.vic_edges,
            self.dens_edges, self.weights,
        )  # fmt: skip


def pack(config: EnvConfig, features: str = "hybrid", comm: str = "global",
         dropout: float = 0.0) -> Params:  # fmt: skip
    """Pack a config and a mode into :class:`Params`."""
    check_mode(features, comm, dropout)
    fp = np.zeros(N_FP, dtype=np.float64)
    fp[FP_DEP_COV] = config.deposit_coverage
    fp[FP_DEP_VIC] = config.deposit_victim
    fp[FP_DEP_RISK] = config.deposit_risk
    fp[FP_COMM_RADIUS] = config.comm_radius
    fp[FP_TAU_MAX] = config.tau_max
    fp[FP_RISK_THR] = config.risk_threshold
    fp[FP_VDIR_THR] = config.victim_dir_threshold
    fp[FP_DROPOUT] = dropout
    fp[FP_W_VICTIM] = config.reward_victim
    fp[FP_W_CELLS] = config.reward_new_cells
    fp[FP_W_NEIGH] = config.reward_neighbour
    fp[FP_W_ENERGY] = config.reward_energy
    fp[FP_E_MOVE] = config.energy_move
    fp[FP_E_HOVER] = config.energy_hover
    fp[FP_W_COLL] = config.reward_collision
    fp[FP_W_HAZ] = config.reward_hazard
    ip = np.zeros(N_IP, dtype=np.int64)
    ip[IP_RS] = config.sensing_radius
    ip[IP_CONE] = config.cone_depth
    ip[IP_MAX_STEPS] = config.max_steps
    ip[IP_BATT_BINS] = config.battery_bins
    ip[IP_LOCAL] = 1 if comm == "local" else 0
    ip[IP_LIVE_LAYERS] = 4  # the whole-episode path may drop the comm layer (run_episode)
    ip[IP_OBSERVE] = OBSERVE_ALL  # ... and the observations its method does not read
    cols, factors = FEATURE_SETS[features]
    radix = _radix(config)
    place = 1
    weights = np.zeros(8, dtype=np.int64)
    for f in reversed(factors):  # mixed radix, first factor most significant
        weights[f] = place
        place *= int(radix[f])
    return Params(
        fp=fp,
        ip=ip,
        keep=np.array([1.0 - r for r in config.evaporation], dtype=np.float64),
        diff=np.array(config.diffusion, dtype=np.float64),
        cov_edges=np.array(config.coverage_bin_edges, dtype=np.float64),
        vic_edges=np.array(config.victim_bin_edges, dtype=np.float64),
        dens_edges=np.array(config.density_bin_edges, dtype=np.int64),
        radix=radix,
        factors=np.array(factors, dtype=np.int64),
        weights=weights,
        cols=np.array(cols, dtype=np.int64),
    )
