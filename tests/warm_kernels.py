"""Fill numba's kernel cache before the test workers start: two processes, each compiling
its own half of the package's largest kernels (``make test`` runs it; on a warm cache it
only loads them, a few seconds).

On a cold cache (CI's clean machine, or any kernel edit: :mod:`stigmarl._jitcache`) each of
the two pytest-xdist workers compiled the same kernels, both at once: in one cold run here
(2026-12-24, 2 cores) 408 and 435 s of each worker went to compiling, 360 s of them to the
same six kernels in both (the episode loop ``stigmarl.rollout._rollout`` 175 s, the vector
env's step and reset 65 + 35 s, the engine's step and reset 61 + 25 s), with the threaded
vector step (67 s) in one of them. Two processes compiling different halves, and the
workers then loading them from the cache, do that work once. Measured here on a cold cache
(2026-12-24, 2 cores): the warm-up took 199 s (its halves compiled 196 and 176 s), the
workers then compiled 19 and 7 s, and the warm-up and the suite took 199 + 515 s, against
1,102 s for the suite before (that run also ran the browser tests, skipped in this one, and
a ``deep-quick`` identity test that was then twice as long).

Run: ``python -m tests.warm_kernels`` (both halves at once); ``python -m tests.warm_kernels
<half>`` compiles one half in this process.
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np


def _engine() -> None:
    """The method-agnostic episode loop (compiled at import) and every registered method's
    kernels (compiled at their first use), then the engine's reset and step and the global
    state, through the PettingZoo env on the smoke world (the types the tests use)."""
    import stigmarl
    import stigmarl.rollout  # noqa: F401 - importing it compiles it
    from stigmarl.methods import compile_kernels

    compile_kernels()

    env = stigmarl.parallel_env("smoke", comm="local", dropout=0.4)
    env.reset(seed=0)
    env.step({agent: 4 for agent in env.agents})
    env.state()


def _vector() -> None:
    """The vector env's reset, step (one thread, then two) and global states, on the smoke
    world."""
    import stigmarl
    from stigmarl.threads import max_threads

    rng = np.random.default_rng(0)
    for threads in sorted({1, min(2, max_threads())}):
        vec = stigmarl.vector_env("smoke", num_envs=2, comm="local", dropout=0.4, threads=threads)
        vec.reset()
        vec.step(rng.integers(0, 5, size=(2, vec.n_drones)))
        vec.state()


HALVES = {"engine": _engine, "vector": _vector}
"""The two halves, each compiling kernels the other does not need: the engine half's
compiles were the episode step 79 s, the rollout steps 74 s and the reset 20 s; the vector
half's the vector step 111 s, its reset 29 s and the threaded step 8 s (the cold run above)."""


def main(argv: list[str]) -> int:
    if argv:
        HALVES[argv[0]]()
        return 0
    start = time.perf_counter()
    children = [
        subprocess.Popen([sys.executable, "-m", "tests.warm_kernels", half]) for half in HALVES
    ]
    codes = [child.wait() for child in children]
    print(f"kernel cache warmed in {time.perf_counter() - start:.0f} s ({len(HALVES)} processes)")
    for half, code in zip(HALVES, codes, strict=True):
        if code:  # the tests meet the same error and report it test by test
            print(f"warning: warming {half} failed (exit {code}); the tests go on")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
