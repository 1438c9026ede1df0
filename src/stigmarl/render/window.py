"""The human-mode matplotlib window (:class:`HumanWindow`) and the display check."""

from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np

__all__ = ["DisplayError", "HumanWindow", "check_display"]


class DisplayError(RuntimeError):
    """``render_mode="human"`` cannot open a window here (no display, no interactive backend)."""


_NON_INTERACTIVE = {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"}


def check_display(environ: dict[str, str] | None = None, platform: str | None = None) -> None:
    """Raise :class:`DisplayError` (a one-line reason) when no window can be shown.

    On Linux and the BSDs a display needs ``DISPLAY`` (X11) or ``WAYLAND_DISPLAY``; macOS and
    Windows always have one.
    """
    env = os.environ if environ is None else environ
    plat = sys.platform if platform is None else platform
    if plat.startswith(("linux", "freebsd", "openbsd", "netbsd")) and not (
        env.get("DISPLAY") or env.get("WAYLAND_DISPLAY")
    ):
        raise DisplayError(
            "render_mode='human' needs a display (DISPLAY is not set); use 'rgb_array' or 'ansi'"
        )


class HumanWindow:
    """A matplotlib window showing frames (``render_mode="human"``).

    Nothing is imported or opened until the first :meth:`show`, which raises
    :class:`DisplayError` when there is no display or matplotlib has no interactive backend.
    """

    def __init__(self, title: str = "stigmarl", fps: float = 10.0) -> None:
        self.title = title
        self.fps = float(fps)
        self._fig: Any = None
        self._im: Any = None
        self._plt: Any = None

    def _open(self, frame: np.ndarray) -> None:
        check_display()
        import matplotlib

        backend = str(matplotlib.get_backend())
        if backend.lower() in _NON_INTERACTIVE:
            raise DisplayError(
                f"render_mode='human' needs an interactive matplotlib backend, but the backend "
                f"is {backend!r} (install tkinter or set MPLBACKEND); use 'rgb_array' or 'ansi'"
            )
        import matplotlib.pyplot as plt

        self._plt = plt
        h, w = frame.shape[:2]
        dpi = 100.0
        self._fig = plt.figure(self.title, figsize=(w / dpi, h / dpi), dpi=dpi)
        ax = self._fig.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.set_axis_off()
        self._im = ax.imshow(frame, interpolation="nearest")
        plt.show(block=False)

    def show(self, frame: np.ndarray) -> None:
        """Draw ``frame`` (``(H, W, 3) uint8``) and let the window's event loop run briefly."""
        plt = self._plt
        if self._fig is None or not plt.fignum_exists(self._fig.number):
            self._fig = None
            self._open(frame)
            plt = self._plt
        elif self._im.get_array().shape != frame.shape:
            self._im.remove()
            self._im = self._fig.axes[0].imshow(frame, interpolation="nearest")
        else:
            self._im.set_data(frame)
        self._fig.canvas.draw_idle()
        plt.pause(1.0 / self.fps)

    def close(self) -> None:
        """Close the window (if one was opened)."""
        if self._fig is not None and self._plt is not None:
            self._plt.close(self._fig)
        self._fig = self._im = None
