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
           "qsr_lmi", "lipschitz_lmi", "check_certificate", "CertificateCheck", "RateCheck", "sharpest_rate"]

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


_LD = np.longdouble
_U_LD = float(np.finfo(_LD).eps) / 2 if np.finfo(_LD).eps < np.finfo(np.float64).eps else None


def _gamma_ld(k: int) -> float:
    ku = k * _U_LD
    return ku / (1.0 - ku)


def _sym(M):
    return 0.5 * (M + M.T)


def _assemble_lmi(builder, arrays: dict, k: int) -> LMI:
    """Form an LMI in float64 and bound its forming error.

    ``builder(arrays, sign)`` assembles the matrix from ``arrays`` as a signed sum of products;
    with ``sign = -1`` it must return the same expression with every subtraction turned into an
    addition (used on |arrays| for the a-priori bound). The float64 matrix M64 is compared with the
    same matrix formed in extended precision (x87 80-bit, u ≈ 5.4e-20):
    ‖M64 − M_exact‖₂ ≤ ‖M64 − M_ld‖_F + γ_k(u_ld)·‖|M|‖_F. Where long double is no wider than
    double, the plain bound γ_k(u)·‖|M|‖_F is used (valid, more pessimistic).
    """
    M64 = _sym(builder({n: np.asarray(a, dtype=np.float64) for n, a in arrays.items()}, 1))
    absM = builder({n: np.abs(np.asarray(a, dtype=np.float64)) for n, a in arrays.items()}, -1)
    if M64.size == 0:
        return LMI(M64, 0.0)
    if _U_LD is None:
        return LMI(M64, gamma_k(k) * float(np.linalg.norm(absM)))
    Mld = builder({n: np.asarray(a, dtype=_LD) for n, a in arrays.items()}, 1)
    Mld = (Mld + Mld.T) / 2
    diff = float(np.sqrt(np.sum((M64.astype(_LD) - Mld) ** 2)))
    bound = diff * (1 + 1e-6) + 2 * _gamma_ld(k) * float(np.linalg.norm(absM))
    return LMI(M64, bound)


def _eye(k, like):
    return np.eye(k, dtype=like.dtype)


def _sector(a, sign, with_input):
    """The multiplier terms for (x, w[, u]): [[0, −C1ᵀΛ, 0], [−ΛC1, W, −ΛD12], [0, −D12ᵀΛ, 0]]."""
    n, q = a["A"].shape[0], a["D11"].shape[0]
    m = a["B2"].shape[1] if with_input else 0
    lam = a["lam"]
    k = n + q + m
    Smat = np.zeros((k, k), dtype=lam.dtype)
    LC1 = lam[:, None] * a["C1"]
    LD11 = lam[:, None] * a["D11"]
    Smat[n:n + q, :n] = -sign * LC1
    Smat[:n, n:n + q] = -sign * LC1.T
    Smat[n:n + q, n:n + q] = 2 * np.diag(lam) - sign * (LD11 + LD11.T)
    if with_input:
        LD12 = lam[:, None] * a["D12"]
        Smat[n:n + q, n + q:] = -sign * LD12
        Smat[n + q:, n:n + q] = -sign * LD12.T
    return Smat


def well_posedness_lmi(D11: np.ndarray, lam: np.ndarray) -> LMI:
    """W = 2Λ − ΛD11 − D11ᵀΛ ≻ 0."""
    def build(a, sign):
        LD = a["lam"][:, None] * a["D11"]
        return 2 * np.diag(a["lam"]) - sign * (LD + LD.T)
    return _assemble_lmi(build, {"D11": D11, "lam": lam}, 3)


def _model_arrays(M: ExplicitMatrices, P, lam) -> dict:
    return {"A": M.A, "B1": M.B1, "B2": M.B2, "C1": M.C1, "D11": M.D11, "D12": M.D12,
            "C2": M.C2, "D21": M.D21, "D22": M.D22, "P": P, "lam": lam}


def contraction_lmi(model, P, lam, alpha_bar: float = 1.0) -> LMI:
    """Contraction with rate ᾱ: [[ᾱ²P, ·], [·, W]] − [A B1]ᵀ P [A B1] ≻ 0 (size n+q)."""
    M = as_matrices(model)
    n, q = M.n, M.q

    def build(a, sign):
        G = np.hstack([a["A"], a["B1"]])
        L = _sector(a, sign, with_input=False)
        L[:n, :n] += alpha_bar ** 2 * a["P"]
        return L - sign * (G.T @ a["P"] @ G)

    return _assemble_lmi(build, _model_arrays(M, P, lam), 2 * (n + q) + 4)


def qsr_lmi(model, P, lam, Q, S, R, alpha_bar: float = 1.0) -> LMI:
    """Incremental (Q, S, R) dissipativity with rate ᾱ (size n+q+m)."""
    M = as_matrices(model)
    n, q, m, p = M.n, M.q, M.m, M.p
    arrays = _model_arrays(M, P, lam)
    arrays.update(Q=Q, S=S, R=R)

    def build(a, sign):
        G = np.hstack([a["A"], a["B1"], a["B2"]])
        Cy = np.hstack([a["C2"], a["D21"], a["D22"]])
        Z = np.vstack([Cy, np.hstack([np.zeros((m, n + q), dtype=Cy.dtype), _eye(m, Cy)])])
        Pi = np.block([[a["Q"], a["S"].T], [a["S"], a["R"]]])
        L = _sector(a, sign, with_input=True)
        L[:n, :n] += alpha_bar ** 2 * a["P"]
        return L + Z.T @ Pi @ Z - sign * (G.T @ a["P"] @ G)

    return _assemble_lmi(build, arrays, 2 * (n + q + m + p) + 6)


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


@dataclass
class RateCheck:
    """The sharpest contraction rate one fixed certificate (P, Λ) proves, and its verified LMI.

    ``alpha_bar`` ≤ ``prescribed``; ``check`` is the contraction LMI at ``alpha_bar``, verified with the
    same rounding bound as every other check, so ``alpha_bar`` is a proven rate, not a float estimate.
    """

    alpha_bar: float
    prescribed: float
    check: PDResult

    @property
    def sharpened(self) -> bool:
        return self.alpha_bar < self.prescribed


def sharpest_rate(model, P, lam, alpha_bar: float = 1.0, *, decimals: int = 4,
                  min_relative_margin: float = 0.0) -> RateCheck:
    """Lower the rate ᾱ of a verified contraction certificate (P, Λ) as far as that certificate allows.

    With P and Λ fixed the contraction LMI depends on ᾱ only through its top-left block:
    H(a) = H(ᾱ) − (ᾱ² − a²)·blkdiag(P, 0). So H(a) ≻ 0 exactly when ᾱ² − a² < ρ, with ρ the smallest
    eigenvalue of the pencil (S, P) and S the Schur complement of H(ᾱ) onto the state block. A REN built
    with ᾱ = 1 (non-expansive in name) is therefore contracting with a rate below 1 whenever its LMI holds
    strictly — which is what its certificate proves and what a user needs for a decay bound
    |Δx_t| ≤ √cond(P)·aᵗ·|Δx_0|. The candidate a (ρ backed off by 0.01 %, rounded up to ``decimals``) is
    re-verified rigorously; if that fails (or lacks the required margin), a is bisected between the exact limit
    and ᾱ under the same check, and at worst ᾱ itself is returned with its own check.

    Parameters
    ----------
    model : ren.Explicit, mapping of arrays or ExplicitMatrices
    P : (n, n) array, lam : (q,) array
        The certificate (metric and multiplier), e.g. from ``ren_model.certificate()``.
    alpha_bar : float
        The rate at which (P, Λ) is known to verify.
    decimals : int
        The returned rate is rounded up to this many decimals (a rate is reported, not a float's last bits).
    min_relative_margin : float
        Accept a sharper rate only where its LMI keeps this relative margin λ_min/‖H‖ (``verify.certify
        --margin``); the default 0 accepts any verified margin.

    Returns
    -------
    RateCheck

    Examples
    --------
    >>> import ren
    >>> from contraction.lmi import as_matrices, sharpest_rate
    >>> model = ren.ContractingREN(2, 4, 8, 1, seed=0)          # built with ᾱ = 1
    >>> cert = model.certificate()
    >>> r = sharpest_rate(as_matrices(model.explicit()), cert.P, cert.multiplier, cert.alpha_bar)
    >>> r.check.verified and r.alpha_bar < 1.0
    True
    """
    M = as_matrices(model)
    P = np.asarray(P, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    prescribed = float(alpha_bar)
    at_prescribed = contraction_lmi(M, P, lam, prescribed)
    base = at_prescribed.verify()
    n = M.n
    if n == 0 or not base.verified:
        return RateCheck(prescribed, prescribed, base)
    import scipy.linalg as sla
    H = at_prescribed.matrix
    try:
        H22 = sla.cho_factor(H[n:, n:]) if H.shape[0] > n else None
        S = H[:n, :n] - (H[:n, n:] @ sla.cho_solve(H22, H[n:, :n]) if H22 is not None else 0.0)
        rho = float(sla.eigh(_sym(S), _sym(P), eigvals_only=True)[0])
    except (np.linalg.LinAlgError, ValueError):
        return RateCheck(prescribed, prescribed, base)
    if not np.isfinite(rho) or rho <= 0:
        return RateCheck(prescribed, prescribed, base)
    scale = 10.0 ** decimals

    def up(x):   # a rate is reported rounded up, never down
        return min(prescribed, float(np.ceil(x * scale) / scale))

    def accepted(a):
        chk = contraction_lmi(M, P, lam, a).verify()
        return chk if chk.verified and chk.margin >= min_relative_margin else None

    exact = float(np.sqrt(max(prescribed ** 2 - rho, 0.0)))
    # first the exact limit backed off by 0.01 % (enough for rounding when no margin is asked), then bisection
    # between the limit and ᾱ for the lowest rate that verifies with the required margin
    a = up(np.sqrt(max(prescribed ** 2 - (1.0 - 1e-4) * rho, 0.0)))
    if a < prescribed and (chk := accepted(a)) is not None:
        return RateCheck(a, prescribed, chk)
    lo, hi, best = exact, prescribed, None
    for _ in range(16):
        mid = up(0.5 * (lo + hi))
        if mid >= hi:
            break
        chk = accepted(mid)
        if chk is not None:
            hi, best = mid, RateCheck(mid, prescribed, chk)
        else:
            lo = mid
    if best is not None:
        return best
    return RateCheck(prescribed, prescribed, base)
