"""A software prefetch hint for the DEM kernels: ``prefetch_row(a, i)`` asks the CPU to bring
row ``i`` of a C-contiguous array into its caches, and returns at once.

The contact loop reads each pair's partner through the neighbour list (``spos[nbr[q]]`` and the
partner body's velocities): an indirect access that the hardware prefetchers cannot predict, so
once the bed's data outgrow the caches every pair waits on its partner's loads. Issuing the
loads of the pair some places ahead as prefetches overlaps those waits (software prefetching
of indirect accesses, Ainsworth & Jones, "Software prefetching for indirect memory accesses",
CGO 2017; the same look-ahead on the index array as theirs). A hint never changes a result:
the kernels give the same bits with and without it.

The hint compiles to LLVM's ``llvm.prefetch`` intrinsic (read, highest temporal locality, data
cache); it cannot fault, so the row index need not be valid memory for the array, but callers
keep it in range anyway.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def prefetch_row(typingctx, arr, idx):
    """Prefetch the first element of row ``idx`` of array ``arr`` (any dimension, C layout)."""
    if not isinstance(arr, types.Array) or not isinstance(idx, types.Integer):
        return None
    sig = types.void(arr, idx)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        zero = context.get_constant(types.intp, 0)
        index = context.cast(builder, args[1], signature.args[1], types.intp)
        ptr = cgutils.get_item_pointer2(context, builder, ary.data, cgutils.unpack_tuple(builder, ary.shape),
                                        cgutils.unpack_tuple(builder, ary.strides), aryty.layout,
                                        [index] + [zero] * (aryty.ndim - 1), wraparound=False,
                                        boundscheck=False)
        i32 = ir.IntType(32)
        if getattr(ptr.type, "is_opaque", False):  # LLVM with opaque pointers (llvmlite >= 0.44)
            name = "llvm.prefetch.p0"
        else:  # typed pointers: the intrinsic takes an i8*
            ptr = builder.bitcast(ptr, ir.IntType(8).as_pointer())
            name = "llvm.prefetch.p0i8"
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [ptr.type, i32, i32, i32]),
                                            name)
        # (address, rw = 0 read, locality = 3 keep in all levels, cache type = 1 data)
        builder.call(fn, [ptr, ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen
