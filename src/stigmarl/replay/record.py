"""The compact ``.npz`` episode record: :func:`save_record`, :func:`load_record` and the
metadata every output shares."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from stigmarl import __version__
from stigmarl.config import ConfigError
from stigmarl.io import load_npz, parse_json, save_npz
from stigmarl.render import LAYER_NAMES
from stigmarl.replay.simulate import Episode
from stigmarl.seeding import FAULT_STREAMS
from stigmarl.sim.metrics import draws_faults

__all__ = [
    "FAULT_RECORD_KEYS",
    "RECORD_KEYS",
    "load_record",
    "quantise_fields",
    "record_path",
    "save_record",
]

RECORD_KEYS = (
    "positions",
    "actions",
    "rewards",
    "coverage_pct",
    "victims_found",
    "detected",
    "victim_step",
    "covered_step",
    "links",
    "link_pairs",
    "field_steps",
    "fields",
    "field_scale",
    "kinds",
    "victims",
    "starts",
    "method",
    "comm",
    "dropout",
    "eval_seed",
    "run_seed",
    "map_index",
    "every",
    "config_json",
    "meta_json",
)
"""Arrays of the ``.npz`` episode record (see :func:`save_record`)."""
FAULT_RECORD_KEYS = ("failed_step", "alarms", "links_down", "links_delayed")
"""Arrays a record holds only when they can hold something: drone failures or false alarms
on, links that can fail (a dropout or a link model), message delay (:func:`save_record`)."""

_SCALAR_KEYS = (
    "method",
    "comm",
    "dropout",
    "eval_seed",
    "run_seed",
    "map_index",
    "every",
    "config_json",
    "meta_json",
)


def record_path(out: str | Path) -> Path:
    """The ``.npz`` record beside an output file: ``run.gif`` -> ``run.npz``."""
    return Path(out).with_suffix(".npz")


def _meta(ep: Episode) -> dict[str, Any]:
    spec, cfg = ep.spec, ep.spec.config
    return {
        "format": "stigmarl-replay",
        "format_version": 2,
        "stigmarl_version": __version__,
        "method": spec.method,
        "eval_seed": spec.eval_seed,
        "run_seed": spec.run_seed,
        "map_index": spec.map_index,
        "maps": spec.maps,
        **spec.comm.as_dict(),
        "every": ep.every,
        "max_steps": cfg.max_steps,
        "height": cfg.height,
        "width": cfg.width,
        "n_drones": cfg.n_drones,
        "n_victims": int(len(ep.world.victims)),
        "sensing_radius": cfg.sensing_radius,
        "comm_radius": cfg.comm_radius,
        "model_config_hash": None if spec.model is None else spec.model.manifest["config_hash"],
        "model_episodes": None if spec.model is None else spec.model.manifest.get("episodes_done"),
        "streams": {
            "map": f"stream({spec.eval_seed}, 'eval_maps', {spec.map_index})",
            "policy": f"stream({spec.eval_seed}, 'policy', {spec.run_seed}, {spec.map_index})",
            "comm": f"stream({spec.eval_seed}, 'comm', {spec.run_seed}, {spec.map_index})",
            # the fault and sensing models' own streams, when one draws (each from its own)
            **(
                {
                    name: f"stream({spec.eval_seed}, '{name}', {spec.run_seed}, {spec.map_index})"
                    for name in FAULT_STREAMS
                }
                if draws_faults(cfg)
                else {}
            ),
        },
        "layers": list(LAYER_NAMES),
        "field_scale": [float(v) for v in ep.field_max],
        "metrics": ep.metrics,
    }


def quantise_fields(fields: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``uint8`` fields on a per-layer scale: ``round(255 * clip(f / scale, 0, 1))``."""
    top = np.where(scale > 0, scale, 1.0).astype(np.float64)[None, :, None, None]
    return np.rint(np.clip(fields / top, 0.0, 1.0) * 255.0).astype(np.uint8)


def _record_arrays(ep: Episode, fields_dtype: str = "uint8") -> dict[str, np.ndarray]:
    if fields_dtype == "uint8":
        fields = quantise_fields(ep.fields, ep.field_max)
    elif fields_dtype == "float32":
        fields = ep.fields.astype(np.float32)
    else:
        raise ConfigError(f"fields dtype: must be uint8 or float32, got {fields_dtype!r}")
    spec = ep.spec
    meta = _meta(ep)
    meta["fields_dtype"] = fields_dtype
    pos_dtype = np.int16 if max(ep.world.shape) < 2**15 else np.int32
    return {
        "positions": ep.positions.astype(pos_dtype),
        "actions": ep.actions.astype(np.int8),
        "rewards": ep.rewards.astype(np.float64),
        "coverage_pct": ep.coverage.astype(np.float64),
        "victims_found": ep.victims_found().astype(np.int32),
        "detected": np.stack([ep.detected(t) for t in range(ep.steps + 1)])
        if len(ep.victim_step)
        else np.zeros((ep.steps + 1, 0), dtype=bool),
        "victim_step": ep.victim_step.astype(np.int32),
        "covered_step": ep.covered_step.astype(np.int32),
        "links": ep.links,
        "link_pairs": ep.link_pairs.astype(np.int32),
        "field_steps": ep.field_steps.astype(np.int32),
        "fields": fields,
        "field_scale": ep.field_max.astype(np.float64),
        "kinds": ep.world.kinds.astype(np.int8),
        "victims": ep.world.victims.astype(np.int32).reshape(-1, 2),
        "starts": ep.world.starts.astype(np.int32),
        "method": np.array(spec.method),
        "comm": np.array(spec.comm.mode),
        "dropout": np.array(spec.comm.dropout),
        "eval_seed": np.array(spec.eval_seed, dtype=np.int64),
        "run_seed": np.array(spec.run_seed, dtype=np.int64),
        "map_index": np.array(spec.map_index, dtype=np.int64),
        "every": np.array(ep.every, dtype=np.int64),
        "config_json": np.array(spec.config.to_json()),
        "meta_json": np.array(json.dumps(meta, sort_keys=True)),
        **({} if ep.failed_step is None else {"failed_step": ep.failed_step.astype(np.int32)}),
        **({} if ep.alarms is None else {"alarms": ep.alarms.astype(np.int32)}),
        **({} if ep.links_down is None else {"links_down": ep.links_down}),
        **({} if ep.links_delayed is None else {"links_delayed": ep.links_delayed}),
    }


def save_record(ep: Episode, path: str | Path, fields_dtype: str = "uint8") -> Path:
    """Write the compact ``.npz`` episode record (deterministic bytes, atomic).

    Arrays (:data:`RECORD_KEYS`; ``T`` steps, ``N`` drones, ``V`` victims, ``P`` drone pairs,
    ``S`` kept steps): ``positions (T+1, N, 2) int16`` (row, col), ``actions (T, N) int8``
    (0 N, 1 S, 2 W, 3 E, 4 HOVER, action of step ``t + 1``), ``rewards (T, N)``,
    ``coverage_pct (T+1,)``, ``victims_found (T+1,)``, ``detected (T+1, V) bool``,
    ``victim_step (V,)`` and ``covered_step (H, W)`` (first step, -1 never), ``links (T+1, P)
    bool`` over ``link_pairs (P, 2)``, ``field_steps (S,)``, ``fields (S, 4, H, W)`` (layers
    coverage, victim, risk, comm; ``uint8`` on the per-layer scale ``field_scale (4,)``, value
    ``fields / 255 * field_scale``, or ``float32`` values with ``fields_dtype="float32"``),
    the world (``kinds``, ``victims``, ``starts``), the run's identity (``method``, ``comm``,
    ``dropout``, ``eval_seed``, ``run_seed``, ``map_index``, ``every``) and two JSON strings,
    ``config_json`` (the resolved config) and ``meta_json`` (all of the above and the run's
    ``episodes.csv`` metrics); with drone failures on also ``failed_step (N,)`` (step each
    drone failed, -1 never), with false alarms ``alarms (K, 3)`` ``(step, row, col)`` (each cell
    where one was raised, once a step; the ``false_alarms`` metric counts every drone's), where
    links can fail (local comm with ``dropout > 0`` or a link model other than ``iid``)
    ``links_down (T+1, P) bool`` (in range, down), with message
    delay ``links_delayed (T+1, P) bool`` (up, carrying an older map). Read it
    with :func:`load_record` or ``numpy.load``.
    """
    return save_npz(Path(path), _record_arrays(ep, fields_dtype))


def load_record(path: str | Path) -> dict[str, Any]:
    """Read a record written by :func:`save_record`: its arrays (the run's identity and the
    JSON strings, stored as 1-element arrays, as Python values), plus ``meta`` and ``config``
    (parsed JSON) and ``fields_float`` (the fields as ``float32`` values)."""
    arrays: dict[str, Any] = load_npz(Path(path))
    missing = [k for k in RECORD_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"{path}: not a stigmarl replay record (lacks {', '.join(missing)})")
    for key in _SCALAR_KEYS:  # saved as 1-element arrays
        arrays[key] = arrays[key].reshape(-1)[0].item()
    arrays["meta"] = parse_json(arrays["meta_json"])
    arrays["config"] = parse_json(arrays["config_json"])
    f = arrays["fields"]
    if f.dtype == np.uint8:
        scale = arrays["field_scale"].astype(np.float32)[None, :, None, None]
        arrays["fields_float"] = f.astype(np.float32) / np.float32(255.0) * scale
    else:
        arrays["fields_float"] = f.astype(np.float32)
    return arrays
