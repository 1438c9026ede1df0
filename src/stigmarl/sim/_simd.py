"""Four-lane float64 vectors for numba kernels (LLVM ``<4 x double>``).

LLVM's loop vectoriser handles one innermost loop at a time, and numba leaves LLVM's SLP
vectoriser off, so a kernel that keeps values in registers from one row to the next (the
Eq. (1) strips in :mod:`stigmarl.sim.fields`) cannot get vector code from plain numba. These
intrinsics give it vectors explicitly (one AVX2 register; LLVM splits them into two SSE2
registers on a CPU without AVX). Every operation is one IEEE operation per lane with no
fast-math flags (no FMA contraction, no reassociation), so a vector result equals the scalar
expression bit for bit.

``vload`` / ``vstore`` take a 1-D C-contiguous float64 array and the index of the first of
four consecutive elements, and do **no bounds check**: the caller guarantees ``0 <= i`` and
``i + 3 < a.size``.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import errors
from numba.extending import intrinsic, models, register_model

__all__ = [
    "LANES",
    "vadd",
    "vload",
    "vmul",
    "vshift_left",
    "vshift_right",
    "vsplat",
    "vstore",
    "vsub",
    "vzero",
]

LANES = 4
"""float64 lanes of a vector."""

_LLVM_VEC = ir.VectorType(ir.DoubleType(), LANES)
_I32xN = ir.VectorType(ir.IntType(32), LANES)


class F64x4(types.Type):
    """numba type of a four-lane float64 vector."""

    def __init__(self) -> None:
        super().__init__(name="F64x4")


f64x4 = F64x4()


@register_model(F64x4)
class _F64x4Model(models.PrimitiveModel):
    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, _LLVM_VEC)


def _check_array(arr) -> None:
    if not (
        isinstance(arr, types.Array)
        and arr.dtype == types.float64
        and arr.ndim == 1
        and arr.layout == "C"
    ):
        raise errors.TypingError(f"a 1-D C-contiguous float64 array is needed, got {arr}")


def _pointer(context, builder, arrty, arr, idx):
    data = context.make_array(arrty)(context, builder, arr).data
    return builder.bitcast(builder.gep(data, [idx]), _LLVM_VEC.as_pointer())


@intrinsic
def vload(typingctx, arr, i):
    """``arr[i : i + 4]`` (unaligned load, no bounds check)."""
    _check_array(arr)
    if not isinstance(i, types.Integer):
        raise errors.TypingError(f"the index must be an integer, got {i}")

    def codegen(context, builder, sig, args):
        return builder.load(_pointer(context, builder, sig.args[0], args[0], args[1]), align=8)

    return f64x4(arr, i), codegen


@intrinsic
def vstore(typingctx, arr, i, v):
    """``arr[i : i + 4] = v`` (unaligned store, no bounds check)."""
    _check_array(arr)
    if not isinstance(i, types.Integer) or v != f64x4:
        raise errors.TypingError(f"vstore(array, integer, F64x4) needed, got ({i}, {v})")

    def codegen(context, builder, sig, args):
        builder.store(args[2], _pointer(context, builder, sig.args[0], args[0], args[1]), align=8)
        return context.get_dummy_value()

    return types.none(arr, i, v), codegen


def _binary(op: str, doc: str):
    @intrinsic
    def fn(typingctx, a, b):
        if a != f64x4 or b != f64x4:
            raise errors.TypingError(f"two F64x4 vectors needed, got ({a}, {b})")

        def codegen(context, builder, sig, args):
            return getattr(builder, op)(args[0], args[1])

        return f64x4(a, b), codegen

    fn.__doc__ = doc
    return fn


vadd = _binary("fadd", "Lane-wise ``a + b``.")
vsub = _binary("fsub", "Lane-wise ``a - b``.")
vmul = _binary("fmul", "Lane-wise ``a * b``.")


@intrinsic
def vsplat(typingctx, x):
    """``[x, x, x, x]`` from a float64 scalar."""
    if x != types.float64:
        raise errors.TypingError(f"a float64 is needed, got {x}")

    def codegen(context, builder, sig, args):
        v = builder.insert_element(
            ir.Constant(_LLVM_VEC, ir.Undefined), args[0], ir.Constant(ir.IntType(32), 0)
        )
        return builder.shuffle_vector(v, v, ir.Constant(_I32xN, [0] * LANES))

    return f64x4(x), codegen


@intrinsic
def vzero(typingctx):
    """``[0.0, 0.0, 0.0, 0.0]`` (positive zeros)."""

    def codegen(context, builder, sig, args):
        return ir.Constant(_LLVM_VEC, [0.0] * LANES)

    return f64x4(), codegen


def _shuffle(lanes: list[int], doc: str):
    @intrinsic
    def fn(typingctx, a):
        if a != f64x4:
            raise errors.TypingError(f"an F64x4 vector is needed, got {a}")

        def codegen(context, builder, sig, args):
            return builder.shuffle_vector(args[0], args[0], ir.Constant(_I32xN, lanes))

        return f64x4(a), codegen

    fn.__doc__ = doc
    return fn


vshift_right = _shuffle(
    [0, 0, 1, 2], "``[a[0], a[0], a[1], a[2]]``: each lane's left neighbour (lane 0: itself)."
)
vshift_left = _shuffle(
    [1, 2, 3, 3], "``[a[1], a[2], a[3], a[3]]``: each lane's right neighbour (lane 3: itself)."
)
