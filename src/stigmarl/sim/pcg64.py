"""numpy's PCG64 inside compiled code, on a plain state array.

Handing a ``numpy.random.Generator`` to a numba function costs about 20 µs per argument per
call (numba rebuilds its view of the generator through ``ctypes`` every time), which is more
than a whole step of the simulation. The kernels therefore take the generator's state as a
``(4,) uint64`` array ``[state_lo, state_hi, inc_lo, inc_hi]`` and draw with
:func:`next_double`, which is ``Generator.random()`` bit for bit (numpy's PCG64: the 128-bit
LCG step, then the XSL-RR output, then the top 53 bits as a double).
:func:`read_state` reads the state from a generator and :func:`write_state` writes it back,
so the generator then continues exactly as if numba had drawn from it (about 10 µs for the
pair). A test compares thousands of draws and the written-back state with numpy's own.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import errors
from numba.extending import intrinsic

__all__ = ["next_double", "read_state", "write_state"]

# numpy's PCG_DEFAULT_MULTIPLIER_128 (pcg64.h): high and low 64-bit words
_MULT = (2549297995355413924 << 64) | 4865540595714422341


def read_state(rng: np.random.Generator, name: str = "rng") -> tuple[np.ndarray, dict]:
    """``(st, saved)``: a new ``(4,) uint64`` state array of ``rng`` (a Generator on numpy's
    PCG64) and the generator's state dict, for :func:`write_state`.

    Raises ``ValueError`` naming ``name`` for anything else.
    """
    bg = getattr(rng, "bit_generator", None)
    if not isinstance(rng, np.random.Generator) or not isinstance(bg, np.random.PCG64):
        got = type(rng).__name__ if bg is None else f"a Generator on {type(bg).__name__}"
        raise ValueError(
            f"{name}: needs a numpy Generator on PCG64 (as np.random.default_rng "
            f"and stigmarl.seeding.stream make), got {got}"
        )
    saved = bg.state
    words = saved["state"]["state"].to_bytes(16, "little") + saved["state"]["inc"].to_bytes(
        16, "little"
    )
    return np.frombuffer(words, dtype="<u8").astype(np.uint64), saved  # (a native copy)


def write_state(rng: np.random.Generator, st: np.ndarray, saved: dict) -> None:
    """Set ``rng``'s PCG64 state to ``st``; ``saved`` is the dict :func:`read_state` gave
    (its increment and buffered 32-bit draw are kept)."""
    saved["state"]["state"] = int.from_bytes(st[:2].astype("<u8").tobytes(), "little")
    rng.bit_generator.state = saved


@intrinsic
def _lcg_step(typingctx, hi, lo, inc_hi, inc_lo):
    """``(hi, lo) * MULT + (inc_hi, inc_lo)`` modulo 2**128, as 128-bit integer arithmetic."""
    if not all(a == types.uint64 for a in (hi, lo, inc_hi, inc_lo)):
        raise errors.TypingError("_lcg_step takes four uint64")
    ret = types.UniTuple(types.uint64, 2)

    def codegen(context, builder, sig, args):
        i128 = ir.IntType(128)
        i64 = ir.IntType(64)
        sixty_four = ir.Constant(i128, 64)

        def join(h, lw):
            return builder.or_(
                builder.shl(builder.zext(h, i128), sixty_four), builder.zext(lw, i128)
            )

        s = builder.add(
            builder.mul(join(args[0], args[1]), ir.Constant(i128, _MULT)), join(args[2], args[3])
        )
        new_hi = builder.trunc(builder.lshr(s, sixty_four), i64)
        new_lo = builder.trunc(s, i64)
        return context.make_tuple(builder, ret, [new_hi, new_lo])

    return ret(hi, lo, inc_hi, inc_lo), codegen


@njit(cache=True, inline="always")
def next_double(st: np.ndarray) -> float:
    """``Generator.random()`` of the PCG64 whose state is ``st`` (advanced in place)."""
    hi, lo = _lcg_step(st[1], st[0], st[3], st[2])
    st[0] = lo
    st[1] = hi
    x = hi ^ lo
    rot = hi >> np.uint64(58)
    out = (x >> rot) | (x << ((np.uint64(64) - rot) & np.uint64(63)))
    return np.float64(out >> np.uint64(11)) * (1.0 / 9007199254740992.0)
