"""Scalar helpers of the ``cpu`` compositing kernels that LLVM can vectorise: exp(−σ) in the working dtype,
integers (slot indices, counts) kept in float slots of the tile state, and a prefetch hint.

Why not ``math.exp``: numba lowers it to a libm call, which stops LLVM's loop vectoriser, and numba
ships no vector math library (SVML is an optional Intel runtime). The compositing lanes of a tile row
need one exponential per pixel, so the float32 specialisation here is a branch-free polynomial that
vectorises with the rest of the row (8 lanes in AVX2 registers), and the float64 specialisation stays
the libm ``exp`` (the float64 path is for gradient checks, where speed does not matter).

float32 accuracy: at most 1.21 ulp over σ ∈ [0, 80] (CUDA's ``__expf``, which gsplat uses, allows
2 + ⌊1.16·|x|⌋ ulp); σ is clamped at 80 (exp(−80) ≈ 1.8e-35, alpha far below 1/255 for any opacity ≤ 1),
so the result is always a normal float. Tested against float64 ``exp`` in
``tests/render/test_cpu_math.py``.

Integers in float slots: the lane loop's state is one working-dtype array, so that every access is a
constant offset from one base and LLVM needs no run-time alias checks (which it refuses to emit for an
8-iteration loop); the last composited slot and the count of each pixel live there too, as int32 bits in
float32 slots and as exact values in float64 slots.

numba's on-disk cache keys a kernel on its own source file only: after editing this module, touch
``cpu_kernels.py`` (or delete its ``__pycache__``) so that the kernels are compiled again.
"""

from __future__ import annotations

import math

import llvmlite.binding as llvm
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, overload

_F = np.float32
_LOG2E = _F(1.4426950408889634)
# Cody-Waite split of ln 2: the high part has 9 significant bits, so n·_LN2_HI is exact for n ≤ 2^15.
_LN2_HI = _F(0.693359375)
_LN2_LO = _F(-2.12194440e-4)
_C2 = _F(1 / 2)
_C3 = _F(1 / 6)
_C4 = _F(1 / 24)
_C5 = _F(1 / 120)
_C6 = _F(1 / 720)
_C7 = _F(1 / 5040)
_ONE = _F(1.0)
_HALF = _F(0.5)
_SMAX = _F(80.0)
_OPAQUE_POINTERS = llvm.llvm_version_info >= (17,)  # "llvm.prefetch.p0" is the name for opaque pointers


@intrinsic
def _f32_from_bits(typingctx, bits):
    """The float32 whose IEEE bits are the low 32 bits of an integer (a bit cast, no conversion)."""
    if not isinstance(bits, types.Integer):
        return None

    def codegen(context, builder, sig, args):
        v = args[0]
        if bits.bitwidth > 32:
            v = builder.trunc(v, ir.IntType(32))
        elif bits.bitwidth < 32:
            v = builder.zext(v, ir.IntType(32))
        return builder.bitcast(v, ir.FloatType())

    return types.float32(bits), codegen


@intrinsic
def _f32_bits(typingctx, x):
    """The IEEE bits of a float32 as an int32 (a bit cast, no conversion)."""
    if x != types.float32:
        return None

    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return types.int32(x), codegen


def int_to_slot(v, like):
    """An integer kept in a float slot of the dtype of ``like`` (see the overload)."""
    return float(v)


@overload(int_to_slot, inline="always")
def _int_to_slot_jit(v, like):
    """float32 slots hold the int32 bits (exact for any int32; the slot is never used in arithmetic);
    float64 slots hold the value (exact below 2^53). Either way a plain load/store/select, vectorisable."""
    if like == types.float32:
        return lambda v, like: _f32_from_bits(v)
    return lambda v, like: np.float64(v)


def slot_to_int(x):
    """The integer kept by ``int_to_slot`` in a float slot."""
    return int(x)


@overload(slot_to_int, inline="always")
def _slot_to_int_jit(x):
    if x == types.float32:
        return lambda x: _f32_bits(x)
    return lambda x: np.int64(x)


@intrinsic
def prefetch_row(typingctx, arr, i):
    """Hint the CPU to fetch row i of an array into the caches (``llvm.prefetch``; no effect on results).

    The compositing walk reads each pair's Gaussian (projection row, colour, depth) at random; a tile's
    next pairs are known ahead (``sorted_fid``), so their rows can be fetched while the current pair is
    composited. numba exposes no prefetch, hence this intrinsic.
    """
    if not isinstance(arr, types.Array) or not isinstance(i, types.Integer):
        return None

    def codegen(context, builder, sig, args):
        if not _OPAQUE_POINTERS:  # the intrinsic's name mangles the pointer type before LLVM 17: skip the hint
            return context.get_dummy_value()
        aty = sig.args[0]
        a = context.make_array(aty)(context, builder, args[0])
        stride0 = cgutils.unpack_tuple(builder, a.strides, aty.ndim)[0]
        idx = args[1]
        if idx.type.width < stride0.type.width:
            idx = builder.sext(idx, stride0.type)
        addr = builder.add(builder.ptrtoint(a.data, stride0.type), builder.mul(idx, stride0))
        i8p = ir.PointerType(ir.IntType(8))
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        # read, high temporal locality, data cache
        builder.call(fn, [builder.inttoptr(addr, i8p), ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return types.none(arr, i), codegen


def exp_neg(s):
    """exp(−s) for s ≥ 0, in the dtype of s (float32: polynomial, vectorisable; float64: libm)."""
    return math.exp(-s)


@overload(exp_neg, inline="always")
def _exp_neg_jit(s):
    if s == types.float32:

        def impl32(s):
            s = min(s, _SMAX)
            ni = np.int32(s * _LOG2E + _HALF)  # s ≥ 0, so truncation rounds to nearest: n = round(s / ln 2)
            n = np.float32(ni)
            r = (n * _LN2_HI - s) + n * _LN2_LO  # −(s − n·ln 2), in [−ln2/2, ln2/2]
            p = _ONE + r * (_ONE + r * (_C2 + r * (_C3 + r * (_C4 + r * (_C5 + r * (_C6 + r * _C7))))))
            return p * _f32_from_bits((127 - ni) << 23)  # · 2^−n, n ≤ 116: a normal float

        return impl32

    def impl64(s):
        return math.exp(-s)

    return impl64
