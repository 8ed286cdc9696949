"""Rounding-aware positive-definiteness test ("verified in floating point") and margins.

A matrix M formed in float64 is declared positive definite only if a floating-point Cholesky
factorisation of M − τI succeeds, where τ bounds (a) the rounding error of the Cholesky itself
(Rump's criterion, INTLAB ``isspd``: Σᵢ (tᵢ + 3)·u·Mᵢᵢ for dense rows, with a safety factor) and
(b) an optional bound on the error made while *forming* M from the model's weights. If the
factorisation of M − τI succeeds, the exact symmetric matrix the caller means is positive definite.

Where that fails, the same test runs once more on D M D, D the diagonal of powers of two nearest to M_ii^(−1/2)
(Jacobi scaling). D M D ≻ 0 exactly when M ≻ 0; the products by powers of two are exact (checked: D⁻¹(DMD)D⁻¹
must give M back bit for bit), and the forming error scales by at most max dᵢ². An LMI whose rows differ in scale
by orders of magnitude — a multiplier Λ spread over 54–3000 beside a supply term of 5·10⁻⁴, say — has a relative
margin near rounding as it stands and a comfortable one once scaled.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

__all__ = ["PDResult", "verify_pd", "gamma_k", "UNIT_ROUNDOFF"]

UNIT_ROUNDOFF = 2.0 ** -53
_SAFETY = 2.0


def gamma_k(k: int) -> float:
    """Higham's γ_k = k·u / (1 − k·u), the relative error bound of a length-k dot product."""
    ku = k * UNIT_ROUNDOFF
    if ku >= 0.5:
        return float("inf")
    return ku / (1.0 - ku)


@dataclass
class PDResult:
    """Outcome of :func:`verify_pd`.

    Attributes
    ----------
    verified : bool
        Cholesky of M − τI succeeded: M is positive definite despite rounding.
    lambda_min : float
        Smallest eigenvalue of M (float64 estimate, for the report).
    norm : float
        Spectral norm of M (estimate).
    margin : float
        ``lambda_min / max(norm, 1e-300)``: the relative margin.
    tau : float
        The shift τ used (rounding bound of the test plus the forming-error bound).
    size : int
    scaled : bool
        The test passed on the Jacobi-scaled D M D (module docstring); ``lambda_min``, ``norm``, ``margin`` and
        ``tau`` are then that matrix's, so that they describe the test that decided.
    """

    verified: bool
    lambda_min: float
    norm: float
    margin: float
    tau: float
    size: int
    scaled: bool = False

    def as_dict(self) -> dict:
        return {"verified": self.verified, "lambda_min": self.lambda_min, "norm": self.norm,
                "relative_margin": self.margin, "tau": self.tau, "size": self.size, "scaled": self.scaled}


def verify_pd(M: np.ndarray, forming_error: float = 0.0, want_eigs: bool = True) -> PDResult:
    """Test ``M ≻ 0`` rigorously in floating point.

    Parameters
    ----------
    M : (k, k) array
        Symmetric matrix (it is symmetrised; asymmetry beyond rounding is an error of the caller).
    forming_error : float
        A bound on ‖M − M_exact‖₂ from forming M (see :mod:`contraction.lmi`), added to τ.
    want_eigs : bool
        Compute λ_min and ‖M‖ for the report (an eigenvalue decomposition).

    Examples
    --------
    >>> import numpy as np
    >>> verify_pd(np.eye(3)).verified
    True
    >>> verify_pd(np.array([[1.0, 1.0], [1.0, 1.0 + 1e-15]])).verified     # λ_min ≈ 5·10⁻¹⁶: below rounding
    False
    >>> r = verify_pd(np.diag([1.0, 1e-17]))     # a scale, not a margin, problem: verified once Jacobi-scaled
    >>> r.verified, r.scaled
    (True, True)
    """
    M = np.asarray(M, dtype=np.float64)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"expected a square matrix, got shape {M.shape}")
    k = M.shape[0]
    if k == 0:
        return PDResult(True, float("inf"), 0.0, float("inf"), 0.0, 0)
    if not np.all(np.isfinite(M)):
        return PDResult(False, float("nan"), float("nan"), float("nan"), float("nan"), k)
    with np.errstate(over="ignore"):
        M = 0.5 * (M + M.T)
    if not np.all(np.isfinite(M)):     # entries near float64's limit overflowed in the sum: nothing can be shown
        return PDResult(False, float("nan"), float("nan"), float("nan"), float("inf"), k)
    result = _shifted_cholesky(M, float(forming_error), want_eigs)
    if result.verified or not np.all(np.diag(M) > 0):
        return result
    d = np.exp2(np.round(-0.5 * np.log2(np.diag(M))))
    scaled = M * d[:, None] * d[None, :]
    with np.errstate(all="ignore"):
        exact = bool(np.all(np.isfinite(scaled)) and np.array_equal(scaled / d[:, None] / d[None, :], M))
    if not exact:     # a product under- or overflowed: the scaled matrix is not D M D
        return result
    second = _shifted_cholesky(scaled, float(forming_error) * float(np.max(d)) ** 2, want_eigs)
    return replace(second, scaled=True) if second.verified else result


def _shifted_cholesky(M: np.ndarray, forming_error: float, want_eigs: bool) -> PDResult:
    """The test itself on a symmetric, finite M: Cholesky of M − τI, τ Rump's bound plus the forming error."""
    k = M.shape[0]
    diag = np.diag(M)
    if want_eigs:
        eig = scipy.linalg.eigvalsh(M)
        lam_min, norm = float(eig[0]), float(max(abs(eig[0]), abs(eig[-1])))
    else:
        lam_min, norm = float("nan"), float("nan")
    if np.any(diag <= 0):
        return PDResult(False, lam_min, norm, lam_min / max(norm, 1e-300), float("nan"), k)
    # Rump: dense row i has t_i = i entries left of the diagonal (0-based i).
    weights = np.arange(k, dtype=np.float64) + 3.0
    with np.errstate(over="ignore", invalid="ignore"):
        tau_chol = _SAFETY * gamma_k(1) * float(np.dot(weights, diag)) * (1 + 4 * gamma_k(k + 3))
        tau = tau_chol + _SAFETY * forming_error + 4 * k * 2.0 ** -1074
    if not np.isfinite(tau):
        # the entries are near float64's limit: the bound overflowed, so nothing can be shown (and M − τI would
        # hold NaN, whose Cholesky is LAPACK's to judge)
        return PDResult(False, lam_min, norm, lam_min / max(norm, 1e-300), float("inf"), k)
    shifted = M - tau * np.eye(k)
    try:
        scipy.linalg.cholesky(shifted, lower=True, check_finite=False)
        ok = True
    except np.linalg.LinAlgError:
        ok = False
    return PDResult(ok, lam_min, norm, lam_min / max(norm, 1e-300), tau, k)
