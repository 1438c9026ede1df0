"""Where numba caches the compiled kernels: a folder keyed by the kernels' source.

numba checks a cached function against its own file only, not against the kernels it calls
from other files, so after an edit of ``fields.py`` the cached ``episode.py`` loop would still
run the old code. Keying the cache folder by a hash of every kernel source file makes any edit
(or upgrade) start from a fresh cache. An explicit ``NUMBA_CACHE_DIR`` is respected.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

_KERNEL_FILES = (
    "sim/_simd.py", "sim/pcg64.py", "sim/fields.py", "sim/features.py", "sim/step.py",
    "sim/episode.py", "sim/maps.py", "sim/params.py", "policies/kernels.py", "seeding.py",
)  # fmt: skip


def configure() -> None:
    """Point numba's cache at ``<cache home>/stigmarl/numba-<source hash>``."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    import numba

    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for rel in _KERNEL_FILES:
        try:
            digest.update((root / rel).read_bytes())
        except OSError:
            return  # unusual install: leave numba's default
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    folder = base / "stigmarl" / f"numba-{digest.hexdigest()[:16]}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    numba.config.CACHE_DIR = str(folder)
