"""A dependency-free progress bar: count, rate and ETA on a terminal; in a log, a plain line a
minute for long work."""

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


LOG_EVERY = 60.0
"""Seconds between two plain progress lines when the stream is not a terminal."""


def _rate(rate: float, unit: str) -> str:
    """``12.3 ep/s``, or ``95.1 s/job`` below one unit a second."""
    if rate >= 1.0 or rate <= 0.0:
        return f"{rate:.1f} {unit}/s"
    return f"{1.0 / rate:.1f} s/{unit}"


class Progress:
    """``Progress(total, "train")``; call :meth:`update` as work is done, :meth:`close` at the end.

    Draws ``desc  done/total [#####.....] rate ETA mm:ss postfix`` on ``stream`` (stderr) when
    it is a terminal (``postfix``: a short status the caller sets, e.g. the recent return), at
    most ten times a second (``enabled`` forces the bar on or off, and ``False`` draws and
    writes nothing). When it is not (a log file, ``nohup``, CI), work that lasts writes a
    plain line ``desc  done/total unit  rate  elapsed mm:ss  ETA mm:ss postfix`` at an
    :meth:`update` once ``log_every`` seconds (default :data:`LOG_EVERY`) have passed since
    the last, and a last one at :meth:`close`; work shorter than that writes nothing, so
    quick commands stay quiet.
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
        log_every: float | None = None,
        from_first: bool = False,
    ) -> None:
        self.total = max(0, int(total))
        self.desc = desc
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        tty = self.stream.isatty()
        self.enabled = tty if enabled is None else enabled
        self._log_lines = enabled is None and not tty  # (enabled=False: nothing at all)
        self.done = initial
        self._start_done = initial
        self._start = time.monotonic()
        self._last_draw = 0.0
        self.log_every = LOG_EVERY if log_every is None else log_every
        self._last_log = self._start  # (the first line after log_every seconds)
        self._logged = False
        self.postfix = ""
        self.from_first = from_first
        self._first: tuple[float, int] | None = None  # (time, done) at the first update

    def update(self, n: int = 1) -> None:
        """Record ``n`` more units done."""
        self.done += n
        now = time.monotonic()
        if self._first is None:
            self._first = (now, self.done)
        if self.enabled:
            if now - self._last_draw >= 0.1 or self.done >= self.total:
                self._last_draw = now
                self._draw(now)
        elif self._log_lines and now - self._last_log >= self.log_every:
            self._last_log = now
            self._log(now)

    def start_from(self, done: int, total: int | None = None) -> None:
        """Count from ``done`` units (and, when given, to a new ``total``): for work that
        learns only once under way where it resumes (a resumed training run, whose first
        update says where it was). The units before ``done`` are not in the rate."""
        self.done = self._start_done = int(done)
        if total is not None:
            self.total = max(0, int(total))

    def rate(self) -> float:
        """Units per second of this process's share of the work since the start; with
        ``from_first``, from the first update on once there is a later one (for work whose
        first unit carries a set-up that is not its pace, such as compiling the kernels and
        building the worlds of a training; not for work done in parallel, whose first units
        end together)."""
        now = time.monotonic()
        first = self._first if self.from_first else None
        if first is not None and self.done > first[1] and now > first[0]:
            return (self.done - first[1]) / (now - first[0])
        elapsed = now - self._start
        return (self.done - self._start_done) / elapsed if elapsed > 0 else 0.0

    def _rate_and_eta(self) -> tuple[str, str]:
        """The rate so far (``12.3 ep/s``) and the time left at that rate (``01:05``)."""
        rate = self.rate()
        left = (self.total - self.done) / rate if rate > 0 else 0.0
        return _rate(rate, self.unit), _clock(left)

    def _draw(self, now: float) -> None:
        width = 24
        filled = int(width * self.done / self.total) if self.total else width
        bar = "#" * filled + "." * (width - filled)
        rate, eta = self._rate_and_eta()
        self.stream.write(
            f"\r{self.desc}  {self.done}/{self.total} [{bar}] {rate} ETA {eta} {self.postfix}  "
        )
        self.stream.flush()

    def _log(self, now: float) -> None:
        self._logged = True
        rate, eta = self._rate_and_eta()
        self.stream.write(
            f"{self.desc}  {self.done}/{self.total} {self.unit}  {rate}"
            f"  elapsed {_clock(now - self._start)}  ETA {eta} {self.postfix}".rstrip()
            + "\n"
        )
        self.stream.flush()

    def close(self) -> None:
        """Finish the line on a terminal; in a log, write the last line if any was written."""
        if self.enabled:
            self._draw(time.monotonic())
            self.stream.write("\n")
            self.stream.flush()
        elif self._logged:
            self._log(time.monotonic())
