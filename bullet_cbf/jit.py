"""numba for the tick's hot kernels: one decorator, compiled on first call, cached on disk.

A tick is a few dozen operations on arrays of 8 cars; in numpy each one costs its
call overhead more than its arithmetic, so the hot loops (the drivers' CBF rows and
intervals, the ego's lookahead, the trackers) are numba kernels.  They are
written as plain loops doing the arithmetic of their numpy references in the same
order, with ``fastmath`` off (no reassociation, no fused multiply-add), so the
results are the same every run; powers are products (``h*h*h``), not ``pow``, so
that they do not depend on which libm or SIMD routine a machine has.

The kernel modules (``cbf_kernels.py`` and ``backup_kernels.py`` beside the formulas they
compile, ``kernels.py`` of ``world``, ``perception`` and ``causality``) are imported at the
top of the modules that call them; a kernel compiles on its first call, and the tick's
are compiled (or loaded) in one place, :func:`bullet_cbf.sim.compiled.warm_kernels`, when
a Simulation is made.
They are compiled once per machine: ``cache=True``
writes the machine code next to the source (``__pycache__``) or, when that is not
writable, under numba's user cache (``NUMBA_CACHE_DIR`` chooses another place).
numba checks a cached kernel against its own source file only: after editing a
function that a kernel of another file calls (:func:`cholesky` here, the CMS
factorisation of :mod:`bullet_cbf.causality.rippa`, the path search of
:mod:`bullet_cbf.world.geometry`, the CBF formulas of :mod:`bullet_cbf.cbf`), delete the
``__pycache__/*.nbi``/``*.nbc`` files (a fresh install has none; the kernels' equality
tests catch a stale one).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar

import numba
from llvmlite import ir
from numba.extending import intrinsic, register_jitable

F = TypeVar("F", bound=Callable[..., Any])


def kernel(fn: F) -> F:
    """``numba.njit`` as every kernel of the project uses it: cached on disk, numpy's
    error model (x/0 is inf or nan, as in numpy, not an exception), no fast-math."""
    return numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")(fn)


def callable_from_kernels(*fns: F) -> None:
    """Let kernels call these plain functions (numba compiles each into its callers,
    with the options of :func:`kernel`); the functions themselves stay plain Python.
    For a function that only kernels call, :func:`kernel` is the simpler choice; this
    one is for the definitions that other plain functions compose (:mod:`bullet_cbf.cbf`)."""
    for fn in fns:
        register_jitable(cache=True, fastmath=False, error_model="numpy")(fn)


@intrinsic
def fma(typingctx, a, b, c):
    """a·b + c rounded once (LLVM's ``llvm.fma``, IEEE fusedMultiplyAdd), in a kernel.

    Exact by definition, so the same bits on every machine: one instruction where the
    CPU has FMA (AVX2 and AVX-512 alike), libm's ``fma`` where it has not.  Only where
    asked for: ``fastmath`` stays off, so ``a * b + c`` is still two roundings."""
    f64 = numba.types.float64
    if not (a == f64 and b == f64 and c == f64):
        return None

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)

    return f64(f64, f64, f64), codegen


@kernel
def cholesky(m, low):
    """low ← L, the lower Cholesky factor of m (LLᵀ = m; lower triangles; ``low`` may be
    ``m`` itself).  Returns (positive definite, det(m)/Π mⱼⱼ): False as soon as a pivot is
    ≤ 0 or NaN (LAPACK potrf's test); the scaled determinant is that of m with a unit
    diagonal (the trackers' margin, :func:`bullet_cbf.perception.kernels.cholesky_verdicts`).
    The CMS closed form has its own blocked factor with the same arithmetic
    (:func:`bullet_cbf.causality.rippa.cholesky_upper`)."""
    det = 1.0
    for j in range(m.shape[0]):
        d = m[j, j]
        for k in range(j):
            d -= low[j, k] * low[j, k]
        if not d > 0.0:
            return False, 0.0
        det *= d / m[j, j]
        d = math.sqrt(d)
        low[j, j] = d
        for r in range(j + 1, m.shape[0]):
            e = m[r, j]
            for k in range(j):
                e -= low[r, k] * low[j, k]
            low[r, j] = e / d
    return True, det
