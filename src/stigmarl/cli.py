"""The ``stigmarl`` command.

Bad input (an unknown key, a bad value, a malformed map file, a missing or mismatched model,
a file that cannot be read or written) ends with one line on stderr, ``stigmarl: error:
<what>: <reason>``, and exit code 2; nothing already written is overwritten. Every integer
flag has a range (:data:`FLAG_RANGES`). An unexpected internal error prints one line and the
file its full traceback was written to, and exits 1. ``train``, ``evaluate``, ``reproduce``,
``study``, ``replay`` and ``run --out`` hold a lock on their output
(:func:`stigmarl.io.folder_lock`): a second writer is refused.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from stigmarl import __version__, _jitcache
from stigmarl.config import (
    MAX_EPISODES,
    MAX_EVAL_MAPS,
    MAX_RUN_SEEDS,
    MAX_SEED,
    PRESETS,
    ConfigError,
    EnvConfig,
    check_fits,
    load_config,
    local_comm_keys_set,
    parse_overrides,
)
from stigmarl.config import resolve_config as _resolve_env
from stigmarl.io import folder_lock, is_empty_folder, parse_json
from stigmarl.seeding import stream
from stigmarl.sim.comm import COMM_MODES, Comm
from stigmarl.sim.maps import generate_world

__all__ = ["main"]


class UsageError(Exception):
    """Bad command-line input; reported as one line with exit code 2."""


FLAG_RANGES: dict[str, tuple[int, int]] = {
    "--seed": (0, MAX_SEED),
    "--run-seed": (0, MAX_SEED),
    "--map-index": (0, MAX_EVAL_MAPS - 1),
    "--maps": (1, MAX_EVAL_MAPS),
    "--seeds": (1, MAX_RUN_SEEDS),
    "--episodes": (1, MAX_EPISODES),
    "--checkpoint-every": (1, MAX_EPISODES),
    "--steps": (1, 10**12),
    "--workers": (1, 1024),
    "--every": (1, 10**9),
    "--cell-px": (1, 64),
}
"""The range of every integer flag (inclusive); a value outside is one line and exit 2.
Flags whose sensible bound depends on the config (runs x steps, frame size) are checked
again once the config is known."""

MAX_CURVE_BYTES = 4 * 2**30
"""Largest coverage-curve table an evaluation may keep (runs x steps float64)."""


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (``--flag: reason``), not a usage block."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(message.removeprefix("argument "))


def _int_flag(flag: str):
    lo, hi = FLAG_RANGES[flag]

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {_short(text)}") from None
        if value < lo:
            bound = "non-negative" if lo == 0 else f">= {lo}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        if value > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi:,}, got {_short(value)}")
        return value

    parse.__name__ = "integer"
    return parse


def _fps(text: str) -> float:
    # the range depends on the format (stigmarl.replay.check_fps, once --out is known)
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {_short(text)}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {value}")
    return value


def _short(value: object, limit: int = 40) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------- parser
def _parser() -> argparse.ArgumentParser:
    from stigmarl.methods import deep_methods, learned_methods, method_names, rule_methods

    METHODS, RULE_METHODS = method_names(), rule_methods()
    LEARNED_METHODS = learned_methods() + deep_methods()

    p = _Parser(
        prog="stigmarl",
        description="Swarm-drone search and rescue with virtual pheromones and MARL.",
    )
    p.add_argument("--version", action="version", version=f"stigmarl {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="one episode of rule-based methods on an evaluation map")
    run.add_argument("--method", default="random", help=f"{', '.join(RULE_METHODS)} or 'all'")
    _add_config_args(run)
    run.add_argument("--seed", type=_int_flag("--seed"), default=0, help="root seed (default 0)")
    run.add_argument(
        "--map-index",
        type=_int_flag("--map-index"),
        default=0,
        help="evaluation map index under the seed (default 0)",
    )
    _add_comm_args(run)
    run.add_argument("--out", type=Path, help="write config.json, metrics.json, curves.csv here")
    run.add_argument("--force", action="store_true", help="overwrite files in a non-empty --out")
    run.add_argument("--json", action="store_true", help="print metrics as JSON lines")

    tr = sub.add_parser(
        "train", help="train tabular Q-learning (SPEC §8) or a deep learner, with checkpoints"
    )
    tr.add_argument("--method", required=True, help=", ".join(LEARNED_METHODS))
    tr.add_argument(
        "--seed",
        type=_int_flag("--seed"),
        default=0,
        help="root seed of the run: the run seed (run_seed) of the trained model's "
        "evaluation runs (default 0)",
    )
    tr.add_argument(
        "--episodes", type=_int_flag("--episodes"), help="training episodes (default 5000)"
    )
    tr.add_argument(
        "--checkpoint-every",
        type=_int_flag("--checkpoint-every"),
        help="episodes between checkpoints (500); iterations for a deep method (10)",
    )
    tr.add_argument(
        "--steps",
        type=_int_flag("--steps"),
        help="agent-steps to train a deep method on (its total_steps; default 2,000,000)",
    )
    _add_config_args(tr, preset_default=None)
    tr.add_argument("--out", type=Path, required=True, help="output folder")
    tr.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    tr.add_argument("--force", action="store_true", help="start over in a non-empty --out")

    ev = sub.add_parser("evaluate", help="evaluation on the evaluation maps (SPEC §10)")
    ev.add_argument("--method", required=True, help=", ".join(METHODS))
    ev.add_argument("--model", type=Path, help="trained model folder (learned methods)")
    ev.add_argument(
        "--maps", type=_int_flag("--maps"), default=30, help="evaluation maps (default 30)"
    )
    _add_eval_seed(ev)
    ev.add_argument(
        "--seeds",
        type=_int_flag("--seeds"),
        help="number of run seeds (policy seeds 0 .. N - 1) of a rule-based method "
        "(default 1); a learned method's run seed is its model's training "
        "seed",
    )
    _add_config_args(ev, preset_default=None)
    _add_comm_args(ev)
    ev.add_argument("--out", type=Path, required=True, help="output folder")
    ev.add_argument("--force", action="store_true", help="overwrite files in a non-empty --out")

    rp = sub.add_parser("reproduce", help="run the paper protocol: tables, figures, report")
    rp.add_argument("--preset", default="paper", help="paper, quick, smoke, deep or deep-quick")
    rp.add_argument("--config", type=Path, help="TOML file of env, training and protocol keys")
    rp.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one key (repeatable)",
    )
    rp.add_argument("--out", type=Path, help="output folder (default results/PRESET)")
    rp.add_argument(
        "--workers", type=_int_flag("--workers"), help="parallel jobs (default: every core)"
    )
    rp.add_argument("--backend", default="local", choices=["local", "ray"])
    rp.add_argument("--ray-address", help="HOST:PORT of a running Ray cluster (--backend ray)")
    rp.add_argument(
        "--resume",
        action="store_true",
        help="reuse the finished jobs in --out (each checked against the sha256 in its "
        "done.json; a damaged one runs again)",
    )
    rp.add_argument(
        "--verify-only",
        action="store_true",
        help="with --resume: check every finished job against the sha256 in its done.json, "
        "list the damaged ones and change nothing",
    )

    st = sub.add_parser("study", help="run a study file: a grid of conditions, statistics, report")
    st.add_argument("file", type=Path, help="study TOML file (see studies/)")
    st.add_argument("--out", type=Path, help="output folder (default results/studies/STEM)")
    st.add_argument(
        "--workers", type=_int_flag("--workers"), help="parallel jobs (default: every core)"
    )
    st.add_argument("--backend", default="local", choices=["local", "ray"])
    st.add_argument("--ray-address", help="HOST:PORT of a running Ray cluster (--backend ray)")
    st.add_argument(
        "--resume", action="store_true", help="reuse the finished (verified) jobs in --out"
    )
    st.add_argument(
        "--dry-run",
        action="store_true",
        help="print the conditions, the jobs (new and cached) and an estimated CPU time; "
        "run nothing",
    )

    rl = sub.add_parser(
        "replay",
        help="re-simulate one evaluation run as a GIF, MP4 or HTML replay (and an .npz record)",
    )
    rl.add_argument("--method", required=True, help=", ".join(METHODS))
    rl.add_argument("--model", type=Path, help="trained model folder (learned methods)")
    rl.add_argument(
        "--map-index",
        type=_int_flag("--map-index"),
        default=0,
        help="evaluation map index, 0 .. MAPS - 1 (default 0)",
    )
    rl.add_argument(
        "--maps",
        type=_int_flag("--maps"),
        default=30,
        help="evaluation maps of the run's protocol (30): the range of --map-index",
    )
    rl.add_argument(
        "--seed", type=_int_flag("--seed"), default=0, help="root seed of the evaluation (0)"
    )
    rl.add_argument(
        "--run-seed",
        type=_int_flag("--run-seed"),
        help="the run's seed: policy seed of a rule-based method (default 0); a "
        "learned method's is its model's training seed",
    )
    _add_config_args(rl, preset_default=None)
    _add_comm_args(rl)
    rl.add_argument(
        "--every",
        type=_int_flag("--every"),
        help="keep the fields (and GIF/MP4 frames) every K steps (default: by "
        "format: mp4 1, gif max_steps/250, html by size)",
    )
    rl.add_argument(
        "--cell-px", type=_int_flag("--cell-px"), help="GIF/MP4 pixels per cell (default by grid)"
    )
    rl.add_argument("--fps", type=_fps, help="GIF/MP4 frames per second (gif 10, mp4 20)")
    rl.add_argument(
        "--fields-dtype",
        default="uint8",
        choices=["uint8", "float32"],
        help="fields in the .npz record (default uint8 on the per-layer scale)",
    )
    rl.add_argument(
        "--out",
        type=Path,
        required=True,
        help="FILE.gif, FILE.mp4 or FILE.html; the record goes to FILE.npz",
    )
    rl.add_argument("--force", action="store_true", help="overwrite existing output files")

    show = sub.add_parser("config", help="print the resolved config as JSON")
    _add_config_args(show)

    mp = sub.add_parser("map", help="print a generated (or the configured) map as text")
    _add_config_args(mp)
    _add_eval_seed(mp)
    mp.add_argument(
        "--map-index",
        type=_int_flag("--map-index"),
        default=0,
        help="which evaluation map of that seed (default 0)",
    )
    return p


def _add_eval_seed(p: argparse.ArgumentParser) -> None:
    """``--seed``, the evaluation's root seed (``evaluate`` and ``map`` name the same maps)."""
    p.add_argument(
        "--seed", type=_int_flag("--seed"), default=0, help="root seed of the evaluation (0)"
    )


def _add_config_args(p: argparse.ArgumentParser, preset_default: str | None = "paper") -> None:
    p.add_argument("--preset", default=preset_default, help=f"one of {', '.join(PRESETS)}")
    p.add_argument("--config", type=Path, help="TOML file of config keys")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config key (repeatable)",
    )


def _add_comm_args(p: argparse.ArgumentParser) -> None:
    # validated together into one Comm by _parse_comm (one line and exit 2 when bad)
    p.add_argument("--comm", default="global", help=f"{' or '.join(COMM_MODES)} (default global)")
    p.add_argument(
        "--dropout", default="0", help="local-comm link failure probability in [0, 1] (default 0)"
    )


def _parse_comm(args: argparse.Namespace) -> None:
    """Replace ``--comm`` and ``--dropout`` by one :class:`Comm` in ``args.comm``."""
    try:
        dropout: object = float(args.dropout)
    except ValueError:
        dropout = args.dropout  # not a number: Comm says so
    try:
        args.comm = Comm(args.comm, dropout)
    except ValueError as exc:
        raise UsageError(f"--{exc}") from None  # "comm: ..." / "dropout: ..." name the flag
    del args.dropout


# ---------------------------------------------------------------------- config
def _split_config(
    args: argparse.Namespace,
    train_keys: Sequence[str] | None = None,
    base: EnvConfig | None = None,
) -> tuple[EnvConfig, dict[str, Any]]:
    """The env config and the training keys (``train_keys``, default the tabular
    :class:`~stigmarl.training.TrainConfig`'s), from --preset, --config and --set: the keys
    of the file and of --set over ``base`` (a model's or a resumed run's config) when neither
    --preset nor the file names a preset, else over that preset (``paper`` by default)."""
    if train_keys is None:  # (imported only then: it compiles the episode loop, which a
        from stigmarl.training import TrainConfig  # deep training never runs, at import)

        train_keys = TrainConfig.keys()
    train_keys = set(train_keys)
    file_values: dict[str, Any] = {}
    train_values: dict[str, Any] = {}
    if args.config is not None:
        file_values = load_config(args.config)
    overrides = parse_overrides(args.overrides)
    for source in (file_values, overrides):
        for key in [k for k in source if k in train_keys]:
            train_values[key] = source.pop(key)
    preset = file_values.pop("preset", None) or args.preset
    if preset is None and base is not None:
        return _resolve_env(base, None, {**file_values, **overrides}), train_values
    preset = preset or "paper"
    if preset not in PRESETS:
        raise ConfigError(f"preset: unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    return _resolve_env(preset, None, {**file_values, **overrides}), train_values


def _config(args: argparse.Namespace, base: EnvConfig | None = None) -> EnvConfig:
    cfg, train_values = _split_config(args, base=base)
    if train_values and args.command != "train":
        raise UsageError(f"{next(iter(train_values))}: a training key, only for 'train'")
    return cfg


def _recorded_config(out: Path, deep: bool) -> EnvConfig | None:
    """The env config of the run in ``out``, the base a ``--resume`` builds its config on:
    its checkpoint's, or the ``config.json`` of a run killed before its first checkpoint
    (None: neither)."""
    from stigmarl.checkpoints import ModelError

    if (out / "manifest.json").is_file():
        if deep:
            from stigmarl.deep.checkpoints import read_manifest
        else:
            from stigmarl.checkpoints import read_manifest
        values, where = read_manifest(out)["config"], "the checkpoint's config"
    elif (out / "config.json").is_file():
        try:
            values = parse_json((out / "config.json").read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise ModelError(f"--resume: {out / 'config.json'} is not valid JSON ({exc})") from None
        where = str(out / "config.json")
    else:
        return None
    try:
        return EnvConfig.from_dict(values)
    except (ValueError, TypeError) as exc:
        raise ModelError(f"--resume: {where} is not a valid config: {exc}") from None


def _check_out(out: Path, force: bool) -> None:
    """Refuse a non-empty ``--out`` (held under :func:`folder_lock`, which created it)."""
    if not is_empty_folder(out) and not force:
        raise UsageError(f"--out: {out} is not empty (use --force to overwrite its files)")


# ---------------------------------------------------------------------- run
def _cmd_run(args: argparse.Namespace) -> int:
    from stigmarl.methods import rule_methods

    cfg = _config(args)
    if args.method == "all":
        methods = list(rule_methods())
    elif args.method in rule_methods():
        methods = [args.method]
    else:
        raise UsageError(
            f"--method: {args.method!r} is not a rule-based method (available: "
            f"{', '.join(rule_methods())}, all; learned methods: train, then "
            "evaluate)"
        )
    check_fits(cfg, local=args.comm.local)
    if args.out is None:
        return _run_methods(args, cfg, methods)
    with folder_lock(args.out):
        _check_out(args.out, args.force)
        return _run_methods(args, cfg, methods)


def _run_methods(args: argparse.Namespace, cfg: EnvConfig, methods: list[str]) -> int:
    from stigmarl.evaluation import eval_world, run_streams
    from stigmarl.rollout import run_episode

    world = eval_world(cfg, args.seed, args.map_index)
    rows = []
    for method in methods:
        start = time.perf_counter()
        # the streams of evaluate's run (policy seed 0, this map): the same episode
        streams = run_streams(args.seed, 0, args.map_index)
        res = run_episode(
            cfg,
            world,
            method,
            policy_rng=streams.policy,
            comm_rng=streams.comm,
            comm=args.comm,
            fault_rngs=streams.faults,
        )
        wall = time.perf_counter() - start
        row = {  # (the seeds named as in a replay and in episodes.csv)
            "method": method,
            "eval_seed": args.seed,
            "run_seed": 0,
            "map_index": args.map_index,
            **args.comm.as_dict(),
            **res.metrics,
        }
        rows.append((row, res.coverage_curve, wall))
    _print_rows(rows, as_json=args.json, cfg=cfg)
    if args.out is not None:
        _write_run(args.out, cfg, rows)
    return 0


def _write_run(out: Path, cfg: EnvConfig, rows) -> None:
    from stigmarl.io import atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    cfg.save_json(out / "config.json")
    atomic_write_text(out / "metrics.json", json.dumps([r for r, _, _ in rows], indent=2) + "\n")
    lines = ["method,step,coverage_pct"]
    for row, curve, _ in rows:
        lines += [f"{row['method']},{t + 1},{v!r}" for t, v in enumerate(curve.tolist())]
    atomic_write_text(out / "curves.csv", "\n".join(lines) + "\n")
    print(f"wrote {out}/config.json, metrics.json, curves.csv")


def _print_rows(rows, as_json: bool, cfg: EnvConfig) -> None:
    from stigmarl.sim.metrics import metric_names

    if as_json:
        for row, _, _ in rows:
            print(json.dumps(row))
        return
    for row, _, wall in rows:
        print(
            f"{row['method']} (eval seed {row['eval_seed']}, map {row['map_index']}, "
            f"{_comm_text(Comm(row['comm'], row['dropout']), cfg)}, {wall * 1e3:.1f} ms)"
        )
        for key in metric_names(cfg):  # (the fault models' metrics when they are on)
            v = row[key]
            text = f"{v:.2f}" if isinstance(v, float) else "none" if v is None else str(v)
            print(f"  {key:<26} {text}")


# ---------------------------------------------------------------------- train
_TRAIN_FLAGS = {"episodes": "--episodes", "total_steps": "--steps"}
"""Training keys that have a flag of their own (besides ``--checkpoint-every``)."""


def _flags_into(train_values: dict[str, Any], flags: dict[str, int | None]) -> None:
    """Put the training flags given (``key: value``, None when not given) into
    ``train_values``; a key also set by ``--set`` or ``--config`` is refused."""
    for key, value in flags.items():
        if value is None:
            continue
        flag = _TRAIN_FLAGS.get(key, f"--{key.replace('_', '-')}")
        if key in train_values and train_values[key] != value:
            raise UsageError(
                f"{flag}: {key} is also set to {train_values[key]!r} (--set or --config); "
                "give it once"
            )
        train_values[key] = value


def _cmd_train(args: argparse.Namespace) -> int:
    from stigmarl.methods import deep_methods, get_method, learned_methods
    from stigmarl.progress import Progress

    LEARNED_METHODS = learned_methods() + deep_methods()

    if args.method not in LEARNED_METHODS:
        raise UsageError(
            f"--method: {args.method!r} is not a learned method "
            f"(choose from {', '.join(LEARNED_METHODS)})"
        )
    if args.resume and args.force:
        raise UsageError("--force: starts over, --resume continues: give one of them")
    row = get_method(args.method)
    if row.deep:
        return _train_deep(args, row)
    # (imported here: importing it compiles the episode loop, which a deep training never
    # runs, on a cold kernel cache: minutes and some hundred MB kept)
    from stigmarl.training import TrainConfig, resume_config, train

    if args.steps is not None:
        raise UsageError(f"--steps: for a deep method; {args.method!r} trains by --episodes")
    base = _recorded_config(args.out, deep=False) if args.resume else None
    cfg, train_values = _split_config(args, base=base)
    _check_global_comm(cfg)
    _flags_into(
        train_values, {"episodes": args.episodes, "checkpoint_every": args.checkpoint_every}
    )
    unknown = [k for k in train_values if k not in TrainConfig.keys()]
    if unknown:  # pragma: no cover - routing only sends known keys here
        raise UsageError(f"{unknown[0]}: unknown training key")
    # a resumed run keeps its own recorded settings (total included) unless given here
    tc = resume_config(args.out, train_values) if args.resume else TrainConfig(**train_values)
    check_fits(cfg, q_tables=1 if tc.q_sharing == "shared" else cfg.n_drones)
    bar = Progress(tc.episodes, f"train {args.method} seed {args.seed}", unit="ep", from_first=True)

    def on_episode(e: int, row: tuple) -> None:
        if bar.done == 0 and e > 0:  # (resumed: the first episode of this process)
            bar.start_from(e)
        bar.update()

    res = train(
        args.method,
        args.seed,
        cfg,
        tc,
        args.out,
        resume=args.resume,
        force=args.force,
        on_episode=on_episode,
    )
    bar.close()
    ran = res.episodes_done - res.resumed_from
    rate = ran / res.wall_seconds if res.wall_seconds > 0 else float("inf")
    resumed = f" (resumed at {res.resumed_from})" if res.resumed_from else ""
    f = res.final
    print(
        f"trained {args.method} seed {args.seed}: {res.episodes_done} episodes{resumed} in "
        f"{res.wall_seconds:.1f} s ({rate:.0f} episodes/s); last {f['episodes']} episodes: "
        f"coverage {f['coverage_pct']:.1f} %, victims {f['victims_pct']:.1f} %, team return "
        f"{f['team_return']:.1f} -> {res.out}"
    )
    return 0


def _check_global_comm(cfg: EnvConfig) -> None:
    """Refuse a link, delay or corruption key: training runs in global comm (SPEC §8)."""
    for key in local_comm_keys_set(cfg)[:1]:
        raise UsageError(
            f"{key}: training runs in global comm, which has no links (set it for "
            "evaluate or replay with --comm local, or for a study's local-comm runs)"
        )


def _fit_memory_defaults(learner, method: str, cfg: EnvConfig, tc, given: set[str]):  # noqa: ANN001, ANN202
    """:func:`stigmarl.deep.fit_memory_defaults`, with a note on stderr for each default
    lowered."""
    from stigmarl.deep import fit_memory_defaults

    tc, lowered = fit_memory_defaults(learner, method, cfg, tc, given)
    for key, default, value in lowered:
        print(
            f"stigmarl: note: {key}: the default {default} does not fit this world under "
            f"{method}'s memory limit; training with {key} = {value} (--set {key}=N to choose)",
            file=sys.stderr,
        )
    return tc


def _train_deep(args: argparse.Namespace, row) -> int:  # noqa: ANN001 - a methods.Method
    """``train`` of a deep method: its learner's config, loop and checkpoints; a progress
    bar of agent-steps with the recent team return."""
    from stigmarl.checkpoints import ModelError
    from stigmarl.deep.checkpoints import read_manifest
    from stigmarl.progress import Progress

    learner = row.learner_module()
    if args.episodes is not None:
        raise UsageError(f"--episodes: {row.name!r} is a deep method: train it by --steps")
    base = _recorded_config(args.out, deep=True) if args.resume else None
    cfg, train_values = _split_config(args, learner.Config.keys(), base)
    _check_global_comm(cfg)
    _flags_into(
        train_values, {"total_steps": args.steps, "checkpoint_every": args.checkpoint_every}
    )
    if args.resume and (args.out / "manifest.json").is_file():  # the run's own settings
        manifest = read_manifest(args.out)
        if manifest["method"] != row.name:  # (before its keys meet another learner's)
            raise ModelError(
                f"--resume: method differs from the checkpoint (checkpoint "
                f"{manifest['method']!r}, now {row.name!r})"
            )
        from stigmarl.deep.ppo import manifest_train_config

        manifest_train_config(learner.Config, manifest)  # (one line when it does not fit)
        train_values = {**manifest["train_config"], **train_values}
        from stigmarl.deep import machine_changes

        for key, was, now in machine_changes(manifest):
            print(
                f"stigmarl: note: {key}: {now} here, {was} in the checkpoint: the run goes "
                "on, but its weights will not be bit-identical to an uninterrupted run's",
                file=sys.stderr,
            )
    tc = _fit_memory_defaults(
        learner, row.name, cfg, learner.Config(**train_values), set(train_values)
    )
    from stigmarl.deep import iteration_steps

    batch = iteration_steps(cfg, tc.num_envs)
    bar = Progress(
        tc.total_steps, f"train {row.name} seed {args.seed}", unit="agent-step", from_first=True
    )

    def on_iteration(done: int, total: int, log_row: tuple) -> None:
        if log_row[0] == 1 and total != tc.total_steps:  # (the run's start, once it is under way)
            print(
                f"stigmarl: note: total_steps {tc.total_steps:,} rounded up to {total:,} "
                f"agent-steps: a run trains whole iterations of {batch:,} (max_steps x "
                f"num_envs x n_drones = {cfg.max_steps} x {tc.num_envs} x {cfg.n_drones})",
                file=sys.stderr,
            )
        if bar.done == 0:  # the first iteration of this process (resumed: later)
            bar.start_from(done - log_row[1] // log_row[0], total)
        bar.postfix = f"return {log_row[3]:.1f}"
        bar.update(done - bar.done)

    res = learner.train(
        row.name,
        args.seed,
        cfg,
        tc,
        args.out,
        resume=args.resume,
        force=args.force,
        on_iteration=on_iteration,
    )
    bar.close()
    ran = res.agent_steps * (1 - res.resumed_from / res.iterations)
    rate = ran / res.wall_seconds if res.wall_seconds > 0 else float("inf")
    resumed = f" (resumed at iteration {res.resumed_from})" if res.resumed_from else ""
    ret = res.final.get("team_return")
    last = f"; last iteration's team return {ret:.1f}" if ret is not None else ""
    print(
        f"trained {row.name} seed {args.seed}: {res.agent_steps:,} agent-steps in "
        f"{res.iterations} iteration{'s' if res.iterations != 1 else ''}{resumed}, "
        f"{res.wall_seconds:.1f} s "
        f"({rate:,.0f} agent-steps/s){last} -> {res.out}"
    )
    return 0


# ---------------------------------------------------------------------- evaluate
def _model_and_config(args: argparse.Namespace):
    """The trained model a learned or deep ``--method`` needs (else None) and the env
    config: the model's own, with the keys of --config and --set over it (a --preset, or a
    --config file naming one, starts from that preset instead)."""
    from stigmarl.methods import get_method
    from stigmarl.training import load_model

    model = None
    row = get_method(args.method)
    if row.trained:
        if args.model is None:
            raise UsageError(f"--model: method {args.method!r} needs a trained model folder")
        if row.deep:
            from stigmarl.deep import load_model as load_deep

            row.learner_module()  # (one line when torch is missing)
            model = load_deep(args.model)
        else:
            model = load_model(args.model)
    elif args.model is not None:
        raise UsageError(f"--model: method {args.method!r} is rule-based and takes no model")
    return model, _config(args, None if model is None else model.env_config())


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from stigmarl.methods import method_names

    if args.method not in method_names():
        raise UsageError(
            f"--method: unknown method {args.method!r} (choose from {', '.join(method_names())})"
        )
    model, cfg = _model_and_config(args)
    if model is not None and args.seeds is not None:
        raise UsageError(
            f"--seeds: {args.method!r} runs with its model's training seed (one run a map)"
        )
    args.seeds = 1 if args.seeds is None else args.seeds  # (the default: one run seed)
    check_fits(cfg, local=args.comm.local, q_tables=_q_tables(model))
    n_runs = args.maps * (1 if model is not None else args.seeds)
    curve_bytes = n_runs * cfg.max_steps * 8
    if curve_bytes > MAX_CURVE_BYTES:
        raise UsageError(
            f"--maps: {n_runs:_} runs of {cfg.max_steps:_} steps need {_gb(curve_bytes)} of "
            f"coverage curves (limit {_gb(MAX_CURVE_BYTES)}); use fewer --maps or --seeds"
        )
    with folder_lock(args.out):
        _check_out(args.out, args.force)
        return _evaluate_into(args, model, cfg, n_runs)


def _q_tables(model) -> int:
    """Q-tables a run of ``model`` holds (0 for a rule-based method)."""
    q = getattr(model, "q", None)
    return 0 if q is None else int(q.shape[0])


def _gb(n_bytes: int) -> str:
    return f"{n_bytes / 1e9:.1f} GB"


def _evaluate_into(args: argparse.Namespace, model, cfg: EnvConfig, n_runs: int) -> int:
    from stigmarl.evaluation import evaluate
    from stigmarl.progress import Progress

    bar = Progress(n_runs, f"evaluate {args.method}", unit="run", from_first=True)
    result = evaluate(
        args.method,
        cfg,
        model=model,
        maps=args.maps,
        eval_seed=args.seed,
        seeds=range(args.seeds),
        comm=args.comm,
        on_run=lambda rec: bar.update(),
    )
    bar.close()
    result.save(args.out)
    cfg.save_json(args.out / "config.json")
    cov = [r["coverage_pct"] for r in result.records]
    vic = [r["victims_pct"] for r in result.records]
    print(
        f"evaluated {args.method} on {args.maps} maps ({len(result.records)} runs, "
        f"{_comm_text(args.comm, cfg)}): "
        f"coverage {sum(cov) / len(cov):.1f} %, victims {sum(vic) / len(vic):.1f} % "
        f"-> {args.out}/episodes.csv, curves.npz"
    )
    return 0


# ---------------------------------------------------------------------- reproduce
def _cmd_reproduce(args: argparse.Namespace) -> int:
    from stigmarl.experiments.protocol import resolve_protocol
    from stigmarl.experiments.runner import RunOptions, reproduce

    protocol, env, tc = resolve_protocol(args.preset, args.config, args.overrides)
    out = args.out or Path("results") / args.preset
    notes = []
    if local_comm_keys_set(env):
        keys = local_comm_keys_set(env)
        verb = "applies" if len(keys) == 1 else "apply"
        notes.append(
            f"stigmarl: note: {', '.join(keys)} {verb} to the local-comm runs (the dropout "
            "sweep); the global-comm runs have no links"
        )
    progress = _JobProgress(f"reproduce {args.preset}", notes)
    options = RunOptions(
        args.workers, args.backend, args.ray_address, args.resume, args.verify_only, progress
    )
    res = reproduce(protocol, env, tc, out, options, preset_name=args.preset)
    progress.close()
    if args.verify_only:
        for d in res.damaged:
            print(f"stigmarl: job {d.key} ({d.label}): {d.reason}", file=sys.stderr)
        unfinished = res.jobs - res.reused - len(res.damaged)
        print(
            f"verified {out}: {res.reused} of {res.jobs} jobs intact, {len(res.damaged)} "
            f"damaged, {unfinished} not finished (nothing changed)"
        )
        return 1 if res.damaged else 0
    if res.failed:
        return _report_failed(res.failed, res.jobs, out)
    ph = res.phases
    earlier = ""  # a resumed run: its calls' time in all (wall_times.json)
    if ph.get("calls", 1) > 1:
        earlier = f"; {ph['calls']} calls in all: {ph['all_calls_seconds']:.1f} s"
        if ph.get("jobs_untimed"):
            earlier += f", {ph['jobs_untimed']} earlier jobs untimed"
    print(
        f"reproduced '{args.preset}': {res.jobs} jobs ({res.reused} reused) in "
        f"{ph['total_seconds']:.1f} s (train {ph['train_seconds']:.1f} s, evaluate "
        f"{ph['evaluate_seconds']:.1f} s, analysis {ph['analysis_seconds']:.1f} s{earlier}) -> "
        f"{out}/report.md, report.html"
    )
    return 0


class _JobProgress:
    """The runner's ``progress(done, total, label)`` callback as a progress bar of jobs (made at
    the first call, which reports the cached jobs). ``notes`` (lines for stderr) are printed
    then: once the output folder has been accepted, so a refused one gets its error alone."""

    def __init__(self, desc: str, notes: Sequence[str] = ()) -> None:
        self.desc = desc
        self.notes = notes
        self.bar = None

    def __call__(self, done: int, total: int, label: str) -> None:
        from stigmarl.progress import Progress

        if self.bar is None:
            for line in self.notes:
                print(line, file=sys.stderr)
            self.bar = Progress(total, self.desc, unit="job", initial=done)
        else:
            self.bar.update(done - self.bar.done)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _report_failed(failed: list[dict[str, Any]], jobs: int, out: Path) -> int:
    """Name every job that did not finish (a job failure, not bad input: exit 1)."""
    for f in failed:
        print(
            f"stigmarl: {f['label']} [{f['key']}]: {f['status']}: {f.get('error', '')}",
            file=sys.stderr,
        )
    print(
        f"stigmarl: {len(failed)} of {jobs} jobs did not finish; the others are "
        f"kept in {out}/jobs (fix and rerun with --resume)",
        file=sys.stderr,
    )
    return 1


# ---------------------------------------------------------------------- study
def _cmd_study(args: argparse.Namespace) -> int:
    import dataclasses

    from stigmarl.experiments.runner import RunOptions
    from stigmarl.experiments.study import check_out, dry_run, load_study, run_study

    study = load_study(args.file)
    out = args.out or Path("results") / "studies" / args.file.stem
    options = RunOptions(args.workers, args.backend, args.ray_address, args.resume).checked()
    check_out(study, out)
    notes = []
    if any(local_comm_keys_set(c.env) and not c.comm.local for c in study.conditions):
        notes.append(
            "stigmarl: note: the link keys (link model, delay, corruption) apply to the "
            "study's local-comm conditions; its global-comm conditions have no links"
        )
    if args.dry_run:
        for line in notes:
            print(line, file=sys.stderr)
        plan = dry_run(study, out)
        for cond in study.conditions:
            print(f"{cond.id}: {cond.label} ({plan.per_condition[cond.id]} new jobs)")
        new = plan.jobs - plan.cached
        print(
            f"{len(study.conditions)} conditions, {plan.jobs} distinct jobs ({new} new, "
            f"{plan.cached} cached in {out}); estimated CPU time {plan.cpu_seconds:.1f} s "
            f"(about {plan.cpu_seconds / options.workers:.1f} s on {options.workers} workers); "
            "nothing run"
        )
        return 0
    progress = _JobProgress(f"study {study.name}", notes)
    res = run_study(study, out, dataclasses.replace(options, progress=progress))
    progress.close()
    if res.failed:
        return _report_failed(res.failed, res.jobs, out)
    print(
        f"study '{study.name}': {len(study.conditions)} conditions, {res.jobs} jobs "
        f"({res.reused} reused) in {res.seconds:.1f} s -> {out}/report.md, report.html"
    )
    return 0


# ---------------------------------------------------------------------- replay
def _cmd_replay(args: argparse.Namespace) -> int:
    from stigmarl import replay as rp
    from stigmarl.methods import method_names

    out: Path = args.out
    fmt = rp.FORMATS.get(out.suffix.lower())
    if fmt is None:
        raise UsageError(
            f"--out: unknown extension {out.suffix or '(none)'!r} of {out} "
            "(choose .gif, .mp4 or .html)"
        )
    if args.method not in method_names():
        raise UsageError(
            f"--method: unknown method {args.method!r} (choose from {', '.join(method_names())})"
        )
    if not args.map_index < args.maps:
        raise UsageError(
            f"--map-index: {args.map_index} is out of range: the evaluation maps "
            f"are 0 .. {args.maps - 1} (--maps {args.maps})"
        )
    if (args.cell_px is not None or args.fps is not None) and fmt == "html":
        raise UsageError("--cell-px and --fps are for .gif and .mp4 output")
    if args.fps is not None:
        rp.check_fps(fmt, args.fps)
    model, cfg = _model_and_config(args)
    spec = rp.make_spec(
        args.method,
        cfg,
        model=model,
        map_index=args.map_index,
        eval_seed=args.seed,
        run_seed=args.run_seed,
        comm=args.comm,
        maps=args.maps,
    )
    check_fits(cfg, local=args.comm.local, q_tables=_q_tables(model), trace=True)
    every = args.every if args.every is not None else rp.auto_every(cfg, fmt)
    rp.check_replay_size((cfg.height, cfg.width), cfg.max_steps, fmt, every, args.cell_px)
    with folder_lock(out.parent, lock_name=f".{out.name}.lock", target=out):
        return _replay_into(args, spec, fmt, every)


def _replay_into(args: argparse.Namespace, spec, fmt: str, every: int) -> int:
    from stigmarl import replay as rp
    from stigmarl.progress import Progress

    out: Path = args.out
    cfg = spec.config
    record = rp.record_path(out)
    if not args.force:
        for path in (out, record):
            if path.exists():
                raise UsageError(f"--out: {path} exists (use --force to overwrite it)")
    for path in (out, record):
        if path.exists() and not path.is_file():
            raise UsageError(f"--out: {path} exists and is not a file")
    start = time.perf_counter()
    bar = Progress(cfg.max_steps, f"replay {args.method}", unit="step")
    episode = rp.simulate(spec, every, on_step=lambda t: bar.update())
    bar.close()
    new = not out.exists()
    if fmt == "html":
        rp.write_html(episode, out)
    else:
        frames = Progress(len(episode.field_steps), f"write {out.name}", unit="frame")
        writer = rp.write_gif if fmt == "gif" else rp.write_mp4
        kwargs: dict[str, Any] = {"cell_px": args.cell_px}
        if args.fps is not None:
            kwargs["fps"] = args.fps
        writer(episode, out, on_frame=lambda i: frames.update(), **kwargs)
        frames.close()
    try:
        rp.save_record(episode, record, fields_dtype=args.fields_dtype)
    except BaseException:  # (a full disk, an interrupt: the new pair or neither file)
        out.unlink(missing_ok=True)
        if not new:  # (--force: the old record would sit beside nothing of its own)
            record.unlink(missing_ok=True)
        raise
    wall = time.perf_counter() - start
    m = episode.metrics
    print(
        f"replayed {args.method} (map {spec.map_index}, run seed {spec.run_seed}, eval seed "
        f"{spec.eval_seed}, {_comm_text(spec.comm, cfg)}): {cfg.max_steps} steps, coverage "
        f"{m['coverage_pct']:.2f} %, victims {m['victims_pct']:.1f} %; fields every {every} "
        f"steps -> {out} ({_size(out)}), {record} ({_size(record)}) in {wall:.1f} s"
    )
    return 0


def _comm_text(comm: Comm, cfg: EnvConfig) -> str:
    """``local comm, dropout 0.25``, with the link keys that are set (``link_model=distance``)."""
    if not comm.local:
        return "global comm"
    text = "local comm" if cfg.link_model != "iid" else f"local comm, dropout {comm.dropout}"
    return ", ".join([text, *(f"{k}={getattr(cfg, k)}" for k in local_comm_keys_set(cfg))])


def _size(path: Path) -> str:
    n = path.stat().st_size
    return f"{n / 1e6:.2f} MB" if n >= 100_000 else f"{n / 1e3:.1f} kB"


# ---------------------------------------------------------------------- misc
def _cmd_config(args: argparse.Namespace) -> int:
    sys.stdout.write(_config(args).to_json(every_key=True))  # (the defaults shown too)
    return 0


def _cmd_map(args: argparse.Namespace) -> int:
    cfg = _config(args)
    if cfg.map_world is not None:
        world = cfg.map_world
    else:
        world = generate_world(cfg, stream(args.seed, "eval_maps", args.map_index))
    sys.stdout.write(world.to_text())
    return 0


_COMMANDS = {
    "run": _cmd_run,
    "train": _cmd_train,
    "evaluate": _cmd_evaluate,
    "reproduce": _cmd_reproduce,
    "replay": _cmd_replay,
    "study": _cmd_study,
    "config": _cmd_config,
    "map": _cmd_map,
}


def _reader_gone() -> bool:
    """Whether stdout is a pipe whose reader has closed it (``poll`` reports an error on its
    write end); False for a stdout without a file descriptor, or without ``poll`` (Windows)."""
    import select

    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):
        return False
    if not hasattr(select, "poll"):
        return False
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(events & select.POLLERR for _, events in poller.poll(0))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stigmarl`` command; returns the exit code.

    The one error path: bad input of any kind (:func:`error_line`) is one line on stderr and
    exit 2; anything else is an internal error: one line naming the file its traceback went
    to, exit 1.
    """
    try:
        args = _parser().parse_args(argv)
        if hasattr(args, "comm"):
            _parse_comm(args)
        _jitcache.note_compiling()  # (a cold kernel cache: minutes that are not silent)
        code = _COMMANDS[args.command](args)
        sys.stdout.flush()  # (here: a reader gone is a BrokenPipeError caught below)
        return code
    except KeyboardInterrupt:
        print("stigmarl: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the one place every error becomes one line
        if isinstance(exc, BrokenPipeError) and _reader_gone():
            # the reader of stdout left (``stigmarl run | head -1``): not an error; stdout to
            # /dev/null, so that the interpreter's flush at exit does not fail again
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 141  # (128 + SIGPIPE, as a shell reports a command a closed pipe stopped)
        line = error_line(exc)
        if line is not None:
            print(f"stigmarl: error: {line}", file=sys.stderr)
            return 2
        print(f"stigmarl: internal error: {_one_line(exc)} ({_save_traceback()})", file=sys.stderr)
        return 1


def error_line(exc: BaseException) -> str | None:
    """The one line (``<what>: <reason>``) for an error caused by bad input, else ``None``.

    Bad input: a usage or config error, any ``ValueError`` (the Python API's bad-input error,
    decode errors included), an ``OSError`` (named by its file) and a ``MemoryError`` (a
    config too large for this machine).
    """
    if isinstance(exc, OSError):
        reason = exc.strerror or _one_line(exc)
        return f"{exc.filename}: {reason}" if exc.filename is not None else reason
    if isinstance(exc, MemoryError):
        return "out of memory: the config needs more memory than this machine has free"
    if isinstance(exc, UnicodeDecodeError):
        return f"not UTF-8 text ({exc.reason} at byte {exc.start})"
    if isinstance(exc, ConfigError | UsageError | ValueError):
        return _one_line(exc)
    return None


def _one_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    text = "; ".join(lines) or type(exc).__name__
    return (
        text
        if isinstance(exc, ConfigError | UsageError | ValueError | OSError)
        else (f"{type(exc).__name__}: {text}")
    )


def _save_traceback() -> str:
    """Write the current exception's traceback to a temp file; say where."""
    try:
        fd, path = tempfile.mkstemp(prefix="stigmarl-traceback-", suffix=".txt")
        with open(fd, "w", encoding="utf-8") as fh:
            fh.write(traceback.format_exc())
    except OSError:
        return "its traceback could not be saved"
    return f"full traceback in {path}; please report it"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
