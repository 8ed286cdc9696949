"""Explicit-form LMIs against closed-form answers on linear systems."""
import numpy as np
import torch

import ren
from hypothesis import given, settings
from hypothesis import strategies as st

from contraction.lmi import check_certificate, contraction_lmi, lipschitz_lmi, qsr_lmi, sharpest_rate


def _linear(A, B, C, D):
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    z = lambda r, c: np.zeros((r, c))  # noqa: E731
    return dict(A=A, B1=z(n, 0), B2=B, C1=z(0, n), D11=z(0, 0), D12=z(0, m), C2=C, D21=z(p, 0), D22=D)


def test_contraction_lmi_of_scalar_system_is_exact():
    M = _linear(np.array([[0.8]]), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))
    # ᾱ²P − A P A = (ᾱ² − 0.64)·P: definite iff ᾱ > 0.8
    assert contraction_lmi(M, np.eye(1), np.zeros(0), 0.81).verify().verified
    assert not contraction_lmi(M, np.eye(1), np.zeros(0), 0.79).verify().verified


def test_lipschitz_lmi_matches_hinf_norm_of_scalar_system():
    a = 0.5  # y = x, x⁺ = a x + u: H∞ norm 1/(1 − a) = 2
    M = _linear(np.array([[a]]), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))
    grid = np.geomspace(0.01, 100, 400)
    assert any(lipschitz_lmi(M, P * np.eye(1), np.zeros(0), 2.02).verify().verified for P in grid)
    for P in grid:
        assert not lipschitz_lmi(M, P * np.eye(1), np.zeros(0), 1.98).verify().verified


def test_perturbed_ren_loses_its_certificate():
    model = ren.ContractingREN(3, 4, 8, 2, seed=0, alpha_bar=0.9)
    cert = model.certificate()
    E = model.explicit(torch.float64).numpy()
    assert check_certificate(E, cert.P, cert.multiplier, 0.9).verified
    E["A"] = E["A"] + 2.0 * np.eye(4)  # spectral radius > 1: no certificate can exist
    assert not check_certificate(E, cert.P, cert.multiplier, 1.0).verified


def test_qsr_lmi_reduces_to_lipschitz():
    model = ren.LipschitzREN(2, 3, 5, 2, gamma=1.7, seed=1)
    cert = model.certificate()
    E = model.explicit(torch.float64).numpy()
    a = lipschitz_lmi(E, cert.P, cert.multiplier, 1.7).matrix
    b = qsr_lmi(E, cert.P, cert.multiplier, -np.eye(2) / 1.7, np.zeros((2, 2)), 1.7 * np.eye(2)).matrix
    assert np.allclose(a, b, atol=1e-12)


def test_sharpest_rate_of_a_fixed_metric_is_its_induced_norm():
    # with P = I the contraction LMI at rate a is a²I − AᵀA ≻ 0: the sharpest rate is ‖A‖₂, not the
    # spectral radius (0.6) — the rate belongs to the certificate, not to the system
    A = np.array([[0.5, 0.3], [0.0, 0.6]])
    M = _linear(A, np.ones((2, 1)), np.ones((1, 2)), np.zeros((1, 1)))
    r = sharpest_rate(M, np.eye(2), np.zeros(0), 1.0)
    norm = np.linalg.norm(A, 2)
    assert r.check.verified and r.sharpened
    assert norm < r.alpha_bar <= norm + 2e-3
    assert not contraction_lmi(M, np.eye(2), np.zeros(0), norm - 1e-3).verify().verified


def test_sharpest_rate_keeps_the_prescribed_rate_when_nothing_is_left():
    # ᾱ exactly at ‖A‖₂ plus a hair: the LMI holds, and no sharper rate can be proved from P = I
    A = np.diag([0.8, 0.5])
    M = _linear(A, np.ones((2, 1)), np.ones((1, 2)), np.zeros((1, 1)))
    r = sharpest_rate(M, np.eye(2), np.zeros(0), 0.80001)
    assert r.alpha_bar == 0.80001 and not r.sharpened and r.check.verified
    # and an unverified certificate is returned as it is, never sharpened
    bad = sharpest_rate(M, np.eye(2), np.zeros(0), 0.7)
    assert bad.alpha_bar == 0.7 and not bad.check.verified


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), alpha_bar=st.floats(0.6, 1.0), lipschitz=st.booleans(),
       width=st.integers(1, 12))
def test_sharpest_rate_is_proved_and_cannot_be_lowered_further(seed, alpha_bar, lipschitz, width):
    if lipschitz:
        model = ren.LipschitzREN(3, 4, width, 2, gamma=2.0, seed=seed)
    else:
        model = ren.ContractingREN(3, 4, width, 2, alpha_bar=alpha_bar, seed=seed)
    cert = model.certificate()
    E = model.explicit(torch.float64).numpy()
    r = sharpest_rate(E, cert.P, cert.multiplier, cert.alpha_bar)
    assert r.prescribed == cert.alpha_bar and r.alpha_bar <= cert.alpha_bar
    # proved: an independent rigorous check of the LMI at the returned rate
    assert contraction_lmi(E, cert.P, cert.multiplier, r.alpha_bar).verify().verified
    # sharp: 0.002 below it the same (P, Λ) no longer satisfies the LMI even in plain float arithmetic
    if r.alpha_bar > 2e-3:
        below = contraction_lmi(E, cert.P, cert.multiplier, r.alpha_bar - 2e-3).matrix
        assert np.linalg.eigvalsh(below)[0] < 0


def test_sharpest_rate_respects_a_required_margin():
    model = ren.ContractingREN(3, 4, 8, 2, seed=3)
    cert = model.certificate()
    E = model.explicit(torch.float64).numpy()
    loose = sharpest_rate(E, cert.P, cert.multiplier, 1.0)
    base = contraction_lmi(E, cert.P, cert.multiplier, 1.0).verify().margin
    strict = sharpest_rate(E, cert.P, cert.multiplier, 1.0, min_relative_margin=0.5 * base)
    assert loose.alpha_bar < strict.alpha_bar < 1.0
    assert strict.check.margin >= 0.5 * base and loose.check.margin < 0.5 * base
    # and it is the lowest such rate: 0.002 below it the margin is short of the requirement
    below = contraction_lmi(E, cert.P, cert.multiplier, strict.alpha_bar - 2e-3).verify()
    assert below.margin < 0.5 * base
