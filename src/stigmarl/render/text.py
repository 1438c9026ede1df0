"""Plain-text (ANSI-free) rendering of a scene: :func:`render_ansi` and its characters."""

from __future__ import annotations

import numpy as np

from stigmarl.render.raster import _check_scene
from stigmarl.sim.maps import HAZARD, OBSTACLE

__all__ = ["ANSI_CHARS", "ANSI_LEGEND", "render_ansi"]

#: Characters of :func:`render_ansi`.
ANSI_CHARS: dict[str, str] = {
    "obstacle": "#",
    "hazard": "~",
    "victim": "V",
    "victim_found": "v",
    "drones_shared": "*",
    "free_covered": ",",
    "free": ".",
}

#: Last line of :func:`render_ansi`.
ANSI_LEGEND = (
    "# obstacle  ~ hazard  V victim  v found  0-9 drone (index mod 10)  * drones sharing  "
    ", covered  . free"
)


def render_ansi(
    kinds: np.ndarray,
    victims: np.ndarray,
    detected: np.ndarray,
    covered: np.ndarray,
    pos: np.ndarray,
) -> str:
    """Render the scene as plain ASCII text.

    Args:
        kinds: ``(H, W) int8`` cell kinds.
        victims: ``(V, 2) int64`` victim cells.
        detected: ``(V,) bool`` found flags.
        covered: ``(H, W) bool`` coverage.
        pos: ``(N, 2) int64`` drone cells.

    Returns:
        ``H`` rows of ``W`` characters followed by the legend line :data:`ANSI_LEGEND`, joined
        by ``"\\n"`` (no trailing newline). Characters: ``#`` obstacle, ``~`` hazard, ``V``
        unfound victim, ``v`` found victim, ``0``-``9`` a drone (index mod 10), ``*`` several
        drones on one cell, ``,`` covered free cell, ``.`` uncovered free cell. Drones are drawn
        over everything, victims over the cell kind.
    """
    kinds, victims, detected, covered, pos = _check_scene(kinds, victims, detected, covered, pos)
    c = ANSI_CHARS
    grid = np.where(covered, c["free_covered"], c["free"]).astype("<U1")
    grid[kinds == HAZARD] = c["hazard"]
    grid[kinds == OBSTACLE] = c["obstacle"]
    if len(victims):
        grid[victims[:, 0], victims[:, 1]] = np.where(detected, c["victim_found"], c["victim"])
    if len(pos):
        h, w = kinds.shape
        flat = pos[:, 0] * w + pos[:, 1]
        counts = np.bincount(flat, minlength=h * w)
        digits = np.array([str(i % 10) for i in range(len(pos))])
        grid[pos[:, 0], pos[:, 1]] = np.where(counts[flat] > 1, c["drones_shared"], digits)
    rows = ["".join(row) for row in grid]
    rows.append(ANSI_LEGEND)
    return "\n".join(rows)
