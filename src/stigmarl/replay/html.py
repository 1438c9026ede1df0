"""The self-contained HTML viewer: its data (compressed typed arrays) and the page writer."""

from __future__ import annotations

import base64
import html
import json
import zlib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from stigmarl.io import atomic_write_text
from stigmarl.methods import get_method
from stigmarl.render import COLORS, HEAT_STOPS
from stigmarl.replay.record import _meta, quantise_fields
from stigmarl.replay.simulate import Episode

__all__ = ["ACTION_NAMES", "html_data", "html_text", "write_html"]

ACTION_NAMES = ("N", "S", "W", "E", "HOVER")
"""Action names (SPEC §2), as the viewer shows them."""


def _b64(arr: np.ndarray) -> dict[str, Any]:
    arr = np.ascontiguousarray(arr)
    raw = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
    return {
        "dtype": {
            "u1": "uint8",
            "i1": "int8",
            "u2": "uint16",
            "i2": "int16",
            "i4": "int32",
            "u4": "uint32",
            "f4": "float32",
            "f8": "float64",
        }[arr.dtype.str[1:]],
        "shape": list(arr.shape),
        "zlib": base64.b64encode(zlib.compress(raw, 6)).decode("ascii"),
    }


def _pack_links(links: np.ndarray) -> np.ndarray:
    """``(T + 1, P) bool`` as ``(T + 1, ceil(P / 8)) uint8``, bit ``p % 8`` of byte ``p // 8``."""
    if not links.shape[1]:
        return np.zeros((links.shape[0], 0), dtype=np.uint8)
    return np.packbits(links, axis=1, bitorder="little")


def html_data(ep: Episode) -> dict[str, Any]:
    """The viewer's data: metadata, per-step coverage (exact floats) and compressed arrays."""
    world = ep.world
    h, w = world.shape
    pos_dtype = np.uint8 if max(h, w) <= 256 else np.uint16
    packed = _pack_links(ep.links)
    meta = _meta(ep)
    meta["actions"] = list(ACTION_NAMES)
    meta["colors"] = {k: list(v) for k, v in COLORS.items()}
    meta["heat_stops"] = HEAT_STOPS.astype(int).tolist()
    meta["link_bytes"] = int(packed.shape[1])
    # a trained method's run seed is its training seed, a rule's its policy seed
    meta["trained"] = get_method(ep.spec.method).trained
    return {
        "meta": meta,
        "coverage": [float(v) for v in ep.coverage],
        "arrays": {
            "kinds": _b64(world.kinds.astype(np.uint8)),
            "victims": _b64(world.victims.astype(np.int32).reshape(-1, 2)),
            "victim_step": _b64(ep.victim_step.astype(np.int32)),
            "covered_step": _b64(ep.covered_step.astype(np.int32)),
            "positions": _b64(ep.positions.astype(pos_dtype)),
            "actions": _b64(ep.actions.astype(np.uint8)),
            "links": _b64(packed),
            "link_pairs": _b64(ep.link_pairs.astype(np.int32).reshape(-1, 2)),
            "field_steps": _b64(ep.field_steps.astype(np.int32)),
            "fields": _b64(quantise_fields(ep.fields, ep.field_max)),
            # with drone failures / false alarms on: failed step per drone (-1 never) and
            # (step, row, col) of every false alarm
            **(
                {}
                if ep.failed_step is None
                else {"failed_step": _b64(ep.failed_step.astype(np.int32))}
            ),
            **({} if ep.alarms is None else {"alarms": _b64(ep.alarms.astype(np.int32))}),
            # with a link model on: the links in range that are down, packed like links
            **({} if ep.links_down is None else {"links_down": _b64(_pack_links(ep.links_down))}),
            # with message delay on: the links up that carried an older map, packed like links
            **(
                {}
                if ep.links_delayed is None
                else {"links_delayed": _b64(_pack_links(ep.links_delayed))}
            ),
        },
    }


def _template() -> str:
    return resources.files("stigmarl").joinpath("viewer/viewer.html").read_text("utf-8")


def html_text(ep: Episode) -> str:
    """The self-contained viewer page of ``ep``."""
    data = json.dumps(html_data(ep), separators=(",", ":"), allow_nan=False)
    # inside <script type="application/json">: keep "</script>" and "<!--" out of the text
    data = data.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
    spec = ep.spec
    title = (
        f"stigmarl replay: {spec.method}, map {spec.map_index}, seed {spec.run_seed}, "
        f"{spec.comm.mode} comm"
    )
    page = _template()
    for key, value in (("__TITLE__", html.escape(title)), ("__DATA__", data)):
        if key not in page:  # pragma: no cover - the template ships with the package
            raise RuntimeError(f"viewer template lacks {key}")
        page = page.replace(key, value, 1)
    return page


def write_html(ep: Episode, path: str | Path) -> Path:
    """Write the self-contained HTML viewer (atomic)."""
    return atomic_write_text(Path(path), html_text(ep))
