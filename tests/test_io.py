"""Crash-safe writes and the output-folder lock (:mod:`stigmarl.io`)."""

from __future__ import annotations

import errno
import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

from stigmarl.io import (
    LOCK_NAME,
    FolderInUse,
    _umask,
    atomic_write_text,
    atomic_write_with,
    folder_lock,
    is_empty_folder,
    sha256_file,
)

_HOLD = (
    "import sys, time\n"
    "from stigmarl.io import folder_lock\n"
    "with folder_lock(sys.argv[1]):\n"
    "    print('locked', flush=True)\n"
    "    sys.stdin.readline()\n"
)


def test_a_second_process_is_refused_with_the_holders_pid(tmp_path):
    folder = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(folder)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline() == "locked\n"
        assert (folder / LOCK_NAME).read_text() == f"{proc.pid}\n"
        with pytest.raises(FolderInUse, match=f"^--out: {folder} is in use by process {proc.pid}$"):
            with folder_lock(folder):
                pass
        proc.stdin.write("\n")
        proc.stdin.flush()
        assert proc.wait(timeout=30) == 0
    finally:
        proc.kill()
    with folder_lock(folder):  # free again once the holder is gone
        assert is_empty_folder(folder)
    assert not folder.exists()  # it made nothing else: the folder it created is gone again


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    folder = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(folder)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline() == "locked\n"
    proc.kill()
    proc.wait()
    assert (folder / LOCK_NAME).exists()  # left by the kill, but no longer locked
    with folder_lock(folder) as lock:
        assert lock.read_text() == f"{os.getpid()}\n"
    assert not (folder / LOCK_NAME).exists()


def test_the_lock_keeps_a_folder_with_content_and_removes_only_what_it_made(tmp_path):
    folder = tmp_path / "a" / "b"
    with folder_lock(folder):
        (folder / "result.csv").write_text("x\n")
        assert not is_empty_folder(folder)
    assert sorted(os.listdir(folder)) == ["result.csv"]
    empty = tmp_path / "c" / "d"
    with folder_lock(empty):
        pass
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize(
    "make,needle",
    [
        (lambda p: p.write_text("x"), "exists and is not a folder"),
        (lambda p: p.symlink_to(p.parent / "nowhere"), "is a symbolic link to nothing"),
    ],
)
def test_a_path_that_cannot_be_the_folder_is_one_line(tmp_path, make, needle):
    path = tmp_path / "out"
    make(path)
    with pytest.raises(ValueError, match=f"^--out: {path} {needle}"):
        with folder_lock(path):
            pass


def test_a_failed_atomic_write_names_its_file(tmp_path, monkeypatch):
    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    target = tmp_path / "episodes.csv"
    with pytest.raises(OSError) as info:
        atomic_write_text(target, "a,b\n")
    assert info.value.filename == str(target) and info.value.errno == errno.ENOSPC
    assert list(tmp_path.iterdir()) == []  # no temp file left


def test_a_write_by_name_replaces_the_file_whole_or_not_at_all(tmp_path):
    """``atomic_write_with`` lets a writer fill the temp file by its name (as safetensors'
    ``save_file`` does); a writer that fails leaves the old file and no temp file."""
    target = tmp_path / "model.bin"
    target.write_bytes(b"old")
    atomic_write_with(target, lambda _fh, tmp: tmp.write_bytes(b"new bytes"))
    assert target.read_bytes() == b"new bytes" and list(tmp_path.iterdir()) == [target]
    assert target.stat().st_mode & 0o777 == 0o666 & ~_umask()

    def half_then_fail(_fh, tmp):
        tmp.write_bytes(b"half")
        raise RuntimeError("writer died")

    with pytest.raises(RuntimeError, match="writer died"):
        atomic_write_with(target, half_then_fail)
    assert target.read_bytes() == b"new bytes" and list(tmp_path.iterdir()) == [target]
    atomic_write_with(target, lambda fh, _tmp: fh.write(b"by handle"))
    assert target.read_bytes() == b"by handle"


def test_sha256_file_reads_in_chunks_and_hashes_every_byte(tmp_path):
    data = bytes(range(256)) * 20_000  # 5 MB, several chunks
    path = tmp_path / "big.bin"
    path.write_bytes(data)
    assert sha256_file(path) == hashlib.sha256(data).hexdigest()


def test_is_empty_folder_ignores_only_the_lock(tmp_path):
    assert is_empty_folder(tmp_path)
    (tmp_path / LOCK_NAME).write_text("")
    assert is_empty_folder(tmp_path)
    (tmp_path / "x").write_text("")
    assert not is_empty_folder(tmp_path)
    assert not is_empty_folder(Path(tmp_path / "missing"))
