"""What a method's compiled kernels receive: the :class:`Context`, the :class:`Memory` and the
two kernel signatures.

Every method is a pair of compiled functions with fixed signatures,

- ``decide(ctx, actions)``: fill ``actions (N,) int64`` from ``ctx.state`` (the episode
  :class:`~stigmarl.sim.state.State`), ``ctx.params`` (the named
  :class:`~stigmarl.sim.params.KernelParams`) and ``ctx.memory`` (the method's own
  :class:`Memory`);
- ``after(ctx, actions, t)``: called once after the reset (``t = 0``) and once after every step
  ``t`` (learning updates, per-drone records),

so that one compiled, cached episode loop (:func:`stigmarl.rollout._rollout`) runs any method
through numba first-class function types (it takes the kernels' addresses,
:func:`kernel_addresses`, and calls their numba entries, so an exception raised in a kernel
reaches the caller). Decorate them with :func:`decision_kernel` and
:func:`hook_kernel`. A method keeps whatever it needs across steps in the :class:`Memory`
slots it sizes when an episode starts (the built-in methods use the slots named after them;
a new method may use any slot).

The context is a numba structref, i.e. a reference: a call through a function pointer then
passes one pointer. Passing the three tuples instead, by value, cost about 0.5 us per call
here (a paper episode with a do-nothing kernel took 2.60 ms against 2.36 ms with no call at
all, 500 calls); through the context a call costs about 20 ns. Inside a kernel, read what you
need straight out of the context where you use it (``ctx.memory.q``, ``ctx.state.pos``):
copying a whole tuple out (``mem = ctx.memory``) and keeping it across branches costs a
reference-count update per array in it, which measured up to 1.4 us per call here.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from llvmlite import ir
from numba import njit, typeof, types
from numba.core import cgutils
from numba.core.dispatcher import Dispatcher
from numba.core.extending import intrinsic
from numba.experimental import structref
from numba.experimental.function_type import _get_jit_address, _get_wrapper_address

from stigmarl.sim.params import KernelParams
from stigmarl.sim.state import PARAMS_TYPE, STATE_TYPE, State

__all__ = [
    "AFTER_SIGNATURE",
    "CONTEXT_TYPE",
    "DECIDE_SIGNATURE",
    "Context",
    "Memory",
    "after_at",
    "compiled",
    "decide_at",
    "decision_kernel",
    "hook_kernel",
    "kernel_addresses",
    "new_context",
    "new_memory",
]


class Memory(NamedTuple):
    """A method's own arrays for one episode (N drones, T tables, S states; unused: empty)."""

    rng: np.ndarray  # (4,) uint64 PCG64 state of the policy stream
    explore_rng: np.ndarray  # (4,) uint64 PCG64 state of the exploration stream (learning)
    q: np.ndarray  # (T, S, 5) float64 Q-tables (learned methods)
    touched: np.ndarray  # (T, S) bool Q rows updated while learning
    prev_state: np.ndarray  # (N,) int64 Table 3 states before the step (-1: failed; learning)
    learning: bool  # epsilon-greedy with Q updates (training) instead of greedy
    epsilon: float  # exploration probability (learning; or evaluation with eval_epsilon > 0)
    learning_rate: float  # Q-learning step size (learning)
    discount: float  # Q-learning discount (learning)
    known: np.ndarray  # (K, H, W) bool cells known as covered (frontier: 1 map, or N local)
    known_prev: np.ndarray  # (K, H, W) bool work space (frontier, local comm)
    labels: np.ndarray  # (H, W) int64 connected component of each free cell (frontier)
    work: np.ndarray  # (3, C) int64 work space (frontier: BFS queue, marks, parents)
    marks: np.ndarray  # (1,) int64 counter of BFS marks (frontier)
    moves: int  # the actions a random draw picks among: 5 (with HOVER) or 4 (random)


def new_memory(n: int, rng: np.ndarray, **slots: np.ndarray | bool | float) -> Memory:
    """A memory whose named ``slots`` are given and the others empty (of the right types).

    ``rng`` is the ``(4,) uint64`` PCG64 state of the policy stream (held, not copied).
    """
    empty = {
        "rng": rng,
        "explore_rng": np.zeros(4, dtype=np.uint64),
        "q": np.zeros((1, 1, 5)),
        "touched": np.zeros((1, 1), dtype=np.bool_),
        "prev_state": np.zeros(n, dtype=np.int64),
        "learning": False,
        "epsilon": 0.0,
        "learning_rate": 0.0,
        "discount": 0.0,
        "known": np.zeros((0, 0, 0), dtype=np.bool_),
        "known_prev": np.zeros((0, 0, 0), dtype=np.bool_),
        "labels": np.zeros((0, 0), dtype=np.int64),
        "work": np.zeros((3, 0), dtype=np.int64),
        "marks": np.zeros(1, dtype=np.int64),
        "moves": 5,
    }
    unknown = set(slots) - set(empty)
    if unknown:
        raise ValueError(f"memory: unknown slot(s) {', '.join(sorted(unknown))}")
    empty.update(slots)
    return Memory(**empty)


MEMORY_TYPE = typeof(new_memory(1, np.zeros(4, dtype=np.uint64)))


@structref.register
class ContextType(types.StructRef):
    """numba type of :class:`Context`."""

    def preprocess_fields(self, fields):  # noqa: ANN001, ANN201 - numba's hook
        return tuple((name, types.unliteral(t)) for name, t in fields)


class Context(structref.StructRefProxy):
    """What a method's kernels read, by reference: ``state``, ``params`` and ``memory``
    (made by :func:`new_context`)."""


structref.define_proxy(Context, ContextType, ["state", "params", "memory"])
CONTEXT_TYPE = ContextType(
    [("state", STATE_TYPE), ("params", PARAMS_TYPE), ("memory", MEMORY_TYPE)]
)


@njit(cache=True)
def new_context(st: State, p: KernelParams, mem: Memory) -> Context:
    """The :class:`Context` of an episode (the same arrays, not copies)."""
    ctx = structref.new(CONTEXT_TYPE)
    ctx.state = st
    ctx.params = p
    ctx.memory = mem
    return ctx


_ACTIONS = types.int64[::1]
DECIDE_SIGNATURE = types.void(CONTEXT_TYPE, _ACTIONS)
"""``decide(ctx: Context, actions: int64[:]) -> None``."""
AFTER_SIGNATURE = types.void(CONTEXT_TYPE, _ACTIONS, types.int64)
"""``after(ctx: Context, actions: int64[:], t: int) -> None``."""


def decision_kernel(fn: Callable) -> Callable:
    """Make ``fn(ctx, actions)`` a decision kernel, compiled at its first use
    (:func:`compiled`)."""
    return _kernel(fn, DECIDE_SIGNATURE)


def hook_kernel(fn: Callable) -> Callable:
    """Make ``fn(ctx, actions, t)`` an after-step hook, compiled at its first use
    (:func:`compiled`)."""
    return _kernel(fn, AFTER_SIGNATURE)


def _kernel(fn: Callable, signature: types.Signature) -> Callable:
    """``njit(cache=True)(fn)`` that :func:`compiled` compiles for ``signature``."""
    kernel = njit(cache=True)(fn)  # (lazy: nothing is compiled or loaded yet)
    kernel.kernel_signature = signature
    return kernel


def compiled(kernel: Callable, signature: types.Signature) -> Callable:
    """``kernel`` ready to be called or to have its address taken as the ``signature`` slot
    (:data:`DECIDE_SIGNATURE` or :data:`AFTER_SIGNATURE`): a kernel of :func:`decision_kernel`
    or :func:`hook_kernel`, or a numba function never compiled yet (one of theirs rebuilt from
    a pickle, which keeps neither the tag nor a compile not yet made), is compiled for that
    signature (or loaded from the disk cache) the first time, and then takes no other
    signature; any other kernel is returned as it is.

    The kernels are compiled at their first use rather than at import, so that a process
    that runs none of them compiles and loads none: the registry (:mod:`stigmarl.methods`)
    names every built-in method's kernels, and a deep training imports it for its own row.
    MAPPO on ``patch`` (paper preset, 40 k agent-steps) on a fresh cache then peaked at
    815,508 against 906,092 KiB and took 2 min 47 s against 4 min 35 s; importing torch and
    a learner takes 2.8-3.0 against 3.8-4.2 s on a warm cache (same host, one after the
    other; the warm peaks 829,676 and 826,628 KiB).

    When numba cannot load a cache entry, the kernel is compiled afresh over the entries of
    its file. numba keys a cached kernel by its file and name, not its module, and rebuilds an
    entry by importing the module it was saved from: a file that ran under another module
    name first (loaded by ``importlib`` under a name of its own, as the tests load the
    examples, then run as a script) raised that name's ``ImportError``, for the kernel and
    for each cached ``njit`` helper it calls from its file (defined above it)."""
    if not isinstance(kernel, Dispatcher):
        return kernel
    tag = getattr(kernel, "kernel_signature", None)
    if tag != signature and (tag is not None or kernel.overloads):
        return kernel  # (the other slot's kernel, or someone else's compiled: as it is)
    with _COMPILING:  # (one thread compiles; the others find it compiled)
        if signature.args not in kernel.signatures:
            _compile(kernel, signature)
        kernel.disable_compile()  # (as njit with a signature: no other signature)
    return kernel


_COMPILING = threading.Lock()


def _compile(kernel: Callable, signature: types.Signature) -> None:
    """:func:`compiled`'s compile of a kernel that does not have ``signature`` yet."""
    try:
        kernel.compile(signature)
    except ImportError:
        source = kernel.py_func.__code__.co_filename
        for f in [kernel, *kernel.py_func.__globals__.values()]:  # (not those loaded since)
            if f is kernel or (
                isinstance(f, Dispatcher)
                and not f.overloads
                and f.py_func.__code__.co_filename == source
            ):
                f._cache.flush()  # numba's Cache.flush: that function's entries, no other's
        kernel.compile(signature)  # (and saved again, under this module)


def _function_at(signature: types.Signature) -> Callable:
    """An intrinsic ``f(c_addr, jit_addr)``: the first-class function value of
    ``signature`` at those addresses (as numba's unboxing of a function argument builds it)."""
    fn_type = types.FunctionType(signature)

    @intrinsic
    def function_at(typingctx, c_addr, jit_addr):  # noqa: ANN001, ANN202, ARG001
        def codegen(context, builder, sig, args):  # noqa: ANN001, ANN202, ARG001
            voidptr = context.get_value_type(types.voidptr)
            fn = cgutils.create_struct_proxy(fn_type)(context, builder)
            fn.c_addr = builder.inttoptr(args[0], voidptr)
            fn.py_addr = ir.Constant(voidptr, None)
            fn.jit_addr = builder.inttoptr(args[1], voidptr)
            return fn._getvalue()

        return fn_type(types.intp, types.intp), codegen

    return function_at


decide_at = _function_at(DECIDE_SIGNATURE)
"""In compiled code, ``decide_at(c_addr, jit_addr)``: the decision kernel at the addresses
of :func:`kernel_addresses`."""
after_at = _function_at(AFTER_SIGNATURE)
"""In compiled code, the hook at the addresses of :func:`kernel_addresses`."""

_ADDRESSES: dict[tuple[int, int], tuple[Callable, Callable, np.ndarray]] = {}


def kernel_addresses(decide: Callable, after: Callable) -> np.ndarray:
    """``(4,) intp`` the (cached) addresses of a method's compiled kernels: ``decide``'s C
    wrapper and its numba entry, then ``after``'s, for :data:`decide_at` / :data:`after_at`.

    The compiled loop takes its kernels as these plain numbers rather than as function
    arguments, which numba resolves in Python on every call (two Python calls per function
    argument): a one-step paper episode (``random``) took 156 against 180 us that way
    (10th percentiles, 4 interleaved rounds of 3,000, busy host).
    """
    key = (id(decide), id(after))
    hit = _ADDRESSES.get(key)
    if hit is None or hit[0] is not decide or hit[1] is not after:
        addresses = []
        for kernel, signature in ((decide, DECIDE_SIGNATURE), (after, AFTER_SIGNATURE)):
            compiled(kernel, signature)
            if not hasattr(kernel, "signatures") or signature.args not in kernel.signatures:
                raise ValueError(
                    f"kernel: {getattr(kernel, '__name__', kernel)!r} is not compiled "
                    f"for {signature} (use decision_kernel / hook_kernel)"
                )
            addresses += [
                _get_wrapper_address(kernel, signature),  # numba's own lookups
                _get_jit_address(kernel, signature),
            ]
        hit = (decide, after, np.array(addresses, dtype=np.intp))
        _ADDRESSES[key] = hit
    return hit[2]


def _check_types(st: State, p: KernelParams, mem: Memory) -> None:
    """Raise ``ValueError`` naming the first field whose type the kernels were not compiled
    for (e.g. a read-only or non-contiguous array)."""
    checks = ((st, STATE_TYPE, "state"), (p, PARAMS_TYPE, "params"), (mem, MEMORY_TYPE, "memory"))
    for value, expected, what in checks:
        got = typeof(value)
        if got != expected:
            for name, g, e in zip(value._fields, got.types, expected.types, strict=True):
                if g != e:
                    raise ValueError(f"{what}.{name}: expected {e}, got {g}")
            raise ValueError(f"{what}: expected {expected}, got {got}")
