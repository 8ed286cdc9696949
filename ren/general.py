"""(Q, S, R) REN: incremental integral-quadratic-constraint (IQC) bound, and its passive case.

Guarantee, for the closed-form P and any two trajectories:
V(Δx⁺) − ᾱ² V(Δx) ≤ s(Δy, Δu) = [Δy; Δu]ᵀ [[Q, Sᵀ], [S, R]] [Δy; Δu].
Preconditions (checked): Q ≺ 0 and R − S Q⁻¹ Sᵀ ≻ 0.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from .direct import REN, Certificate, _randn, check_sizes, real_number
from .errors import RENConstructionError

__all__ = ["GeneralREN", "PassiveREN"]


def _as_matrix(name, value, shape):
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RENConstructionError(f"{name} must be a real matrix: {exc}") from exc
    if arr.shape != shape:
        raise RENConstructionError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise RENConstructionError(f"{name} contains NaN or Inf")
    return arr


def _upper_factor(name, M):
    """Upper-triangular L with LᵀL = M, or a clear error if M is not positive definite."""
    try:
        return np.linalg.cholesky(M).T
    except np.linalg.LinAlgError:
        raise RENConstructionError(f"{name} must be positive definite") from None


class GeneralREN(REN):
    """REN satisfying the incremental (Q, S, R) supply rate with rate bound ᾱ.

    Parameters
    ----------
    input_dim, state_dim, hidden_dim, output_dim : int
        m, n, q, p.
    Q : (p, p) array, symmetric negative definite
    S : (m, p) array
    R : (m, m) array, symmetric, with R − S Q⁻¹ Sᵀ ≻ 0
    d22_zero : bool, default False
        Fix D22 = 0 (then R ≻ 0 is required as well).
    feedthrough_margin : float, default 1e-3
        δ ∈ [0, 1): the Cayley factor N is scaled by (1 − δ), so ℛ = L_Rᵀ(I − NᵀN)L_R ⪰
        (2δ − δ²)·L_RᵀL_R stays away from singular for every direct parameter value. With δ = 0
        (the published construction) ‖N‖ → 1 is reachable (e.g. X3 → 0), ℛ⁻¹ blows up and the
        certificate, exact in real arithmetic, can no longer be verified in float64 (measured:
        relative LMI margin 3e-16 at X3 ≈ 0.1). Costs at most a factor (1 − δ) of the feedthrough gain.
    **options
        See :class:`ren.direct.REN`.

    Raises
    ------
    RENConstructionError
        If the preconditions on (Q, S, R) fail.
    """

    kind = "general"

    def __init__(self, input_dim, state_dim, hidden_dim, output_dim, *, Q, S, R, d22_zero: bool = False,
                 feedthrough_margin: float = 1e-3, **options):
        check_sizes(input_dim, state_dim, hidden_dim, output_dim)
        p, m = int(output_dim), int(input_dim)
        feedthrough_margin = real_number("feedthrough_margin", feedthrough_margin)
        if not (0.0 <= feedthrough_margin < 1.0):
            raise RENConstructionError(f"feedthrough_margin must lie in [0, 1), got {feedthrough_margin}")
        self.feedthrough_margin = feedthrough_margin
        Q = _as_matrix("Q", Q, (p, p))
        S = _as_matrix("S", S, (m, p))
        R = _as_matrix("R", R, (m, m))
        if not (np.allclose(Q, Q.T, rtol=0, atol=1e-12 * max(1.0, np.abs(Q).max(initial=0))) and
                np.allclose(R, R.T, rtol=0, atol=1e-12 * max(1.0, np.abs(R).max(initial=0)))):
            raise RENConstructionError("Q and R must be symmetric")
        Q, R = 0.5 * (Q + Q.T), 0.5 * (R + R.T)
        LQ = _upper_factor("-Q (Q must be negative definite)", -Q)
        Qinv_St = np.linalg.solve(Q, S.T) if p > 0 else np.zeros((0, m))
        LR = _upper_factor("R - S Q^-1 S^T", R - S @ Qinv_St)
        if d22_zero:
            _upper_factor("R (required with d22_zero=True)", R)
        self.d22_zero = bool(d22_zero)
        self.Q_mat, self.S_mat, self.R_mat = Q, S, R
        super().__init__(input_dim, state_dim, hidden_dim, output_dim, **options)
        for name, arr in (("_Q", Q), ("_S", S), ("_R", R), ("_LQ", LQ), ("_LR", LR), ("_Qinv_St", Qinv_St)):
            self.register_buffer(name, torch.as_tensor(arr, dtype=torch.float64), persistent=False)

    def _init_output(self, gen, dtype):
        if self.d22_zero:
            return
        m, p = self.input_dim, self.output_dim
        d = min(m, p)
        if self.zero_output_init:  # M = I ⇒ N = 0
            X3 = math.sqrt(max(1.0 - self.eps, 0.0)) * torch.eye(d, dtype=torch.float64)
            Y3 = torch.zeros(d, d, dtype=torch.float64)
            Z3 = torch.zeros(abs(p - m), d, dtype=torch.float64)
        else:
            # Near M = I (N ≈ 0) with small random parts: a random X3 can be nearly singular and a
            # Z3 with many rows makes M large; both push ‖N‖ to 1, leave ℛ = L_Rᵀ(I − NᵀN)L_R nearly
            # singular and the closed-form certificate badly conditioned (measured: cond(P) ~ 1e6
            # at paper size with plain Glorot initialisation).
            std = 0.2 / math.sqrt(max(d, 1))
            X3 = torch.eye(d, dtype=torch.float64) + _randn(d, d, gen=gen) * std
            Y3 = _randn(d, d, gen=gen) * std
            Z3 = _randn(abs(p - m), d, gen=gen) * (0.5 / math.sqrt(max(abs(p - m) + d, 1)))
        self.X3 = nn.Parameter(X3.to(dtype))
        self.Y3 = nn.Parameter(Y3.to(dtype))
        self.Z3 = nn.Parameter(Z3.to(dtype))

    def _contraction_N(self, d, dtype, device):
        """N with ‖N‖₂ < 1 from the free (X3, Y3, Z3) by a Cayley transform; shape (p, m)."""
        m, p = self.input_dim, self.output_dim
        X3, Y3, Z3 = d["X3"], d["Y3"], d["Z3"]
        k = X3.shape[0]
        I = torch.eye(k, dtype=dtype, device=device)
        M = X3.T @ X3 + Y3 - Y3.T + Z3.T @ Z3 + self.eps * I
        inv = torch.linalg.inv(I + M)
        if p >= m:
            N = torch.cat([(I - M) @ inv, -2.0 * Z3 @ inv], dim=0)
        else:
            N = torch.cat([inv @ (I - M), -2.0 * inv @ Z3.T], dim=1)
        return (1.0 - self.feedthrough_margin) * N

    def _cayley_inverse(self, N: torch.Tensor):
        """Direct (X3, Y3, Z3), float64, whose :meth:`_contraction_N` is ``N`` ((p, m), ‖N‖₂ < 1 − δ).

        Raises :class:`RENConstructionError` if ``N`` is too close to the unit ball's edge for the
        strictness margin ε.
        """
        m, p = self.input_dim, self.output_dim
        k = min(m, p)
        N = N.to(torch.float64) / (1.0 - self.feedthrough_margin)
        I = torch.eye(k, dtype=torch.float64)
        if p >= m:  # N = [(I − M); −2 Z3] (I + M)⁻¹
            N1, N2 = N[:k], N[k:]
            M = torch.linalg.solve(I + N1, I - N1)
            Z3 = -0.5 * N2 @ (I + M)
        else:  # N = (I + M)⁻¹ [(I − M), −2 Z3ᵀ]
            N1, N2 = N[:, :k], N[:, k:]
            M = (I - N1) @ torch.linalg.inv(I + N1)
            Z3 = (-0.5 * (I + M) @ N2).T
        sym = 0.5 * (M + M.T) - Z3.T @ Z3 - self.eps * I
        try:
            X3 = torch.linalg.cholesky(0.5 * (sym + sym.T)).T
        except RuntimeError:
            raise RENConstructionError("the feedthrough D22 is too close to the edge of its bound to be "
                                       "re-parameterised") from None
        return X3, 0.25 * (M - M.T), Z3

    def _implicit(self, d):
        H0 = self._H0(d)
        dtype, dev = H0.dtype, H0.device
        m, p = self.input_dim, self.output_dim
        if self.d22_zero:
            D22 = torch.zeros(p, m, dtype=dtype, device=dev)
        else:
            N = self._contraction_N(d, dtype, dev)
            LQ_inv_N = torch.linalg.solve_triangular(self._LQ.to(dtype), N, upper=True)
            D22 = -self._Qinv_St.to(dtype) + LQ_inv_N @ self._LR.to(dtype)
        return H0 + self._supply_terms(d, D22), D22

    def _supply_terms(self, d, D22):
        """Γ2 − Γ1: what the (Q, S, R) supply adds to H0 (H = H0 + Γ2 − Γ1), from the output and input
        direct parameters and D22."""
        dtype, dev = D22.dtype, D22.device
        n, p, m = self.state_dim, self.output_dim, self.input_dim
        Q, S, R = (self._Q.to(dtype), self._S.to(dtype), self._R.to(dtype))
        C2, D21, B2i, D12i = d["C2"], d["D21"], d["B2"], d["D12"]
        Rcal = R + S @ D22 + D22.T @ S.T + D22.T @ Q @ D22
        Rcal = 0.5 * (Rcal + Rcal.T)
        K = D22.T @ Q + S  # (m, p)
        C2hat = K @ C2
        D21hat = K @ D21 - D12i.T
        left = torch.cat([C2, D21, torch.zeros(p, n, dtype=dtype, device=dev)], dim=1)  # (p, 2n+q)
        right = torch.cat([C2hat, D21hat, B2i.T], dim=1)  # (m, 2n+q)
        Gamma1 = left.T @ Q @ left
        N = 2 * n + self.hidden_dim
        Gamma2 = (right.T @ torch.linalg.solve(Rcal, right) if m > 0
                  else torch.zeros(N, N, dtype=dtype, device=dev))
        return Gamma2 - Gamma1

    def _make_certificate(self, P, lam):
        return Certificate(kind=self.kind, P=P, multiplier=lam, alpha_bar=self.alpha_bar,
                           Q=self.Q_mat.copy(), S=self.S_mat.copy(), R=self.R_mat.copy())

    def _extra_config(self):
        return {"Q": self.Q_mat.tolist(), "S": self.S_mat.tolist(), "R": self.R_mat.tolist(),
                "d22_zero": self.d22_zero, "feedthrough_margin": self.feedthrough_margin}


class PassiveREN(GeneralREN):
    """Input/output-strictly incrementally passive REN (m = p).

    Supply s(Δy, Δu) = 2ΔuᵀΔy − 2ρ‖Δy‖² − 2ν‖Δu‖², i.e. (Q, S, R) = (−2ρI, I, −2νI).

    Only certifiable cases are built: ρ > 0 and ν < 1/(4ρ) (so that R − S Q⁻¹ Sᵀ ≻ 0). The
    case ρ = 0 (Q = 0) is refused — the (Q, S, R) construction needs Q ≺ 0 — and ρ, ν combinations
    outside the bound are refused rather than built with an indefinite ℛ, a defect of published
    implementations.
    """

    kind = "passive"

    def __init__(self, input_dim, state_dim, hidden_dim, output_dim, *, rho: float, nu: float = 0.0, **options):
        check_sizes(input_dim, state_dim, hidden_dim, output_dim)
        if input_dim != output_dim:
            raise RENConstructionError("a passive REN needs input_dim == output_dim")
        rho, nu = real_number("rho", rho), real_number("nu", nu)
        if not (rho > 0.0 and math.isfinite(rho)):
            raise RENConstructionError(
                f"passive REN with rho={rho} is not certifiable by this construction (needs rho > 0)")
        if not (nu < 1.0 / (4.0 * rho)):
            raise RENConstructionError(
                f"passive REN with rho={rho}, nu={nu} is not certifiable: needs nu < 1/(4 rho) = {1 / (4 * rho):g}")
        self.rho, self.nu = rho, nu
        k = int(input_dim)
        I = np.eye(k)
        super().__init__(input_dim, state_dim, hidden_dim, output_dim,
                         Q=-2.0 * rho * I, S=I, R=-2.0 * nu * I, **options)

    def _extra_config(self):
        return {"rho": self.rho, "nu": self.nu, "d22_zero": self.d22_zero,
                "feedthrough_margin": self.feedthrough_margin}
