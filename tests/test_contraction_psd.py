"""The rounding-aware positive-definiteness test never calls an indefinite matrix definite."""
import numpy as np
import pytest
from hypothesis import given, strategies as st
from scipy.stats import ortho_group

from contraction.psd import verify_pd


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


def test_shape_is_checked():
    with pytest.raises(ValueError):
        verify_pd(np.ones((2, 3)))
