"""Threads for the kernels with independent pieces: the count checked, restored, and TBB."""

from __future__ import annotations

import os

import numba
import numpy as np
import pytest

from stigmarl.threads import check_threads, max_threads, running_on


def test_max_threads_is_numbas_pool():
    assert max_threads() == numba.config.NUMBA_NUM_THREADS >= 1


@pytest.mark.parametrize("threads", [1, max_threads(), np.int64(1)])
def test_a_count_in_range_is_taken_as_an_int(threads):
    assert check_threads(threads) == int(threads)
    assert type(check_threads(threads)) is int


@pytest.mark.parametrize("threads", [0, -1, max_threads() + 1, 1.0, True, "2", None])
def test_a_count_out_of_range_or_not_an_integer_is_refused_in_one_line(threads):
    with pytest.raises(ValueError, match=rf"^threads: expected an integer in 1\.\.{max_threads()}"):
        check_threads(threads)


@pytest.mark.skipif(max_threads() < 2, reason="one numba thread here")
def test_running_on_sets_the_count_inside_and_restores_it_after():
    with running_on(1):  # (loads the layer: numba's count exists from then on)
        assert numba.get_num_threads() == 1
    before = numba.get_num_threads()
    with running_on(2):
        assert numba.get_num_threads() == 2
    assert numba.get_num_threads() == before
    with pytest.raises(KeyError), running_on(2):
        raise KeyError("restored on an error too")
    assert numba.get_num_threads() == before


two_threads = pytest.mark.skipif(max_threads() < 2, reason="one numba thread here")


@two_threads
@pytest.mark.skipif("NUMBA_THREADING_LAYER" in os.environ, reason="the user's layer")
def test_the_threading_layer_is_tbb():
    from stigmarl.vector import vector_env

    env = vector_env("smoke", num_envs=2, threads=max_threads())
    env.reset()
    env.step(np.zeros((2, env.n_drones), dtype=np.int64))
    assert numba.threading_layer() == "tbb"


@two_threads
def test_a_threading_layer_that_cannot_start_is_refused_in_one_line(monkeypatch):
    from stigmarl import threads

    def cannot_start():
        raise ValueError("No threading layer could be loaded.\nHINT:\nIntel TBB is required")

    monkeypatch.setattr(threads, "_ready", False)
    monkeypatch.setattr(numba, "get_num_threads", cannot_start)
    assert check_threads(1) == 1  # (one thread needs no layer)
    with pytest.raises(ValueError) as exc:
        check_threads(2)
    assert str(exc.value) == (
        "threads: more than 1 needs numba's threading layer, which could not start here "
        "(No threading layer could be loaded.); use threads=1, install Intel TBB (pip "
        "install tbb), or set NUMBA_THREADING_LAYER=workqueue"
    )
    assert not threads._ready


@two_threads
@pytest.mark.slow
def test_numba_threading_layer_tbb_set_by_the_user_still_finds_the_wheels_library():
    import subprocess
    import sys

    code = (
        "import numpy as np, numba, stigmarl\n"
        "env = stigmarl.vector_env('smoke', num_envs=2, threads=2)\n"
        "env.reset()\n"
        "env.step(np.zeros((2, env.n_drones), dtype=np.int64))\n"
        "print(numba.threading_layer(), env.t)\n"
    )
    env = {**os.environ, "NUMBA_THREADING_LAYER": "tbb"}
    env.pop("LD_LIBRARY_PATH", None)
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["tbb", "1"]
