"""A log-barrier interior-point method for the package's LMIs at sizes where Clarabel does not fit.

Why a solver of our own. At paper size (the shipped Q: LMI size 419 for γ, 320 for the rate) Clarabel's dense
KKT block needs tens of GB, and SCS needs 14 minutes for one γ search and 8 for the rate's bisection
(``results/ngtc_certificate_sdp.json``), at a first-order method's accuracy (on 2 of 16 benchmark RENs its point
failed the re-check). These problems have few variables (E, 𝒫, λ, γ: about 1 800 at paper size) beside a large
cone (88 000 entries), and every variable enters the LMI as a matrix of rank 2 or 4 (a row and column of the LMI:
``E_ij`` scales row j of [A B1 B2] into one row, λ_i one row of the w-block). So Newton's method on the barrier of
the variables is cheap: its Hessian tr(S⁻¹F_iS⁻¹F_j) is formed from S⁻¹ and those low-rank factors in
O(R²k) (R ≈ 2 × the number of variables, k the LMI size), with no dense k² × k² block, and in O(R²) for the
factors that are single entries of the LMI (most of them at paper size).

The problem is taken in the conic form cvxpy compiles for SCS (``problem.get_problem_data(cvxpy.SCS)``)::

    minimise cᵀx   subject to   s = b − A x ∈ K,   K = ℝ₊ˡ × 𝕊₊^{k₁} × 𝕊₊^{k₂} × …

(PSD cones vectorised as SCS does: upper triangle row by row, off-diagonal entries × √2), and its point handed
back through ``problem.unpack_results``, so the LMIs are written once, in :mod:`contraction.sdp`. The method is
the barrier method of Boyd & Vandenberghe (*Convex Optimization*, §11.3–11.4): a phase I that minimises t with
S(x) + tI ≻ 0 (the trace of that slack bounded, which keeps it bounded), then the central path of
τcᵀx − log det S(x) with τ × ``TAU_FACTOR`` per step, each new centring started from a step along the path's
tangent, damped Newton with backtracking and a Cholesky test of every trial point, and a full step doubled while it
keeps lowering the objective (far from the centre a block of the certificate may have to grow by orders of
magnitude, and a Newton step of a log barrier grows it by a bounded factor: at paper size one centring took 58
Newton steps). A problem with no objective (the contraction probes) ends with phase I at the most interior point it
finds — the largest margin relative to the slack's size — which is what the rigorous re-check needs, and a point
``sharpest_rate`` gains much from.

Nothing here certifies anything: :mod:`contraction.sdp` re-checks every point this returns, exactly as it does
SCS's and Clarabel's.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ._blas import one_blas_thread

__all__ = ["BarrierResult", "BarrierUnsupported", "solve_conic", "solve_problem"]

TAU_FACTOR = 4.0
# Phase I bounds the trace of the shifted slack, eᵀ(s(x) + t·e) ≤ R, R this factor times its value at the start.
# Without it the barrier of a homogeneous LMI (the contraction probes) falls without bound along the ray that
# scales the certificate up, and Newton follows it; with it, phase I maximises the margin relative to the
# slack's size, which is what the rigorous re-check asks of the point. The factor leaves room for metrics whose
# eigenvalues span 10⁴ beyond the problem's own normalisation (𝒫 ⪰ I).
PHASE1_TRACE_FACTOR = 1e4
# ... and from a warm start (the previous rate probe's point, already at its scale) this much
PHASE1_WARM_TRACE_FACTOR = 4.0
# a feasibility problem ends phase I once its margin t < 0 is known to within this share of itself (so the point keeps
# at least 1/1.3 of the largest margin): 0.3 against 0.1 took 0.83–0.88× the Newton steps and 0.73–0.87× the time of
# the method of centres' rate search, the same probes or one fewer, every rate within 2·10⁻⁴ of the other (the
# search's tolerance is 10⁻³) and verified (benchmarks/bench_barrier_phase1.py: 8 random RENs at LMI sizes 48 and 80,
# and the shipped Q, 201 → 147 s); 0.5 saved no more there
PHASE1_RELATIVE_GAP = 0.3
# phase I's first τ is this over t at the start for a problem with an objective (1 for a feasibility problem):
# 0.1 / 1 / 10 / 100 took 36 / 104 / 263 / 257 Newton steps to t < 0 (γ search, LMI size 72), 50 against 143 at 120
PHASE1_TAU_SCALE = 0.1
# An accepted full Newton step is doubled, up to this factor, while the objective keeps falling (``_extend``), but only
# where the decrement λ² exceeds EXTEND_DECREMENT: inside the region of quadratic convergence a full step is right.
EXTEND_MAX = 64.0
EXTEND_DECREMENT = 0.5
# a centring ends once λ²/2 is below this many rounding units of the objective τcᵀx + φ(x), if not at ``tol`` before
NEWTON_ROUNDING = 8.0


class BarrierUnsupported(ValueError):
    """The problem has a cone this method does not handle (equalities, second-order, exponential or power)."""


@dataclass
class BarrierResult:
    """``status``: 'optimal', 'infeasible', 'inaccurate' (no conclusion within the step budget) or
    'iteration_limit'. ``x`` is the last strictly feasible point (None when phase I found none)."""

    status: str
    x: Optional[np.ndarray]
    objective: Optional[float]
    gap_bound: Optional[float]
    newton_steps: int
    phase1_t: Optional[float]
    solve_time_s: float
    history: list = field(default_factory=list)


class _PsdCone:
    """One k×k PSD block of s = b − Ax: S(x) = mat(b) − Σ_j x_j F_j, each F_j = mat(A_j) stored as its terms
    Σ_t (e_p bᵀ + b e_pᵀ), a pivot row p and a vector b per term (``p``, ``V``), a variable's terms contiguous;
    except a variable whose F_j is a multiple c·I of the identity (phase I's t), kept as (j, c) in ``identity``."""

    def __init__(self, k: int, A_rows: sp.csc_matrix, b_rows: np.ndarray):
        self.k = k
        r, c = np.triu_indices(k)
        scale = np.where(r == c, 1.0, 1.0 / np.sqrt(2.0))
        self._r, self._c, self._scale = r, c, scale
        pivots, owners, vectors = [], [], []
        self.identity = []
        diagonal = np.flatnonzero(r == c)
        A_rows = A_rows.tocsc()
        for j in range(A_rows.shape[1]):
            lo, hi = A_rows.indptr[j], A_rows.indptr[j + 1]
            if lo == hi:
                continue
            idx = A_rows.indices[lo:hi]
            data = A_rows.data[lo:hi]
            # c·I would be k terms, a seventh of the pairs at paper size; its Hessian entries are traces instead
            if idx.size == k and data[0] != 0 and np.array_equal(np.sort(idx), diagonal) and np.all(data == data[0]):
                self.identity.append((j, float(data[0])))
                continue
            rr, cc, vv = r[idx], c[idx], data * scale[idx]
            # greedy cover of the entries by rows: each pivot row p takes every remaining entry in row/column p
            while rr.size:
                counts = np.bincount(rr, minlength=k) + np.bincount(cc, minlength=k)
                p = int(np.argmax(counts))
                sel = (rr == p) | (cc == p)
                b = np.zeros(k)
                other = np.where(rr[sel] == p, cc[sel], rr[sel])
                vals = np.where(other == p, 0.5 * vv[sel], vv[sel])
                np.add.at(b, other, vals)
                pivots.append(p)
                owners.append(j)
                vectors.append(b)
                rr, cc, vv = rr[~sel], cc[~sel], vv[~sel]
        self.p = np.asarray(pivots, dtype=np.int64)
        self.V = np.array(vectors).T if vectors else np.zeros((k, 0))
        # terms are made column by column, so each variable's terms are one contiguous run
        owners = np.asarray(owners, dtype=np.int64)
        self.variables, self.starts = np.unique(owners, return_index=True)
        self.m = A_rows.shape[1]
        self.A_rows = A_rows
        self.b_rows = b_rows
        # The Hessian is formed with the terms in another order: first those whose vector is one entry v·e_q (at paper
        # size 2 080 of 3 360: the entries of 𝒫 and E on the diagonal blocks), whose products with S⁻¹ are gathers of
        # S⁻¹, then the rest, whose vectors share the rows ``_spread_rows`` (288 of 320 there), by one dense product
        # over those rows. Each variable's terms are summed by a sparse 0/1 matrix, which allows any order.
        nonzero = np.count_nonzero(self.V, axis=0)
        unit, spread = np.flatnonzero(nonzero <= 1), np.flatnonzero(nonzero > 1)
        self._order = np.concatenate([unit, spread])
        self._n_unit = unit.size
        self._unit_rows = np.argmax(self.V[:, unit] != 0, axis=0)
        self._unit_values = self.V[self._unit_rows, unit]
        self._spread_rows = np.flatnonzero(np.any(self.V[:, spread] != 0, axis=1))
        self._spread_V = np.ascontiguousarray(self.V[np.ix_(self._spread_rows, spread)])
        self._pivots = self.p[self._order]
        run = np.repeat(np.arange(self.variables.size), np.diff(np.append(self.starts, self.p.size)))
        self._run_sums = sp.csr_matrix((np.ones(self.p.size), (run[self._order], np.arange(self.p.size))),
                                       shape=(self.variables.size, self.p.size))
        # where the variables with terms are a contiguous range (all of them, or all but phase I's t), H takes their
        # block as a slice, not a scatter
        v = self.variables
        contiguous = v.size and np.array_equal(v, np.arange(v[0], v[0] + v.size))
        self._variable_block = slice(int(v[0]), int(v[0]) + v.size) if contiguous else None

    def matrix(self, x: np.ndarray) -> np.ndarray:
        """S(x), k×k."""
        vals = (self.b_rows - self.A_rows @ x) * self._scale
        S = np.empty((self.k, self.k))
        S[self._r, self._c] = vals
        S[self._c, self._r] = vals
        return S

    def grad_hess(self, W: np.ndarray):
        """Gradient tr(W F_j) and Hessian tr(W F_i W F_j) for W = S⁻¹, shapes (m,) and (m, m)."""
        g = np.zeros(self.m)
        H = np.zeros((self.m, self.m))
        self.add_grad_hess(W, g, H)
        return g, H

    def add_grad_hess(self, W: np.ndarray, g: np.ndarray, H: np.ndarray) -> None:
        """Add tr(W F_j) to ``g`` and tr(W F_i W F_j) to ``H`` in place, W = S⁻¹ symmetric k × k.

        For terms a = (p, u), b = (q, v) the pair's share is 2[(uᵀWv)·W_pq + (Wv)_p·(Wu)_q]; the R × R matrix of
        those (less the 2) is formed in the order ``_order`` and summed over each variable's terms, rows and columns.
        Measured against the previous form (one dense VᵀWV over all terms, sums by ``numpy.add.reduceat``):
        benchmarks/bench_barrier_hessian.py."""
        R = self.p.size
        if self.identity:
            self._add_identity_terms(W, g, H)
        if not R:
            return
        n = self._n_unit
        unit_rows, unit_values, rows = self._unit_rows, self._unit_values, self._spread_rows
        Y = np.empty((self.k, R))                      # W v for every term's vector v, in ``_order``
        Y[:, :n] = np.take(W, unit_rows, axis=1) * unit_values
        Y[:, n:] = np.take(W, rows, axis=1) @ self._spread_V
        T = np.empty((R, R))
        T[:n, :n] = np.take(np.take(W, unit_rows, axis=0), unit_rows, axis=1)
        T[:n, :n] *= unit_values[:, None] * unit_values[None, :]
        T[:n, n:] = np.take(Y[:, n:], unit_rows, axis=0) * unit_values[:, None]
        T[n:, :n] = T[:n, n:].T
        T[n:, n:] = self._spread_V.T @ np.take(Y[:, n:], rows, axis=0)
        W_pivots = np.take(W, self._pivots, axis=0)   # R × k: S⁻¹'s rows at the terms' pivots
        T *= np.take(W_pivots, self._pivots, axis=1)
        G = np.take(Y, self._pivots, axis=0)           # G[a, b] = (W v_b)_{p_a}
        block = 256  # G ∘ Gᵀ by row blocks: the strided transpose read whole is ~2× slower (measured, R = 3 459)
        for i in range(0, R, block):
            T[i:i + block] += G[i:i + block] * np.ascontiguousarray(G[:, i:i + block].T)
        sums = self._run_sums
        g_runs = sums @ (2.0 * np.diagonal(G))
        H_runs = sums @ np.ascontiguousarray((sums @ T).T)   # T is symmetric: (SᵀT)ᵀ = T S
        H_runs *= 2.0
        if self._variable_block is not None:
            g[self._variable_block] += g_runs
            H[self._variable_block, self._variable_block] += H_runs
        else:
            g[self.variables] += g_runs
            H[np.ix_(self.variables, self.variables)] += H_runs
        if self.identity:   # tr(W F_i W cI) = c·tr(W² F_i) = c Σ_a 2 (W W v_a)_{p_a} over F_i's terms a
            cross = 2.0 * (sums @ np.einsum("al,la->a", W_pivots, Y))
            for j, c in self.identity:
                H[j, self.variables] += c * cross
                H[self.variables, j] += c * cross

    def _add_identity_terms(self, W: np.ndarray, g: np.ndarray, H: np.ndarray) -> None:
        """The gradient and Hessian entries among the variables whose F_j = c_j·I: c_j·tr W and c_i c_j·tr W²."""
        trace, trace_sq = float(np.trace(W)), float(np.sum(W * W))   # W symmetric: tr W² = ‖W‖_F²
        for i, ci in self.identity:
            g[i] += ci * trace
            for j, cj in self.identity:
                H[i, j] += ci * cj * trace_sq


class _Conic:
    """min cᵀx s.t. b − Ax ∈ ℝ₊ˡ × 𝕊₊^{k₁} × …; the barrier, its gradient and Hessian."""

    def __init__(self, c, A, b, nonneg: int, psd_sizes):
        self.c = np.asarray(c, dtype=np.float64)
        A = sp.csr_matrix(A, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        self.m = A.shape[1]
        self.A_lp, self.b_lp = A[:nonneg], b[:nonneg]
        self.cones = []
        row = nonneg
        for k in psd_sizes:
            size = k * (k + 1) // 2
            self.cones.append(_PsdCone(k, A[row:row + size].tocsc(), b[row:row + size]))
            row += size
        if row != A.shape[0]:
            raise BarrierUnsupported("rows left over after the nonnegative and PSD cones")
        self.nu = nonneg + sum(psd_sizes)

    def value(self, x):
        """Barrier value −Σ log s − Σ log det S, or None when x is not strictly inside the cone."""
        s = self.b_lp - self.A_lp @ x
        if np.any(s <= 0) or not np.all(np.isfinite(s)):
            return None, None
        val = -float(np.sum(np.log(s)))
        chols = []
        for cone in self.cones:
            S = cone.matrix(x)
            try:
                L = sla.cholesky(S, lower=True, check_finite=True)
            except (np.linalg.LinAlgError, ValueError):
                return None, None
            val -= 2.0 * float(np.sum(np.log(np.diag(L))))
            chols.append(L)
        return val, (s, chols)

    def grad_hess(self, x, cache):
        s, chols = cache
        inv_s = 1.0 / s
        g = np.array(self.A_lp.T @ inv_s, dtype=np.float64)
        Als = sp.diags(inv_s) @ self.A_lp
        H = (Als.T @ Als).toarray()
        for cone, L in zip(self.cones, chols):
            W = sla.cho_solve((L, True), np.eye(cone.k))
            W = 0.5 * (W + W.T)
            cone.add_grad_hess(W, g, H)
        return g, H

    def min_eig(self, x) -> float:
        s = self.b_lp - self.A_lp @ x
        vals = [float(s.min())] if s.size else []
        vals += [float(np.linalg.eigvalsh(cone.matrix(x))[0]) for cone in self.cones]
        return min(vals) if vals else np.inf


def _newton_solve(H, g):
    scale = max(float(np.max(np.abs(np.diag(H)))), 1e-300)
    reg = 0.0
    for _ in range(8):
        try:
            L = sla.cho_factor(H + reg * np.eye(H.shape[0]), lower=True, check_finite=False)
            dx = -sla.cho_solve(L, g, check_finite=False)
            if np.all(np.isfinite(dx)):
                return dx
        except (np.linalg.LinAlgError, ValueError):
            pass
        reg = scale * (1e-14 if reg == 0.0 else 100.0 * reg / scale)
    return -np.linalg.lstsq(H, g, rcond=None)[0]


def _center(prob: _Conic, x, tau, budget, stop=None, tol=1e-6):
    """Damped Newton on τcᵀx + φ(x) from the strictly feasible x, the step extended where a full one is short.

    Returns (x, Newton steps, whether ``stop`` ended it, damped steps, extended steps, the last Hessian)."""
    phi, cache = prob.value(x)
    f = tau * float(prob.c @ x) + phi
    steps, short, extended, H = 0, 0, 0, None
    while steps < budget:
        g, H = prob.grad_hess(x, cache)
        g = tau * prob.c + g
        dx = _newton_solve(H, g)
        dec2 = -float(g @ dx)
        # λ²/2 is the decrease a full step predicts; below the rounding of f itself (large τ) no line search can see
        # it, and steps were accepted by chance: 34 steps of 225 at the last τ of a γ search, none of them a decrease
        if not np.isfinite(dec2) or dec2 / 2 <= max(tol, NEWTON_ROUNDING * np.finfo(float).eps * abs(f)):
            break
        step = 1.0
        while step > 1e-12:
            xn = x + step * dx
            phin, cachen = prob.value(xn)
            if phin is not None:
                fn = tau * float(prob.c @ xn) + phin
                if fn <= f - 0.25 * step * dec2:
                    break
            step *= 0.5
        else:
            break
        if step == 1.0 and dec2 > EXTEND_DECREMENT:
            step, xn, phin, cachen, fn = _extend(prob, tau, x, dx, xn, phin, cachen, fn)
            extended += step > 1.0
        x, phi, cache, f = xn, phin, cachen, fn
        steps += 1
        short += step < 1.0
        if stop is not None and stop(x):
            return x, steps, True, short, extended, H
    return x, steps, False, short, extended, H


def _extend(prob: _Conic, tau, x, dx, xn, phin, cachen, fn):
    """Double an accepted full Newton step while the objective keeps falling (at most ``EXTEND_MAX``×).

    Why: far from the centre along a direction where the barrier is logarithmic (a block of the certificate that must
    grow by orders of magnitude), a Newton step is limited to a fixed *factor* of growth; the decrement then stays
    near a constant and centring takes one Hessian per factor. Each doubling costs one Cholesky test, no Hessian;
    near the centre the first doubling already raises the objective and is refused."""
    step = 1.0
    while step < EXTEND_MAX:
        xt = x + 2.0 * step * dx
        phit, cachet = prob.value(xt)
        if phit is None:
            break
        ft = tau * float(prob.c @ xt) + phit
        if not ft < fn:
            break
        step, xn, phin, cachen, fn = 2.0 * step, xt, phit, cachet, ft
    return step, xn, phin, cachen, fn


@one_blas_thread   # 0.76× the time of the first rate probe on the shipped Q (benchmarks/bench_blas_threads.py)
def solve_conic(c, A, b, nonneg: int, psd_sizes, *, rtol: float = 1e-8, max_newton: int = 400,
                x0: Optional[np.ndarray] = None) -> BarrierResult:
    """Minimise cᵀx subject to b − Ax ∈ ℝ₊^``nonneg`` × 𝕊₊^k₁ × … (SCS's vectorisation of the PSD cones).

    Parameters
    ----------
    c, A, b : arrays
        The problem data; A sparse or dense, shape (rows, m).
    nonneg : int
        Number of leading rows in the nonnegative cone.
    psd_sizes : sequence of int
        Sizes of the PSD cones that follow, in order.
    rtol : float
        Stop when the duality-gap bound ν/τ is below ``rtol``·max(1, |cᵀx|).
    max_newton : int
        Newton steps in all, both phases.
    x0 : array, optional
        Starting point (need not be feasible).

    Returns
    -------
    BarrierResult

    Examples
    --------
    Smallest t with [[t, 1], [1, t]] ⪰ 0 (t = 1), as vectorised for SCS:

    >>> import numpy as np
    >>> res = solve_conic([1.0], np.array([[-1.0], [0.0], [-1.0]]), np.array([0.0, np.sqrt(2) * 1.0, 0.0]),
    ...                   0, [2])
    >>> res.status, round(res.objective, 6)
    ('optimal', 1.0)
    """
    t0 = time.perf_counter()
    prob = _Conic(c, A, b, nonneg, list(psd_sizes))
    m = prob.m
    x = np.zeros(m) if x0 is None else np.asarray(x0, dtype=np.float64).copy()
    feasibility = not np.any(prob.c)
    steps, history = 0, []
    # Phase I on (x, t): min t, b − Ax + t·e ∈ K (e the identity of each cone), its trace bounded.
    t_start = max(0.0, -prob.min_eig(x)) + 1.0
    phase1_t = None
    if feasibility or t_start > 1.0 or prob.value(x)[0] is None:
        factor = PHASE1_TRACE_FACTOR if x0 is None else PHASE1_WARM_TRACE_FACTOR
        A1, b1, c1 = _phase_one_data(prob, A, b, x, t_start, factor)
        p1 = _Conic(c1, A1, b1, nonneg + 2, list(psd_sizes))
        z = np.concatenate([x, [t_start]])
        tau = (1.0 if feasibility else PHASE1_TAU_SCALE) / max(1.0, t_start)
        status = None
        while steps < max_newton:
            z, k, hit, short, ext, _ = _center(p1, z, tau, max_newton - steps,
                                            stop=(lambda zz: zz[-1] < 0.0) if not feasibility else None)
            steps += k
            t = float(z[-1])
            gap = p1.nu / tau
            history.append({"phase": 1, "tau": tau, "newton": k, "damped": short, "extended": ext, "t": t})
            if hit or (t < 0 and (not feasibility or gap <= PHASE1_RELATIVE_GAP * abs(t))):
                break
            if t - gap > 0:
                status = "infeasible"
                break
            if gap < 1e-13 * max(1.0, abs(t)):
                break
            tau *= TAU_FACTOR
        phase1_t = float(z[-1])
        x = z[:-1]
        if status == "infeasible" or phase1_t >= 0:
            return BarrierResult(status or "inaccurate", None, None, None, steps, phase1_t,
                                 time.perf_counter() - t0, history)
        if feasibility:
            return BarrierResult("optimal", x, 0.0, 0.0, steps, phase1_t, time.perf_counter() - t0, history)
    # Phase II: the central path from the strictly feasible x.
    obj = float(prob.c @ x)
    tau = _first_tau(prob, x, obj)
    while True:
        x, k, _, short, ext, H = _center(prob, x, tau, max_newton - steps)
        steps += k
        obj = float(prob.c @ x)
        gap = prob.nu / tau
        history.append({"phase": 2, "tau": tau, "newton": k, "damped": short, "extended": ext, "objective": obj})
        if gap <= rtol * max(1.0, abs(obj)):
            return BarrierResult("optimal", x, obj, gap, steps, phase1_t, time.perf_counter() - t0, history)
        if steps >= max_newton:
            return BarrierResult("iteration_limit", x, obj, gap, steps, phase1_t, time.perf_counter() - t0, history)
        x = _predict(prob, x, tau, TAU_FACTOR * tau, H)
        tau *= TAU_FACTOR


def _predict(prob: _Conic, x, tau, tau_next, H):
    """Step along the central path's tangent, dx/dτ = −H⁻¹c, towards x(τ_next), halved until it is strictly
    feasible and lowers the next centering's objective; x itself when none does. Without it the first Newton
    steps after τ × 20 were damped to 1/32 (measured, LMI size 211)."""
    if H is None:
        return x
    d = _newton_solve(H, prob.c)  # −H⁻¹c
    phi = prob.value(x)[0]
    f = tau_next * float(prob.c @ x) + phi
    step = tau_next - tau
    for _ in range(30):
        xn = x + step * d
        phin = prob.value(xn)[0]
        if phin is not None and tau_next * float(prob.c @ xn) + phin < f:
            return xn
        step *= 0.5
    return x


def _first_tau(prob: _Conic, x, obj) -> float:
    """τ that brings x nearest to the central path, ‖τc + ∇φ(x)‖ in the Hessian's inverse norm least
    (Boyd & Vandenberghe §11.3.1): a phase I point far from the optimum gets a small τ, not ν/|cᵀx|."""
    _, cache = prob.value(x)
    g, H = prob.grad_hess(x, cache)
    Hc = _newton_solve(H, -prob.c)  # H⁻¹c
    Hg = _newton_solve(H, -g)       # H⁻¹g
    denom = float(prob.c @ Hc)
    tau = -float(prob.c @ Hg) / denom if denom > 0 else np.nan
    fallback = prob.nu / max(abs(obj), 1.0)
    return tau if np.isfinite(tau) and tau > 0 else fallback


def _phase_one_data(prob: _Conic, A, b, x, t_start, factor):
    """(A, b, c) of phase I in (x, t): the column −e for t, and two rows first: the trace bound
    eᵀ(b − Ax + t·e) ≤ R and a floor t ≥ −R (for an LMI whose slack can grow along e alone)."""
    A = sp.csr_matrix(A, dtype=np.float64)
    # e: the identity of each cone, vectorised (ones in the LP rows and on each PSD cone's diagonal)
    e = np.concatenate([np.ones(prob.b_lp.size)] + [(cone._r == cone._c).astype(np.float64) for cone in prob.cones])
    b = np.asarray(b, dtype=np.float64)
    nu = float(prob.nu)
    R = factor * max(1.0, float(e @ (b - A @ x)) + nu * t_start)
    A1 = sp.hstack([A, sp.csr_matrix(-e[:, None])]).tocsr()
    trace_row = sp.hstack([sp.csr_matrix(-(A.T @ e)[None, :]), sp.csr_matrix([[nu]])])
    floor = sp.csr_matrix(([-1.0], ([0], [prob.m])), shape=(1, prob.m + 1))
    A1 = sp.vstack([trace_row, floor, A1]).tocsr()
    b1 = np.concatenate([[R - float(e @ b), R], b])
    c1 = np.zeros(prob.m + 1)
    c1[-1] = 1.0
    return A1, b1, c1


def solve_problem(problem, *, rtol: float = 1e-8, max_newton: int = 400,
                  warm_start: Optional[dict] = None) -> BarrierResult:
    """Solve a cvxpy problem with :func:`solve_conic` and write its point into the problem's variables.

    The problem is compiled as for SCS; ``problem.status`` becomes 'optimal', 'infeasible' or
    'optimal_inaccurate' / 'solver_error' as the result says. Raises :class:`BarrierUnsupported` for
    cones other than nonnegative and PSD. ``warm_start``: a dict whose ``"x"`` (from an earlier solve of a
    problem with the same variables) is the starting point, and into which this solve's point is written.
    """
    import cvxpy as cp
    data, chain, inverse_data = problem.get_problem_data(cp.SCS)
    dims = data["dims"]
    if dims.zero or dims.exp or dims.soc or getattr(dims, "p3d", None):
        raise BarrierUnsupported("equality, second-order, exponential or power cones")
    x0 = None
    if warm_start is not None and np.shape(warm_start.get("x")) == (data["A"].shape[1],):
        x0 = warm_start["x"]
    res = solve_conic(data["c"], data["A"], data["b"], dims.nonneg, list(dims.psd), rtol=rtol,
                      max_newton=max_newton, x0=x0)
    if warm_start is not None and res.x is not None:
        warm_start["x"] = res.x
    # no conclusion from phase I is "infeasible, inaccurate" to cvxpy (no point), not an error that it raises
    code = {"optimal": 1, "iteration_limit": 2, "infeasible": -2, "inaccurate": -7}[res.status]
    x = res.x if res.x is not None else np.zeros(data["A"].shape[1])
    s = data["b"] - data["A"] @ x
    ms = 1000.0 * res.solve_time_s
    solution = {"x": x, "y": np.zeros(data["A"].shape[0]), "s": s,
                "info": {"status_val": code, "statusVal": code, "solve_time": ms, "solveTime": ms,
                         "setup_time": 0.0, "setupTime": 0.0, "iter": res.newton_steps,
                         "pobj": float(np.dot(data["c"], x))}}
    problem.unpack_results(solution, chain, inverse_data)
    return res
