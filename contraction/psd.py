"""Rounding-aware positive-definiteness test ("verified in floating point") and margins.

A matrix M formed in float64 is declared positive definite only if a floating-point Cholesky
factorisation of M − τI succeeds, where τ bounds (a) the rounding error of the Cholesky itself
(Rump's criterion, INTLAB ``isspd``: Σᵢ (tᵢ + 3)·u·Mᵢᵢ for dense rows, with a safety factor) and
(b) an optional bound on the error made while *forming* M from the model's weights. If the
factorisation of M − τI succeeds, the exact symmetric matrix the caller means is positive definite.
"""
from __future__ import annotations

from dataclasses import dataclass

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
    """

    verified: bool
    lambda_min: float
    norm: float
    margin: float
    tau: float
    size: int

    def as_dict(self) -> dict:
        return {"verified": self.verified, "lambda_min": self.lambda_min, "norm": self.norm,
                "relative_margin": self.margin, "tau": self.tau, "size": self.size}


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
    >>> verify_pd(np.diag([1.0, 1e-17])).verified
    False
    """
    M = np.asarray(M, dtype=np.float64)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"expected a square matrix, got shape {M.shape}")
    k = M.shape[0]
    if k == 0:
        return PDResult(True, float("inf"), 0.0, float("inf"), 0.0, 0)
    if not np.all(np.isfinite(M)):
        return PDResult(False, float("nan"), float("nan"), float("nan"), float("nan"), k)
    M = 0.5 * (M + M.T)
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
    tau_chol = _SAFETY * gamma_k(1) * float(np.dot(weights, diag)) * (1 + 4 * gamma_k(k + 3))
    tau = tau_chol + _SAFETY * float(forming_error) + 4 * k * 2.0 ** -1074
    shifted = M - tau * np.eye(k)
    try:
        scipy.linalg.cholesky(shifted, lower=True, check_finite=False)
        ok = True
    except np.linalg.LinAlgError:
        ok = False
    return PDResult(ok, lam_min, norm, lam_min / max(norm, 1e-300), tau, k)
