"""One BLAS thread for the checks' many small products and solves (:func:`one_blas_thread`).

numpy and scipy each load their own OpenBLAS (``numpy.libs`` and ``scipy.libs``), and each library has its own pool
of threads, which keep spinning for a while after a call. Where small calls of the two alternate — a triangular
solve by scipy, then a product by numpy, as in a Newton step of the fixed-point search or a linearisation of
:func:`contraction.certificate_limits` — each call waits until the other pool's spinning threads give up the core.
Measured on the 2-core host of the README (``benchmarks/bench_blas_threads.py``, two runs): ``certificate_limits``
on the shipped Q 2–2.6× faster with one BLAS thread, the fixed-point search as fast or faster (0.6–0.92× the time),
and the barrier method's first rate probe there 1.2–1.3× faster (its products of a few hundred rows alternate with
scipy's Cholesky factors). Wrapped:
``certificate_limits``, ``fixed_point_test`` and ``barrier.solve_conic``. Where a machine has many cores the
barrier's Cholesky factor of its Newton system (1 809 variables at paper size, 0.07 s of a 0.3 s step here) is what a
second thread could speed up; not measured, as no such machine is at hand.
"""
from __future__ import annotations

import functools
import importlib
import sys

__all__ = ["one_blas_thread"]

_controller = None
_modules_seen = -1


def _blas_controller():
    """The libraries' controller, found again whenever modules were imported since (one may bring its own BLAS:
    SCS does): finding them takes about a millisecond, a call of the cached one 20 µs."""
    global _controller, _modules_seen
    if _controller is None or len(sys.modules) != _modules_seen:
        from threadpoolctl import ThreadpoolController
        importlib.import_module("scipy.linalg")   # its OpenBLAS loaded before the controller looks for libraries
        _controller = ThreadpoolController()
        _modules_seen = len(sys.modules)
    return _controller


def one_blas_thread(fn):
    """Decorate ``fn`` to run with every loaded BLAS limited to one thread, restored after (nesting is fine).

    The limit is the process's, not the calling thread's: while a wrapped call runs, BLAS calls from other Python
    threads run on one thread too."""
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with _blas_controller().limit(limits=1, user_api="blas"):
            return fn(*args, **kwargs)
    return wrapped
