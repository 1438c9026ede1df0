"""Processes that end with the process that started them (a worker of ``reproduce``, a deep
training job, a kernel-compiling child): on Linux, even when that process is killed by
SIGKILL, so no orphan goes on writing into a run folder or compiling into the kernel cache.
A module of its own, importing nothing else of the package (a child importing it runs only
the package's ``__init__``, which loads no kernel), so a child can call it first."""

from __future__ import annotations

import os
import sys

__all__ = ["die_with_parent"]


def die_with_parent(parent: int) -> None:
    """Linux: have this process killed when its parent dies (``PR_SET_PDEATHSIG``), and exit
    at once when ``parent`` (the parent's process id, which it handed down) died before that
    took effect (the process has another parent then: ``init``, or a subreaper). A parent
    that is itself process 1 (a container's first process) is no reason to exit. Elsewhere:
    nothing."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - exotic libc
            pass
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)
