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
from typing import Any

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


APART_CODE = (
    "import json, sys; sys.path[:0] = json.loads(sys.argv[1]); "
    "from stigmarl._jitcache import _apart_child; _apart_child(int(sys.argv[2]))"
)
"""What :func:`compile_apart`'s child runs (``python -c``): the caller's ``sys.path`` first,
then the job from stdin; the caller's process id in ``argv``."""


def compile_apart(name: str, target: str, args: dict[str, Any]) -> bool:
    """Run ``target(**args)`` in a child interpreter, unless one has run it to the end before
    for this kernel cache, checkout, Python, numba and CPU; True when a child ran it and
    exited 0.

    ``target`` (``"module:function"``) calls the kernels a long run is about to use, so that
    numba compiles them into the cache (or, on a warm cache, only loads them) in the child;
    the caller then loads them from the cache. numba keeps what it compiled in the process
    that compiled it: MAPPO on ``patch`` (paper preset, 2 worlds, 40 k agent-steps, each run
    on a fresh cache, one after the other; 2026-12-25, AVX2 host) peaked at 1,432,836 KiB
    compiling the vector env's kernels itself and at 892,172 KiB with them compiled in a
    child (its own ``VmHWM``; 245 and 175 s, the same team return), which hands that memory
    back when it exits; on a warm cache the same run peaks at about 840,000 KiB.

    The child gets the caller's cache folder (``NUMBA_CACHE_DIR``), ``sys.path`` and stderr
    (a terminal gets :func:`note_compiling`'s line), and dies with the caller. A child that
    ran to the end leaves a record, ``<cache folder>/compiled-apart/<name>-<key>``, the key
    naming what numba's cache entries depend on beyond the source (:func:`_machine_key`): on
    a warm cache no child starts (one would cost about 2.6 s of imports here). Nothing is
    done when the cache folder is not known (``configure`` left numba's default: the child's
    work might not be cached) or the JIT is off. A child that fails, or cannot start,
    changes nothing: the caller compiles the kernels itself, as before, and meets any error
    there.
    """
    import numba

    folder = numba.config.CACHE_DIR
    if not folder or numba.config.DISABLE_JIT:
        return False
    import json
    import subprocess

    try:
        record = Path(folder) / "compiled-apart" / f"{name}-{_machine_key()}"
        if record.is_file():
            return False
        path = json.dumps([p for p in sys.path if isinstance(p, str)])
        spec = json.dumps({"target": target, "args": args})
        proc = subprocess.run(
            [sys.executable, "-c", APART_CODE, path, str(os.getpid())],
            input=spec.encode(),
            stdout=subprocess.DEVNULL,
            env={**os.environ, "NUMBA_CACHE_DIR": folder},
            check=False,
        )
    except (OSError, RuntimeError, ValueError):  # (no interpreter to start, an odd host)
        return False
    if proc.returncode != 0:
        return False
    from stigmarl.io import atomic_write_bytes

    try:
        atomic_write_bytes(record, spec.encode())
    except OSError:
        pass  # (a read-only cache: the next run starts a child again)
    return True


def _machine_key() -> str:
    """12 hex digits naming what numba files its cache entries by beyond the source and the
    cache folder: this package's folder (an entry is filed under its source's path), the
    Python (``cache_tag``), numba's version and numba's own target key (triple, CPU name and
    the features it compiles for, with ``NUMBA_CPU_NAME`` / ``NUMBA_CPU_FEATURES`` /
    ``NUMBA_ENABLE_AVX`` applied)."""
    import numba
    from numba.core.registry import cpu_target

    parts = (
        str(Path(__file__).resolve().parent),
        sys.implementation.cache_tag or "",
        numba.__version__,
        *cpu_target.target_context.codegen().magic_tuple(),
    )
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:12]


def _apart_child(parent: int) -> None:
    """:data:`APART_CODE`'s body: the job from stdin; exit 1 on any failure, quietly (the
    caller then compiles itself and reports what goes wrong there)."""
    try:
        from stigmarl._child import die_with_parent

        die_with_parent(parent)
        import json
        from importlib import import_module

        job = json.loads(sys.stdin.read())
        module, function = job["target"].split(":")
        note_compiling()
        getattr(import_module(module), function)(**job["args"])
    except BaseException:  # noqa: BLE001 - interrupted or failed: the caller goes on
        sys.stderr.flush()
        os._exit(1)
