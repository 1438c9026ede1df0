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
    atomic_write_named,
    atomic_write_text,
    folder_lock,
    is_empty_folder,
    remove_stale_temps,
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


def _renaming_writer(data: bytes):
    """A writer like safetensors' ``save_file``: it writes a temp file of its own (0600)
    beside the name it is given and renames it over that name."""

    def write(name: Path) -> None:
        tmp = name.parent / ".tmpWRITER"
        tmp.write_bytes(data)
        tmp.chmod(0o600)
        os.replace(tmp, name)

    return write


def test_a_write_by_name_replaces_the_file_whole_with_the_usual_mode(tmp_path):
    target = tmp_path / "model.bin"
    target.write_bytes(b"old")
    atomic_write_named(target, _renaming_writer(b"new bytes"))
    assert target.read_bytes() == b"new bytes" and list(tmp_path.iterdir()) == [target]
    assert target.stat().st_mode & 0o777 == 0o666 & ~_umask()  # not the writer's 0600


def test_a_failed_write_by_name_leaves_the_old_file_and_no_temp(tmp_path):
    target = tmp_path / "model.bin"
    target.write_bytes(b"old")

    def half_then_fail(name: Path) -> None:
        (name.parent / ".tmpWRITER").write_bytes(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError) as info:
        atomic_write_named(target, half_then_fail)
    assert info.value.filename == str(target) and info.value.errno == errno.ENOSPC
    assert target.read_bytes() == b"old" and list(tmp_path.iterdir()) == [target]


def test_a_write_by_name_cut_short_leaves_a_temp_folder_that_is_removed(tmp_path):
    stale = tmp_path / ".model.bin.x1y2z3.tmp"  # what a kill during the writer leaves
    stale.mkdir()
    (stale / ".tmpWRITER").write_bytes(b"half")
    (tmp_path / ".other.csv.abc.tmp").write_bytes(b"half")  # an atomic_write_bytes temp
    (tmp_path / "keep.csv").write_bytes(b"a")
    assert remove_stale_temps(tmp_path) == 2
    assert [p.name for p in tmp_path.iterdir()] == ["keep.csv"]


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
