"""SDP certificate search: finds certificates that exist, refuses where none can exist, re-verifies."""
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import ren
from contraction.sdp import (best_contraction_rate, choose_solver, clarabel_memory_estimate,
                             search_contraction, search_lipschitz)
from conftest import build, ren_specs


def _linear(A, B=None, C=None):
    n = A.shape[0]
    B = np.ones((n, 1)) if B is None else B
    C = np.ones((1, n)) if C is None else C
    z = lambda r, c: np.zeros((r, c))  # noqa: E731
    return dict(A=A, B1=z(n, 0), B2=B, C1=z(0, n), D11=z(0, 0), D12=z(0, B.shape[1]), C2=C, D21=z(C.shape[0], 0),
                D22=z(C.shape[0], B.shape[1]))


@settings(max_examples=10)
@given(ren_specs(max_dim=4, max_hidden=6))
def test_every_ren_type_is_certified_by_sdp(spec):
    model = build(spec)
    E = model.explicit(torch.float64).detach()
    res = search_contraction(E, spec["alpha_bar"])
    assert res.verified, res.summary()
    assert res.check.contraction.verified  # the re-check, not the status, is what counted


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sdp_gamma_is_at_most_the_prescribed_gamma(seed):
    gamma = 2.5
    model = ren.LipschitzREN(3, 4, 10, 2, gamma=gamma, seed=seed, dtype=torch.float64)
    res = search_lipschitz(model.explicit(torch.float64).detach())
    assert res.verified
    assert res.gamma <= gamma * (1 + 1e-3)


def test_perturbed_ren_is_not_certified():
    model = ren.ContractingREN(3, 4, 8, 2, seed=0)
    E = model.explicit(torch.float64).numpy()
    E["A"] = E["A"] + 1.5 * np.eye(4)
    for solver in ("CLARABEL", "SCS"):
        assert not search_contraction(E, 1.0, solver=solver).verified


@given(st.integers(1, 5), st.integers(0, 10 ** 6), st.floats(0.1, 0.95))
@settings(max_examples=10)
def test_linear_system_best_rate_is_its_spectral_radius(n, seed, rho):
    g = np.random.default_rng(seed)
    V = g.standard_normal((n, n)) + 3 * np.eye(n)
    A = V @ np.diag(rho * np.linspace(1.0, 0.3, n)) @ np.linalg.inv(V)
    res = best_contraction_rate(_linear(A), tol=1e-3)
    assert res.verified
    assert rho - 1e-9 <= res.alpha_bar <= rho + 5e-3


def test_unstable_linear_system_is_not_certified():
    res = search_contraction(_linear(np.array([[1.05, 0.3], [0.0, 0.5]])), 1.0)
    assert not res.verified


def test_solver_choice_follows_clarabel_memory_estimate():
    assert choose_solver([40]) == "CLARABEL"
    assert clarabel_memory_estimate([320]) > 1e10
    assert choose_solver([320]) == "SCS"
    assert choose_solver([320], "clarabel") == "CLARABEL"
