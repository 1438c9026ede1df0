"""Processes that end with the process that started them (a worker of ``reproduce``, a deep
training job, a kernel-compiling child): on Linux, even when that process is killed by
SIGKILL, so no orphan goes on writing into a run folder or compiling into the kernel cache.
A module of its own, importing nothing of the package: a child calls it first."""

from __future__ import annotations

import os
import sys

__all__ = ["die_with_parent"]


def die_with_parent() -> None:
    """Linux: have this process killed when its parent dies (``PR_SET_PDEATHSIG``); exit at
    once when the parent died before that took effect. Elsewhere: nothing."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - exotic libc
            pass
        if os.getppid() == 1:  # the parent died before prctl took effect
            os._exit(1)
