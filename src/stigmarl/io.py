"""Crash-safe file writes (temp file in the same folder, fsync, rename) and safe ``.npz`` I/O."""

from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import json
import os
import shutil
import tempfile
import tomllib
import zipfile
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "LOCK_NAME",
    "FolderInUse",
    "atomic_write_bytes",
    "atomic_write_named",
    "folder_lock",
    "is_empty_folder",
    "atomic_write_text",
    "load_npz",
    "parse_json",
    "parse_toml",
    "remove_stale_temps",
    "save_npz",
    "sha256_array",
    "sha256_file",
]


def parse_json(text: str | bytes) -> Any:
    """``json.loads(text)``, with text nested too deeply for the parser (Python recurses per
    level) a ``ValueError`` like any other bad JSON, not a ``RecursionError``."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError("nested too deeply to parse") from None


def parse_toml(text: str) -> dict[str, Any]:
    """``tomllib.loads(text)``, with text nested too deeply for the parser a ``ValueError``
    (its ``TOMLDecodeError`` is one too), not a ``RecursionError``."""
    try:
        return tomllib.loads(text)
    except RecursionError:
        raise ValueError("nested too deeply to parse") from None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that a crash leaves either the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _FILE_MODE)  # mkstemp makes 0600; give the file the usual permissions
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError) and exc.filename is None:  # e.g. ENOSPC from write()
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
        raise
    _fsync_folder(path.parent)
    return path


def atomic_write_named(path: Path, write: Callable[[Path], object]) -> Path:
    """Write ``path`` through ``write(name)``, a writer that makes the file ``name`` itself
    (``safetensors.torch.save_file`` does, from the tensors' memory, renaming a temp file
    of its own over ``name``), so that a crash leaves either the old file or the new one.

    ``write`` runs in a temp folder of its own beside ``path`` (``.NAME.*.tmp``, which
    :func:`remove_stale_temps` removes after a crash, with whatever the writer left in it);
    then the file gets the usual permissions, its fsync and its rename to ``path``, and the
    folder its fsync. An ``OSError`` names ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        inner = tmp_dir / path.name
        write(inner)
        os.chmod(inner, _FILE_MODE)
        fd = os.open(inner, os.O_RDONLY)
        try:
            os.fsync(fd)  # (the file that is renamed, whatever the writer did before)
        finally:
            os.close(fd)
        os.replace(inner, path)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    _fsync_folder(path.parent)
    return path


def _fsync_folder(folder: Path) -> None:
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def remove_stale_temps(folder: Path, recursive: bool = False) -> int:
    """Delete the temp files of atomic writes cut short by a crash (``.NAME.*.tmp``), and
    the temp folders of :func:`atomic_write_named` with what they hold.

    Returns how many were removed. Call it only under the folder's :func:`folder_lock`,
    so that no other writer's temp file is taken for a stale one.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    pattern = "**/.*.tmp" if recursive else ".*.tmp"
    stale = [p for p in folder.glob(pattern) if p.is_file() or p.is_dir()]
    for p in stale:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)  # (missing: inside a temp folder removed before it)
    return len(stale)


LOCK_NAME = ".stigmarl.lock"
"""The lock file a writer holds inside its output folder (see :func:`folder_lock`)."""


class FolderInUse(ValueError):
    """Another process holds the lock of an output folder."""


def is_empty_folder(folder: Path) -> bool:
    """``folder`` is a folder holding nothing but (at most) its lock file."""
    folder = Path(folder)
    return folder.is_dir() and all(p.name == LOCK_NAME for p in folder.iterdir())


@contextmanager
def folder_lock(
    folder: Path, flag: str = "--out", lock_name: str = LOCK_NAME, target: Path | None = None
) -> Iterator[Path]:
    """Hold an exclusive lock on ``folder`` (created if missing) for the ``with`` block.

    One writer per output folder: the lock is an ``fcntl.flock`` on ``folder/lock_name``,
    held until the block ends or the process dies (the OS releases it, so a ``kill -9``
    never leaves a stale lock). A second writer gets :class:`FolderInUse`, ``"<flag>: DIR
    is in use by process PID"``, and touches nothing. The lock file holds the holder's PID
    while held and is removed on release; a folder this call created is removed again if
    the block leaves it empty (a refused command leaves no empty folder behind).

    A single output file (a replay) locks its folder's ``.<name>.lock`` instead: pass that
    ``lock_name`` and the file as ``target`` (named in the messages).

    Why our own: no library in the dependency set locks a folder; ``flock`` is the OS's.
    """
    folder = Path(folder)
    named = target if target is not None else folder
    if folder.is_symlink() and not folder.exists():
        raise ValueError(f"{flag}: {folder} is a symbolic link to nothing")
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{flag}: {folder} exists and is not a folder")
    created = [f for f in (folder, *folder.parents) if not f.exists()]  # deepest first
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{flag}: cannot create {folder}: {exc.strerror or exc}") from None
    path = folder / lock_name
    try:
        fd = _lock_file(path, flag, folder, named)
    except BaseException:
        _remove_empty(created)
        raise
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield path
    finally:
        try:
            os.unlink(path)  # while still locked: a waiting opener re-checks the inode
        except FileNotFoundError:
            pass
        os.close(fd)
        _remove_empty(created)


def _lock_file(path: Path, flag: str, folder: Path, named: Path) -> int:
    """Open and ``flock`` the lock file ``path``; its descriptor (see :func:`folder_lock`)."""
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise ValueError(f"{flag}: cannot write in {folder}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = os.read(fd, 32).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise FolderInUse(f"{flag}: {named} is in use by process {holder}") from None
            raise
        # the holder before us may have removed the file between our open and our lock:
        # then we hold a lock on a file nobody else will see; start again on the new one
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)


def _remove_empty(created: list[Path]) -> None:
    """Remove the folders :func:`folder_lock` made (deepest first) while they are empty."""
    for made in created:
        try:
            made.rmdir()  # only succeeds if it is empty
        except OSError:
            break


def atomic_write_text(path: Path, text: str) -> Path:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def save_npz(path: Path, arrays: dict[str, np.ndarray], compress: bool = True) -> Path:
    """Write ``arrays`` as a deflate-compressed ``.npz`` whose bytes depend only on the data.

    ``compress=False`` stores the members uncompressed (same reader, faster to write).

    ``numpy.savez`` stamps each member with the current time; here every member gets a fixed
    date, so the same arrays always give the same file (byte-identical resume). The write is
    atomic. Object arrays are refused: files are read back with ``allow_pickle=False``.
    """
    buf = io.BytesIO()
    # level 1: float64 tables barely compress further (2.62 vs 2.50 MB for a paper model)
    # and it is twice as fast as the default, which matters at every training checkpoint
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        for name, arr in arrays.items():
            arr = np.ascontiguousarray(arr)
            if arr.dtype.hasobject:
                raise ValueError(f"{name}: object arrays cannot be saved")
            member = io.BytesIO()
            np.lib.format.write_array(member, arr, allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = method
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue(), compresslevel=1)
    return atomic_write_bytes(path, buf.getvalue())


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """Read every array of an ``.npz`` with ``allow_pickle=False``.

    Raises ``ValueError`` with a one-line reason for a missing, truncated or corrupted file,
    or one that holds pickled objects.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: data[name] for name in data.files}
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise ValueError(f"{path}: refused, it holds pickled objects") from None
        raise ValueError(f"{path}: not a valid .npz file ({exc})") from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise ValueError(f"{path}: truncated or corrupted ({exc})") from None


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes (read in chunks: no copy of a large file in memory)."""
    with Path(path).open("rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def sha256_array(arr: np.ndarray) -> str:
    """Hex sha256 of an array's dtype, shape and C-order bytes."""
    arr = np.ascontiguousarray(arr)
    h = hashlib.sha256(f"{arr.dtype.str}{arr.shape}".encode())
    h.update(arr.tobytes())
    return h.hexdigest()
