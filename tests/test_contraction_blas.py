"""contraction._blas: the checks run with every BLAS at one thread, and the process's settings come back after."""
import importlib

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from contraction import _blas, barrier, certificate_limits, fixed_point_test


def _blas_threads() -> list:
    return sorted((i["filepath"], i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas")


def test_inside_every_blas_has_one_thread_and_after_the_settings_are_restored_even_on_an_error():
    importlib.import_module("scipy.linalg")   # both numpy's and scipy's OpenBLAS loaded
    seen = []

    @_blas.one_blas_thread
    def inside(fail: bool):
        seen.append(_blas_threads())
        if fail:
            raise RuntimeError("on purpose")
        return "done"
    with threadpool_limits(limits=2, user_api="blas"):   # above one where a library allows it, whatever the host's
        before = _blas_threads()
        assert inside(False) == "done"
        with pytest.raises(RuntimeError):
            inside(True)
        assert _blas_threads() == before
    assert seen and all(threads == 1 for pools in seen for _, threads in pools)
    assert len(seen[0]) == len(before) and any(t == 2 for _, t in before)   # the wrapper changed a setting


def test_the_libraries_are_looked_for_again_after_an_import_which_may_have_brought_a_blas():
    import sys
    import types

    @_blas.one_blas_thread
    def inside():
        return _blas_threads()
    inside()
    first = _blas._controller
    inside()
    assert _blas._controller is first            # nothing imported: the libraries found before serve
    sys.modules["_ngtc_test_newly_imported"] = types.ModuleType("_ngtc_test_newly_imported")
    try:
        pools = inside()
        assert _blas._controller is not first    # an import since: found again (SCS, for one, brings its own BLAS)
    finally:
        del sys.modules["_ngtc_test_newly_imported"]
    assert all(threads == 1 for _, threads in pools) and len(pools) == len(_blas_threads())


def test_the_checks_that_alternate_small_calls_are_the_wrapped_ones_and_keep_their_names_and_docs():
    for fn in (certificate_limits, fixed_point_test, barrier.solve_conic):
        assert hasattr(fn, "__wrapped__"), fn
        assert fn.__name__ == fn.__wrapped__.__name__ and fn.__doc__ == fn.__wrapped__.__doc__


def test_the_newton_steps_jacobian_is_the_same_with_and_without_the_pre_activations():
    import torch
    import ren
    from contraction.empirical import _ExplicitMap
    M = ren.LipschitzREN(3, 4, 12, 2, gamma=2.0, seed=1).explicit(torch.float64).detach().numpy()
    f = _ExplicitMap(M, "tanh")
    s = np.random.default_rng(0).uniform(0.0, 1.0, 12)
    J = f.jacobian(s)
    J2, dv = f.jacobian(s, pre_activation=True)
    assert np.array_equal(J, J2)
    # ∂v/∂x by its definition: v = C1 x + D11 w, w = σ(v) with slopes s, so ∂v = C1 + D11 diag(s) ∂v
    np.testing.assert_allclose(dv, np.linalg.solve(np.eye(12) - M["D11"] * s[None, :], M["C1"]), atol=1e-12)
