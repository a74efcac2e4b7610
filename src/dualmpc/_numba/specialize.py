"""Size-specialised closed-loop kernels: the inline cost model and the renamed second dispatcher.

:func:`dualmpc._numba.closed_loop.learn_kernel` and ``post_kernel`` take their sizes either from the arrays
(one compilation for every size) or as the lengths of tuple arguments (compile-time constants). The second form
runs under another name (:func:`renamed`), so that numba caches it on its own and the small helpers whose
``inline`` option is :func:`into_fixed_size` are inlined there only, where their loops unroll.
"""

from __future__ import annotations

import types

FIXED_SIZE_KERNELS = ("learn_kernel_fixed", "post_kernel_fixed")
"""The names of the size-specialised kernels, into which :func:`into_fixed_size` inlines."""


def into_fixed_size(expr, caller_ir, callee_ir):  # pragma: no cover - called by numba while compiling
    """numba inline cost model: inline a small helper into the fixed-size closed-loop kernels only.

    There the sizes are compile-time constants, so the inlined loops unroll; everywhere else, the generic
    kernels included, the helper stays a call (inlining there doubles the compile time for no gain).
    """
    return caller_ir.func_id.func_name in FIXED_SIZE_KERNELS


def renamed(fn, name):
    """The Python function ``fn`` under another name, for a second numba dispatcher of the same code.

    numba keys its on-disk cache and the inline cost model above on the function's name, so the copy is cached
    on its own and gets the helpers inlined.
    """
    code = fn.__code__.replace(co_name=name, co_qualname=name)
    out = types.FunctionType(code, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    out.__qualname__ = name
    out.__doc__ = fn.__doc__
    return out
