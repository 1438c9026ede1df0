"""The ``patch`` observation: the raw window around each drone, for learners that learn their
own gradients (issue 13), written beside the observed feature columns.

One compiled pass per drone over its ``(2r + 1) x (2r + 1)`` window of the map it reads (its
own in local comm, the shared one in global comm): the four layers clipped to ``[0, tau_max]``
(as the Eq. (2) features are), then the obstacle and hazard masks, channel-major
(:data:`~stigmarl.sim.params.PATCH_CHANNELS`); a cell off the grid is an obstacle with no
pheromone. The PettingZoo env (:attr:`~stigmarl.sim.engine.Engine.obs`) and the vector env
(:mod:`stigmarl._vector_kernels`) call the same kernel.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from stigmarl.sim.maps import HAZARD, OBSTACLE

__all__ = ["write_obs"]

N_CHANNELS = 6  # len(PATCH_CHANNELS): the four layers, obstacle, hazard


@njit(cache=True)
def write_obs(fields, kinds, pos, local, radius, tau_max, feats, cols, out) -> None:  # noqa: ANN001
    """``out (N, F) float32``: for each drone its window (``radius >= 0``; ``6 (2r + 1)^2``
    values, channel, row, column order), then its feature columns ``feats[i, cols]``.

    Args:
        fields: ``(M, 4, H, W)`` current maps; ``kinds``: ``(H, W)`` cell kinds.
        pos: ``(N, 2)`` drone cells; ``local``: each drone reads its own map.
        radius: the window's radius (-1: no window, the columns only).
        tau_max: the clip of the pheromone channels; ``feats``: ``(N, 18)`` features;
        cols: ``int64`` the observed columns.
    """
    h, w = kinds.shape
    side = 2 * radius + 1
    for i in range(pos.shape[0]):
        m = i if local else 0
        q = 0
        if radius >= 0:
            for ch in range(N_CHANNELS):
                for dr in range(side):
                    r = pos[i, 0] - radius + dr
                    for dc in range(side):
                        c = pos[i, 1] - radius + dc
                        inside = 0 <= r < h and 0 <= c < w
                        if not inside:
                            v = 1.0 if ch == 4 else 0.0  # off the grid: an obstacle, empty
                        elif ch < 4:
                            v = min(max(fields[m, ch, r, c], 0.0), tau_max)
                        elif ch == 4:
                            v = 1.0 if kinds[r, c] == OBSTACLE else 0.0
                        else:
                            v = 1.0 if kinds[r, c] == HAZARD else 0.0
                        out[i, q] = np.float32(v)
                        q += 1
        for k in range(cols.shape[0]):
            out[i, q + k] = np.float32(feats[i, cols[k]])
