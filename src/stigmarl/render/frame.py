"""The labelled frame: panel labels, caption, colour bars, their layout, and live-engine frames.

:func:`render_frame` is what ``render_mode="rgb_array"`` returns; :func:`frame_layout` gives its
pixel geometry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from stigmarl.render.font import _GLYPH_H, draw_text, text_width
from stigmarl.render.raster import (
    _N_LAYERS,
    _check_cell_px,
    _quantise,
    _rgb,
    colormap,
    layer_scales,
    panel_gap,
    render_rgb,
)
from stigmarl.sim.maps import OBSTACLE

__all__ = [
    "LAYER_NAMES",
    "FrameLayout",
    "default_cell_px",
    "engine_frame",
    "format_scale",
    "frame_layout",
    "render_frame",
]

#: Names of the four pheromone layers, in SPEC §4 order (the heat-map labels).
LAYER_NAMES = ("coverage", "victim", "risk", "comm")


def format_scale(value: float) -> str:
    """Short text of a colour-scale maximum: 3 significant digits, exponent when needed."""
    v = float(value)
    if v == 0.0 or not np.isfinite(v):
        return "0"
    if 0.01 <= abs(v) < 1000.0:
        text = f"{v:.3g}"
        return text if "e" not in text else f"{v:.2e}"
    return f"{v:.2e}"


@dataclass(frozen=True)
class FrameLayout:
    """Pixel geometry of a :func:`render_frame` image.

    Attributes:
        height, width: image size.
        text_scale: pixel size of one font dot (texts are ``9 * text_scale`` px high).
        caption_y: top row of the caption (``-1`` without a caption).
        label_y: top row of the panel labels.
        panel_y: top row of the five panels (world, then the four layers).
        panel_x: left column of each of the five panels.
        panel_h, panel_w: size of one panel.
        bar_y, bar_h: top row and height of the colour bars under the four layer panels.
        scale_y: top row of the colour-bar texts (``0`` and the scale maximum).
    """

    height: int
    width: int
    text_scale: int
    caption_y: int
    label_y: int
    panel_y: int
    panel_x: tuple[int, ...]
    panel_h: int
    panel_w: int
    bar_y: int
    bar_h: int
    scale_y: int


def frame_layout(
    grid_shape: tuple[int, int], cell_px: int = 12, caption: bool = False
) -> FrameLayout:
    """The :class:`FrameLayout` of :func:`render_frame` for a grid of ``grid_shape`` cells.

    Rows, top to bottom: optional caption, panel labels, the five panels of :func:`render_rgb`
    (shifted right by a margin of ``2 * text_scale`` px, the same margin on the right), a colour
    bar under each layer panel, and the texts of the bars (``0`` left, the maximum right). The
    text scale is 1 for panels narrower than 240 px, else 2.
    """
    cell_px = _check_cell_px(cell_px)
    h, w = int(grid_shape[0]), int(grid_shape[1])
    ph, pw = h * cell_px, w * cell_px
    s = 1 if pw < 240 else 2
    pad, th = 2 * s, _GLYPH_H * s
    y = 0
    caption_y = -1
    if caption:
        caption_y = y + pad
        y = caption_y + th
    label_y = y + pad
    panel_y = label_y + th + pad
    bar_y = panel_y + ph + pad
    bar_h = 4 * s
    scale_y = bar_y + bar_h + pad
    height = scale_y + th + pad
    gap = panel_gap(cell_px)
    margin = pad
    xs = (margin, *(margin + pw + gap + k * (gap + pw) for k in range(_N_LAYERS)))
    width = 2 * margin + pw + _N_LAYERS * (gap + pw)
    return FrameLayout(
        height=height,
        width=width,
        text_scale=s,
        caption_y=caption_y,
        label_y=label_y,
        panel_y=panel_y,
        panel_x=xs,
        panel_h=ph,
        panel_w=pw,
        bar_y=bar_y,
        bar_h=bar_h,
        scale_y=scale_y,
    )


def render_frame(
    kinds: np.ndarray,
    victims: np.ndarray,
    detected: np.ndarray,
    covered: np.ndarray,
    pos: np.ndarray,
    fields: np.ndarray,
    *,
    cell_px: int = 12,
    sensing_radius: int = 2,
    comm_links: np.ndarray | None = None,
    scales: np.ndarray | None = None,
    caption: str | None = None,
    heat_levels: int | None = None,
    failed: np.ndarray | None = None,
    alarms: np.ndarray | None = None,
    down_links: np.ndarray | None = None,
    delayed_links: np.ndarray | None = None,
) -> np.ndarray:
    """The full labelled frame: the world and the four pheromone layers as labelled heat maps.

    The panels are those of :func:`render_rgb` (same arguments); above them the labels
    ``world``, ``coverage``, ``victim``, ``risk``, ``comm`` in the built-in font, an optional
    ``caption`` line on top, and under each layer panel its colour bar (the :data:`HEAT_STOPS`
    ramp from 0 on the left to the top of the scale on the right) with the texts ``0`` and
    ``max <value>``. ``scales`` fixes the top of each layer's scale (a replay passes the
    episode maximum, so that its frames are comparable); without it each layer uses its
    current maximum. Geometry: :func:`frame_layout`.

    Returns:
        ``(layout.height, layout.width, 3) uint8``.
    """
    kinds = np.asarray(kinds)
    if kinds.ndim != 2:
        raise ValueError(f"kinds must be 2-D (H, W), got shape {kinds.shape}")
    fields = np.asarray(fields, dtype=np.float64)
    lay = frame_layout(kinds.shape, cell_px, caption is not None)
    top = layer_scales(fields, scales)
    out = np.empty((lay.height, lay.width, 3), dtype=np.uint8)
    out[...] = _rgb("background")
    x0 = lay.panel_x[0]
    out[lay.panel_y : lay.panel_y + lay.panel_h, x0 : lay.width - x0] = render_rgb(
        kinds,
        victims,
        detected,
        covered,
        pos,
        fields,
        cell_px=cell_px,
        sensing_radius=sensing_radius,
        comm_links=comm_links,
        scales=top,
        heat_levels=heat_levels,
        failed=failed,
        alarms=alarms,
        down_links=down_links,
        delayed_links=delayed_links,
    )
    s, ink = lay.text_scale, _rgb("text")
    if caption is not None:
        draw_text(out, caption, lay.caption_y, x0, ink, s)
    names = ("world", *LAYER_NAMES)
    for px, name in zip(lay.panel_x, names, strict=True):
        draw_text(out, name, lay.label_y, px, ink, s, x_max=px + lay.panel_w)
    ramp = colormap(_quantise(np.linspace(0.0, 1.0, lay.panel_w), heat_levels))
    for k in range(_N_LAYERS):
        x0 = lay.panel_x[k + 1]
        out[lay.bar_y : lay.bar_y + lay.bar_h, x0 : x0 + lay.panel_w] = ramp[None]
        inset = 2 * s  # keeps the texts of neighbouring bars apart
        draw_text(out, "0", lay.scale_y, x0 + inset, ink, s)
        label = f"max {format_scale(top[k])}"
        right = x0 + lay.panel_w - inset
        lx = max(x0 + inset + text_width("0 ", s), right - text_width(label, s))
        draw_text(out, label, lay.scale_y, lx, ink, s, x_max=right)
    return out


def engine_frame(
    engine: Any,
    *,
    cell_px: int | None = None,
    scales: np.ndarray | None = None,
    caption: bool = True,
) -> np.ndarray:
    """:func:`render_frame` of a live :class:`~stigmarl.sim.engine.Engine` (after ``reset``).

    The layers are the shared map (global comm) or the element-wise maximum of the drones'
    maps (local comm); the comm links drawn are those of the last step; each layer's scale is
    its current maximum unless ``scales`` is given. ``cell_px`` defaults to
    :func:`default_cell_px` of the grid.
    """
    world = engine.world
    if world is None:
        raise RuntimeError("render() before reset()")
    cfg = engine.config
    if cell_px is None:
        cell_px = default_cell_px(world.shape)
    text = None
    if caption:
        cov = engine.n_covered / max(1, int((world.kinds != OBSTACLE).sum())) * 100.0
        text = (
            f"step {engine.t}/{cfg.max_steps}  coverage {cov:.1f}%  "
            f"victims {engine.n_detected}/{len(world.victims)}"
        )
    return render_frame(
        world.kinds,
        world.victims,
        engine.detected,
        engine.covered,
        engine.pos,
        engine.fields.max(axis=0),
        cell_px=cell_px,
        sensing_radius=cfg.sensing_radius,
        comm_links=engine.links,
        scales=scales,
        caption=text,
        failed=~engine.working,
        alarms=engine.alarms,
    )


def default_cell_px(grid_shape: tuple[int, int], panel_px: int = 480) -> int:
    """Cell size giving a panel about ``panel_px`` wide: ``clip(panel_px // max(H, W), 1, 12)``."""
    return int(np.clip(panel_px // max(1, max(grid_shape)), 1, 12))
