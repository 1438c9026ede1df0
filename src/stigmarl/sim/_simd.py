"""Two-lane float64 vectors for numba kernels (LLVM ``<2 x double>``).

LLVM's loop vectoriser handles one innermost loop at a time, and numba leaves LLVM's SLP
vectoriser off, so a kernel that keeps values in registers from one row to the next (the
Eq. (1) strips in :mod:`stigmarl.sim.fields`) cannot get vector code from plain numba. These
intrinsics give it vectors explicitly. Every operation is one IEEE operation per lane with no
fast-math flags (no FMA contraction, no reassociation), so a vector result equals the scalar
expression bit for bit.

``vload`` / ``vstore`` take a 1-D C-contiguous float64 array and the index of the first of two
consecutive elements, and do **no bounds check**: the caller guarantees ``0 <= i`` and
``i + 1 < a.size``.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import errors
from numba.extending import intrinsic, models, register_model

__all__ = ["vadd", "vdup_hi", "vload", "vmid", "vmul", "vsplat", "vstore", "vsub", "vzero"]

_LLVM_VEC = ir.VectorType(ir.DoubleType(), 2)
_I32x2 = ir.VectorType(ir.IntType(32), 2)


class F64x2(types.Type):
    """numba type of a two-lane float64 vector."""

    def __init__(self) -> None:
        super().__init__(name="F64x2")


f64x2 = F64x2()


@register_model(F64x2)
class _F64x2Model(models.PrimitiveModel):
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
    """``[arr[i], arr[i + 1]]`` (unaligned load, no bounds check)."""
    _check_array(arr)
    if not isinstance(i, types.Integer):
        raise errors.TypingError(f"the index must be an integer, got {i}")

    def codegen(context, builder, sig, args):
        return builder.load(_pointer(context, builder, sig.args[0], args[0], args[1]), align=8)

    return f64x2(arr, i), codegen


@intrinsic
def vstore(typingctx, arr, i, v):
    """``arr[i], arr[i + 1] = v`` (unaligned store, no bounds check)."""
    _check_array(arr)
    if not isinstance(i, types.Integer) or v != f64x2:
        raise errors.TypingError(f"vstore(array, integer, F64x2) needed, got ({i}, {v})")

    def codegen(context, builder, sig, args):
        builder.store(args[2], _pointer(context, builder, sig.args[0], args[0], args[1]), align=8)
        return context.get_dummy_value()

    return types.none(arr, i, v), codegen


def _binary(op: str, doc: str):
    @intrinsic
    def fn(typingctx, a, b):
        if a != f64x2 or b != f64x2:
            raise errors.TypingError(f"two F64x2 vectors needed, got ({a}, {b})")

        def codegen(context, builder, sig, args):
            return getattr(builder, op)(args[0], args[1])

        return f64x2(a, b), codegen

    fn.__doc__ = doc
    return fn


vadd = _binary("fadd", "Lane-wise ``a + b``.")
vsub = _binary("fsub", "Lane-wise ``a - b``.")
vmul = _binary("fmul", "Lane-wise ``a * b``.")


@intrinsic
def vsplat(typingctx, x):
    """``[x, x]`` from a float64 scalar."""
    if x != types.float64:
        raise errors.TypingError(f"a float64 is needed, got {x}")

    def codegen(context, builder, sig, args):
        v = builder.insert_element(
            ir.Constant(_LLVM_VEC, ir.Undefined), args[0], ir.Constant(ir.IntType(32), 0)
        )
        return builder.shuffle_vector(v, v, ir.Constant(_I32x2, [0, 0]))

    return f64x2(x), codegen


@intrinsic
def vzero(typingctx):
    """``[0.0, 0.0]`` (positive zeros)."""

    def codegen(context, builder, sig, args):
        return ir.Constant(_LLVM_VEC, [0.0, 0.0])

    return f64x2(), codegen


@intrinsic
def vmid(typingctx, a, b):
    """``[a[1], b[0]]``: the middle two of the four lanes ``a, b``."""
    if a != f64x2 or b != f64x2:
        raise errors.TypingError(f"two F64x2 vectors needed, got ({a}, {b})")

    def codegen(context, builder, sig, args):
        return builder.shuffle_vector(args[0], args[1], ir.Constant(_I32x2, [1, 2]))

    return f64x2(a, b), codegen


@intrinsic
def vdup_hi(typingctx, a):
    """``[a[1], a[1]]``."""
    if a != f64x2:
        raise errors.TypingError(f"an F64x2 vector is needed, got {a}")

    def codegen(context, builder, sig, args):
        return builder.shuffle_vector(args[0], args[0], ir.Constant(_I32x2, [1, 1]))

    return f64x2(a), codegen
