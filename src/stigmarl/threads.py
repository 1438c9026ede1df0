"""Threads for kernels whose pieces are independent (numba ``prange`` over worlds).

A threaded kernel hands whole pieces (a vector env's worlds) to numba's threads; each piece's
arithmetic is exactly what one thread does, so results are bit-identical whatever the thread
count. A count of 1 runs the plain serial kernel and never loads a threading layer.

The threading layer is Intel TBB (the ``tbb`` wheel, a dependency): numba's ``workqueue``
layer wakes its threads on every call, which cost 75 us a call here (a vector env of one
paper world: 86 against 12 us a step; 64 worlds on 2 threads 233 against 174 us with TBB,
same host and hour), and GNU OpenMP cannot run in a forked worker once its parent has used
it; TBB is safe under fork. An explicit ``NUMBA_THREADING_LAYER`` is respected.
"""

from __future__ import annotations

import ctypes
import importlib.metadata
import os
import reprlib
from pathlib import Path

import numba
import numpy as np

__all__ = ["check_threads", "max_threads", "running_on"]

_ready = False


def max_threads() -> int:
    """The most threads a kernel may use: numba's pool size (``NUMBA_NUM_THREADS``, by
    default the cores)."""
    return int(numba.config.NUMBA_NUM_THREADS)


def check_threads(threads: object) -> int:
    """``threads`` as an int in ``1..max_threads()``, else ValueError naming it; above 1,
    with the threading layer loaded (ValueError when TBB cannot be)."""
    top = max_threads()
    if (
        isinstance(threads, bool)
        or not isinstance(threads, int | np.integer)
        or not 1 <= threads <= top
    ):
        raise ValueError(
            f"threads: expected an integer in 1..{top} (numba's threads, NUMBA_NUM_THREADS), "
            f"got {reprlib.repr(threads)}"
        )
    if threads > 1:
        _load_tbb()
    return int(threads)


_TBB_LIBRARIES = ("libtbb.so.12", "libtbb.12.dylib", "tbb12.dll")
"""The TBB library of the ``tbb`` wheel on Linux, macOS and Windows."""


def _load_tbb() -> None:
    """Make TBB numba's threading layer and start numba's threads, once, before a threaded
    kernel first runs; a one-line ValueError when that fails.

    pip puts the wheel's library in ``<prefix>/lib`` (``Library/bin`` on Windows), which a
    virtual environment's loader does not search, and numba's TBB module links it by name:
    loading it by its path first lets numba's find it (the one thing the ``tbb`` wheel does
    not do for us). An explicit ``NUMBA_THREADING_LAYER`` is respected (the library is still
    loaded, for its ``tbb``); a layer numba already runs (the caller's own parallel code)
    stays, and is then what the threads run on.
    """
    global _ready
    if _ready:
        return
    try:
        found = importlib.metadata.files("tbb") or ()
    except importlib.metadata.PackageNotFoundError:
        found = ()  # (a TBB of the system's, or none: numba then finds it or not)
    for lib in (f for f in found if f.name in _TBB_LIBRARIES):
        path = lib.locate()
        if os.name == "nt":
            os.add_dll_directory(str(Path(path).parent))
        try:
            ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
        except OSError:
            pass  # (numba's own search may still find one)
    if not os.environ.get("NUMBA_THREADING_LAYER"):  # (else the user's choice)
        numba.config.THREADING_LAYER = "tbb"
    try:
        numba.get_num_threads()  # (starts numba's threads on the layer)
    except (ValueError, ImportError, OSError) as exc:
        reason = str(exc).strip().splitlines()[0]
        raise ValueError(
            "threads: more than 1 needs numba's threading layer, which could not start "
            f"here ({reason}); use threads=1, install Intel TBB (pip install tbb), or set "
            "NUMBA_THREADING_LAYER=workqueue"
        ) from None
    _ready = True


class running_on:  # noqa: N801 - used as a context manager, like contextlib's
    """``with running_on(threads):`` runs the block's threaded kernels on ``threads`` threads
    (numba's count for this Python thread), restoring the count after. (A class, not a
    generator: half the cost a call.)"""

    __slots__ = ("before", "threads")

    def __init__(self, threads: int) -> None:
        self.threads = threads

    def __enter__(self) -> None:
        _load_tbb()
        self.before = numba.get_num_threads()
        numba.set_num_threads(self.threads)

    def __exit__(self, *exc: object) -> None:
        numba.set_num_threads(self.before)
