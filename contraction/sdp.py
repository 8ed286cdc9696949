"""Certificate search by semidefinite programming (cvxpy), with rigorous re-verification.

For an explicit model with no certificate of its own (an ``.npz`` from another tool, or a model
whose closed-form certificate fails), search a metric in the *implicit* form — linear in
(E, 𝒫, λ), the LMI the REN parameterisation satisfies (size 2n+q for contraction)::

    [[E + Eᵀ − 𝒫/ᾱ²,  −C1ᵀΛ,   AᵀEᵀ ],
     [−ΛC1,            W,       B1ᵀEᵀ],   ⪰ margin·I,   𝒫 ⪰ I
     [EA,              EB1,     𝒫    ]]

and recover P = Eᵀ𝒫⁻¹E, which satisfies the explicit LMI (since ᾱ²Eᵀ𝒫⁻¹E ⪰ E + Eᵀ − 𝒫/ᾱ²).
This avoids P-sandwiches AᵀPA that blow up cvxpy's canonicalisation at paper size (measured
> 20 GB) and is what the verification notes measured fastest. Products with Λ are row scalings.

The returned (P, λ) is *always* re-checked with :func:`contraction.lmi.check_certificate`; a
solver status alone never certifies.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .lmi import CertificateCheck, as_matrices, check_certificate

__all__ = ["SDPResult", "search_contraction", "search_lipschitz", "best_contraction_rate", "tightest_gamma",
           "choose_solver", "clarabel_memory_estimate", "SDPError"]

CLARABEL_MEMORY_LIMIT = 1.0e9  # bytes


class SDPError(RuntimeError):
    """The SDP could not be set up or solved (no solver, solver failure)."""


@dataclass
class SDPResult:
    """Outcome of an SDP certificate search.

    ``verified`` is the rigorous float64 re-check of the returned point, never the solver status.
    """

    verified: bool
    P: Optional[np.ndarray]
    multiplier: Optional[np.ndarray]
    alpha_bar: float
    gamma: Optional[float]
    solver: str
    status: str
    solve_time_s: float
    check: Optional[CertificateCheck] = None
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        d = {"verified": self.verified, "alpha_bar": self.alpha_bar, "gamma": self.gamma,
             "solver": self.solver, "status": self.status, "solve_time_s": round(self.solve_time_s, 3)}
        if self.check is not None:
            d["contraction_margin"] = self.check.contraction.lambda_min
            if self.check.supply is not None:
                d["supply_margin"] = self.check.supply.lambda_min
        d.update(self.extra)
        return d


def clarabel_memory_estimate(psd_sizes) -> float:
    """Bytes Clarabel needs: it builds a dense block of size k(k+1)/2 squared per k×k PSD cone.

    Factor 7 fitted to a measurement (k = 136: 4.6 GB).
    """
    return float(sum(7 * 8 * (k * (k + 1) / 2) ** 2 for k in psd_sizes))


def choose_solver(psd_sizes, solver: Optional[str] = None) -> str:
    """``solver=None``: Clarabel where its memory estimate fits, SCS otherwise."""
    import cvxpy as cp
    installed = set(cp.installed_solvers())
    if solver is not None:
        solver = solver.upper()
        if solver not in installed:
            raise SDPError(f"solver {solver} is not installed (available: {', '.join(sorted(installed))})")
        return solver
    if "CLARABEL" in installed and clarabel_memory_estimate(psd_sizes) <= CLARABEL_MEMORY_LIMIT:
        return "CLARABEL"
    if "SCS" in installed:
        return "SCS"
    raise SDPError("no SDP solver available (install scs or clarabel)")


def _solve(problem, solver: str, verbose: bool, scs_eps: float):
    import cvxpy as cp
    kwargs = {"verbose": verbose}
    if solver == "SCS":
        kwargs.update(eps_abs=scs_eps, eps_rel=scs_eps, max_iters=200_000)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "inaccurate" is reported in the status instead
            problem.solve(solver=solver, **kwargs)
    except cp.error.SolverError as exc:
        return f"solver_error: {' '.join(str(exc).split())[:200]}", time.perf_counter() - t0
    return str(problem.status), time.perf_counter() - t0


def _row_scale(lam, M):
    """Λ·M = diag(λ) M as an elementwise product (never diag(lam) @ M: canonicalisation blows up)."""
    import cvxpy as cp
    q, k = M.shape
    if k == 0 or q == 0:
        return np.zeros((q, k))
    return cp.multiply(cp.reshape(lam, (q, 1), order="F") @ np.ones((1, k)), M)


def _data_scale(M) -> float:
    return max(1.0, max((float(np.abs(a).max(initial=0.0)) for a in
                         (M.A, M.B1, M.B2, M.C1, M.D11, M.D12, M.C2, M.D21, M.D22)), default=1.0))


def _implicit_blocks(M, E, Pc, lam, alpha_bar, with_input: bool):
    """The (x, w[, u]) blocks and EG of the implicit LMI."""
    import cvxpy as cp
    n, q, m = M.n, M.q, M.m
    LC1 = _row_scale(lam, M.C1)
    LD11 = _row_scale(lam, M.D11)
    W = 2 * cp.diag(lam) - LD11 - LD11.T if q > 0 else np.zeros((0, 0))
    top = E + E.T - Pc / alpha_bar ** 2
    rows = [[top, -LC1.T], [-LC1, W]]
    EG = [E @ M.A, E @ M.B1]
    if with_input:
        LD12 = _row_scale(lam, M.D12)
        rows[0].append(np.zeros((n, m)))
        rows[1].append(-LD12)
        rows.append([np.zeros((m, n)), -LD12.T, None])
        EG.append(E @ M.B2)
    return rows, EG


def search_contraction(model, alpha_bar: float = 1.0, *, solver: Optional[str] = None, margin: float = 1e-7,
                       verbose: bool = False, scs_eps: float = 1e-7) -> SDPResult:
    """Search (P, Λ) certifying contraction with rate ``alpha_bar``.

    Parameters
    ----------
    model : Explicit, mapping of arrays, or ExplicitMatrices
    alpha_bar : float
        Rate to certify, in (0, 1].
    solver : str, optional
        'CLARABEL' or 'SCS'; ``None`` chooses by Clarabel's memory estimate.
    margin : float
        The LMI is asked to be ⪰ margin·max(1, max|data|)·I (cvxpy has no strict inequalities).

    Examples
    --------
    >>> import numpy as np
    >>> z = lambda r, c: np.zeros((r, c))
    >>> lin = dict(A=np.array([[0.5]]), B1=z(1, 0), B2=np.ones((1, 1)), C1=z(0, 1), D11=z(0, 0),
    ...            D12=z(0, 1), C2=np.ones((1, 1)), D21=z(1, 0), D22=z(1, 1))
    >>> search_contraction(lin, 0.9).verified
    True
    """
    import cvxpy as cp
    M = as_matrices(model)
    n, q = M.n, M.q
    k = 2 * n + q
    chosen = choose_solver([k], solver)
    if n == 0 and q == 0:
        return _finish(M, np.zeros((0, 0)), np.zeros(0), alpha_bar, None, chosen, "trivial", 0.0)
    E = cp.Variable((n, n)) if n else np.zeros((0, 0))
    Pc = cp.Variable((n, n), symmetric=True) if n else np.zeros((0, 0))
    lam = cp.Variable(q) if q else np.zeros(0)
    rows, EG = _implicit_blocks(M, E, Pc, lam, alpha_bar, with_input=False)
    if n:
        L = cp.bmat([rows[0] + [EG[0].T], rows[1] + [EG[1].T], [EG[0], EG[1], Pc]])
    else:
        L = rows[1][1]
    s = margin * _data_scale(M)
    cons = [0.5 * (L + L.T) >> s * np.eye(k)]
    if n:
        cons.append(Pc >> np.eye(n))
    if q:
        cons.append(lam >= s)
    prob = cp.Problem(cp.Minimize(0), cons)
    status, dt = _solve(prob, chosen, verbose, scs_eps)
    return _recover(M, E, Pc, lam, alpha_bar, None, chosen, status, dt)


def _recover(M, E, Pc, lam, alpha_bar, gamma, solver, status, dt, extra=None):
    n, q = M.n, M.q
    try:
        Ev = np.asarray(E.value, dtype=np.float64) if n else np.zeros((0, 0))
        Pv = np.asarray(Pc.value, dtype=np.float64) if n else np.zeros((0, 0))
        lv = np.asarray(lam.value, dtype=np.float64).reshape(q) if q else np.zeros(0)
    except (TypeError, ValueError, AttributeError):
        return SDPResult(False, None, None, alpha_bar, gamma, solver, status, dt, extra=extra or {})
    if not (np.all(np.isfinite(Ev)) and np.all(np.isfinite(Pv)) and np.all(np.isfinite(lv))):
        return SDPResult(False, None, None, alpha_bar, gamma, solver, status, dt, extra=extra or {})
    Pv = 0.5 * (Pv + Pv.T)
    try:
        P = Ev.T @ np.linalg.solve(Pv, Ev) if n else Pv
    except np.linalg.LinAlgError:
        return SDPResult(False, None, None, alpha_bar, gamma, solver, status, dt, extra=extra or {})
    return _finish(M, 0.5 * (P + P.T), lv, alpha_bar, gamma, solver, status, dt, extra)


def _finish(M, P, lam, alpha_bar, gamma, solver, status, dt, extra=None):
    chk = check_certificate(M, P, lam, alpha_bar, gamma=gamma)
    return SDPResult(chk.verified, P, lam, alpha_bar, gamma, solver, status, dt, chk, extra or {})


def search_lipschitz(model, gamma: Optional[float] = None, alpha_bar: float = 1.0, *, solver: Optional[str] = None,
                     margin: float = 1e-7, verbose: bool = False, scs_eps: float = 1e-5) -> SDPResult:
    """Certify a Lipschitz bound: the smallest γ (``gamma=None``) or a given one.

    Implicit Schur form, jointly linear in (E, 𝒫, λ, γ), size 2n+q+m+p::

        [[K_γ,  C_yᵀ,  (EG)ᵀ],
         [C_y,  γI,    0    ],   ⪰ margin·I,   K_γ = [[E+Eᵀ−𝒫/ᾱ², −C1ᵀΛ, 0], [−ΛC1, W, −ΛD12], [0, −D12ᵀΛ, γI]]
         [EG,   0,     𝒫    ]]

    The SDP is solved to a loose tolerance (its point is a hint); the returned γ is then the
    smallest value at which the recovered (P, λ) passes the rigorous explicit check
    (:func:`tightest_gamma`), so solver inaccuracy costs tightness, never soundness.
    """
    import cvxpy as cp
    M = as_matrices(model)
    n, q, m, p = M.n, M.q, M.m, M.p
    k = 2 * n + q + m + p
    chosen = choose_solver([k], solver)
    E = cp.Variable((n, n)) if n else np.zeros((0, 0))
    Pc = cp.Variable((n, n), symmetric=True) if n else np.zeros((0, 0))
    lam = cp.Variable(q) if q else np.zeros(0)
    g = cp.Variable(nonneg=True) if gamma is None else float(gamma)
    rows, EG = _implicit_blocks(M, E, Pc, lam, alpha_bar, with_input=True)
    rows[2][2] = g * np.eye(m)
    Cy = [M.C2, M.D21, M.D22]
    EGl = [eg if n else np.zeros((0, c)) for eg, c in zip(EG, (n, q, m))]
    full = []
    sizes = (n, q, m)
    for i in range(3):
        full.append([rows[i][j] for j in range(3)] + [Cy[i].T, EGl[i].T])
    full.append(Cy + [g * np.eye(p), np.zeros((p, n))])
    full.append(EGl + [np.zeros((n, p)), Pc])
    # Remove zero-sized block rows/columns (n = 0 or q = 0).
    keep = [i for i, sz in enumerate(sizes + (p, n)) if sz > 0]
    L = cp.bmat([[full[i][j] for j in keep] for i in keep])
    s = margin * _data_scale(M)
    cons = [0.5 * (L + L.T) >> s * np.eye(k)]
    if q:
        cons.append(lam >= s)
    # No normalisation of 𝒫: the γ-blocks make the problem inhomogeneous and bounded (scaling
    # (E, 𝒫, λ) up eventually violates the u-block γI − B2ᵀPB2). Bounding trace 𝒫 instead left
    # SCS with primal residuals ~1 after 3000 iterations at paper size (measured).
    objective = cp.Minimize(g) if gamma is None else cp.Minimize(0)
    if gamma is not None and n:
        cons.append(Pc >> np.eye(n))
    prob = cp.Problem(objective, cons)
    status, dt = _solve(prob, chosen, verbose, scs_eps)
    if gamma is not None:
        return _recover(M, E, Pc, lam, alpha_bar, float(gamma), chosen, status, dt)
    gv = g.value
    if gv is None or not np.isfinite(gv):
        return SDPResult(False, None, None, alpha_bar, None, chosen, status, dt)
    sdp_gamma = float(gv)
    # The SDP point is only a hint: with (P, λ) fixed, find the smallest γ the rigorous check accepts.
    res = _recover(M, E, Pc, lam, alpha_bar, None, chosen, status, dt, extra={"sdp_gamma": sdp_gamma})
    if res.P is None:
        return res
    t0 = time.perf_counter()
    best = tightest_gamma(M, res.P, res.multiplier, alpha_bar, hint=sdp_gamma)
    if best is None:
        res.verified = False
        return res
    final = _finish(M, res.P, res.multiplier, alpha_bar, best, chosen, status, dt,
                    extra={"sdp_gamma": sdp_gamma, "refine_s": round(time.perf_counter() - t0, 3)})
    return final


def tightest_gamma(model, P, lam, alpha_bar: float = 1.0, hint: Optional[float] = None, rtol: float = 1e-4) -> Optional[float]:
    """Smallest γ (to relative ``rtol``) for which a fixed (P, λ) passes the rigorous Lipschitz check.

    The Lipschitz LMI is monotone in γ (its γ-dependent part γE_uᵀE_u − C_yᵀC_y/γ grows with γ),
    so bisection on log γ applies; each probe is one rigorous check. Returns None if even a very
    large γ fails (then (P, λ) does not certify any bound).
    """
    from .lmi import lipschitz_lmi
    M = as_matrices(model)

    def ok(g):
        return lipschitz_lmi(M, P, lam, g, alpha_bar).verify().verified

    hi = hint * 1.01 if hint and hint > 0 else 1.0
    tries = 0
    while not ok(hi):
        hi *= 4.0
        tries += 1
        if tries > 30:
            return None
    lo = hi / 4.0
    while ok(lo) and lo > 1e-12:
        hi, lo = lo, lo / 4.0
    while hi / lo - 1 > rtol:
        mid = math.sqrt(lo * hi)
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return hi


def best_contraction_rate(model, *, tol: float = 1e-3, solver: Optional[str] = None, margin: float = 1e-7,
                          verbose: bool = False) -> SDPResult:
    """Smallest certifiable ᾱ by bisection (the problem is quasi-convex in ᾱ); each probe is verified."""
    best = search_contraction(model, 1.0, solver=solver, margin=margin, verbose=verbose)
    if not best.verified:
        return best
    lo, hi = 0.0, 1.0
    probes = 1
    total = best.solve_time_s
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        res = search_contraction(model, mid, solver=solver, margin=margin, verbose=verbose)
        probes += 1
        total += res.solve_time_s
        if res.verified:
            hi, best = mid, res
        else:
            lo = mid
    best.extra.update(bisection_probes=probes, total_solve_time_s=total)
    return best
