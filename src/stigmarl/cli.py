"""The ``stigmarl`` command.

Bad input (an unknown key, a bad value, a malformed map file) ends with one line on stderr,
``stigmarl: error: ...``, and exit code 2; nothing already written is overwritten.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from stigmarl import __version__
from stigmarl.config import PRESETS, ConfigError, EnvConfig, resolve_config
from stigmarl.seeding import stream
from stigmarl.sim.episode import run_episode
from stigmarl.sim.maps import generate_world, world_for
from stigmarl.sim.params import COMM_MODES, FEATURE_SETS

__all__ = ["main"]

RULE_METHODS = ("random", "frontier", "stigmergy")
"""Methods that need no trained model."""

METRIC_ORDER = (
    "coverage_pct", "victims_pct", "first_victim_step", "first_victim_found",
    "steps_to_90_coverage", "collisions", "hazard_entries", "team_return",
)  # fmt: skip


class UsageError(Exception):
    """Bad command-line input; reported as one line with exit code 2."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="stigmarl",
        description="Swarm-drone search and rescue with virtual pheromones and MARL.",
    )
    p.add_argument("--version", action="version", version=f"stigmarl {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run evaluation episodes of built-in methods, print metrics")
    run.add_argument("--method", default="random",
                     help=f"built-in method ({', '.join(RULE_METHODS)}) or 'all'")  # fmt: skip
    _add_config_args(run)
    run.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    run.add_argument("--map-index", type=int, default=0,
                     help="evaluation map index under the seed (default 0)")  # fmt: skip
    run.add_argument("--features", default="hybrid", choices=list(FEATURE_SETS))
    run.add_argument("--comm", default="global", choices=list(COMM_MODES))
    run.add_argument("--dropout", type=float, default=0.0,
                     help="local-comm link failure probability in [0, 1]")  # fmt: skip
    run.add_argument("--out", type=Path, help="write config.json, metrics.json, curves.csv here")
    run.add_argument("--force", action="store_true", help="overwrite files in a non-empty --out")
    run.add_argument("--json", action="store_true", help="print metrics as JSON lines")

    show = sub.add_parser("config", help="print the resolved config as JSON")
    _add_config_args(show)

    mp = sub.add_parser("map", help="print a generated (or the configured) map as text")
    _add_config_args(mp)
    mp.add_argument("--seed", type=int, default=0)
    mp.add_argument("--map-index", type=int, default=0)
    return p


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="paper", help=f"one of {', '.join(PRESETS)}")
    p.add_argument("--config", type=Path, help="TOML file of config keys")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key (repeatable)")  # fmt: skip


def _config(args: argparse.Namespace) -> EnvConfig:
    return resolve_config(args.preset, args.config, args.overrides)


def _eval_world(cfg: EnvConfig, seed: int, index: int):
    if seed < 0 or index < 0:
        raise UsageError("--seed and --map-index must be non-negative")
    return world_for(cfg, stream(seed, "eval_maps", index))


def _cmd_run(args: argparse.Namespace) -> int:
    cfg = _config(args)
    if args.method == "all":
        methods = list(RULE_METHODS)
    elif args.method in RULE_METHODS:
        methods = [args.method]
    else:
        raise UsageError(
            f"--method: unknown method {args.method!r} (available: {', '.join(RULE_METHODS)}, all)"
        )
    if not 0.0 <= args.dropout <= 1.0:
        raise UsageError(f"--dropout: must be in [0, 1], got {args.dropout}")
    if args.comm == "global" and args.dropout != 0.0:
        raise UsageError("--dropout: link dropout needs --comm local")
    if args.out is not None:
        _check_out(args.out, args.force)
    world = _eval_world(cfg, args.seed, args.map_index)
    rows = []
    for m, method in enumerate(methods):
        start = time.perf_counter()
        res = run_episode(
            cfg, world, method,
            policy_rng=stream(args.seed, "policy", args.map_index, m),
            comm_rng=stream(args.seed, "comm", args.map_index, m),
            features=args.features, comm=args.comm, dropout=args.dropout,
        )  # fmt: skip
        wall = time.perf_counter() - start
        row = {"method": method, "seed": args.seed, "map_index": args.map_index,
               "comm": args.comm, "dropout": args.dropout, **res.metrics}  # fmt: skip
        rows.append((row, res.coverage_curve, wall))
    _print_rows(rows, as_json=args.json)
    if args.out is not None:
        _write_run(args.out, cfg, rows)
    return 0


def _check_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise UsageError(f"--out: {out} is not empty (use --force to overwrite its files)")


def _write_run(out: Path, cfg: EnvConfig, rows) -> None:
    from stigmarl.io import atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    cfg.save_json(out / "config.json")
    atomic_write_text(out / "metrics.json",
                      json.dumps([r for r, _, _ in rows], indent=2) + "\n")  # fmt: skip
    lines = ["method,step,coverage_pct"]
    for row, curve, _ in rows:
        lines += [f"{row['method']},{t + 1},{v!r}" for t, v in enumerate(curve.tolist())]
    atomic_write_text(out / "curves.csv", "\n".join(lines) + "\n")
    print(f"wrote {out}/config.json, metrics.json, curves.csv")


def _dropout_text(row: dict) -> str:
    return "" if row["comm"] == "global" else f", dropout {row['dropout']}"


def _print_rows(rows, as_json: bool) -> None:
    if as_json:
        for row, _, _ in rows:
            print(json.dumps(row))
        return
    for row, _, wall in rows:
        print(f"{row['method']} (seed {row['seed']}, map {row['map_index']}, {row['comm']} comm"
              f"{_dropout_text(row)}"
              f", {wall * 1e3:.1f} ms)")  # fmt: skip
        for key in METRIC_ORDER:
            v = row[key]
            text = f"{v:.2f}" if isinstance(v, float) else str(v)
            print(f"  {key:<22} {text}")


def _cmd_config(args: argparse.Namespace) -> int:
    sys.stdout.write(_config(args).to_json())
    return 0


def _cmd_map(args: argparse.Namespace) -> int:
    cfg = _config(args)
    if cfg.map_world is not None:
        world = cfg.map_world
    else:
        world = generate_world(cfg, stream(args.seed, "eval_maps", args.map_index))
    sys.stdout.write(world.to_text())
    return 0


_COMMANDS = {"run": _cmd_run, "config": _cmd_config, "map": _cmd_map}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stigmarl`` command; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        return _COMMANDS[args.command](args)
    except (ConfigError, UsageError, ValueError) as exc:
        print(f"stigmarl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("stigmarl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
