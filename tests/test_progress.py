"""The progress bar: count, rate and ETA on a terminal; nothing when not a terminal."""

from __future__ import annotations

import io

from stigmarl.progress import Progress


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_draws_count_rate_and_eta_on_a_terminal():
    out = _Tty()
    bar = Progress(4, "train hybrid", unit="ep", stream=out)
    for _ in range(4):
        bar.update()
    bar.close()
    text = out.getvalue()
    assert "train hybrid  4/4 [" in text and " ep/s ETA " in text
    assert text.endswith("\n") and "\r" in text


def test_silent_when_not_a_terminal():
    out = io.StringIO()
    bar = Progress(3, "evaluate", stream=out)
    bar.update(3)
    bar.close()
    assert out.getvalue() == ""


def test_resumed_work_counts_from_the_initial_value():
    out = _Tty()
    bar = Progress(10, "reproduce", unit="job", stream=out, initial=6)
    bar.update(4)
    bar.close()
    assert "10/10" in out.getvalue()
    assert bar.rate() > 0
