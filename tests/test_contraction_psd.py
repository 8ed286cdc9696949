"""The rounding-aware positive-definiteness test never calls an indefinite matrix definite."""
import numpy as np
import pytest
from hypothesis import given, strategies as st
from scipy.stats import ortho_group

from contraction.psd import _shifted_cholesky, verify_pd


def _with_spectrum(eigs, seed):
    Q = ortho_group.rvs(len(eigs), random_state=seed) if len(eigs) > 1 else np.ones((1, 1))
    return (Q * eigs) @ Q.T


@given(st.integers(2, 60), st.floats(-1e-6, -1e-11), st.integers(0, 10 ** 6), st.floats(1.0, 1e6))
def test_indefinite_matrices_are_never_verified(k, neg, seed, top):
    eigs = np.linspace(1.0, top, k)
    eigs[seed % k] = neg * top
    assert not verify_pd(_with_spectrum(eigs, seed)).verified


@given(st.integers(1, 60), st.integers(0, 10 ** 6), st.floats(1e-3, 1.0))
def test_well_conditioned_definite_matrices_are_verified(k, seed, low):
    res = verify_pd(_with_spectrum(np.linspace(low, 1.0, k), seed))
    assert res.verified and res.lambda_min > 0 and res.margin > 0


def test_margin_below_the_rounding_bound_is_not_verified():
    eigs = np.array([1e-17, 1.0, 2.0])
    res = verify_pd(_with_spectrum(eigs, 0))
    assert not res.verified and res.tau > 1e-17


def test_forming_error_is_charged():
    M = np.diag([1e-6, 1.0])
    assert verify_pd(M).verified
    assert not verify_pd(M, forming_error=1e-6).verified


@pytest.mark.parametrize("bad", [np.array([[1.0, 0], [0, np.nan]]), np.array([[0.0, 0], [0, 1.0]]), -np.eye(3)])
def test_degenerate_inputs_are_not_verified(bad):
    assert not verify_pd(bad).verified


def test_a_matrix_whose_rounding_bound_overflows_is_not_verified_and_raises_no_warning():
    # finite entries near float64's limit: τ (a weighted sum of the diagonal) overflows, so nothing is shown
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = verify_pd(np.diag([1e308, 1e308, 1e308]))                  # M + Mᵀ overflows
        big = np.diag([5e307, 5e307, 5e307])        # M + Mᵀ fits; the weighted sum of the diagonal in τ overflows
        unscaled = _shifted_cholesky(big, 0.0, True)
        rescued = verify_pd(big)                    # the power-of-two Jacobi scaling turns it into a margin again
    assert not r.verified and r.tau == float("inf")
    assert not unscaled.verified and unscaled.tau == float("inf") and rescued.verified and rescued.scaled
    assert verify_pd(np.diag([1e300, 1e300, 1e300])).verified       # below the limit: still a margin


def test_shape_is_checked():
    with pytest.raises(ValueError):
        verify_pd(np.ones((2, 3)))


@given(st.integers(2, 30), st.integers(0, 10 ** 6), st.floats(1e-3, 1.0), st.floats(2.0, 12.0))
def test_a_definite_matrix_with_rows_of_very_different_scales_is_verified_after_a_power_of_two_scaling(k, seed, low, spread):
    # M = D A D with A well conditioned and D spanning 10^±spread/2: as it stands the rounding bound, set by the
    # largest diagonal entries, swamps the smallest eigenvalue; the scaled matrix is A again, up to powers of two
    g = np.random.default_rng(seed)
    D = 10.0 ** g.uniform(-spread / 2, spread / 2, k)
    M = _with_spectrum(np.linspace(low, 1.0, k), seed) * D[:, None] * D[None, :]
    res = verify_pd(M)
    assert res.verified
    if res.scaled:   # the numbers reported are the scaled matrix's, the test that decided
        assert res.tau < res.lambda_min <= res.norm < 4 * k


@given(st.integers(2, 30), st.floats(-1e-3, -1e-12), st.integers(0, 10 ** 6), st.floats(0.0, 12.0))
def test_an_indefinite_matrix_is_never_verified_however_its_rows_are_scaled(k, neg, seed, spread):
    # congruence keeps the inertia: D A D is indefinite with A, by however little, and must never pass either test
    g = np.random.default_rng(seed)
    D = 10.0 ** g.uniform(-spread / 2, spread / 2, k)
    eigs = np.linspace(1.0, 2.0, k)
    eigs[seed % k] = neg
    assert not verify_pd(_with_spectrum(eigs, seed) * D[:, None] * D[None, :]).verified


def test_the_scaled_test_is_not_used_where_scaling_would_round():
    # rows 0 and 1 are scaled by ~1e-100 each, so their 1e-150 coupling would underflow to 0: the scaled matrix is
    # then not D M D, and the verdict stays the unscaled test's (which the 1e-200 entry fails)
    M = np.diag([1e200, 1e200, 1e-200])
    M[0, 1] = M[1, 0] = 1e-150
    res = verify_pd(M)
    assert not res.verified and not res.scaled
    M[0, 1] = M[1, 0] = 0.0     # nothing to round: the same matrix is verified once scaled
    res = verify_pd(M)
    assert res.verified and res.scaled
