"""Explicit-form LMIs of a REN-like model and bounds on the error of forming them.

The model is the explicit system (σ slope-restricted to [0, 1])::

    x⁺ = A x + B1 w + B2 u,   v = C1 x + D11 w + D12 u,   w = σ(v),   y = C2 x + D21 w + D22 u

with unknowns P = Pᵀ ≻ 0 and λ > 0 (Λ = diag(λ)), W = 2Λ − ΛD11 − D11ᵀΛ,
G = [A B1 B2], C_y = [C2 D21 D22]. Each builder returns an :class:`LMI`: the float64 matrix and
a bound on ‖M_float − M_exact‖₂ (from |·|-versions of the same products and Higham's γ_k), so
:func:`contraction.psd.verify_pd` can decide definiteness of the *exact* matrix.

- contraction with rate ᾱ (size n+q)::

      [[ᾱ²P − AᵀPA, −C1ᵀΛ − AᵀPB1], [−ΛC1 − B1ᵀPA, W − B1ᵀPB1]] ≻ 0

- incremental (Q, S, R) dissipativity with rate ᾱ (size n+q+m)::

      blkdiag(ᾱ²P, 0, 0) + sector(Λ) + [C_y; E_u]ᵀ[[Q, Sᵀ], [S, R]][C_y; E_u] − GᵀPG ≻ 0

- Lipschitz bound γ: (Q, S, R) = (−I/γ, 0, γI).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .psd import PDResult, gamma_k, verify_pd

__all__ = ["LMI", "ExplicitMatrices", "as_matrices", "well_posedness_lmi", "contraction_lmi",
           "qsr_lmi", "lipschitz_lmi", "check_certificate", "CertificateCheck"]

_NAMES = ("A", "B1", "B2", "C1", "D11", "D12", "C2", "D21", "D22")


@dataclass
class LMI:
    """A symmetric float64 matrix and a bound on its forming error (spectral norm)."""

    matrix: np.ndarray
    forming_error: float

    def verify(self) -> PDResult:
        return verify_pd(self.matrix, self.forming_error)


@dataclass
class ExplicitMatrices:
    """The float64 matrices of an explicit model (biases are irrelevant to incremental LMIs)."""

    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    C1: np.ndarray
    D11: np.ndarray
    D12: np.ndarray
    C2: np.ndarray
    D21: np.ndarray
    D22: np.ndarray

    @property
    def n(self):
        return self.A.shape[0]

    @property
    def q(self):
        return self.D11.shape[0]

    @property
    def m(self):
        return self.B2.shape[1]

    @property
    def p(self):
        return self.C2.shape[0]


def as_matrices(model) -> ExplicitMatrices:
    """Accept an :class:`ren.Explicit`, a mapping of arrays, or an ExplicitMatrices."""
    if isinstance(model, ExplicitMatrices):
        return model
    if hasattr(model, "numpy") and not isinstance(model, Mapping):
        model = model.numpy()
    return ExplicitMatrices(**{k: np.asarray(model[k], dtype=np.float64) for k in _NAMES})


def _err(abs_matrix: np.ndarray, k: int) -> float:
    """γ_k · ‖|M|‖_F: bounds ‖fl(M) − M‖₂ when every entry of M is a sum of ≤ k products."""
    if abs_matrix.size == 0:
        return 0.0
    return gamma_k(k) * float(np.linalg.norm(abs_matrix))


def _sym(M):
    return 0.5 * (M + M.T)


def well_posedness_lmi(D11: np.ndarray, lam: np.ndarray) -> LMI:
    """W = 2Λ − ΛD11 − D11ᵀΛ ≻ 0."""
    D11 = np.asarray(D11, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    LD = lam[:, None] * D11
    W = 2.0 * np.diag(lam) - LD - LD.T
    Wabs = 2.0 * np.diag(np.abs(lam)) + np.abs(LD) + np.abs(LD.T)
    return LMI(_sym(W), _err(Wabs, 3))


def _blocks(M: ExplicitMatrices, P, lam, with_input: bool):
    """Common pieces: G, its |G|, the sector term and W, for the (x, w[, u]) variables."""
    n, q, m = M.n, M.q, M.m
    G = np.hstack([M.A, M.B1] + ([M.B2] if with_input else []))
    k = n + q + (m if with_input else 0)
    LC1 = lam[:, None] * M.C1
    LD11 = lam[:, None] * M.D11
    S = np.zeros((k, k))
    S[n:n + q, :n] = -LC1
    S[:n, n:n + q] = -LC1.T
    S[n:n + q, n:n + q] = 2.0 * np.diag(lam) - LD11 - LD11.T
    Sabs = np.abs(S)
    if with_input:
        LD12 = lam[:, None] * M.D12
        S[n:n + q, n + q:] = -LD12
        S[n + q:, n:n + q] = -LD12.T
        Sabs[n:n + q, n + q:] = np.abs(LD12)
        Sabs[n + q:, n:n + q] = np.abs(LD12.T)
    return G, S, Sabs, k


def contraction_lmi(model, P, lam, alpha_bar: float = 1.0) -> LMI:
    """Contraction with rate ᾱ: [[ᾱ²P, ·], [·, W]] − [A B1]ᵀ P [A B1] ≻ 0 (size n+q)."""
    M = as_matrices(model)
    P = np.asarray(P, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    n = M.n
    G, S, Sabs, k = _blocks(M, P, lam, with_input=False)
    L = S.copy()
    L[:n, :n] += alpha_bar ** 2 * P
    L -= G.T @ P @ G
    absL = Sabs.copy()
    absL[:n, :n] += alpha_bar ** 2 * np.abs(P)
    absL += np.abs(G).T @ np.abs(P) @ np.abs(G)
    return LMI(_sym(L), _err(absL, 2 * (n + k) + 4))


def qsr_lmi(model, P, lam, Q, S, R, alpha_bar: float = 1.0) -> LMI:
    """Incremental (Q, S, R) dissipativity with rate ᾱ (size n+q+m)."""
    M = as_matrices(model)
    P = np.asarray(P, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    Q, S_, R = (np.asarray(a, dtype=np.float64) for a in (Q, S, R))
    n, q, m, p = M.n, M.q, M.m, M.p
    G, Sec, Sabs, k = _blocks(M, P, lam, with_input=True)
    Cy = np.hstack([M.C2, M.D21, M.D22])  # (p, k)
    Eu = np.hstack([np.zeros((m, n + q)), np.eye(m)])  # (m, k)
    Z = np.vstack([Cy, Eu])
    Pi = np.block([[Q, S_.T], [S_, R]])
    L = Sec.copy()
    L[:n, :n] += alpha_bar ** 2 * P
    L += Z.T @ Pi @ Z - G.T @ P @ G
    absL = Sabs.copy()
    absL[:n, :n] += alpha_bar ** 2 * np.abs(P)
    absL += np.abs(Z).T @ np.abs(Pi) @ np.abs(Z) + np.abs(G).T @ np.abs(P) @ np.abs(G)
    return LMI(_sym(L), _err(absL, 2 * (n + p + m + k) + 6))


def lipschitz_lmi(model, P, lam, gamma: float, alpha_bar: float = 1.0) -> LMI:
    """Lipschitz bound γ: the (Q, S, R) = (−I/γ, 0, γI) case (size n+q+m)."""
    M = as_matrices(model)
    return qsr_lmi(M, P, lam, -np.eye(M.p) / gamma, np.zeros((M.m, M.p)), gamma * np.eye(M.m), alpha_bar)


@dataclass
class CertificateCheck:
    """Results of checking a (P, Λ) against every LMI that applies."""

    P_positive: PDResult
    multiplier_positive: bool
    well_posed: PDResult
    contraction: PDResult
    supply: PDResult | None  # Lipschitz or (Q, S, R), if asked

    @property
    def verified(self) -> bool:
        ok = self.P_positive.verified and self.multiplier_positive and self.well_posed.verified
        ok = ok and self.contraction.verified
        return ok and (self.supply is None or self.supply.verified)


def check_certificate(model, P, lam, alpha_bar: float = 1.0, gamma=None, Q=None, S=None, R=None) -> CertificateCheck:
    """Verify a given (P, Λ) for contraction at ᾱ and, if given, the Lipschitz γ or (Q, S, R) supply."""
    M = as_matrices(model)
    P = np.asarray(P, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    Pres = verify_pd(P)
    lam_ok = bool(np.all(np.isfinite(lam)) and np.all(lam > 0))
    wp = well_posedness_lmi(M.D11, lam).verify()
    con = contraction_lmi(M, P, lam, alpha_bar).verify()
    sup = None
    if gamma is not None:
        sup = lipschitz_lmi(M, P, lam, gamma, alpha_bar).verify()
    elif Q is not None:
        sup = qsr_lmi(M, P, lam, Q, S, R, alpha_bar).verify()
    return CertificateCheck(Pres, lam_ok, wp, con, sup)
