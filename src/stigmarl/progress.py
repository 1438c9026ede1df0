"""A dependency-free progress bar: count, rate and ETA on a terminal, silent otherwise."""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress"]


def _clock(seconds: float) -> str:
    seconds = max(0, int(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """``Progress(total, "train")``; call :meth:`update` as work is done, :meth:`close` at the end.

    Draws ``desc  done/total [#####.....] rate/s ETA mm:ss postfix`` on ``stream`` (stderr) when
    it is a terminal (``postfix``: a short status the caller sets, e.g. the recent return), at
    most ten times a second; draws nothing when it is not (logs and CI stay clean).
    """

    def __init__(
        self,
        total: int,
        desc: str,
        *,
        unit: str = "it",
        stream: TextIO | None = None,
        enabled: bool | None = None,
        initial: int = 0,
    ) -> None:
        self.total = max(0, int(total))
        self.desc = desc
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.done = initial
        self._start_done = initial
        self._start = time.monotonic()
        self._last_draw = 0.0
        self.postfix = ""

    def update(self, n: int = 1) -> None:
        """Record ``n`` more units done."""
        self.done += n
        now = time.monotonic()
        if self.enabled and (now - self._last_draw >= 0.1 or self.done >= self.total):
            self._last_draw = now
            self._draw(now)

    def rate(self) -> float:
        """Units per second since the start (of this process's share of the work)."""
        elapsed = time.monotonic() - self._start
        return (self.done - self._start_done) / elapsed if elapsed > 0 else 0.0

    def _draw(self, now: float) -> None:
        rate = self.rate()
        left = (self.total - self.done) / rate if rate > 0 else 0.0
        width = 24
        filled = int(width * self.done / self.total) if self.total else width
        bar = "#" * filled + "." * (width - filled)
        self.stream.write(
            f"\r{self.desc}  {self.done}/{self.total} [{bar}] "
            f"{rate:.1f} {self.unit}/s ETA {_clock(left)} {self.postfix}  "
        )
        self.stream.flush()

    def close(self) -> None:
        """Finish the line (terminal only)."""
        if self.enabled:
            self._draw(time.monotonic())
            self.stream.write("\n")
            self.stream.flush()
