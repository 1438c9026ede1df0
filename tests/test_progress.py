"""The progress bar: count, rate and ETA on a terminal; in a log, plain lines for long work."""

from __future__ import annotations

import io
import itertools

import pytest

from stigmarl.progress import Progress, _rate


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_draws_count_rate_and_eta_on_a_terminal(monkeypatch):
    clock = itertools.count(0.0, 0.001)  # (real time: 4 updates past 4 s would print s/ep)
    monkeypatch.setattr("stigmarl.progress.time.monotonic", lambda: next(clock))
    out = _Tty()
    bar = Progress(4, "train hybrid", unit="ep", stream=out)
    for _ in range(4):
        bar.update()
    bar.close()
    text = out.getvalue()
    assert "train hybrid  4/4 [" in text and " ep/s ETA " in text
    assert text.endswith("\n") and "\r" in text


def test_short_work_is_silent_when_not_a_terminal(monkeypatch):
    monkeypatch.undo()  # the real default (tests/conftest.py turns the lines off)
    out = io.StringIO()
    bar = Progress(3, "evaluate", stream=out)
    assert bar.log_every == 60.0
    bar.update(3)
    bar.close()
    assert out.getvalue() == ""


def test_long_work_writes_plain_lines_when_not_a_terminal(monkeypatch):
    clock = itertools.count(0.0, 0.001)  # a millisecond a reading, whatever the host's speed
    monkeypatch.setattr("stigmarl.progress.time.monotonic", lambda: next(clock))
    out = io.StringIO()
    bar = Progress(3, "reproduce deep", unit="job", stream=out, log_every=0.0)
    bar.update(2)
    bar.postfix = "return 12.5"
    bar.update()
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == 3  # two updates and the close
    assert lines[0].startswith("reproduce deep  2/3 job  ") and "  ETA " in lines[0]
    assert " elapsed 00:00 " in lines[0] and lines[0].endswith(("ETA 00:00", "ETA 00:01"))
    assert all(x.startswith("reproduce deep  3/3 job  ") for x in lines[1:])
    assert lines[2].endswith(" return 12.5") and "return" not in lines[0]


def test_a_slow_rate_is_seconds_per_unit():
    assert _rate(0.01, "job") == "100.0 s/job"
    assert _rate(2.5, "ep") == "2.5 ep/s"
    assert _rate(0.0, "ep") == "0.0 ep/s"


def test_resumed_work_counts_from_the_initial_value():
    out = _Tty()
    bar = Progress(10, "reproduce", unit="job", stream=out, initial=6)
    bar.update(4)
    bar.close()
    assert "10/10" in out.getvalue()
    assert bar.rate() > 0


def test_work_that_learns_where_it_resumes_counts_from_there(monkeypatch):
    clock = iter([0.0, 10.0, 10.0])  # start; the update; the rate
    monkeypatch.setattr("stigmarl.progress.time.monotonic", lambda: next(clock))
    bar = Progress(100, "train", stream=io.StringIO(), enabled=False)
    bar.start_from(40, total=120)
    bar.update(20)
    assert (bar.done, bar.total) == (60, 120)
    assert bar.rate() == 2.0  # the 20 units of this process in 10 s, not the 40 before


@pytest.mark.parametrize("from_first,rate", [(True, 4.0), (False, 5 / 101)])
def test_from_first_the_rate_leaves_out_the_set_up_before_the_first_unit(
    monkeypatch, from_first, rate
):
    clock = iter([0.0, 100.0, 100.0, 101.0, 101.0])  # 100 s of set-up
    monkeypatch.setattr("stigmarl.progress.time.monotonic", lambda: next(clock))
    out = io.StringIO()
    bar = Progress(10, "train", stream=out, enabled=False, from_first=from_first)
    bar.update(1)  # at 100 s: the first unit (one unit in 100 s so far)
    assert bar.rate() == 1 / 100
    bar.update(4)  # at 101 s: 4 more units in 1 s (jobs of parallel workers: not from_first)
    assert bar.rate() == rate
