"""Rendering of a search-and-rescue scene as text (ANSI-free) or as an RGB image.

Two renderers share the same inputs:

- ``kinds``: ``(H, W) int8`` cell kinds (``FREE=0``, ``OBSTACLE=1``, ``HAZARD=2``, SPEC §1);
- ``victims``: ``(V, 2) int64`` victim cells ``(row, col)``;
- ``detected``: ``(V,) bool``, whether each victim has been found;
- ``covered``: ``(H, W) bool``, the global coverage ground truth (SPEC §3);
- ``pos``: ``(N, 2) int64`` drone cells ``(row, col)``.

:func:`render_ansi` returns plain ASCII (no escape codes, safe to write to files).
:func:`render_rgb` returns an ``(H_px, W_px, 3) uint8`` image built with numpy only: the world
panel, optionally followed by four pheromone heat-map panels (:func:`layer_panels`).
:func:`render_frame` (what ``render_mode="rgb_array"`` returns) adds labels in a built-in 5 x 7
bitmap font (with descenders), an optional caption and a colour bar with its maximum under each
layer;
:class:`HumanWindow` shows frames in a matplotlib window (``render_mode="human"``) and raises
:class:`DisplayError` with a one-line reason where no window can be opened.

Colours are fixed module constants (:data:`COLORS`, :data:`HEAT_STOPS`) so images are
reproducible and comparable between runs.
"""

from stigmarl.render.font import draw_text, text_mask, text_width
from stigmarl.render.frame import (
    LAYER_NAMES,
    FrameLayout,
    default_cell_px,
    engine_frame,
    format_scale,
    frame_layout,
    render_frame,
)
from stigmarl.render.raster import (
    COLORS,
    HEAT_STOPS,
    colormap,
    layer_panels,
    layer_scales,
    panel_gap,
    render_rgb,
)
from stigmarl.render.text import ANSI_CHARS, ANSI_LEGEND, render_ansi
from stigmarl.render.window import DisplayError, HumanWindow, check_display

__all__ = [
    "ANSI_CHARS",
    "ANSI_LEGEND",
    "COLORS",
    "HEAT_STOPS",
    "LAYER_NAMES",
    "DisplayError",
    "FrameLayout",
    "HumanWindow",
    "check_display",
    "colormap",
    "default_cell_px",
    "draw_text",
    "engine_frame",
    "format_scale",
    "frame_layout",
    "layer_panels",
    "layer_scales",
    "panel_gap",
    "render_ansi",
    "render_frame",
    "render_rgb",
    "text_mask",
    "text_width",
]
