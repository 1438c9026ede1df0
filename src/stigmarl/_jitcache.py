"""Where numba caches the compiled kernels: a folder keyed by the kernels' source.

numba checks a cached function against its own file only, not against the kernels it calls
from other files (nor the module constants it compiled in), so after an edit of ``fields.py``
the cached ``episode.py`` loop would still run the old code. Keying the cache folder by a hash
of every kernel source file makes any edit (or upgrade) start from a fresh cache. An explicit
``NUMBA_CACHE_DIR`` is respected.

The kernel files are found, not listed: every module of the package that imports numba at
module level, and the package modules those import from, transitively (numba freezes their
globals, e.g. ``maps.OBSTACLE``, into the compiled code). Finding them reads the package's
``.py`` files once at import (a few ms).

A cold cache (the first run after an install or an upgrade) means minutes of compiling before
anything shows; the command line says so on a terminal (:func:`note_compiling`).
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
from pathlib import Path

_NUMBA_IMPORT = re.compile(rb"^(?:from[ \t]+numba[ \t.]|import[ \t]+numba\b)", re.MULTILINE)
_FROM_IMPORT = re.compile(
    rb"^from[ \t]+(\.*[\w.]*)[ \t]+import[ \t]*(\([^)]*\)|[^\n]*)", re.MULTILINE
)


def kernel_files(root: Path) -> list[str] | None:
    """The kernel sources of the package at ``root``, as sorted relative POSIX paths.

    Every ``.py`` file under ``root`` with a module-level ``import numba`` / ``from numba
    ...``, plus the package's modules they import from (``from <package>.x import ...`` or
    relative), transitively. None when a file cannot be read or no kernel file is found
    (an unusual install: the caller then leaves numba's default).
    """
    try:
        sources = {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*.py")}
    except OSError:
        return None
    todo = [
        rel for rel, text in sources.items() if b"numba" in text and _NUMBA_IMPORT.search(text)
    ]  # (the regex alone: 1 ms)
    found = set(todo)
    while todo:
        rel = todo.pop()
        for module, names in _FROM_IMPORT.findall(sources[rel]):
            for dep in _resolve(root.name, rel, module.decode(), names.decode(), sources):
                if dep not in found:
                    found.add(dep)
                    todo.append(dep)
    return sorted(found) or None


def _resolve(package: str, rel: str, module: str, names: str, sources: dict) -> list[str]:
    """Files of ``sources`` that ``from <module> import <names>`` in file ``rel`` reads."""
    if module.startswith("."):
        dots = len(module) - len(module.lstrip("."))
        parts = rel.split("/")[:-1]  # the importing module's package
        if dots - 1 > len(parts):
            return []
        parts = parts[: len(parts) - (dots - 1)] + [p for p in module[dots:].split(".") if p]
    elif module == package or module.startswith(package + "."):
        parts = module.split(".")[1:]
    else:
        return []  # another distribution
    base = "/".join(parts)
    prefix = base + "/" if base else ""
    out = [f for f in (f"{base}.py", f"{prefix}__init__.py") if f in sources]
    for name in re.findall(r"\w+", names):  # ``from pkg import submodule``
        if f"{prefix}{name}.py" in sources:
            out.append(f"{prefix}{name}.py")
    return out


def source_digest(root: Path) -> str | None:
    """SHA-256 over the kernel files of :func:`kernel_files` (relative path and content of
    each, in order), or None when they cannot be found."""
    files = kernel_files(root)
    if files is None:
        return None
    digest = hashlib.sha256()
    for rel in files:
        try:
            data = (root / rel).read_bytes()
        except OSError:
            return None
        digest.update(f"{rel}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


def configure() -> None:
    """Point numba's cache at ``<cache home>/stigmarl/numba-<source hash>``."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    digest = source_digest(Path(__file__).resolve().parent)
    if digest is None:
        return  # unusual install: leave numba's default
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    folder = base / "stigmarl" / f"numba-{digest[:16]}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    import numba

    numba.config.CACHE_DIR = str(folder)


COMPILING_NOTE = (
    "stigmarl: note: compiling the simulation kernels (the first run after an install or an "
    "upgrade; a few minutes, then cached in {folder})"
)
"""What :func:`note_compiling` says, once a process."""


def _compiling(event) -> None:  # noqa: ANN001 - a numba.core.event.Event
    """A ``numba:compile`` event (a real compile, never a cache hit): :data:`COMPILING_NOTE` on
    stderr the first time a kernel of the package compiles in this process, when stderr is a
    terminal (a log or a test's captured stream stays as it was)."""
    global _SAID
    if _SAID:
        return
    py_func = getattr(event.data["dispatcher"], "py_func", None)
    if not getattr(py_func, "__module__", "").startswith(__package__ + "."):
        return  # (numba's own helpers, another package's kernels)
    stream = sys.stderr
    if stream is None or not stream.isatty():
        return
    _SAID = True
    import numba

    stream.write(COMPILING_NOTE.format(folder=numba.config.CACHE_DIR) + "\n")
    stream.flush()


_SAID = False
_LISTENING = False


def note_compiling() -> None:
    """Say once on stderr (a terminal) when this process starts compiling a kernel of the
    package, which only a cold cache makes it do, so that those minutes are not silent (the
    command line calls it; calling it again changes nothing). numba's event API, whose
    listeners must be its ``Listener`` class."""
    global _LISTENING
    if _LISTENING:
        return
    from numba.core import event

    class Note(event.Listener):
        def on_start(self, ev) -> None:  # noqa: ANN001
            _compiling(ev)

        def on_end(self, ev) -> None:  # noqa: ANN001
            pass

    event.register("numba:compile", Note())
    _LISTENING = True
