"""The method kernels' decorators (``stigmarl.policies.memory``): compiled at their first use,
for their signature only; a kernel file cached under one module name loads under another."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

from stigmarl.policies.memory import (
    AFTER_SIGNATURE,
    DECIDE_SIGNATURE,
    compiled,
    decision_kernel,
    hook_kernel,
    kernel_addresses,
)

KERNEL = textwrap.dedent(
    """
    from numba import njit

    from stigmarl.policies.memory import decision_kernel, hook_kernel

    @njit(cache=True)
    def hover():
        return 4

    @decision_kernel
    def decide(ctx, actions):
        actions[:] = hover()  # (a cached helper of the file: its entry fails to load too)

    @hook_kernel
    def after(ctx, actions, t):
        pass
    """
)

LOAD = textwrap.dedent(
    """
    import importlib.util, sys
    spec = importlib.util.spec_from_file_location(sys.argv[2], sys.argv[1])
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    from stigmarl.policies.memory import AFTER_SIGNATURE, DECIDE_SIGNATURE, compiled
    print(len(module.decide.signatures), len(module.after.signatures), end=" ")
    compiled(module.decide, DECIDE_SIGNATURE), compiled(module.after, AFTER_SIGNATURE)
    print(len(module.decide.signatures), len(module.after.signatures), end=" ")
    print(sum(module.decide.stats.cache_hits.values()), sum(module.after.stats.cache_hits.values()))
    """
)


def test_a_kernel_file_cached_as_one_module_loads_as_another(tmp_path):
    # numba's cache entry of a kernel is its file's; saved while the file was module
    # ``first``, it cannot be rebuilt in a process without that module (as ``__main__``)
    path = tmp_path / "my_kernels.py"
    path.write_text(KERNEL)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    hits = []
    for name in ("first", "first", "second", "second"):
        done = subprocess.run(
            [sys.executable, "-c", LOAD, str(path), name],
            capture_output=True,
            text=True,
            timeout=600,
            check=False,
            env=env,
        )
        assert done.returncode == 0, done.stderr[-2000:]
        hits.append(done.stdout.strip())
    # nothing at import; then compiled, loaded; compiled again over the entry of ``first``,
    # loaded (each kernel)
    assert hits == ["0 0 1 1 0 0", "0 0 1 1 1 1", "0 0 1 1 0 0", "0 0 1 1 1 1"]


@decision_kernel
def _hover_all(ctx, actions):
    for i in range(actions.shape[0]):
        actions[i] = 4


@hook_kernel
def _nothing(ctx, actions, t):
    pass


@hook_kernel
def _nothing_yet(ctx, actions, t):
    pass


def test_a_kernel_compiles_at_its_first_use_for_its_signature_only():
    import numpy as np
    import pytest

    assert _hover_all.signatures == [] and _nothing.signatures == []  # (nothing at import)
    addresses = kernel_addresses(_hover_all, _nothing)
    assert _hover_all.signatures == [DECIDE_SIGNATURE.args]
    assert _nothing.signatures == [AFTER_SIGNATURE.args]
    assert addresses.shape == (4,) and np.all(addresses != 0)
    assert compiled(_hover_all, DECIDE_SIGNATURE) is _hover_all
    assert _hover_all.signatures == [DECIDE_SIGNATURE.args]
    with pytest.raises(TypeError):  # (no other signature: as njit with one)
        _hover_all(1, 2)
    # a hook in the decision slot is not compiled as one: refused with one line
    with pytest.raises(ValueError, match="is not compiled for"):
        kernel_addresses(_nothing_yet, _nothing)
    assert _nothing_yet.signatures == []


def test_the_registry_kernels_compile_when_used_or_asked():
    import subprocess as sp

    code = (
        "import stigmarl.methods as m; "
        "from stigmarl.policies import kernels as k; "
        "ready = lambda: ' '.join(n for n in dir(k) if getattr(getattr(k, n), 'overloads', 0)); "
        "print(ready()); m.compile_kernels(); print(ready())"
    )
    done = sp.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    before, after = done.stdout.split("\n")[:2]
    assert before == ""  # importing the registry compiles none of them
    kernels = "frontier_after frontier_decide no_after q_after q_decide random_decide"
    kernels += " stigmergy_decide"
    assert set(kernels.split()) <= set(after.split())


@decision_kernel
def _hover_too(ctx, actions):
    for i in range(actions.shape[0]):
        actions[i] = 4


def test_two_threads_compiling_one_kernel_both_get_it():
    import threading

    errors = []

    def use():
        try:
            compiled(_hover_too, DECIDE_SIGNATURE)
        except Exception as e:  # noqa: BLE001 - the test reports whatever a thread met
            errors.append(e)

    threads = [threading.Thread(target=use) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and _hover_too.signatures == [DECIDE_SIGNATURE.args]


@decision_kernel
def _hover_direct(ctx, actions):
    for i in range(actions.shape[0]):
        actions[i] = 4


def test_a_kernel_called_before_takes_no_other_signature_after():
    import numpy as np
    import pytest

    import stigmarl
    from stigmarl.methods import get_method
    from stigmarl.policies.memory import new_context

    env = stigmarl.parallel_env("smoke")
    env.reset(seed=0)
    eng = env.engine
    mem = get_method("random").memory(eng.kernel_params, eng.world, np.zeros(4, np.uint64))
    ctx = new_context(eng.state, eng.kernel_params, mem)
    actions = np.zeros(2 * eng.pos.shape[0], dtype=np.int64)
    _hover_direct(ctx, actions[: eng.pos.shape[0]])  # (called directly first: compiled so)
    assert _hover_direct.signatures == [DECIDE_SIGNATURE.args]
    compiled(_hover_direct, DECIDE_SIGNATURE)
    with pytest.raises(TypeError):  # a strided array would have compiled a second version
        _hover_direct(ctx, actions[::2])
    assert _hover_direct.signatures == [DECIDE_SIGNATURE.args]


def test_a_method_row_pickled_before_its_kernels_compiled_runs_in_another_process():
    # numba pickles a kernel with the signatures compiled so far: none yet, and not the tag
    import pickle
    import subprocess as sp

    code = (
        "import pickle, sys, numpy as np, stigmarl; "
        "from stigmarl.rollout import run_episode; "
        "from stigmarl.sim.maps import generate_world; "
        "row = pickle.loads(sys.stdin.buffer.read()); cfg = stigmarl.preset('smoke'); "
        "w = generate_world(cfg, np.random.default_rng(0)); "
        "r = run_episode(cfg, w, method=row, policy_rng=np.random.default_rng(1)); "
        "again = run_episode(cfg, w, method='frontier', policy_rng=np.random.default_rng(1)); "
        "print(len(row.decide.signatures), r.metrics == again.metrics)"
    )
    blob = sp.run(
        [
            sys.executable,
            "-c",
            "import pickle, sys; from stigmarl.methods import get_method; "
            "sys.stdout.buffer.write(pickle.dumps(get_method('frontier')))",
        ],
        capture_output=True,
        check=True,
    ).stdout
    assert pickle.loads(blob).name == "frontier"
    done = sp.run([sys.executable, "-c", code], input=blob, capture_output=True, check=False)
    assert done.returncode == 0, done.stderr[-2000:].decode()
    assert done.stdout.decode().split() == ["1", "True"]  # (as the registry's own row)
