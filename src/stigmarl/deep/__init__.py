"""Deep multi-agent learners on the CPU with torch (issue 13): ``stigmarl[deep]``.

One readable module per algorithm, each a method of the registry (:mod:`stigmarl.methods`,
kind ``deep``, its ``learner`` naming the module): :mod:`~stigmarl.deep.ippo` and
:mod:`~stigmarl.deep.mappo`, on the PPO loop they share (:mod:`stigmarl.deep.ppo`), and
:mod:`~stigmarl.deep.iql` (a double DQN, its own loop on the same run pieces) with its
value-factorisation siblings :mod:`~stigmarl.deep.qmix` and :mod:`~stigmarl.deep.vdn` (one
loop, :func:`stigmarl.deep.qmix.train_factorised`). A learner module provides:

- ``Config``: its frozen hyper-parameter dataclass (a docstring per field, defaults cited),
  with ``keys()``, ``to_dict()`` and a validating ``__post_init__``;
- ``train(method, seed, config, train_config, out, *, resume, force, on_iteration)``: the
  training loop, checkpointing into ``out`` (:mod:`stigmarl.deep.checkpoints`);
- ``build_network(manifest)``: the network a checkpoint's manifest describes, with freshly
  initialised weights, whose ``action_probs(obs, drone_ids)`` gives the policy (IQL's: the
  one-hot of its greedy action, as QMIX's and VDN's);
- optionally ``check_fits(method, env_config, config)``: a one-line ``ConfigError`` when a run
  would break the learner's memory limits (every built-in learner has one), which its
  training loop raises too; ``train`` (which lowers a memory-bound default that does not
  fit, :func:`fit_memory_defaults`, saying so), ``reproduce`` and studies call it before
  they plan any job.

Loading, verifying and running a trained model is shared (:func:`load_model`,
:class:`~stigmarl.deep.checkpoints.DeepModel`, :mod:`stigmarl.deep.rollout`). Nothing here
imports torch at import time; :func:`import_torch` does, once a deep method is used, fixes its
thread count and, before that import, maps the process's large blocks apart
(:func:`map_large_blocks_apart`).
"""

from __future__ import annotations

import ctypes
import dataclasses
import importlib.util
import os
import platform
import sys
from types import ModuleType
from typing import Any

from stigmarl.errors import ConfigError

__all__ = [
    "MEMORY_BOUND_KEYS",
    "TORCH_THREADS",
    "cpu_kernels",
    "fit_memory_defaults",
    "import_torch",
    "iteration_steps",
    "machine_changes",
    "machine_fields",
    "map_large_blocks_apart",
    "resumed_machine_fields",
]

TORCH_THREADS = 1
"""torch's intra-op thread count, fixed in code: on the CPU a rerun gives the same bits
only with the same count (1 and 2 threads differ). One thread measured faster than two for
these small networks on the 2-core machines (``benchmarks/bench_ippo.py``), and leaves the
other core to a second worker."""


LARGE_BLOCK_BYTES = 4 * 2**20
"""Allocations from this size up get a memory map of their own in a deep learner's process
(:func:`map_large_blocks_apart`), handed back whole when freed."""

HEAP_TOP_KEPT_BYTES = 2**30
"""Free memory at the top of the heap that glibc keeps rather than hands back, once
:func:`map_large_blocks_apart` has fixed the thresholds (the heap then holds blocks under
:data:`LARGE_BLOCK_BYTES` only; at glibc's default, 128 kB, it hands back the heap's free
top whenever it grows past that, to fault it in again at the next update)."""


def map_large_blocks_apart() -> bool:
    """Before torch is imported: have glibc's ``malloc`` give every block of at least
    :data:`LARGE_BLOCK_BYTES` a memory map of its own (``mallopt(M_MMAP_THRESHOLD)``, and
    ``M_TRIM_THRESHOLD`` :data:`HEAP_TOP_KEPT_BYTES`), and torch's allocator ask for huge
    pages for its large tensors (``THP_MEM_ALLOC_ENABLE=1``); whether it did. The same
    results bit for bit: only where memory comes from changes.

    Why: glibc's default threshold grows to the size of the largest block freed (up to 32
    MB), so an update's activations, convolution buffers and gathered global states, freed
    and made again in a changing order, go into the heap and leave holes in it that the
    resident set keeps: at the peak of MAPPO on ``patch`` (paper preset, 2 worlds) the
    heap held about 250 MB of live blocks and 170-310 MB of free ones. Mapped apart, each
    such block goes back to the system when it is freed. Without huge pages each new map
    costs a page fault per 4 kB (10.5 M against 1.8 M minor faults over 8 iterations, 8.8
    against 6.7-7.3 s an iteration); with them about as many as before (1.8 M).

    Measured (MAPPO on ``patch``, paper preset, 2 worlds, one host, 2026-12-25; the same
    model file bit for bit): over the full 2 M agent-steps, side by side with the code
    before, a peak of 713,600 against 831,012 KiB at 7.43 against 6.93 s an iteration; over
    8 iterations one after the other, 725,096 against 772,140-800,568 KiB.

    Why 4 MiB: 4, 8 and 16 MiB, 2 rounds one after the other later that day (MAPPO on
    ``patch`` over 8 iterations, IPPO on ``paper`` over 2 M agent-steps): MAPPO 709-735,
    797-807 and 934-963 MB at 6.44-6.59, 5.83-6.32 and 5.61-5.69 s an iteration; IPPO
    49.7-50.9, 53.8-54.2 and 50.1-50.8 k agent-steps/s at 574-575, 727-731 and 712-745 MB
    (glibc's default: 48.2-51.4 k, 661-682 MB). 8 MiB keeps IPPO's activations (minibatches
    of 20,000 rows of 64 floats, 5.1 MB) in the heap, 7 % faster, but MAPPO on ``patch``
    then peaked at 889,072 KiB over the full 2 M agent-steps (6.35 s an iteration), near
    the 1 GB a worker has, where 4 MiB keeps it at 714-725 MB.

    Not done (returns False, nothing changed) off Linux's glibc, when the kernel gives no
    transparent huge pages (``/sys/kernel/mm/transparent_hugepage/enabled`` at ``never``),
    once torch is imported (its allocator reads the variable once), in a process without
    torch to import, or when the user has
    set ``MALLOC_MMAP_THRESHOLD_``, ``THP_MEM_ALLOC_ENABLE`` (other than ``1``, which child
    processes inherit) or a malloc tunable (``GLIBC_TUNABLES``) of their own. It applies
    to the whole process: :func:`import_torch` calls it, so every process that trains or
    runs a deep learner has it.
    """
    if "torch" in sys.modules or importlib.util.find_spec("torch") is None:
        return False  # (too late, or a process without torch: it gets import_torch's error)
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return False
    env = os.environ
    if (
        "MALLOC_MMAP_THRESHOLD_" in env
        or env.get("THP_MEM_ALLOC_ENABLE", "1") != "1"
        or "glibc.malloc." in env.get("GLIBC_TUNABLES", "")
    ):
        return False
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as f:
            if "[never]" in f.read():
                return False
    except OSError:
        return False
    mallopt = ctypes.CDLL(None).mallopt  # glibc's, in the interpreter's own process
    m_trim_threshold, m_mmap_threshold = -1, -3  # (malloc.h)
    if not mallopt(m_mmap_threshold, LARGE_BLOCK_BYTES):
        return False
    mallopt(m_trim_threshold, HEAP_TOP_KEPT_BYTES)
    env["THP_MEM_ALLOC_ENABLE"] = "1"
    return True


def import_torch() -> ModuleType:
    """``torch``, with its thread count fixed (:data:`TORCH_THREADS`), in a process whose
    large blocks are mapped apart (:func:`map_large_blocks_apart`, on the first call before
    torch is imported); a ``ValueError`` of one line when the ``deep`` extra is not
    installed."""
    map_large_blocks_apart()  # (a no-op once torch is imported)
    try:
        import torch
    except ImportError:
        raise ValueError(
            "method: deep learners need torch: pip install torch==2.13.0 safetensors "
            "(or pip install 'stigmarl[deep]', torch first)"
        ) from None
    if torch.get_num_threads() != TORCH_THREADS:
        torch.set_num_threads(TORCH_THREADS)
    return torch


def cpu_kernels() -> str:
    """The vector instructions of torch's CPU kernels here, which set a conv net's bits as the
    thread count does: ``"avx512"`` or ``"avx2"`` by the CPU's features (llvmlite's, numba's
    own reading of the host), else the CPU's name as LLVM knows it (an ARM host's), then
    ``", ONEDNN_MAX_CPU_ISA=<value>"`` when that variable caps oneDNN's (its convolutions
    round differently under AVX2 and AVX-512 kernels: MAPPO's 288 k smoke run reached 43.53
    on AVX2 and 49.73 on AVX-512, and 43.53 there with ``ONEDNN_MAX_CPU_ISA=AVX2``)."""
    from llvmlite import binding

    try:
        features = binding.get_host_cpu_features()
    except RuntimeError:  # (a host whose features LLVM cannot read)
        features = {}
    isa = (
        "avx512"
        if features.get("avx512f")
        else "avx2"
        if features.get("avx2")
        else binding.get_host_cpu_name()
    )
    for var in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"):  # (oneDNN reads either)
        if os.environ.get(var):
            return f"{isa}, {var}={os.environ[var]}"
    return isa


def machine_fields() -> dict[str, Any]:
    """The manifest fields of the machine a run trains on, beside which a resume gives the
    same bits as an uninterrupted run (:func:`machine_changes`)."""
    torch = import_torch()
    return {
        "torch_version": torch.__version__,
        "torch_threads": TORCH_THREADS,
        "cpu_kernels": cpu_kernels(),
    }


def machine_changes(manifest: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(key, checkpoint value, value here)`` of each :func:`machine_fields` key recorded in
    a checkpoint's ``manifest`` whose last value differs from this machine's. A resume
    across them runs (a run may move machines) but its bits will not be an uninterrupted
    run's; its later checkpoints record both values (:func:`resumed_machine_fields`)."""
    return _changes(manifest, machine_fields())


def _changes(manifest: dict[str, Any], here: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """:func:`machine_changes` against the machine fields ``here``."""
    changes = []
    for key, now in here.items():
        was = manifest.get(key)
        if was is not None and str(was).rpartition(" then ")[2] != str(now):
            changes.append((key, was, now))
    return changes


def resumed_machine_fields(manifest: dict[str, Any]) -> dict[str, Any]:
    """The :func:`machine_fields` a run resumed from ``manifest`` records: the checkpoint's
    value where it has one (the machines the run has trained on), followed by this
    machine's, ``"<checkpoint's> then <here>"``, where that differs."""
    here = machine_fields()
    fields = {**here, **{k: manifest[k] for k in here if k in manifest}}
    for key, was, now in _changes(manifest, here):
        fields[key] = f"{was} then {now}"
    return fields


def load_model(folder):  # noqa: ANN001, ANN201 - re-exported, typed there
    """Load and verify a deep model folder (:func:`stigmarl.deep.checkpoints.load_model`)."""
    from stigmarl.deep.checkpoints import load_model as load

    return load(folder)


MEMORY_BOUND_KEYS = ("num_envs", "buffer_size")
"""Training keys whose learner default may not fit a world under the learner's memory
limits (its ``check_fits``): :func:`fit_memory_defaults` lowers such a default."""


def fit_memory_defaults(
    learner: ModuleType, method: str, config: Any, train_config: Any, given: set[str]
) -> tuple[Any, list[tuple[str, int, int]]]:
    """``train_config`` with each of :data:`MEMORY_BOUND_KEYS` that is not ``given`` and whose
    default breaks the ``learner``'s memory limits (its ``check_fits``) on the env
    ``config`` lowered to the largest value that fits, and ``(key, default, value)`` of each
    key lowered. A value given, or one no lower value helps (another key's limit, or a world
    too large for any), is left for training to refuse."""
    check = getattr(learner, "check_fits", None)
    lowered = []
    for key in MEMORY_BOUND_KEYS:
        if check is None or key not in train_config.keys() or key in given:
            continue

        def fits(value: int, key: str = key, tc: Any = train_config) -> bool:
            try:
                check(method, config, dataclasses.replace(tc, **{key: value}))
            except ConfigError as exc:  # (another key's limit, not this one's: it fits)
                return key not in str(exc).partition(":")[0].split(", ")
            return True

        default = getattr(train_config, key)
        if fits(default) or not fits(1):
            continue
        lo, hi = 1, default  # fits(lo), not fits(hi)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if fits(mid) else (lo, mid)
        train_config = dataclasses.replace(train_config, **{key: lo})
        lowered.append((key, default, lo))
    return train_config, lowered


def iteration_steps(config: Any, num_envs: int) -> int:
    """Agent-steps of one training iteration of every built-in learner on the env ``config``:
    one episode of each of the ``num_envs`` worlds, ``max_steps x num_envs x n_drones``. A run
    trains whole iterations, ``total_steps`` rounded up to a multiple of this."""
    return config.max_steps * num_envs * config.n_drones
