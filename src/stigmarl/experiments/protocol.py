"""Experiment presets and the job grid of the paper protocol (SPEC §10).

A job is keyed by the sha256 of everything that determines its result (kind, method, seed,
condition, the resolved env and training configs, the model it depends on, the package
version), so a finished job's output can be reused safely, by ``--resume`` or by another run
asking for the same thing.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

from stigmarl import __version__
from stigmarl.config import (
    FAULT_KEYS,
    LOCAL_COMM_KEYS,
    MAX_EPISODES,
    MAX_EVAL_MAPS,
    MAX_RUN_SEEDS,
    MAX_SEED,
    METHOD_OPTIONS,
    PRESETS,
    ConfigError,
    EnvConfig,
    check_fits,
    load_config,
    local_comm_keys_set,
    parse_overrides,
    without_faults,
)
from stigmarl.config import resolve_config as resolve_env
from stigmarl.evaluation import RULE_METHODS
from stigmarl.methods import deep_methods, get_method, learned_methods, rule_methods
from stigmarl.sim.comm import Comm
from stigmarl.training import LEARNED_METHODS, TrainConfig

__all__ = [
    "PROTOCOLS",
    "Job",
    "Protocol",
    "build_jobs",
    "check_deep_config",
    "check_protocol_fits",
    "deep_train_config",
    "plan_jobs",
    "resolve_protocol",
]


@dataclass(frozen=True)
class Protocol:
    """What ``reproduce`` runs (SPEC §10); the ``paper`` preset is the paper's protocol."""

    env_preset: str = "paper"
    """Env preset the runs start from (``--config`` / ``--set`` keys apply on top)."""
    seeds: int = 5
    """Training seeds per learned method (and policy seeds per rule-based method)."""
    episodes: int = 5000
    """Training episodes per run."""
    maps: int = 30
    """Evaluation maps."""
    eval_seed: int = 0
    """Root seed of the evaluation maps and run streams."""
    dropouts: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    """Link failure probabilities of the local-comm sweep."""
    dropout_methods: tuple[str, ...] = ("hybrid", "rl_only")
    """Methods evaluated in the dropout sweep."""
    learned: tuple[str, ...] = LEARNED_METHODS
    """Learned methods to train and evaluate."""
    rules: tuple[str, ...] = RULE_METHODS
    """Rule-based methods to evaluate."""
    deep: tuple[str, ...] = ()
    """Deep methods (torch learners, ``stigmarl[deep]``) to train and evaluate, each with its
    learner's default hyper-parameters but for ``deep_config``, for ``deep_steps``
    agent-steps (the ``deep`` preset)."""
    deep_steps: int = 2_000_000
    """Agent-steps (drone transitions) each deep method trains on, per seed (its learner's
    ``total_steps``, rounded up to whole iterations)."""
    deep_config: Mapping[str, Mapping[str, Any]] = field(default_factory=dict, hash=False)
    """Learner keys of a deep method that differ from its learner's defaults, by method, e.g.
    ``{"mappo": {"num_envs": 4}}`` (a TOML table ``[deep_config.mappo]``), each method's keys
    set on top of the preset's (:func:`merge_deep_config`); a deep method not in ``deep`` may
    have a row, checked all the same (:func:`build_jobs`)."""

    def __post_init__(self) -> None:
        if not isinstance(self.env_preset, str) or self.env_preset not in PRESETS:
            raise ConfigError(f"env_preset: unknown preset {self.env_preset!r}")
        for key, (low, high) in _INT_RANGES.items():
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= high:
                raise ConfigError(f"{key}: must be an integer in {low}..{high:,}, got {v!r}")
        if not isinstance(self.dropouts, list | tuple) or not all(
            isinstance(d, int | float) and not isinstance(d, bool) for d in self.dropouts
        ):
            raise ConfigError(f"dropouts: expected a list of numbers, got {self.dropouts!r}")
        drops = tuple(float(d) for d in self.dropouts)
        if any(not 0.0 <= d <= 1.0 for d in drops) or len(set(drops)) != len(drops):
            raise ConfigError(f"dropouts: need distinct values in [0, 1], got {self.dropouts!r}")
        object.__setattr__(self, "dropouts", drops)
        learned, rules, deep = learned_methods(), rule_methods(), deep_methods()
        for key, allowed, kind in (
            ("learned", learned, "learned"),
            ("rules", rules, "rule-based"),
            ("deep", deep, "deep"),
            ("dropout_methods", learned + deep, "learned or deep"),
        ):
            value = getattr(self, key)
            if isinstance(value, str) or not isinstance(value, list | tuple):
                raise ConfigError(f"{key}: expected a list of method names, got {value!r}")
            bad = [m for m in value if m not in allowed]
            if bad:
                if bad[0] in (*learned, *rules, *deep):  # a method, of another kind
                    raise ConfigError(
                        f"{key}: {bad[0]!r} is not a {kind} method "
                        f"(choose from {', '.join(allowed)})"
                    )
                raise ConfigError(f"{key}: unknown method {bad[0]!r}")
            if len(set(value)) != len(value):
                raise ConfigError(f"{key}: a method is listed twice in {list(value)!r}")
            object.__setattr__(self, key, tuple(value))
        # (a deep method the protocol does not train may have a row: unused)
        object.__setattr__(self, "deep_config", check_deep_config(self.deep_config, deep))
        missing = [m for m in self.dropout_methods if m not in (*self.learned, *self.deep)]
        if missing:
            raise ConfigError(
                f"dropout_methods: {missing[0]!r} is not among the learned or deep methods"
            )

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """Config keys of the protocol."""
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict."""
        return {
            f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
            for f in fields(self)
        }


def check_deep_config(
    value: Any, methods: Sequence[str], unknown: str = "is not a deep method"
) -> dict[str, dict[str, Any]]:
    """A ``deep_config`` value (learner keys by deep method) as plain dicts: a table of tables
    whose methods are among ``methods`` (else ``'<method>' <unknown>``), none setting
    ``total_steps`` (the budget is ``deep_steps``). The keys and values themselves are the
    learner's to check (:func:`deep_train_config`, which imports torch)."""
    if not isinstance(value, Mapping) or not all(isinstance(v, Mapping) for v in value.values()):
        raise ConfigError(f"deep_config: expected a table of tables by method, got {value!r}")
    for method, values in value.items():
        if method not in methods:
            raise ConfigError(f"deep_config: {method!r} {unknown}")
        if "total_steps" in values:
            raise ConfigError(f"deep_config: {method}: set the budget with deep_steps")
    return {m: dict(v) for m, v in value.items()}


def merge_deep_config(base: Mapping[str, Any], given: Any) -> Any:
    """``given`` learner keys by deep method on top of ``base``'s, method by method (a preset's
    other keys and methods stay); ``given`` as it is when it is not a table of tables (for
    :func:`check_deep_config` to refuse)."""
    if not isinstance(given, Mapping) or not all(isinstance(v, Mapping) for v in given.values()):
        return given
    return {**base, **{m: {**base.get(m, {}), **v} for m, v in given.items()}}


MAX_DEEP_STEPS = 10**10
"""Most agent-steps a deep method may train on in a protocol (``deep_steps``)."""

_INT_RANGES = {
    "seeds": (1, MAX_RUN_SEEDS),
    "episodes": (1, MAX_EPISODES),
    "maps": (1, MAX_EVAL_MAPS),
    "eval_seed": (0, MAX_SEED),
    "deep_steps": (1, MAX_DEEP_STEPS),
}
"""Inclusive ``(lowest, highest)`` value of every integer key of :class:`Protocol`."""


# MAPPO's rollouts on the paper grid: 4 worlds fit ppo.STATE_BUFFER_LIMIT, but MAPPO on the
# patch window then peaked at 1.3 GB (its conv nets' activations), and at 950 MB with 2; the
# three MAPPO variants of the ablation share the value
_MAPPO_FIT = {"num_envs": 2}
DEEP_PRESET = {
    "learned": ("hybrid",),
    "rules": ("random", "frontier", "stigmergy"),
    "deep": ("ippo", "mappo", "iql", "qmix", "vdn", "mappo_rl_only", "mappo_patch"),
    "deep_config": {
        "mappo": _MAPPO_FIT,
        "mappo_rl_only": _MAPPO_FIT,
        "mappo_patch": _MAPPO_FIT,
        "qmix": {"buffer_size": 800},  # 800 states of 40 x 40 under iql.REPLAY_LIMIT
    },
    "dropouts": (),
    "dropout_methods": (),
}
"""What the ``deep`` presets run (issue 13, item 5): every deep learner, and the deep version
of the paper's ablation (MAPPO on the ``hybrid``, ``rl_only`` and ``patch`` observations),
beside ``hybrid`` and the rule-based methods, under global comm (no dropout sweep). The
learners' defaults but where the paper grid needs less memory: MAPPO's rollouts of 2 worlds
(its global states and, on ``patch``, its conv nets), QMIX's replay of 800 world-steps (their
states before and after)."""

PROTOCOLS: dict[str, dict[str, Any]] = {
    "paper": {},
    # same structure, fewer seeds/episodes/maps: about 20 s on two cores
    "quick": {"seeds": 2, "episodes": 300, "maps": 10},
    # seconds; used by the tests
    "smoke": {
        "env_preset": "smoke",
        "seeds": 2,
        "episodes": 60,
        "maps": 3,
        "dropouts": (0.0, 0.5, 1.0),
    },
    # beyond the paper: the deep learners beside hybrid, 5 seeds, the 30 evaluation maps
    "deep": {**DEEP_PRESET},
    # the same on the smoke world in seconds a method; used by the tests
    "deep-quick": {
        **DEEP_PRESET,
        "env_preset": "smoke",
        "seeds": 2,
        "episodes": 60,
        "maps": 3,
        "deep_steps": 20_000,
    },
}


def resolve_protocol(
    preset: str = "paper",
    config_file: str | None = None,
    overrides: list[str] | Mapping[str, Any] | None = None,
) -> tuple[Protocol, EnvConfig, TrainConfig]:
    """Protocol, env config and training config from a preset, a TOML file and overrides.

    Keys are routed by name: protocol keys (``seeds``, ``maps``, ``dropouts``, ...), training
    keys (``learning_rate``, ...; ``episodes`` belongs to the protocol) and env keys.
    """
    if preset not in PROTOCOLS:
        raise ConfigError(f"preset: unknown preset {preset!r} (choose from {', '.join(PROTOCOLS)})")
    values: dict[str, Any] = {}
    proto_vals = dict(PROTOCOLS[preset])
    sources = [load_config(config_file)] if config_file is not None else []
    if overrides:
        sources.append(overrides if isinstance(overrides, Mapping) else parse_overrides(overrides))
    for source in sources:
        values.update(source)
        if "deep_config" in source:  # each method's keys on top of the earlier ones
            proto_vals["deep_config"] = merge_deep_config(
                proto_vals.get("deep_config", {}), source["deep_config"]
            )
            values.pop("deep_config")
    train_vals: dict[str, Any] = {}
    env_vals: dict[str, Any] = {}
    if "preset" in values:
        raise ConfigError("preset: set the preset with --preset, not in the config file")
    for key, v in values.items():
        if key in Protocol.keys():
            proto_vals[key] = v
        elif key in TrainConfig.keys():
            train_vals[key] = v
        else:
            env_vals[key] = v
    try:
        protocol = Protocol(**proto_vals)
    except TypeError as exc:  # pragma: no cover - keys are routed above
        raise ConfigError(str(exc)) from None
    env = resolve_env(protocol.env_preset, None, env_vals)
    if env.link_model != "iid" and any(d != 0.0 for d in protocol.dropouts):
        raise ConfigError(
            f"dropouts: read by link_model = 'iid' only (link_model is {env.link_model!r}); "
            "set dropouts = [0.0]"
        )
    links = local_comm_keys_set(env)
    if links and not (protocol.dropouts and protocol.dropout_methods):
        raise ConfigError(
            f"{links[0]}: needs the local-comm runs of a dropout sweep (dropouts and "
            "dropout_methods); this protocol runs global comm only, where no link can fail"
        )
    train_vals["episodes"] = protocol.episodes
    train = TrainConfig(**train_vals)
    check_protocol_fits(protocol, env, train)
    return protocol, env, train


def check_protocol_fits(protocol: Protocol, env: EnvConfig, train: TrainConfig) -> None:
    """Raise :class:`ConfigError` when one job of the protocol would need more memory than
    :data:`~stigmarl.config.MEMORY_LIMIT` (:func:`~stigmarl.config.check_fits`): the dropout
    sweep runs local comm, and a learned method holds its Q-tables (one per drone unless
    ``q_sharing`` is ``shared``). The limit is per job; workers run one job each."""
    local = bool(protocol.dropouts and protocol.dropout_methods)
    q_tables = 0
    if protocol.learned:
        q_tables = 1 if train.q_sharing == "shared" else env.n_drones
    check_fits(env, local=local, q_tables=q_tables)


@dataclass(frozen=True)
class Job:
    """One unit of work: train one method/seed, or evaluate one method/seed/condition.

    ``seed`` is the run seed (a learned method's training seed, a rule-based method's policy
    seed); ``comm`` is the evaluation's comm setting (global for a training job). ``spec`` is
    what the job's ``key`` hashes; it holds ``comm`` as :meth:`Comm.as_dict` fields."""

    kind: str
    method: str
    seed: int
    comm: Comm = Comm()
    depends: tuple[str, ...] = ()
    spec: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)
    key: str = ""

    @property
    def label(self) -> str:
        """Human-readable name, e.g. ``eval hybrid seed 2 local 0.5``."""
        cond = (
            ""
            if self.kind == "train"
            else f" {self.comm.mode}" + (f" {self.comm.dropout:g}" if self.comm.local else "")
        )
        return f"{self.kind} {self.method} seed {self.seed}{cond}"


def _key(spec: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:24]


def build_jobs(protocol: Protocol, env: EnvConfig, train: TrainConfig) -> list[Job]:
    """Every job of the protocol, training jobs first, in a fixed order."""
    for method, values in protocol.deep_config.items():  # (also the rows of untrained ones)
        deep_train_config(method, protocol.deep_steps, values)
    trained = (*protocol.learned, *protocol.deep)
    evals = [(m, Comm("global")) for m in (*protocol.rules, *trained)]
    evals += [(m, Comm("local", d)) for m in protocol.dropout_methods for d in protocol.dropouts]
    return plan_jobs(
        env,
        train,
        learned=trained,
        seeds=protocol.seeds,
        maps=protocol.maps,
        eval_seed=protocol.eval_seed,
        evals=evals,
        deep_steps=protocol.deep_steps,
        deep_config=protocol.deep_config,
    )


def deep_train_config(
    method: str,
    total_steps: int,
    values: Mapping[str, Any] | None = None,
    env: EnvConfig | None = None,
) -> dict[str, Any]:
    """The hyper-parameters a deep ``method`` trains with in a protocol: its learner's
    ``Config`` defaults with ``values`` and ``total_steps`` (imports torch; one line when it
    is missing, or for a key or value the learner refuses, named with the method). With
    ``env``, the world it trains in, also the learner's memory limits on that world (its
    ``check_fits``: a PPO rollout, with MAPPO's global states, or IQL's, QMIX's and VDN's
    replay), so that a protocol or study that would fail there is refused before any job
    runs."""
    learner = get_method(method).learner_module()
    values = dict(values or {})
    unknown = [k for k in values if k not in learner.Config.keys()]
    if unknown:
        raise ConfigError(
            f"deep_config: {method}: {unknown[0]!r} is not a key of {get_method(method).learner}"
        )
    try:
        config = learner.Config(**values, total_steps=total_steps)
        check_fits = getattr(learner, "check_fits", None)
        if env is not None and check_fits is not None:
            check_fits(method, env, config)
    except ConfigError as exc:
        raise ConfigError(f"deep_config: {method}: {exc}") from None
    return config.to_dict()


def plan_jobs(
    env: EnvConfig,
    train: TrainConfig,
    *,
    learned: Sequence[str],
    seeds: int,
    maps: int,
    eval_seed: int,
    evals: Sequence[tuple[str, Comm]],
    deep_steps: int = 2_000_000,
    deep_config: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[Job]:
    """The jobs of one env and training config: a training job per ``learned`` method (tabular
    or deep) and seed, then an evaluation job per ``(method, comm)`` of ``evals`` and seed, in
    that order. A tabular method trains with ``train``, a deep one with its learner's defaults
    and its ``deep_config`` keys for ``deep_steps`` agent-steps (:func:`deep_train_config`).

    A job's key hashes only what can change its result: a rule-based method's evaluation
    does not hash ``train``, so it has the same key under any training config, and a job
    hashes only the method options (:data:`~stigmarl.config.METHOD_OPTIONS`) its method
    reads in evaluation (a training job none), so the random walk has one key under any
    ``eval_epsilon``. Training jobs train without the fault models
    (:data:`~stigmarl.config.FAULT_KEYS`); evaluation jobs run under them, global-comm ones
    without the link keys (:data:`~stigmarl.config.LOCAL_COMM_KEYS`: no link can fail there).
    """
    env_keys = json.loads(env.to_json())

    def env_of(reads: Sequence[str]) -> dict[str, Any]:
        return {k: v for k, v in env_keys.items() if k not in METHOD_OPTIONS or k in reads}

    # training runs in the world without the fault models (config.FAULT_KEYS), as the
    # paper trains before its dropout sweep: one model serves every fault condition
    clean = {k: v for k, v in env_of(()).items() if k not in FAULT_KEYS}
    base = {"stigmarl": __version__, "env": clean}
    jobs: list[Job] = []
    train_key: dict[tuple[str, int], str] = {}
    for method in learned:
        if get_method(method).deep:
            hyper = deep_train_config(
                method, deep_steps, (deep_config or {}).get(method), without_faults(env)
            )
        else:
            hyper = train.to_dict()
        for seed in range(seeds):
            spec = {**base, "kind": "train", "method": method, "seed": seed, "train": hyper}
            key = _key(spec)
            train_key[method, seed] = key
            jobs.append(Job("train", method, seed, spec=spec, key=key))
    ev = {**base, "kind": "eval", "maps": maps, "eval_seed": eval_seed}
    for method, comm in evals:
        env_keys_of = env_of(get_method(method).options)  # (with the fault keys)
        if not comm.local:  # global comm has no links: the link keys are not its condition
            env_keys_of = {k: v for k, v in env_keys_of.items() if k not in LOCAL_COMM_KEYS}
        ev_env = {**ev, "env": env_keys_of}
        for seed in range(seeds):
            model = train_key.get((method, seed))
            # the key content of every version so far: "comm" (the mode) and "dropout" fields
            spec = {**ev_env, "method": method, "seed": seed, **comm.as_dict(), "model": model}
            jobs.append(
                Job(
                    "eval", method, seed, comm, (model,) if model else (), spec=spec, key=_key(spec)
                )
            )
    return jobs
