"""Explicit-form LMIs against closed-form answers on linear systems."""
import numpy as np
import pytest
import torch

import ren
from contraction.lmi import check_certificate, contraction_lmi, lipschitz_lmi, qsr_lmi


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
