"""The method kernels' decorators (``stigmarl.policies.memory``): a kernel file cached under
one module name loads under another."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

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
    # compiled, loaded; compiled again over the entry of ``first``, loaded (each kernel)
    assert hits == ["1 1 0 0", "1 1 1 1", "1 1 0 0", "1 1 1 1"]
