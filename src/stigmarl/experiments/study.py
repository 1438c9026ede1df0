"""Studies: a research question as one declarative TOML file, run on the job runner.

A study file (``studies/*.toml``)::

    preset = "paper"                 # env preset of the base config
    methods = ["frontier", "hybrid"] # registered methods, in the order of tables and figures
    reference = "frontier"           # every other method is compared with this one
    seeds = 3                        # run seeds (training seeds of learned methods)
    maps = 10                        # evaluation maps
    eval_seed = 0                    # root seed of the evaluation maps and run streams
    episodes = 300                   # training episodes (a grid may vary it)
    comm = [{ comm = "global" }]     # comm conditions: tables of comm (and dropout, local)
    metrics = ["coverage_pct"]       # metrics of summary.csv, comparisons.csv, figures
    deep_steps = 2000000             # agent-steps each deep method trains on per seed
    [deep_config.mappo]              # a deep method's learner keys (num_envs = 4, ...)
    [base]                           # env and training keys on top of the preset
    [grid]                           # config key -> list of values: Cartesian product
    [[conditions]]                   # explicit conditions (tables of config keys)

Only ``methods`` and ``reference`` are required; the defaults are ``preset = "paper"``,
``seeds = 3``, ``maps = 10``, ``eval_seed = 0``, ``episodes = 5000`` (the paper's),
``comm = [{ comm = "global" }]`` and the metrics ``coverage_pct``, ``victims_pct``,
``steps_to_90_coverage``. A method of any kind may be listed: a learned (tabular Q) method
trains with the condition's training keys and ``episodes``, a deep one (a torch learner,
``stigmarl[deep]``) with its learner's defaults, its ``deep_config`` keys and ``deep_steps``
agent-steps (as ``reproduce``'s, :func:`~stigmarl.experiments.protocol.deep_train_config`);
both train per condition and seed in the condition's env without its fault keys. A
``comm`` entry is a table ``{ comm = "global" }`` or
``{ comm = "local", dropout = 0.25 }``. A study's config conditions are every
explicit condition crossed with every grid point (without ``[[conditions]]``: the grid points;
without ``[grid]``: the explicit conditions; without both: the base alone); each is crossed
with every ``comm`` entry. Grid and condition values override ``[base]``. A *factor* is a
key that a grid or the explicit conditions set; ``episodes.csv`` has a column per factor.
Figures are drawn against each grid key and the first key of the explicit conditions.
Refused, with one line ``<key>: <reason>`` (:class:`~stigmarl.config.ConfigError`): an
unknown key anywhere, an empty or repeated grid list, a value of the wrong type (found by
building every condition's config), a reference not among the methods, a training key in
``[base]``, the grid or the conditions, or ``episodes``, when no method of the study is
learned (tabular: a deep
learner's keys are ``deep_config``'s), ``deep_steps`` or ``deep_config`` when no method is
deep (or a ``deep_config`` row of a method the study does not list); a deep method without
torch installed (``method: deep learners need torch: ...``).

The output folder: ``manifest.json`` (the study, its ``study_hash``, the conditions and their
job keys, every job's state), ``jobs/<key>/``, ``episodes.csv``, ``summary.csv``,
``comparisons.csv``, ``figures/``, ``report.md``, ``report.html`` (all byte-identical between
runs), and ``timing.csv``, ``timing.png``, ``run_info.json``, ``wall_times.json`` and a deep
model's TensorBoard events (``jobs/<key>/model/tensorboard/``; wall times, they differ).

Jobs come from :func:`~stigmarl.experiments.protocol.plan_jobs`, one set per condition; a
job's key hashes only what can change its result, so a job two conditions share (a
rule-based method under a grid of training keys) has one key and runs once.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stigmarl import __version__
from stigmarl.config import (
    LOCAL_COMM_KEYS,
    MAX_EPISODES,
    MAX_EVAL_MAPS,
    MAX_RUN_SEEDS,
    MAX_SEED,
    METHOD_OPTIONS,
    PRESETS,
    ConfigError,
    EnvConfig,
    local_comm_keys_set,
    without_faults,
)
from stigmarl.config import resolve_config as resolve_env
from stigmarl.deep import iteration_steps
from stigmarl.evaluation import RECORD_COLUMNS
from stigmarl.experiments.deep_job import in_child, start_seconds
from stigmarl.experiments.protocol import (
    MAX_DEEP_STEPS,
    Job,
    Protocol,
    check_deep_config,
    plan_jobs,
)
from stigmarl.experiments.runner import (
    JobRun,
    RunOptions,
    _check_jobs,
    _dumps,
    _read_records,
    run_jobs,
)
from stigmarl.io import atomic_write_text, parse_json, parse_toml
from stigmarl.methods import get_method, method_names
from stigmarl.sim.comm import Comm
from stigmarl.sim.metrics import FAULT_METRICS, METRIC_NAMES
from stigmarl.sim.params import check_comm_keys
from stigmarl.training import TrainConfig

__all__ = [
    "Condition",
    "DryRun",
    "Study",
    "StudyResult",
    "check_out",
    "dry_run",
    "load_study",
    "parse_study",
    "run_study",
]

FORMAT = "stigmarl-study"
FORMAT_VERSION = 1
DEFAULT_METRICS = ("coverage_pct", "victims_pct", "steps_to_90_coverage")

_ENV_KEYS = frozenset(EnvConfig.__dataclass_fields__) - {"_map"}
_TRAIN_KEYS = frozenset(TrainConfig.keys())
CONFIG_KEYS = _ENV_KEYS | _TRAIN_KEYS
"""Keys a grid or a condition may set: every env and training key."""


@dataclass(frozen=True)
class Condition:
    """One condition: its factor values, comm setting, configs and evaluation jobs."""

    id: str
    values: dict[str, Any]
    """Factor key -> value (``Study.factors`` order)."""
    comm: Comm
    env: EnvConfig
    train: TrainConfig
    evals: tuple[Job, ...]
    """Its evaluation jobs, method-major then seed."""

    @property
    def label(self) -> str:
        """E.g. ``n_drones=5, height=20, global``."""
        parts = [f"{k}={v}" for k, v in self.values.items()]
        return ", ".join([*parts, str(self.comm)])


@dataclass(frozen=True)
class Study:
    """A parsed, validated study file (module docstring)."""

    name: str
    spec: dict[str, Any]
    """The normalised file content (every key, defaults filled in); ``study_hash`` hashes it."""
    factors: tuple[str, ...]
    conditions: tuple[Condition, ...]
    jobs: tuple[Job, ...]
    """Every distinct job, training jobs first."""
    defaults: dict[str, Any] = field(default_factory=dict)
    """Factor key -> its value in the base config (the preset, ``[base]`` and ``episodes``):
    the reading a study is set against (SPEC's, for a key ``[base]`` does not set)."""

    @property
    def default_condition(self) -> Condition | None:
        """The first condition whose factors all take their :attr:`defaults` (or None)."""
        return next(
            (c for c in self.conditions if all(c.values[k] == v for k, v in self.defaults.items())),
            None,
        )

    @property
    def axes(self) -> tuple[str, ...]:
        """The factors figures are drawn against: every grid key, and the explicit conditions'
        ``label`` or else their first key (which stands for them: their other keys vary
        with it)."""
        explicit = self.spec["conditions"]
        if not explicit:
            return (*self.spec["grid"],)
        first = LABEL if LABEL in explicit[0] else next(iter(explicit[0]))
        return (*self.spec["grid"], first)

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(self.spec["methods"])

    @property
    def reference(self) -> str:
        return self.spec["reference"]

    @property
    def metrics(self) -> tuple[str, ...]:
        return tuple(self.spec["metrics"])

    @property
    def study_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.spec, sort_keys=True).encode()).hexdigest()[:24]

    def header(self) -> dict[str, Any]:
        """The manifest fields of this study (the runner adds the jobs)."""
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "stigmarl_version": __version__,
            "study": self.spec,
            "study_hash": self.study_hash,
            "conditions": [
                {
                    "id": c.id,
                    "values": c.values,
                    **c.comm.as_dict(),
                    "jobs": [j.key for j in c.evals],
                }
                for c in self.conditions
            ],
        }


# ---------------------------------------------------------------------- parsing
def _fail(key: str, reason: str) -> ConfigError:
    return ConfigError(f"{key}: {reason}")


def _int(data: dict, key: str, default: int, low: int, high: int | None = None) -> int:
    v = data.get(key, default)
    if not isinstance(v, int) or isinstance(v, bool) or v < low or (high is not None and v > high):
        bounds = f">= {low}" if high is None else f"in {low}..{high:,}"
        raise _fail(key, f"must be an integer {bounds}, got {v!r}")
    return v


def _names(data: dict, key: str, allowed: tuple[str, ...], default: Any = None) -> list[str]:
    v = data.get(key, default)
    if v is None:
        raise _fail(key, "is required (a list of names)")
    if isinstance(v, str) or not isinstance(v, list) or not v:
        raise _fail(key, f"expected a non-empty list of names, got {v!r}")
    bad = [m for m in v if m not in allowed]
    if bad:
        raise _fail(key, f"unknown name {bad[0]!r} (choose from {', '.join(allowed)})")
    if len(set(v)) != len(v):
        raise _fail(key, f"a name is listed twice in {v!r}")
    return list(v)


def _config_table(table: Any, where: str, allow_episodes: bool = True) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise _fail(where, f"expected a table of config keys, got {table!r}")
    for key in table:
        if key not in CONFIG_KEYS or (key == "episodes" and not allow_episodes):
            reason = (
                "set it with the top-level episodes key"
                if key == "episodes"
                else "unknown key (not an env or training key)"
            )
            raise _fail(f"{where}.{key}", reason)
    return dict(table)


LABEL = "label"
"""An explicit condition's optional name (a string), a factor of its own: the axis of the
figures and a column of ``episodes.csv``, not a config key."""


def _condition_table(table: Any, where: str) -> dict[str, Any]:
    """An explicit condition: config keys and an optional ``label``."""
    if isinstance(table, dict) and LABEL in table:
        label = table[LABEL]
        if not isinstance(label, str) or not label:
            raise _fail(f"{where}.{LABEL}", f"expected a non-empty string, got {label!r}")
        rest = _config_table({k: v for k, v in table.items() if k != LABEL}, where)
        return {LABEL: label, **rest}
    return _config_table(table, where)


def _comms(data: dict) -> list[Comm]:
    raw = data.get("comm", [{"comm": "global"}])
    if not isinstance(raw, list) or not raw:
        raise _fail("comm", f"expected a non-empty list of tables, got {raw!r}")
    out = []
    for i, entry in enumerate(raw):
        if not isinstance(entry, dict) or "comm" not in entry:
            raise _fail(f"comm[{i}]", f"expected a table with comm (and dropout), got {entry!r}")
        extra = set(entry) - {"comm", "dropout"}
        if extra:
            raise _fail(f"comm[{i}].{sorted(extra)[0]}", "unknown key (comm, dropout)")
        try:
            out.append(Comm.of(entry["comm"], entry.get("dropout")))
        except ValueError as exc:
            raise _fail(f"comm[{i}]", str(exc)) from None
    if len(set(out)) != len(out):
        raise _fail("comm", "a comm condition is listed twice")
    return out


TOP_KEYS = (
    "preset",
    "methods",
    "reference",
    "seeds",
    "maps",
    "eval_seed",
    "episodes",
    "comm",
    "metrics",
    "base",
    "grid",
    "conditions",
    "paper",
    "deep_steps",
    "deep_config",
)
"""Every key a study file may hold."""

DEEP_KEYS = ("deep_steps", "deep_config")
"""The keys of a study's deep methods (as :class:`~stigmarl.experiments.protocol.Protocol`'s):
``deep_steps``, the agent-steps each trains on per seed (default the learners' 2,000,000),
and ``deep_config``, learner keys by method (``[deep_config.ippo]``)."""


def _deep(data: dict, methods: list[str]) -> dict[str, Any]:
    """The deep keys of a study (:data:`DEEP_KEYS`), checked as a protocol's; empty when no
    method of the study is deep (and then a deep key is refused: it changes nothing)."""
    deep = [m for m in methods if get_method(m).deep]
    if not deep:
        for key in DEEP_KEYS:
            if key in data:
                raise _fail(
                    key,
                    f"no method of the study is deep (methods: {', '.join(methods)}); "
                    "it changes nothing",
                )
        return {}
    steps = _int(data, "deep_steps", Protocol.deep_steps, 1, MAX_DEEP_STEPS)
    unused = f"is not a deep method of the study ({', '.join(deep)}); it changes nothing"
    config = check_deep_config(data.get("deep_config", {}), deep, unused)
    return {"deep_steps": steps, "deep_config": config}


PAPER_TABLES = ("table4",)
"""Paper tables a study's ``[paper]`` section may set its numbers against."""
PAPER_KEYS = ("table", "beats", "on")


def _paper(data: dict, methods: list[str], reference: str, metrics: list[str]) -> dict | None:
    """The ``[paper]`` section: ``table`` (the paper table, :data:`PAPER_TABLES`), ``beats``
    (methods the paper says the reference beats) and ``on`` (the metrics of that claim,
    default coverage and victims found)."""
    raw = data.get("paper")
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise _fail("paper", f"expected a table (table, beats, on), got {raw!r}")
    for key in raw:
        if key not in PAPER_KEYS:
            raise _fail(f"paper.{key}", f"unknown key (choose from {', '.join(PAPER_KEYS)})")
    table = raw.get("table")
    if table not in PAPER_TABLES:
        raise _fail("paper.table", f"expected one of {', '.join(PAPER_TABLES)}, got {table!r}")
    others = [m for m in methods if m != reference]
    named = {f"paper.{k}": v for k, v in raw.items()}
    beats = _names(named, "paper.beats", tuple(others))
    on = _names(named, "paper.on", tuple(metrics), ["coverage_pct", "victims_pct"])
    return {"table": table, "beats": beats, "on": on}


def parse_study(data: dict[str, Any], name: str = "study") -> Study:
    """Validate a study file's content and build its conditions and jobs.

    Raises :class:`ConfigError` with one line, ``<key>: <reason>``, for the first problem.
    """
    for key in data:
        if key not in TOP_KEYS:
            raise _fail(key, f"unknown key (choose from {', '.join(TOP_KEYS)})")
    preset = data.get("preset", "paper")
    if preset not in PRESETS:
        raise _fail("preset", f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    methods = _names(data, "methods", method_names())
    reference = data.get("reference")
    if reference not in methods:
        raise _fail("reference", f"{reference!r} is not among the methods ({', '.join(methods)})")
    learned = [m for m in methods if get_method(m).learned]  # (tabular: TrainConfig's keys)
    trained = [m for m in methods if get_method(m).learned or get_method(m).deep]
    deep = _deep(data, methods)
    base = _config_table(data.get("base", {}), "base", allow_episodes=False)
    grid = _config_table(data.get("grid", {}), "grid")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise _fail(f"grid.{key}", f"expected a non-empty list of values, got {values!r}")
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            raise _fail(f"grid.{key}", f"a value is listed twice in {values!r}")
    explicit = data.get("conditions", [])
    if not isinstance(explicit, list):
        raise _fail("conditions", f"expected a list of tables, got {explicit!r}")
    explicit = [_condition_table(c, f"conditions[{i}]") for i, c in enumerate(explicit)]
    labels = [c[LABEL] for c in explicit if LABEL in c]
    if len(set(labels)) != len(labels):
        raise _fail("conditions", f"a label is given twice in {labels!r}")
    for i, cond in enumerate(explicit):
        if not set(cond) - {LABEL}:
            raise _fail(f"conditions[{i}]", "an empty condition (set at least one key)")
        if set(cond) != set(explicit[0]):
            raise _fail(
                f"conditions[{i}]",
                f"sets {', '.join(sorted(cond))} but conditions[0] sets "
                f"{', '.join(sorted(explicit[0]))} (every condition sets the same keys)",
            )
        both = sorted(set(cond) & set(grid))
        if both:
            raise _fail(f"conditions[{i}].{both[0]}", "also a grid key (set it in one place)")
    cond_keys = sorted(explicit[0], key=lambda k: k != LABEL) if explicit else []
    placed = [("base", k) for k in base] + [("grid", k) for k in grid]
    placed += [("conditions", k) for k in cond_keys]
    for where, key in placed + ([("", "episodes")] if "episodes" in data else []):
        if key in _TRAIN_KEYS and not learned:
            learners = " (a deep learner's keys go in deep_config)" if deep else ""
            raise _fail(
                f"{where}.{key}" if where else key,
                f"a training key, and no method of the study is learned (tabular Q; "
                f"methods: {', '.join(methods)}); it changes nothing{learners}",
            )
        if key in METHOD_OPTIONS and not any(key in get_method(m).options for m in methods):
            readers = [m for m in method_names() if key in get_method(m).options]
            raise _fail(
                f"{where}.{key}",
                f"no method of the study reads it (read by: {', '.join(readers) or 'none'}); "
                "it changes nothing",
            )
    metrics = _names(data, "metrics", METRIC_NAMES + FAULT_METRICS, list(DEFAULT_METRICS))
    paper = _paper(data, methods, reference, metrics)
    spec = {
        "preset": preset,
        "methods": methods,
        "reference": reference,
        "seeds": _int(data, "seeds", 3, 1, MAX_RUN_SEEDS),  # (the CLI's --seeds, --maps,
        "maps": _int(data, "maps", 10, 1, MAX_EVAL_MAPS),  # --seed ranges)
        "eval_seed": _int(data, "eval_seed", 0, 0, MAX_SEED),
        "episodes": _int(data, "episodes", TrainConfig().episodes, 1, MAX_EPISODES),
        "comm": [c.as_dict() for c in _comms(data)],
        "metrics": metrics,
        "base": base,
        "grid": grid,
        "conditions": explicit,
    }
    if paper is not None:  # (only when given: an older study keeps its study_hash)
        spec["paper"] = paper
    spec.update(deep)  # (only with a deep method: so too, a study without one keeps its hash)
    factors = (*grid, *cond_keys)
    points = [dict(zip(grid, combo, strict=True)) for combo in itertools.product(*grid.values())]
    config_points = [{**c, **p} for c in (explicit or [{}]) for p in points]
    comms = [Comm.of(c["comm"], c["dropout"]) for c in spec["comm"]]
    n = len(config_points) * len(comms)
    width = len(str(n - 1))
    conditions: list[Condition] = []
    planned: list[Job] = []
    for point in config_points:
        values = {k: point[k] for k in factors}
        env, tc = _configs(spec, point, values)
        for comm in comms:
            if comm.local:  # (global-comm runs leave the link keys out: no link can fail)
                try:
                    check_comm_keys(env, comm)
                except ValueError as exc:
                    raise ConfigError(f"{exc} (in the condition {_where(values)})") from None
            evals = plan_jobs(
                env,
                tc,
                learned=trained,
                seeds=spec["seeds"],
                maps=spec["maps"],
                eval_seed=spec["eval_seed"],
                evals=[(m, comm) for m in methods],
                **deep,
            )
            planned.extend(evals)
            conditions.append(
                Condition(
                    f"c{len(conditions):0{width}d}",
                    values,
                    comm,
                    env,
                    tc,
                    tuple(j for j in evals if j.kind == "eval"),
                )
            )
    _check_links_can_fail(conditions)
    base_env, base_train = _configs(spec, {}, {})
    defaults = {
        k: getattr(base_env if k in _ENV_KEYS else base_train, k) for k in factors if k != LABEL
    }
    return Study(name, spec, factors, tuple(conditions), _distinct(planned), defaults)


def _check_links_can_fail(conditions: list[Condition]) -> None:
    """Refuse link, delay or corruption keys in a study without a local-comm condition
    (global comm has no links, so they would change nothing), as ``run`` refuses them."""
    if any(c.comm.local for c in conditions):
        return
    for cond in conditions:
        keys = local_comm_keys_set(cond.env)
        if keys:
            raise ConfigError(
                f'{keys[0]}: needs a local-comm condition (comm = [{{ comm = "local" }}]); every '
                f"condition of this study is global comm, where no link can fail (in the condition "
                f"{_where(cond.values)})"
            )


def _where(values: dict) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in values.items()) or "the base"


def _configs(spec: dict, point: dict, values: dict) -> tuple[EnvConfig, TrainConfig]:
    """The env and training configs of one condition (its type errors name the condition)."""
    merged = {"episodes": spec["episodes"], **spec["base"], **point}
    env_vals = {k: v for k, v in merged.items() if k in _ENV_KEYS}
    train_vals = {k: v for k, v in merged.items() if k in _TRAIN_KEYS}
    where = _where(values)
    try:
        return resolve_env(spec["preset"], None, env_vals), TrainConfig(**train_vals)
    except (ConfigError, ValueError) as exc:
        raise ConfigError(f"{exc} (in the condition {where})") from None


def _distinct(jobs: list[Job]) -> tuple[Job, ...]:
    """Each job once (the first of equal keys), training jobs first, order kept."""
    seen: dict[str, Job] = {}
    for job in [j for j in jobs if j.kind == "train"] + [j for j in jobs if j.kind != "train"]:
        seen.setdefault(job.key, job)
    return tuple(seen.values())


def load_study(path: str | Path) -> Study:
    """Read and validate a study file (:func:`parse_study`); its name is the file's stem."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"study: cannot read {p}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:  # (its message would quote the file's bytes)
        raise ConfigError(f"study: {p}: not a UTF-8 TOML file") from None
    try:
        data = parse_toml(text)
    except ValueError as exc:  # (a TOMLDecodeError, or nested too deeply)
        raise ConfigError(f"study: {p} is not valid TOML: {exc}") from None
    return parse_study(data, p.stem)


# ---------------------------------------------------------------------- running
@dataclass(frozen=True)
class StudyResult:
    """Outcome of :func:`run_study`."""

    out: Path
    jobs: int
    reused: int
    failed: list[dict[str, Any]]
    seconds: float


def _cell(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def episode_columns(study: Study, metrics: Sequence[str] = ()) -> tuple[str, ...]:
    """Columns of a study's ``episodes.csv``: the condition, its factors, the run's
    :data:`~stigmarl.evaluation.RECORD_COLUMNS`, and the fault-model ``metrics`` that any of
    its conditions records."""
    return ("condition", *study.factors, *RECORD_COLUMNS, *metrics)


def _write_episodes(study: Study, out: Path) -> list[dict[str, Any]]:
    """Write ``episodes.csv`` (every condition's runs, condition order) and return its rows.
    A condition without a fault metric another has leaves its cells empty."""
    headers = {}
    for cond in study.conditions:
        for job in cond.evals:
            path = out / "jobs" / job.key / "episodes.csv"
            with path.open(newline="") as fh:
                headers[job.key] = next(csv.reader(fh))
    extra = [k for k in FAULT_METRICS if any(k in h for h in headers.values())]
    run_columns = [*RECORD_COLUMNS, *extra]
    text = io.StringIO()
    text.write(",".join(episode_columns(study, extra)) + "\n")
    records: list[dict[str, Any]] = []
    for cond in study.conditions:
        prefix = io.StringIO()
        csv.writer(prefix, lineterminator="").writerow(
            [cond.id, *(_cell(v) for v in cond.values.values())]
        )
        for job in cond.evals:
            path = out / "jobs" / job.key / "episodes.csv"
            if headers[job.key] == run_columns:  # as it is
                for line in path.read_text().splitlines()[1:]:
                    text.write(f"{prefix.getvalue()},{line}\n")
            else:
                with path.open(newline="") as fh:
                    for row in csv.DictReader(fh):
                        line = io.StringIO()
                        csv.writer(line, lineterminator="").writerow(
                            [row.get(c, "") for c in run_columns]
                        )
                        text.write(f"{prefix.getvalue()},{line.getvalue()}\n")
            records.extend(
                {"condition": cond.id, **cond.values, **rec} for rec in _read_records(path)
            )
    atomic_write_text(out / "episodes.csv", text.getvalue())
    return records


TIMING_COLUMNS = (
    "key",
    "kind",
    "method",
    "cells",
    "drones",
    "steps",
    "episodes",
    "seconds",
    "seconds_per_episode",
)


def job_episodes(job: Job, env: EnvConfig) -> int:
    """The episodes ``job`` runs on ``env`` (its condition's): an evaluation its ``maps``, a
    tabular training its ``episodes``, a deep training its iterations of ``num_envs`` worlds
    (each learner runs ``total_steps`` rounded up to whole iterations of ``max_steps x
    num_envs x n_drones`` agent-steps). A unit of cost for ``timing.csv`` and :func:`dry_run`."""
    if job.kind != "train":
        return job.spec["maps"]
    hyper = job.spec["train"]
    if not get_method(job.method).deep:
        return hyper["episodes"]
    worlds = hyper["num_envs"]
    iterations = -(-hyper["total_steps"] // iteration_steps(env, worlds))
    return iterations * worlds


def _job_envs(study: Study) -> dict[str, tuple[EnvConfig, str]]:
    """Job key -> the env of the first condition that has the job, and that condition's id."""
    of: dict[str, tuple[EnvConfig, str]] = {}
    for cond in study.conditions:
        for job in cond.evals:
            for key in (job.key, *job.depends):
                of.setdefault(key, (cond.env, cond.id))
    return of


def _write_timing(study: Study, out: Path, run: JobRun) -> float:
    """``timing.csv``: wall seconds of each job, from the call that ran it (a job finished
    by a version that kept no ``wall_times.json`` has no row), and
    ``timing.png`` (:func:`~stigmarl.analysis.study.write_timing_figure`); returns the fitted
    cost exponent. Neither file is one of the byte-identical outputs. A job's ``episodes``
    are :func:`job_episodes` (a deep training's: world-episodes of its iterations)."""
    from stigmarl.analysis.study import write_timing_figure

    env_of = _job_envs(study)
    rows = []
    for job in study.jobs:
        if job.key not in run.times.jobs:
            continue
        env = env_of[job.key][0]
        episodes = job_episodes(job, env)
        sec = run.times.jobs[job.key]
        values = (job.key, job.kind, job.method, env.height * env.width, env.n_drones)
        values += (env.max_steps, episodes, sec, sec / episodes)
        rows.append(dict(zip(TIMING_COLUMNS, values, strict=True)))
    lines = [",".join(TIMING_COLUMNS)]
    lines += [",".join(str(r[c]) for c in TIMING_COLUMNS) for r in rows]
    atomic_write_text(out / "timing.csv", "\n".join(lines) + "\n")
    return write_timing_figure(out, rows)


def check_out(study: Study, out: str | Path) -> None:
    """:class:`ConfigError` if ``out`` holds a study whose hash differs from ``study``'s (or
    a run that is not a study); nothing is read but its ``manifest.json``."""
    manifest = Path(out) / "manifest.json"
    if not manifest.is_file():
        return
    try:
        old = parse_json(manifest.read_text())
    except ValueError:
        raise ConfigError(f"--out: {manifest} is not valid JSON") from None
    if not isinstance(old, dict) or old.get("format") != FORMAT:
        raise ConfigError(f"--out: {out} holds a run that is not a study")
    if old.get("study_hash") != study.study_hash:
        raise ConfigError(
            f"--out: {out} holds another study (study_hash {old.get('study_hash')}, "
            f"this one {study.study_hash})"
        )


def run_study(study: Study, out: str | Path, options: RunOptions) -> StudyResult:
    """Run (or resume) ``study`` into ``out``: the jobs (:func:`~stigmarl.experiments.runner.
    run_jobs`), then ``episodes.csv``, ``summary.csv``, ``comparisons.csv``, the figures and
    the report (:mod:`stigmarl.analysis.study`), and ``timing.csv`` / ``run_info.json``.

    Everything but ``timing.csv``, ``timing.png``, ``run_info.json``, ``wall_times.json`` and
    a deep model's TensorBoard events is byte-identical whatever the workers, the backend or
    the resumes (the report's metadata holds only what the study fixes).
    """
    from stigmarl.analysis.study import write_study_analysis

    out = Path(out)
    check_out(study, out)

    def assemble(run: JobRun) -> None:
        t0 = time.perf_counter()
        records = _write_episodes(study, out)
        meta = {  # the report's metadata: the same in every run of the study
            "study": study.name,
            "study_hash": study.study_hash,
            "stigmarl": __version__,
            "jobs": len(study.jobs),
        }
        write_study_analysis(out, study, records, meta)
        exponent = _write_timing(study, out, run)
        meta["cost_exponent"] = exponent if math.isfinite(exponent) else None  # (JSON: no NaN)
        meta["jobs_reused"] = run.reused
        meta["backend"] = options.backend
        meta["workers"] = options.workers or "every core"
        meta["wall_time"] = {
            **run.phases,
            "analysis_seconds": time.perf_counter() - t0,
            "total_seconds": run.times.record(),
        }
        meta["wall_time"].update(run.times.summary())
        atomic_write_text(out / "run_info.json", _dumps(meta))

    start = time.perf_counter()
    run = run_jobs(list(study.jobs), out, study.header(), options, assemble)
    return StudyResult(out, len(study.jobs), run.reused, run.failed, time.perf_counter() - start)


# ---------------------------------------------------------------------- dry run
CALIBRATION_STEPS = 50
"""Steps of each calibration episode (the estimate scales them to ``max_steps``)."""
CALIBRATION_TRIALS = 3
CALIBRATION_MIN_SECONDS = 0.2
"""Timed runs of each length; the fastest counts (other load on the machine only adds)."""


@dataclass(frozen=True)
class DryRun:
    """What :func:`dry_run` found: job counts and an estimated CPU time."""

    jobs: int
    cached: int
    cpu_seconds: float
    """Estimated single-core seconds of the jobs that would run."""
    per_condition: dict[str, int] = field(default_factory=dict)
    """New jobs per condition id (a shared job counts for its first condition)."""


def _shortened(env: EnvConfig, steps: int) -> EnvConfig:
    """``env`` with at most ``steps`` steps an episode (more when its message delay needs
    them: ``comm_delay + comm_delay_jitter + 1``), a failure schedule's steps scaled to them
    (rounded up, at least 1), so that its drones fail as far into the episode."""
    n = min(env.max_steps, max(steps, env.comm_delay + env.comm_delay_jitter + 1))
    schedule = tuple((max(1, -(-s * n // env.max_steps)), d) for s, d in env.failure_schedule)
    return env.replace(max_steps=n, failure_schedule=schedule)


def _episode_seconds(
    method: str, env: EnvConfig, deep: dict[str, Any] | None = None, comm: Comm | None = None
) -> tuple[float, float]:
    """``(fixed, per_episode)`` estimated seconds of a job of ``method`` on ``env``: without
    ``comm`` its training job (tabular or, with ``deep``, its learner config, a deep one: the
    training job's ``train``), with ``comm`` an evaluation job in that comm (a learned or deep
    method's with a model trained for one unit first, untimed).

    A run of ``n`` units of ``CALIBRATION_STEPS``-step episodes is taken to cost ``fixed + n
    u``: a unit is an episode (a training episode, or an evaluation episode on one map) or,
    for a deep training, an iteration (``num_envs`` episodes, with ``learning_starts`` 1 so
    that every step updates, as nearly all of a full run's do). ``u`` is the difference
    between runs of ``1 + k`` and of 1 units over ``k``, with ``k`` = 4, 16, 64 until the
    difference exceeds ``CALIBRATION_MIN_SECONDS`` (short runs drown in timer noise), each run
    the fastest of ``CALIBRATION_TRIALS``; ``per_episode`` is ``u`` per episode, scaled to
    ``max_steps``. A first, untimed run compiles the kernels. A deep training job's ``fixed``
    also holds the start of the interpreter it runs in (:func:`~stigmarl.experiments.
    deep_job.start_seconds`)."""
    import tempfile

    from stigmarl.deep import load_model as load_deep_model
    from stigmarl.evaluation import evaluate
    from stigmarl.training import load_model, train

    row = get_method(method)
    short = _shortened(env, CALIBRATION_STEPS)
    episodes_per_unit = 1 if deep is None or comm is not None else deep["num_envs"]

    def trained(units: int, folder: Path) -> None:  # (in the world training runs in)
        world = without_faults(short)
        if deep is not None:
            learner = row.learner_module()
            steps = units * iteration_steps(world, deep["num_envs"])
            starts = {"learning_starts": 1} if "learning_starts" in deep else {}
            config = learner.Config(**{**deep, **starts, "total_steps": steps})
            learner.train(method, 0, world, config, folder, force=True)
        else:
            tc = TrainConfig(episodes=units, checkpoint_every=units)
            train(method, 0, world, tc, folder, force=True)

    with tempfile.TemporaryDirectory() as models:
        model = None
        if comm is not None and row.trained:  # what the evaluation runs: a model, any
            trained(1, Path(models) / "m")
            load = load_deep_model if row.deep else load_model
            model = load(Path(models) / "m")

        def run(units: int, folder: Path) -> None:
            if comm is None:
                trained(units, folder)
            else:
                evaluate(method, short, model=model, maps=units, seeds=[0], comm=comm)

        def timed(units: int) -> float:
            best = float("inf")
            for _ in range(CALIBRATION_TRIALS):
                with tempfile.TemporaryDirectory() as tmp:
                    t0 = time.perf_counter()
                    run(units, Path(tmp) / "m")
                    best = min(best, time.perf_counter() - t0)
            return best

        timed(1)  # compiles the kernels of a first call
        one = timed(1)
        for k in (4, 16, 64):
            extra = timed(1 + k) - one
            if extra > CALIBRATION_MIN_SECONDS:
                break
    per_unit = max(0.0, extra) / k
    per_episode = per_unit / episodes_per_unit * env.max_steps / short.max_steps
    # a deep training job runs in a fresh interpreter (deep_job), which starts on top
    start = start_seconds(row) if comm is None and deep is not None and in_child(row) else 0.0
    return max(0.0, one - per_unit) + start, per_episode


def dry_run(
    study: Study,
    out: str | Path,
    calibrate: Callable[..., tuple[float, float]] = _episode_seconds,
) -> DryRun:
    """Count the jobs ``out`` already holds (:func:`~stigmarl.experiments.runner.verify_job`)
    and estimate the CPU time of the rest from ``calibrate(method, env, deep, comm)``,
    ``(fixed, per_episode)`` seconds (:func:`_episode_seconds`), once per kind of job,
    method, world it runs in, comm and, for a deep method, learner config ``deep`` (else
    None): a training job's world is its condition's without the fault keys, in global
    comm (``comm`` None), an evaluation job's its condition's (without the link keys in
    global comm) in the job's comm. A job costs ``fixed`` plus ``per_episode`` times its
    :func:`job_episodes`. Runs no job and changes nothing."""
    out = Path(out)
    status, _ = _check_jobs(list(study.jobs), out / "jobs") if (out / "jobs").is_dir() else ({}, [])
    env_of = _job_envs(study)
    hyper = {j.key: j.spec["train"] for j in study.jobs if j.kind == "train"}
    cost: dict[tuple[str, str, str], tuple[float, float]] = {}
    seconds = 0.0
    per_condition = {c.id: 0 for c in study.conditions}
    for job in study.jobs:
        if job.key in status:
            continue
        env, first = env_of[job.key]
        deep = None
        if get_method(job.method).deep:  # its learner config, from its training job
            deep = hyper[job.key if job.kind == "train" else job.depends[0]]
        comm = None if job.kind == "train" else job.comm
        world = without_faults(env) if comm is None else env
        if comm is not None and not comm.local:
            world = without_faults(env, LOCAL_COMM_KEYS)  # (no link to fail)
        where = None if comm is None else comm.as_dict()
        probe = (job.method, world.to_json(), json.dumps([deep, where], sort_keys=True))
        if probe not in cost:
            cost[probe] = calibrate(job.method, world, deep, comm)
        fixed, per_episode = cost[probe]
        seconds += fixed + per_episode * job_episodes(job, env)
        per_condition[first] += 1
    return DryRun(len(study.jobs), len(status), seconds, per_condition)
