"""The numba cache folder is keyed by the kernel sources, which ``_jitcache`` finds itself."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numba
import pytest

import stigmarl
from stigmarl import _jitcache
from stigmarl._jitcache import kernel_files, source_digest
from stigmarl.cli import main

PACKAGE = Path(stigmarl.__file__).resolve().parent


def _write(root: Path, rel: str, text: str) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


@pytest.fixture
def fake(tmp_path: Path) -> Path:
    """A small package: two kernel modules, what they import, and unrelated modules."""
    root = tmp_path / "fakepkg"
    _write(root, "__init__.py", "")
    _write(root, "consts.py", "WALL = 1\n")
    _write(root, "sub/__init__.py", "")
    _write(
        root,
        "sub/kern.py",
        "import numpy as np\nfrom numba import njit\n\n"
        "from fakepkg.consts import WALL\nfrom .helpers import (\n"
        "    twice,\n)\n",
    )
    _write(root, "sub/helpers.py", "from fakepkg import leaf\n\ndef twice(x):\n    return 2 * x\n")
    _write(root, "leaf.py", "X = 0\n")
    _write(
        root,
        "other.py",
        "import os\n\ndef f():\n    import numba  # not at module level\n"
        "    return numba, 'numba'\n",
    )
    _write(root, "simd.py", "from numba.extending import intrinsic\n")
    return root


def test_finds_numba_modules_and_what_they_import(fake: Path) -> None:
    # (``from fakepkg import leaf`` reads the package's ``__init__`` and its module ``leaf``)
    assert kernel_files(fake) == [
        "__init__.py",
        "consts.py",
        "leaf.py",
        "simd.py",
        "sub/helpers.py",
        "sub/kern.py",
    ]


def test_a_new_kernel_file_is_found_and_changes_the_digest(fake: Path) -> None:
    before = source_digest(fake)
    _write(fake, "sub/new.py", "import numba\n")
    assert "sub/new.py" in kernel_files(fake)
    assert source_digest(fake) != before


def test_digest_follows_kernel_sources_only(fake: Path) -> None:
    before = source_digest(fake)
    assert source_digest(fake) == before
    _write(fake, "other.py", "import os\n# edited\n")  # not a kernel file
    assert source_digest(fake) == before
    _write(fake, "leaf.py", "X = 1\n")  # a constant a kernel module imports (transitively)
    assert source_digest(fake) != before


def test_digest_covers_relative_paths(fake: Path) -> None:
    before = source_digest(fake)
    (fake / "simd.py").rename(fake / "simd2.py")  # same content, another path
    assert source_digest(fake) != before


def test_unreadable_or_empty_package_gives_none(fake: Path, tmp_path: Path) -> None:
    (fake / "broken.py").mkdir()  # reading it fails
    assert kernel_files(fake) is None
    assert source_digest(fake) is None
    empty = tmp_path / "empty"
    _write(empty, "a.py", "import os\n")
    assert kernel_files(empty) is None


def test_the_package_kernel_files() -> None:
    files = kernel_files(PACKAGE)
    for rel in (
        "sim/fields.py",
        "sim/features.py",
        "sim/step.py",
        "sim/episode.py",
        "sim/_simd.py",
        "sim/pcg64.py",
        "policies/kernels.py",  # import numba
        "sim/maps.py",
        "sim/params.py",
    ):  # their constants are compiled in
        assert rel in files
    for rel in ("cli.py", "env.py", "_jitcache.py", "experiments/runner.py"):
        assert rel not in files


def test_configure_uses_the_digest(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(numba.config, "CACHE_DIR", "unset")
    _jitcache.configure()
    folder = tmp_path / "stigmarl" / f"numba-{source_digest(PACKAGE)[:16]}"
    assert numba.config.CACHE_DIR == str(folder)
    assert folder.is_dir()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    monkeypatch.setattr(numba.config, "CACHE_DIR", "unset")
    _jitcache.configure()  # an explicit NUMBA_CACHE_DIR is left alone
    assert numba.config.CACHE_DIR == "unset"


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _compile_kernel(module: str) -> None:
    """Compile (no cache) a new kernel that says it is of ``module``."""

    def kernel(x):
        return x + 1

    kernel.__module__ = module
    numba.njit(kernel)(1)


@pytest.mark.parametrize(
    ("module", "terminal", "said"),
    [
        ("stigmarl.sim.fake", True, True),
        ("stigmarl.sim.fake", False, False),  # a log or a captured stream stays as it was
        ("numba.typed.fake", True, False),  # numba's own helpers
        ("stigmarlx.fake", True, False),  # another package
    ],
)
def test_a_compile_of_a_package_kernel_is_said_once_on_a_terminal(
    monkeypatch: pytest.MonkeyPatch, module: str, terminal: bool, said: bool
) -> None:
    stream = _Terminal() if terminal else io.StringIO()
    monkeypatch.setattr("sys.stderr", stream)
    monkeypatch.setattr(_jitcache, "_SAID", False)
    assert main(["config"]) == 0  # the command line listens (once a process)
    _compile_kernel(module)
    _compile_kernel(module)  # a second compile: nothing more
    note = _jitcache.COMPILING_NOTE.format(folder=numba.config.CACHE_DIR) + "\n"
    assert stream.getvalue().endswith(note) == said
    assert stream.getvalue().count("compiling") == int(said)


def touch(path: str, fail: bool = False) -> None:
    """A :func:`~stigmarl._jitcache.compile_apart` target: writes its process id to ``path``
    (then raises, when ``fail``)."""
    Path(path).write_text(str(os.getpid()))
    if fail:
        raise RuntimeError("a failing target")


TOUCH = "tests.test_jitcache:touch"


@pytest.mark.slow
def test_compile_apart_runs_once_in_a_child(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path / "cache"))
    ran = tmp_path / "ran"
    assert _jitcache.compile_apart("probe", TOUCH, {"path": str(ran)})
    assert int(ran.read_text()) != os.getpid()  # (another process)
    records = list((tmp_path / "cache" / "compiled-apart").iterdir())
    assert [p.name.split("-")[0] for p in records] == ["probe"]
    ran.unlink()
    assert not _jitcache.compile_apart("probe", TOUCH, {"path": str(ran)})  # recorded
    assert not ran.exists()
    assert _jitcache.compile_apart("other", TOUCH, {"path": str(ran)})  # another name
    assert ran.exists()


@pytest.mark.parametrize(
    ("cache_dir", "disable_jit"), [("", False), ("cache", True)], ids=["unknown", "jit off"]
)
def test_compile_apart_without_a_cache_starts_no_child(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, cache_dir: str, disable_jit: bool
) -> None:
    monkeypatch.setattr(numba.config, "CACHE_DIR", cache_dir and str(tmp_path / cache_dir))
    monkeypatch.setattr(numba.config, "DISABLE_JIT", disable_jit)
    ran = tmp_path / "ran"
    assert not _jitcache.compile_apart("probe", TOUCH, {"path": str(ran)})
    assert not ran.exists()


@pytest.mark.slow
def test_a_failing_child_leaves_no_record_and_no_output(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path / "cache"))
    ran = tmp_path / "ran"
    assert not _jitcache.compile_apart("probe", TOUCH, {"path": str(ran), "fail": True})
    assert ran.exists()  # it ran, and failed
    assert not (tmp_path / "cache" / "compiled-apart").exists()
    assert not _jitcache.compile_apart("probe", "tests.test_jitcache:no_such_target", {})
    assert capfd.readouterr() == ("", "")  # (the caller compiles and reports itself)


PROBE = """from numba import njit


@njit(cache=True)
def plus_one(x):
    return x + 1


def run():
    plus_one(1)
"""


@pytest.mark.slow
def test_after_compile_apart_the_caller_loads_the_kernel_and_compiles_nothing(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The child compiles into the caller's cache folder (set here in-process, as a script
    may), so the caller's first call is a cache load, not a compile."""
    from numba.core import event

    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path / "cache"))
    (tmp_path / "apart_probe.py").write_text(PROBE)
    monkeypatch.syspath_prepend(str(tmp_path))
    assert _jitcache.compile_apart("probe", "apart_probe:run", {})
    import apart_probe

    with event.install_recorder("numba:compile") as compiled:
        assert apart_probe.plus_one(1) == 2
    ours = [
        e
        for e in compiled.buffer
        if e[1].data["dispatcher"].py_func is apart_probe.plus_one.py_func
    ]
    assert ours == []
    assert apart_probe.plus_one.stats.cache_hits
