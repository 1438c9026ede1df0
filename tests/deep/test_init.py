"""The deep learners' process settings (``stigmarl.deep``): large blocks mapped apart.

Each case runs in a fresh interpreter: the settings are the process's, made before torch is
imported."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("torch")

from stigmarl.deep import LARGE_BLOCK_BYTES  # noqa: E402 (after the skip)

ABOVE = 5 * LARGE_BLOCK_BYTES // 4  # (5 MB): mapped apart
BELOW = LARGE_BLOCK_BYTES // 2  # (2 MB): in the heap

_THP = Path("/sys/kernel/mm/transparent_hugepage/enabled")
pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux")
    or platform.libc_ver()[0] != "glibc"
    or not _THP.exists()
    or "[never]" in _THP.read_text(),
    reason="glibc's malloc and transparent huge pages (Linux)",
)

# malloc 1.5 LARGE_BLOCK_BYTES (6 MB), free it, malloc a block (ABOVE or BELOW the
# threshold): prints the bytes glibc mapped apart for that block (by glibc's default, freeing
# the 6 MB map raises its threshold to 6 MB: a smaller block then goes into the heap and
# nothing is mapped for it)
_PROBE = textwrap.dedent(
    """
    import ctypes, os, sys
    libc = ctypes.CDLL(None)
    class MallInfo2(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in (
            "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost"
        ).split()]
    libc.mallinfo2.restype = MallInfo2
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    {setup}
    libc.free(libc.malloc({big}))
    before = libc.mallinfo2().hblkhd
    block = libc.malloc({block})
    mapped = libc.mallinfo2().hblkhd - before
    libc.free(block)
    print(result, mapped, os.environ.get("THP_MEM_ALLOC_ENABLE"), "torch" in sys.modules)
    """
)


def _probe(setup: str, block: int = ABOVE, **env: str) -> tuple[str, int, str, str]:
    code = _PROBE.format(setup=setup, big=3 * LARGE_BLOCK_BYTES // 2, block=block)
    environ = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    out = subprocess.run(
        [sys.executable, "-c", code],
        env={**environ, **env},
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return out[0], int(out[1]), out[2], out[3]


def test_import_torch_maps_large_blocks_apart_and_asks_for_huge_pages() -> None:
    # the default first: the ABOVE block goes into the heap
    assert _probe("result = 'none'") == ("none", 0, "None", "False")
    result, mapped, thp, torch_in = _probe(
        "from stigmarl.deep import import_torch\nresult = import_torch().__name__"
    )
    assert (result, thp, torch_in) == ("torch", "1", "True")
    assert mapped >= ABOVE
    # and a block under the threshold stays in the heap
    below = _probe(
        "from stigmarl.deep import import_torch\nresult = import_torch().__name__", BELOW
    )
    assert below[1] == 0


@pytest.mark.parametrize(
    ("setup", "env"),
    [
        ("import torch", {}),  # torch first: its allocator has read its settings
        ("", {"MALLOC_MMAP_THRESHOLD_": str(64 << 20)}),
        ("", {"THP_MEM_ALLOC_ENABLE": "0"}),
        ("", {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}),
    ],
    ids=["torch-imported", "user-threshold", "user-no-huge-pages", "user-tunable"],
)
def test_map_large_blocks_apart_leaves_a_process_as_it_is(setup: str, env: dict) -> None:
    result, mapped, thp, _ = _probe(
        f"{setup}\nfrom stigmarl.deep import map_large_blocks_apart\n"
        "result = map_large_blocks_apart()",
        **env,
    )
    assert result == "False"
    assert thp == env.get("THP_MEM_ALLOC_ENABLE", "None")
    assert mapped == 0  # (the user's threshold of 64 MB puts the ABOVE block in the heap too)
