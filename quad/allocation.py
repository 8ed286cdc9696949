"""Control allocation: the exact box-constrained weighted least-squares QP.

u* = argmin_{0 ≤ u ≤ u_max} (G u − ν)ᵀ W_c (G u − ν),  ν = [T; τx; τy; τz],
W_c = diag(1e−3, 10, 10, 0.1): roll/pitch first, thrust last. Clipping the unconstrained solution
is not equivalent. With four variables the KKT conditions are checked on all 3⁴ = 81 active sets
(each rotor free, at 0 or at u_max), precomputed as affine maps u = A_s ν + b_s: the problem is
strictly convex (G invertible, W_c ≻ 0), so exactly one active set satisfies KKT. The batched
torch version evaluates all sets at once and is piecewise-linear differentiable.
"""
from __future__ import annotations

import itertools

import numpy as np
import torch

__all__ = ["BoxAllocator", "W_C_DEFAULT"]

W_C_DEFAULT = (1e-3, 10.0, 10.0, 0.1)


class BoxAllocator:
    """Exact box-QP allocation for a 4×4 allocation matrix ``G``."""

    def __init__(self, G: np.ndarray, u_max: float, W=W_C_DEFAULT, u_min: float = 0.0):
        self.G = np.asarray(G, dtype=np.float64)
        self.W = np.diag(np.asarray(W, dtype=np.float64))
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.G_inv = np.linalg.inv(self.G)
        H = self.G.T @ self.W @ self.G  # Hessian/2 of the objective in u
        self.H = H
        mats, offs, masks = [], [], []
        for pattern in itertools.product((0, 1, 2), repeat=4):  # 0 free, 1 at u_min, 2 at u_max
            free = [i for i in range(4) if pattern[i] == 0]
            fixed = np.array([0.0 if p == 0 else (self.u_min if p == 1 else self.u_max) for p in pattern])
            A = np.zeros((4, 4))
            b = fixed.copy()
            if free:
                GF = self.G[:, free]
                HF = GF.T @ self.W @ GF
                # u_F = HF⁻¹ GFᵀ W (ν − G u_fixed)
                K = np.linalg.solve(HF, GF.T @ self.W)
                A[free, :] = K
                b[free] = -K @ (self.G @ fixed)
            mats.append(A)
            offs.append(b)
            masks.append(pattern)
        self.A_sets = np.stack(mats)        # (81, 4, 4)
        self.b_sets = np.stack(offs)        # (81, 4)
        self.patterns = np.array(masks)     # (81, 4)
        self._tA = torch.as_tensor(self.A_sets)
        self._tb = torch.as_tensor(self.b_sets)
        self._tpat = torch.as_tensor(self.patterns)
        self._tG = torch.as_tensor(self.G)
        self._w = np.diag(self.W).copy()
        self._tW = torch.as_tensor(self._w)
        self._free, self._low, self._up = self.patterns == 0, self.patterns == 1, self.patterns == 2

    def solve(self, nu: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Single wrench ``nu`` (4,) → rotor thrusts (4,)."""
        u = self.G_inv @ nu
        if np.all(u >= self.u_min) and np.all(u <= self.u_max):
            return u
        U = self.A_sets @ nu + self.b_sets            # (81, 4)
        R = U @ self.G.T - nu                          # residuals G u − ν
        w = self._w
        grad = 2.0 * (R * w) @ self.G
        span = self.u_max - self.u_min
        feas = ((U >= self.u_min - tol * span) & (U <= self.u_max + tol * span)) | ~self._free
        gs = tol * (1.0 + np.abs(grad).max())
        kkt = ((grad >= -gs) | ~self._low) & ((grad <= gs) | ~self._up)
        valid = np.all(feas & kkt, axis=1)
        cost = np.where(valid, np.einsum("si,si,i->s", R, R, w), np.inf)
        return np.clip(U[int(np.argmin(cost))], self.u_min, self.u_max)

    def solve_symbolic(self, nu, tol: float = 1e-9):
        """CasADi SX ``nu`` (4×1) → (4×1): :meth:`solve` as an expression for generated C (every
        active set evaluated, the first valid minimiser selected, exactly as ``solve`` does)."""
        import casadi as ca
        G, w = ca.DM(self.G), self._w
        span = self.u_max - self.u_min
        u_free = ca.mtimes(ca.DM(self.G_inv), nu)
        inside = ca.logic_and(ca.mmin(u_free) >= self.u_min, ca.mmax(u_free) <= self.u_max)
        best_u, best_cost = ca.SX.zeros(4, 1), ca.SX(np.inf)
        grads, Us, Rs = [], [], []
        for A, b in zip(self.A_sets, self.b_sets):
            U = ca.mtimes(ca.DM(A), nu) + ca.DM(b)
            R = ca.mtimes(G, U) - nu
            Us.append(U), Rs.append(R), grads.append(2.0 * ca.mtimes(G.T, R * ca.DM(w)))
        gs = tol * (1.0 + ca.mmax(ca.fabs(ca.vertcat(*grads))))  # one scale over all sets, as in solve
        for s_idx, (U, R, grad) in enumerate(zip(Us, Rs, grads)):
            ok = ca.SX(1)
            for i, pat in enumerate(self.patterns[s_idx]):
                if pat == 0:
                    ok = ca.logic_and(ok, ca.logic_and(U[i] >= self.u_min - tol * span, U[i] <= self.u_max + tol * span))
                elif pat == 1:
                    ok = ca.logic_and(ok, grad[i] >= -gs)
                else:
                    ok = ca.logic_and(ok, grad[i] <= gs)
            cost = ca.sum1(R * R * ca.DM(w))
            better = ca.logic_and(ok, cost < best_cost)
            best_u = ca.if_else(better, U, best_u)
            best_cost = ca.if_else(better, cost, best_cost)
        clipped = ca.fmin(ca.fmax(best_u, self.u_min), self.u_max)
        return ca.if_else(inside, u_free, clipped)

    def solve_torch(self, nu: torch.Tensor, tol: float = 1e-9) -> torch.Tensor:
        """Batched ``nu`` (B, 4) → (B, 4); differentiable (piecewise linear in ν)."""
        dt = nu.dtype
        A, b, pat = self._tA.to(dt), self._tb.to(dt), self._tpat
        G, W = self._tG.to(dt), self._tW.to(dt)
        U = torch.einsum("sij,bj->bsi", A, nu) + b            # (B, 81, 4)
        R = U @ G.T - nu[:, None, :]
        grad = 2.0 * (R * W) @ G
        span = self.u_max - self.u_min
        free, low, up = pat == 0, pat == 1, pat == 2
        with torch.no_grad():
            feas = ((U >= self.u_min - tol * span) & (U <= self.u_max + tol * span)) | ~free
            gs = tol * (1.0 + grad.abs().amax(dim=(1, 2), keepdim=True))
            kkt = ((grad >= -gs) | ~low) & ((grad <= gs) | ~up)
            valid = (feas & kkt).all(dim=2)                   # (B, 81)
            cost = (R * R * W).sum(2).masked_fill(~valid, float("inf"))
            idx = cost.argmin(dim=1)
        u = U[torch.arange(nu.shape[0]), idx]
        # where the unconstrained solution is inside the box use it exactly (as ``solve`` does)
        u_free = nu @ torch.as_tensor(self.G_inv.T, dtype=dt)
        inside = ((u_free >= self.u_min) & (u_free <= self.u_max)).all(dim=1, keepdim=True)
        return torch.where(inside, u_free, u.clamp(self.u_min, self.u_max))
