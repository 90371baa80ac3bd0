"""Fused multiply-add inside compiled kernels: a * b + c rounded once (LLVM's llvm.fma; one instruction where
the CPU has FMA). Kernels that repeat another library's rounding call these where it fuses: the
radius-neighbour search (``_neighbors_numba``: torch's float32 norm) and the synthetic town's ray casting
(``scenarios/synth/_raycast_numba``: OpenBLAS's float64 products). Imported by those kernels only, like
every numba module of the package."""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.extending import intrinsic


def _llvm_fma(value: ir.Type):
    def codegen(context, builder, signature, args):
        fn = builder.module.declare_intrinsic("llvm.fma", [value], ir.FunctionType(value, [value, value, value]))
        return builder.call(fn, args)

    return codegen


@intrinsic
def fma32(typingctx, a, b, c):
    """a * b + c in float32, rounded once."""
    return types.float32(types.float32, types.float32, types.float32), _llvm_fma(ir.FloatType())


@intrinsic
def fma64(typingctx, a, b, c):
    """a * b + c in float64, rounded once."""
    return types.float64(types.float64, types.float64, types.float64), _llvm_fma(ir.DoubleType())
