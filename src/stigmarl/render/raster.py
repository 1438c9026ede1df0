"""Drawing primitives and the unlabelled RGB image of a scene (world panel and heat maps).

The colour constants (:data:`COLORS`, :data:`HEAT_STOPS`), the heat colormap, the per-cell block
painting and :func:`render_rgb` live here, with the scene validation both renderers share.
"""

from __future__ import annotations

import numpy as np

from stigmarl.sim.maps import FREE, HAZARD, OBSTACLE

__all__ = [
    "COLORS",
    "HEAT_STOPS",
    "colormap",
    "layer_panels",
    "layer_scales",
    "panel_gap",
    "render_rgb",
]

#: RGB colours (0-255) of the world panel.
#:
#: - ``background``: gap between panels (pure white);
#: - ``free``: free cell not yet covered (near white);
#: - ``free_covered``: free cell covered by some drone's sensing window (light blue tint);
#: - ``obstacle``: obstacle cell (dark grey);
#: - ``hazard``: hazard cell not yet covered (orange);
#: - ``hazard_covered``: covered hazard cell (orange tinted towards blue);
#: - ``victim``: marker of an unfound victim (red), a centred square half the cell wide;
#: - ``victim_found``: marker of a found victim (green);
#: - ``drone``: drone disc (blue), centred, smaller than the cell so its corners keep the cell's
#:   colour;
#: - ``sensing``: 1-px outline of each drone's ``(2 r_s + 1)^2`` window, clipped to the grid;
#: - ``comm_link``: 1-px line between the centres of two linked drones (purple);
#: - ``comm_link_down``: dotted line between two drones in range whose link is down (grey);
#: - ``comm_link_delayed``: dashed line of a link up that carried an older map (teal);
#: - ``drone_failed``: a failed drone, a cross over its cell (dark red), without its window;
#: - ``false_alarm``: 1-px outline of a cell where a false alarm was raised in the step
#:   (in a video that skips steps: since the frame before) (magenta);
#: - ``text``: labels, caption and colour-bar texts of :func:`render_frame` (near black).
COLORS: dict[str, tuple[int, int, int]] = {
    "background": (255, 255, 255),
    "free": (246, 246, 242),
    "free_covered": (200, 222, 245),
    "obstacle": (64, 64, 64),
    "hazard": (247, 148, 30),
    "hazard_covered": (222, 150, 100),
    "victim": (220, 30, 30),
    "victim_found": (30, 170, 60),
    "drone": (25, 60, 210),
    "sensing": (90, 130, 200),
    "comm_link": (150, 50, 190),
    "comm_link_down": (160, 160, 170),
    "comm_link_delayed": (0, 150, 150),
    "drone_failed": (140, 20, 20),
    "false_alarm": (230, 0, 200),
    "text": (20, 20, 20),
}

#: Heat-map colormap: five equally spaced stops (at 0, 0.25, 0.5, 0.75, 1) sampled from
#: matplotlib's *viridis*, linearly interpolated per channel. Dark purple is 0, yellow is the
#: layer's current maximum; brightness increases monotonically along the ramp.
HEAT_STOPS: np.ndarray = np.array(
    [
        [68, 1, 84],
        [59, 82, 139],
        [33, 145, 140],
        [94, 201, 98],
        [253, 231, 37],
    ],
    dtype=np.float64,
)

_N_LAYERS = 4


_LINK_COLOR = {
    "down_links": "comm_link_down",
    "comm_links": "comm_link",
    "delayed_links": "comm_link_delayed",
}


def _rgb(name: str) -> np.ndarray:
    return np.array(COLORS[name], dtype=np.uint8)


def _check_scene(
    kinds: np.ndarray,
    victims: np.ndarray,
    detected: np.ndarray,
    covered: np.ndarray,
    pos: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validate shapes and coerce dtypes; return ``(kinds, victims, detected, covered, pos)``."""
    kinds = np.asarray(kinds)
    if kinds.ndim != 2:
        raise ValueError(f"kinds must be 2-D (H, W), got shape {kinds.shape}")
    h, w = kinds.shape
    victims = np.asarray(victims, dtype=np.int64).reshape(-1, 2)
    detected = np.asarray(detected, dtype=bool).reshape(-1)
    if detected.shape[0] != victims.shape[0]:
        raise ValueError(
            f"detected has {detected.shape[0]} entries but there are {victims.shape[0]} victims"
        )
    covered = np.asarray(covered, dtype=bool)
    if covered.shape != kinds.shape:
        raise ValueError(f"covered has shape {covered.shape}, expected {kinds.shape}")
    pos = np.asarray(pos, dtype=np.int64).reshape(-1, 2)
    for name, cells in (("victims", victims), ("pos", pos)):
        if cells.size and (
            cells[:, 0].min() < 0
            or cells[:, 0].max() >= h
            or cells[:, 1].min() < 0
            or cells[:, 1].max() >= w
        ):
            raise ValueError(f"{name} has a cell outside the {h}x{w} grid")
    return kinds, victims, detected, covered, pos


def panel_gap(cell_px: int) -> int:
    """Width in pixels of the background gap between two panels: ``max(2, cell_px // 2)``."""
    return max(2, int(cell_px) // 2)


def colormap(values: np.ndarray) -> np.ndarray:
    """Map values in ``[0, 1]`` to RGB with the :data:`HEAT_STOPS` ramp.

    Args:
        values: float array of any shape ``S``; values are clipped to ``[0, 1]``, NaN maps to 0.

    Returns:
        ``S + (3,) uint8`` colours.
    """
    x = np.clip(np.nan_to_num(np.asarray(values, dtype=np.float64), nan=0.0), 0.0, 1.0)
    n_seg = len(HEAT_STOPS) - 1
    t = x * n_seg
    i = np.minimum(t.astype(np.int64), n_seg - 1)
    f = (t - i)[..., None]
    rgb = HEAT_STOPS[i] * (1.0 - f) + HEAT_STOPS[i + 1] * f
    return np.rint(rgb).astype(np.uint8)


def _blocks(cell_rgb: np.ndarray, cell_px: int, out: np.ndarray | None = None) -> np.ndarray:
    """Expand an ``(H, W, 3)`` per-cell image into ``(H*cell_px, W*cell_px, 3)`` blocks.

    Writes into ``out`` (which may be a column slice of a larger image) when given. Columns are
    repeated first on the small image, then rows are broadcast, which is ~10x faster than two
    ``np.repeat`` calls on the full-size image.
    """
    h, w, _ = cell_rgb.shape
    if out is None:
        out = np.empty((h * cell_px, w * cell_px, 3), dtype=np.uint8)
    rows = np.repeat(cell_rgb, cell_px, axis=1)  # (H, W*cell_px, 3)
    # Splitting the first axis of a (possibly column-sliced) array is always a view.
    out.reshape(h, cell_px, w * cell_px, 3)[...] = rows[:, None]
    return out


def layer_scales(fields: np.ndarray, scales: np.ndarray | None = None) -> np.ndarray:
    """``(4,) float64`` top of each layer's colour scale.

    ``scales`` (``(4,)``, e.g. the maximum of each layer over a whole episode, so that the frames
    of a replay are comparable) is used where it is positive; elsewhere (and when ``scales`` is
    ``None``) the layer's current maximum; 1.0 for a layer that is nowhere positive.
    """
    fields = np.asarray(fields, dtype=np.float64)
    if fields.ndim != 3 or fields.shape[0] != _N_LAYERS:
        raise ValueError(f"fields must have shape (4, H, W), got {fields.shape}")
    clean = np.nan_to_num(fields, nan=0.0, posinf=0.0, neginf=0.0)
    vmax = clean.reshape(_N_LAYERS, -1).max(axis=1, initial=0.0)
    if scales is not None:
        given = np.asarray(scales, dtype=np.float64).reshape(-1)
        if given.shape != (_N_LAYERS,):
            raise ValueError(f"scales must have 4 entries (one per layer), got {given.shape}")
        vmax = np.where(np.isfinite(given) & (given > 0.0), given, vmax)
    return np.where(vmax > 0.0, vmax, 1.0)


def _quantise(x: np.ndarray, levels: int | None) -> np.ndarray:
    """Round ``x`` in ``[0, 1]`` to ``levels`` equally spaced values (``None``: unchanged)."""
    if levels is None:
        return x
    if int(levels) < 2:
        raise ValueError(f"heat_levels must be >= 2, got {levels}")
    n = int(levels) - 1
    return np.rint(np.clip(x, 0.0, 1.0) * n) / n


def _layer_cells(
    fields: np.ndarray, scales: np.ndarray | None = None, levels: int | None = None
) -> np.ndarray:
    """``(4, H, W, 3) uint8`` per-cell heat colours of the layers (see :func:`layer_panels`)."""
    top = layer_scales(fields, scales)
    clean = np.nan_to_num(np.asarray(fields, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return colormap(_quantise(np.clip(clean / top[:, None, None], 0.0, 1.0), levels))


def layer_panels(
    fields: np.ndarray, cell_px: int = 12, *, scales: np.ndarray | None = None
) -> list[np.ndarray]:
    """Heat maps of the four pheromone layers.

    Each layer has its own colour scale: 0 (and any negative value) maps to the first
    :data:`HEAT_STOPS` colour, the top of the scale (see :func:`layer_scales`: ``scales`` if
    given, else the layer's current maximum) to the last; values above the top are clipped. A
    layer whose maximum is not positive is drawn entirely in the first colour.

    Args:
        fields: ``(4, H, W) float64`` layers in SPEC §4 order (coverage, victim, risk, comm).
        cell_px: side in pixels of one cell's block.
        scales: optional ``(4,)`` fixed top of each layer's scale (a replay's episode maximum).

    Returns:
        A list of 4 ``(H*cell_px, W*cell_px, 3) uint8`` panels, in layer order.
    """
    cell_px = _check_cell_px(cell_px)
    rgb = _layer_cells(fields, scales)
    return [_blocks(rgb[k], cell_px) for k in range(_N_LAYERS)]


def _check_cell_px(cell_px: int) -> int:
    cell_px = int(cell_px)
    if cell_px < 1:
        raise ValueError(f"cell_px must be >= 1, got {cell_px}")
    return cell_px


def _inset_square(cell_px: int, margin: int) -> tuple[np.ndarray, np.ndarray]:
    """Block offsets ``(dy, dx)`` of a square inset by ``margin`` (whole block if empty)."""
    if cell_px - 2 * margin < 1:
        margin = 0
    side = np.arange(margin, cell_px - margin)
    dy, dx = np.meshgrid(side, side, indexing="ij")
    return dy.ravel(), dx.ravel()


def _disc(cell_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets ``(dy, dx)`` of the drone disc inside a block (the whole block if ``cell_px < 3``).

    The disc is centred on the block with radius ``cell_px / 2 - m``, ``m = max(1,
    round(cell_px / 6))``, so the block's corner pixels are never part of it.
    """
    if cell_px < 3:
        return _inset_square(cell_px, 0)
    m = max(1, round(cell_px / 6))
    radius = cell_px / 2 - m
    c = (cell_px - 1) / 2
    yy, xx = np.mgrid[0:cell_px, 0:cell_px]
    inside = (yy - c) ** 2 + (xx - c) ** 2 <= radius**2 + 1e-9
    inside[cell_px // 2, cell_px // 2] = True  # the block's centre pixel is always drone
    dy, dx = np.nonzero(inside)
    return dy, dx


def _cross(cell_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets ``(dy, dx)`` of a failed drone's cross: both diagonals of the block, inset like
    the disc (the whole block if ``cell_px < 3``)."""
    if cell_px < 3:
        return _inset_square(cell_px, 0)
    m = max(1, round(cell_px / 6))
    k = np.arange(m, cell_px - m)
    return np.concatenate([k, k]), np.concatenate([k, cell_px - 1 - k])


def _paint_blocks(
    img: np.ndarray,
    cells: np.ndarray,
    offsets: tuple[np.ndarray, np.ndarray],
    colors: np.ndarray,
    cell_px: int,
) -> None:
    """Paint the pixel pattern ``offsets`` into the blocks of ``cells`` ((K, 2)) in place.

    ``colors`` is ``(3,)`` or ``(K, 3)``.
    """
    if not len(cells):
        return
    dy, dx = offsets
    ys = cells[:, 0:1] * cell_px + dy[None, :]
    xs = cells[:, 1:2] * cell_px + dx[None, :]
    colors = np.asarray(colors, dtype=np.uint8)
    if colors.ndim == 2:
        colors = np.broadcast_to(colors[:, None, :], (*ys.shape, 3))
    img[ys, xs] = colors


def _draw_outlines(
    img: np.ndarray,
    pos: np.ndarray,
    radius: int,
    grid_shape: tuple[int, int],
    cell_px: int,
    color: np.ndarray,
) -> None:
    """Draw the 1-px outline of each drone's sensing window (clipped to the grid) in place."""
    h, w = grid_shape
    r0 = np.maximum(pos[:, 0] - radius, 0) * cell_px
    r1 = (np.minimum(pos[:, 0] + radius, h - 1) + 1) * cell_px - 1
    c0 = np.maximum(pos[:, 1] - radius, 0) * cell_px
    c1 = (np.minimum(pos[:, 1] + radius, w - 1) + 1) * cell_px - 1
    for y0, y1, x0, x1 in zip(r0, r1, c0, c1, strict=True):
        img[y0, x0 : x1 + 1] = color
        img[y1, x0 : x1 + 1] = color
        img[y0 : y1 + 1, x0] = color
        img[y0 : y1 + 1, x1] = color


def _line_pixels(p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise segments ``p0[k] -> p1[k]`` ((K, 2) pixel coords) into 1-px lines.

    Each segment is sampled at ``max(|dy|, |dx|) + 1`` evenly spaced points rounded to the
    nearest pixel (a DDA line, 8-connected, endpoints included). Returns ``(ys, xs)``.
    """
    d = p1 - p0
    n = np.abs(d).max(axis=1) + 1  # points per segment
    seg = np.repeat(np.arange(len(n)), n)
    start = np.cumsum(n) - n
    k = np.arange(int(n.sum())) - start[seg]
    t = k / np.maximum(n[seg] - 1, 1)
    ys = np.rint(p0[seg, 0] + t * d[seg, 0]).astype(np.int64)
    xs = np.rint(p0[seg, 1] + t * d[seg, 1]).astype(np.int64)
    return ys, xs


def render_rgb(
    kinds: np.ndarray,
    victims: np.ndarray,
    detected: np.ndarray,
    covered: np.ndarray,
    pos: np.ndarray,
    fields: np.ndarray | None = None,
    *,
    cell_px: int = 12,
    sensing_radius: int = 2,
    comm_links: np.ndarray | None = None,
    scales: np.ndarray | None = None,
    heat_levels: int | None = None,
    failed: np.ndarray | None = None,
    alarms: np.ndarray | None = None,
    down_links: np.ndarray | None = None,
    delayed_links: np.ndarray | None = None,
) -> np.ndarray:
    """Render the scene as an RGB image (no labels; :func:`render_frame` adds them).

    The world panel has one ``cell_px x cell_px`` block per cell, drawn in this order: cell
    colour (free / covered free / obstacle / hazard / covered hazard), victim markers (a
    centred square about half the cell wide, red if unfound, green if found), the 1-px outline
    of every drone's sensing window ``max(|dr|, |dc|) <= sensing_radius`` clipped to the grid,
    the 1-px comm-link lines between linked drone centres, and the drone discs (centred,
    smaller than the cell; for ``cell_px < 3`` a drone fills its block). Colours are in
    :data:`COLORS`. The centre pixel of cell ``(r, c)`` is ``(r*cell_px + cell_px//2,
    c*cell_px + cell_px//2)``.

    When ``fields`` is given, the four panels of :func:`layer_panels` follow to the right, each
    preceded by a :func:`panel_gap`-wide ``background`` gap.

    Args:
        kinds: ``(H, W) int8`` cell kinds.
        victims: ``(V, 2) int64`` victim cells.
        detected: ``(V,) bool`` found flags.
        covered: ``(H, W) bool`` coverage.
        pos: ``(N, 2) int64`` drone cells.
        fields: optional ``(4, H, W) float64`` pheromone layers (coverage, victim, risk, comm).
        cell_px: side in pixels of one cell's block (>= 1).
        sensing_radius: Chebyshev radius ``r_s`` of the drawn sensing windows; negative
            disables the outlines.
        comm_links: optional ``(N, N) bool``; a line is drawn for each pair ``i < j`` with
            ``comm_links[i, j]`` or ``comm_links[j, i]`` (the diagonal is ignored).
        scales: optional ``(4,)`` fixed top of each layer's colour scale (see
            :func:`layer_scales`); default: each layer's current maximum.
        heat_levels: optional number of distinct heat colours (values are rounded to
            ``heat_levels`` equally spaced steps of the scale; used for GIF palettes).
        failed: optional ``(N,) bool`` drones that have failed: drawn as a cross
            (``drone_failed``), without a sensing window or links.
        alarms: optional ``(K, 2)`` cells of this frame's false alarms: a 1-px outline
            (``false_alarm``) drawn after the windows and links, before the drones.
        down_links: optional ``(N, N) bool`` links in range but down this step: a dotted
            line (``comm_link_down``, every other pixel), drawn before the links up.
        delayed_links: optional ``(N, N) bool`` links up that carried an older map (message
            delay): a dashed line (``comm_link_delayed``, two pixels of every three) drawn
            instead of the solid one.

    Returns:
        ``(H*cell_px, W_px, 3) uint8`` with ``W_px = W*cell_px`` without fields and
        ``W_px = W*cell_px + 4*(panel_gap(cell_px) + W*cell_px)`` with fields.
    """
    kinds, victims, detected, covered, pos = _check_scene(kinds, victims, detected, covered, pos)
    cell_px = _check_cell_px(cell_px)
    h, w = kinds.shape

    # Cell colours, then blocks.
    palette = np.array(
        [
            COLORS["free"],
            COLORS["free_covered"],
            COLORS["obstacle"],
            COLORS["obstacle"],
            COLORS["hazard"],
            COLORS["hazard_covered"],
        ],
        dtype=np.uint8,
    )
    kind_idx = np.select([kinds == OBSTACLE, kinds == HAZARD], [1, 2], default=FREE)
    pw = w * cell_px
    if fields is None:
        out = np.empty((h * cell_px, pw, 3), dtype=np.uint8)
    else:
        fields = np.asarray(fields)
        if fields.shape != (_N_LAYERS, h, w):
            raise ValueError(f"fields has shape {fields.shape}, expected {(_N_LAYERS, h, w)}")
        gap = panel_gap(cell_px)
        out = np.empty((h * cell_px, pw + _N_LAYERS * (gap + pw), 3), dtype=np.uint8)
        heat = _layer_cells(fields, scales, heat_levels)
        for k in range(_N_LAYERS):
            x0 = pw + gap + k * (gap + pw)
            # Fill only the gaps (broadcasting a colour over the whole image is slow).
            out[:, x0 - gap : x0] = _rgb("background")
            _blocks(heat[k], cell_px, out=out[:, x0 : x0 + pw])
    world = _blocks(palette[kind_idx * 2 + covered], cell_px, out=out[:, :pw])

    # Victim markers.
    if len(victims):
        vcol = np.where(detected[:, None], _rgb("victim_found"), _rgb("victim"))
        _paint_blocks(world, victims, _inset_square(cell_px, max(1, cell_px // 4)), vcol, cell_px)

    dead = np.zeros(len(pos), dtype=bool) if failed is None else np.asarray(failed, dtype=bool)
    if dead.shape != (len(pos),):
        raise ValueError(f"failed has shape {dead.shape}, expected {(len(pos),)}")
    down = pos[dead]
    pos = pos[~dead]
    if len(pos):
        # Sensing-window outlines.
        if sensing_radius >= 0:
            _draw_outlines(world, pos, int(sensing_radius), (h, w), cell_px, _rgb("sensing"))

        # Comm links: the ones down first (dotted), then the ones up, then the delayed ones
        # over them (dashed)
        n_all = len(dead)
        drawn = (("down_links", down_links), ("comm_links", comm_links))
        for name, matrix in (*drawn, ("delayed_links", delayed_links)):
            if matrix is None:
                continue
            links = np.asarray(matrix, dtype=bool)
            if links.shape != (n_all, n_all):
                raise ValueError(f"{name} has shape {links.shape}, expected {(n_all, n_all)}")
            links = links[~dead][:, ~dead]  # (a failed drone has no link)
            ii, jj = np.nonzero(np.triu(links | links.T, k=1))
            if len(ii):
                centres = pos * cell_px + cell_px // 2
                ys, xs = _line_pixels(centres[ii], centres[jj])
                if name == "down_links":  # every other pixel of the line
                    ys, xs = ys[::2], xs[::2]
                elif name == "delayed_links":  # two of every three
                    keep = np.arange(len(ys)) % 3 != 2
                    ys, xs = ys[keep], xs[keep]
                world[ys, xs] = _rgb(_LINK_COLOR[name])

    if alarms is not None and len(alarms):
        cells = np.asarray(alarms, dtype=np.int64).reshape(-1, 2)
        _draw_outlines(world, cells, 0, (h, w), cell_px, _rgb("false_alarm"))
    # Drones.
    _paint_blocks(world, pos, _disc(cell_px), _rgb("drone"), cell_px)
    _paint_blocks(world, down, _cross(cell_px), _rgb("drone_failed"), cell_px)

    return out
