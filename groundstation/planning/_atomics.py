"""Acquire/release loads and stores on int64 arrays, and a yield, for numba ``nogil`` kernels
that run on several threads at once (numba has no atomics of its own).

``load_acquire(a, i)`` is an LLVM ``load atomic acquire`` of ``a[i]`` (int64, 1-d): it is
never hoisted out of a spin loop, and no later memory access of the thread moves before it.
``store_release(a, i, v)`` is a ``store atomic release``: every earlier store of the thread
is visible to a thread whose acquire load sees ``v``. ``cpu_yield()`` calls the C library's
``sched_yield`` (a thread waiting for another gives up its core: the machine may be
loaded); ``cpu_relax()`` is the spin-wait hint (x86 ``pause``; nothing elsewhere). No
bounds checks: the caller passes valid indices.
"""

from __future__ import annotations

import platform
from typing import Any

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["cpu_relax", "cpu_yield", "load_acquire", "store_release"]

_X86 = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")


@intrinsic
def _load_acquire(typingctx, arr, i):
    if not (isinstance(arr, types.Array) and arr.dtype == types.int64 and arr.ndim == 1):
        return None

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        return builder.load_atomic(ptr, "acquire", 8)

    return types.int64(arr, i), codegen


@intrinsic
def _store_release(typingctx, arr, i, v):
    if not (isinstance(arr, types.Array) and arr.dtype == types.int64 and arr.ndim == 1):
        return None

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        val = context.cast(builder, args[2], sig.args[2], types.int64)
        builder.store_atomic(val, ptr, "release", 8)
        return context.get_dummy_value()

    return types.void(arr, i, v), codegen


@intrinsic
def _cpu_yield(typingctx):
    def codegen(context, builder, sig, args):
        fnty = ir.FunctionType(ir.IntType(32), [])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "sched_yield")
        builder.call(fn, [])
        return context.get_dummy_value()

    return types.void(), codegen


@intrinsic
def _cpu_relax(typingctx):
    def codegen(context, builder, sig, args):
        if _X86:   # the spin-wait hint (LLVM's intrinsic for x86 ``pause``); else nothing
            fnty = ir.FunctionType(ir.VoidType(), [])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.x86.sse2.pause")
            builder.call(fn, [])
        return context.get_dummy_value()

    return types.void(), codegen


# numba's intrinsics take the typing context first; callers (numba kernels) do not pass it
load_acquire: Any = _load_acquire
store_release: Any = _store_release
cpu_yield: Any = _cpu_yield
cpu_relax: Any = _cpu_relax

