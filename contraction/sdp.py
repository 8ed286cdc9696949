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

Badly scaled coordinates (a state in millimetres beside one in kilometres, a Jordan block with a large
off-diagonal) leave the solver a problem whose solution spans many orders of magnitude: it then reports
"infeasible" or fails for a model that contracts, or returns a loose Lipschitz bound. Neither contraction
nor the best Lipschitz bound of the LMI depends on the state's coordinates, nor on a positive scaling of
the hidden units (the multiplier Λ absorbs it), so the search can be solved in balanced coordinates
(:func:`balance_scaling`: powers of two, so the change of coordinates is exact) and its point mapped
back. The rigorous re-check, and the tightest γ, are computed in the balanced coordinates when the change
of coordinates is exact (checked bit for bit: every matrix entry and the certificate map back to the
model's own), which proves the same statement about the model itself; otherwise in the model's own
coordinates, where float64 rounding may cost the bound tightness.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from .lmi import _NAMES, CertificateCheck, ExplicitMatrices, as_matrices, check_certificate

__all__ = ["SDPResult", "search_contraction", "search_lipschitz", "best_contraction_rate", "tightest_gamma",
           "choose_solver", "clarabel_memory_estimate", "balance_scaling", "frequency_grid", "frequency_peak",
           "riccati_lipschitz", "SDPError"]

CLARABEL_MEMORY_LIMIT = 1.0e9  # bytes
# search_lipschitz asks SCS for 10⁻⁵ (its point is only a hint), but on 2 of 16 random RENs (LMI sizes 72, 88) that
# point failed the re-check outright; at 10⁻⁷ both verified, γ within 10⁻⁷ of Clarabel's, for 1.5× the time
# (benchmarks/bench_sdp_solvers.py, docs/benchmarks.md)
SCS_RETRY_EPS = 1e-7
# ... and the same retry where the point verifies but proves a γ more than this above the SDP's own optimum: 7.9 %
# on one of them (size 88; 10⁻⁷ closed it to 10⁻⁴). On the shipped Q (size 419) the gap is 0.09 %: no retry
SCS_RETRY_GAP = 0.01
# balance=None solves a model as given while every balancing scale lies within [1/16, 16]: so mild a
# scaling did not change what the solvers found, and the shipped certificates stay reproducible
AUTO_BALANCE_LIMIT = 16.0
# best_contraction_rate(method="centers") stops after this many probes whatever it gains (it gains about half the
# distance to the answer per probe: 9 probes from ᾱ = 1 to within 10⁻⁴ on a REN of LMI size 48, measured)
CENTERS_MAX_PROBES = 40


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
    checked_point: Optional[tuple] = field(default=None, repr=False)

    def __post_init__(self):
        # (matrices, P, λ) the check was made on: the model's own, or the same model and certificate in
        # exactly scaled coordinates (:func:`balance_scaling`), so that a further check (a sharper rate,
        # another γ) of this certificate can be made where this one was
        if self.checked_point is None and self.P is not None:
            self.checked_point = (None, self.P, self.multiplier)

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
    """``solver=None``: Clarabel where its memory estimate fits, the package's barrier method
    (:mod:`contraction.barrier`, ``"BARRIER"``) otherwise — faster than SCS there and at an interior-point
    method's accuracy (``benchmarks/bench_sdp_solvers.py``). SCS is the fallback where a barrier search of that
    default certifies nothing, and an option (``solver="SCS"``)."""
    import cvxpy as cp
    installed = set(cp.installed_solvers()) | {"BARRIER"}
    if solver is not None:
        solver = solver.upper()
        if solver not in installed:
            raise SDPError(f"solver {solver} is not installed (available: {', '.join(sorted(installed))})")
        return solver
    if "CLARABEL" in installed and clarabel_memory_estimate(psd_sizes) <= CLARABEL_MEMORY_LIMIT:
        return "CLARABEL"
    return "BARRIER"


def _with_fallback(search, solver: Optional[str]) -> SDPResult:
    """``search(solver)``; where the default chose the barrier method and its point certifies nothing, SCS
    searches once more and is kept if it certifies (``extra["fallback"]`` says what happened)."""
    res = search(solver)
    if solver is not None or res.solver != "BARRIER" or res.verified:
        return res
    import cvxpy as cp
    if "SCS" not in cp.installed_solvers():
        return res
    alt = search("SCS")
    note = {"from": "BARRIER", "status": res.status, "to": "SCS", "verified": bool(alt.verified)}
    kept = alt if alt.verified else res
    kept.extra["fallback"] = note
    kept.solve_time_s = res.solve_time_s + alt.solve_time_s
    return kept


def _solve(problem, solver: str, verbose: bool, scs_eps: float, warm_start: Optional[dict] = None):
    import cvxpy as cp
    kwargs = {"verbose": verbose}
    if solver == "SCS":
        kwargs.update(eps_abs=scs_eps, eps_rel=scs_eps, max_iters=200_000)
    t0 = time.perf_counter()
    if solver == "BARRIER":
        from .barrier import BarrierUnsupported, solve_problem
        try:
            solve_problem(problem, warm_start=warm_start)
        except BarrierUnsupported as exc:
            return f"solver_error: {exc}", time.perf_counter() - t0
        return str(problem.status), time.perf_counter() - t0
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


def balance_scaling(model, sweeps: int = 100):
    """Powers-of-two scales (t, s) of the state (n,) and hidden units (q,) that balance the model.

    The model in the coordinates x = diag(t) x̃, w = diag(s) w̃, v = diag(s) ṽ has the same incremental
    properties (contraction at every rate; the Lipschitz bound from u to y): the slope restriction of σ to
    [0, 1] survives the scaling w̃ = s⁻¹σ(s ṽ). The scales balance, by Osborne's iteration, each state's
    and hidden unit's row of [[A, B1, B2], [C1, D11, D12]] (what drives it, inputs included) against its
    column of [[A, B1], [C1, D11], [C2, D21]] (what it drives, outputs included), in the 2-norm and
    without the diagonal; u and y keep their units, since the Lipschitz bound depends on them.

    Returns
    -------
    t, s : ndarray
        Positive powers of two, so that every scaled matrix entry is exact (barring overflow).

    Examples
    --------
    >>> import numpy as np
    >>> z = lambda r, c: np.zeros((r, c))
    >>> jordan = dict(A=np.array([[0.9, 1e4], [0.0, 0.9]]), B1=z(2, 0), B2=np.ones((2, 1)), C1=z(0, 2),
    ...               D11=z(0, 0), D12=z(0, 1), C2=np.ones((1, 2)), D21=z(1, 0), D22=z(1, 1))
    >>> t, s = balance_scaling(jordan)
    >>> float(t[0] / t[1]) >= 64, s.shape
    (True, (0,))
    """
    M = as_matrices(model)
    n, q = M.n, M.q
    k = n + q
    if k == 0:
        return np.ones(0), np.ones(0)
    inner = np.block([[M.A, M.B1], [M.C1, M.D11]])      # (k, k): state and hidden to state and hidden
    drive = np.vstack([M.B2, M.D12]) if M.m else np.zeros((k, 0))   # (k, m): inputs to them
    read = np.hstack([M.C2, M.D21]) if M.p else np.zeros((0, k))    # (p, k): them to outputs
    if not all(np.all(np.isfinite(a)) for a in (inner, drive, read)):
        return np.ones(n), np.ones(q)
    inner2 = inner ** 2
    np.fill_diagonal(inner2, 0.0)
    drive2, read2 = (drive ** 2).sum(1), (read ** 2).sum(0)
    log_d = np.zeros(k)                        # d = 2^log_d; scaled inner entry (i, j) is inner_ij d_j / d_i
    for _ in range(sweeps):
        changed = False
        for i in range(k):
            d2 = np.exp2(2.0 * log_d)
            row = (inner2[i] * d2).sum() / d2[i] + drive2[i] / d2[i]
            col = (inner2[:, i] / d2).sum() * d2[i] + read2[i] * d2[i]
            if row <= 0.0 or col <= 0.0:
                continue          # a unit that drives or reads nothing: any scale balances it
            # multiplying d_i by f divides the row's squares by f² and multiplies the column's by f²
            step = np.round(0.25 * np.log2(row / col))
            if step != 0.0:
                log_d[i] += step
                changed = True
        if not changed:
            break
    d = np.exp2(log_d)
    return d[:n].copy(), d[n:].copy()


def _balanced(M, balance):
    """``(M̃, (t, s))`` for ``balance`` True / False / None (None: only if a scale lies outside
    [1/16, 16], :data:`AUTO_BALANCE_LIMIT`); ``(M, None)`` when the model is solved as given."""
    if balance is False:
        return M, None
    t, s = balance_scaling(M)
    d = np.concatenate([t, s])
    if d.size == 0 or np.all(d == 1.0) or (balance is None and np.all(np.abs(np.log2(d)) <= np.log2(AUTO_BALANCE_LIMIT))):
        return M, None
    Mb = _exactly_rescaled(M, t, s)
    return (M, None) if Mb is None else (Mb, (t, s))


def _in_coordinates(M, t, s, b=1.0):
    """The model in the coordinates x = diag(t) x̃, w = diag(s) w̃ and with output ỹ = b·y."""
    return ExplicitMatrices(A=M.A * t[None, :] / t[:, None], B1=M.B1 * s[None, :] / t[:, None],
                            B2=M.B2 / t[:, None], C1=M.C1 * t[None, :] / s[:, None],
                            D11=M.D11 * s[None, :] / s[:, None], D12=M.D12 / s[:, None], C2=M.C2 * t[None, :] * b,
                            D21=M.D21 * s[None, :] * b, D22=M.D22 * b)


def _exactly_rescaled(M, t, s, b=1.0):
    """:func:`_in_coordinates` for powers of two, or None where an entry under- or overflowed (the scaled
    model would then be another model): checked by mapping every entry back, bit for bit."""
    scaled = _in_coordinates(M, t, s, b)
    back = _in_coordinates(scaled, 1.0 / t, 1.0 / s, 1.0 / b)
    return scaled if all(np.array_equal(getattr(back, k), getattr(M, k)) for k in _NAMES) else None


def _balance_note(scaling, checked_balanced: Optional[bool] = None) -> dict:
    """What the result's JSON says of the coordinates: ``checked_balanced`` None when nothing was checked."""
    if scaling is None:
        return {"balanced": False}
    d = np.concatenate(scaling)
    note = {"balanced": True, "balance_range": [float(d.min()), float(d.max())]}
    if checked_balanced is not None:
        note["checked_in"] = ("balanced coordinates (powers of two: model and certificate map back bit for bit)"
                              if checked_balanced else "the model's coordinates")
    return note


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
                       verbose: bool = False, scs_eps: float = 1e-7, balance: Optional[bool] = None,
                       warm_start: Optional[dict] = None) -> SDPResult:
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
    balance : bool, optional
        Solve in balanced coordinates (:func:`balance_scaling`) and map the point back: ``True`` always,
        ``False`` never, ``None`` (default) when a balancing scale lies outside [1/16, 16].
        The re-check runs in the balanced coordinates when model and certificate map back bit for bit, else
        in the model's own; ``extra["balanced"]`` and ``extra["checked_in"]`` say which.
    warm_start : dict, optional
        For ``solver="BARRIER"``: a dict it starts from (key ``"x"``, the solver's variable vector) and writes
        its point to. Pass one dict to successive searches of one model, as :func:`best_contraction_rate` does;
        a vector of another length is ignored. The start only saves Newton steps; the point is re-checked.

    Examples
    --------
    >>> import numpy as np
    >>> z = lambda r, c: np.zeros((r, c))
    >>> lin = dict(A=np.array([[0.5]]), B1=z(1, 0), B2=np.ones((1, 1)), C1=z(0, 1), D11=z(0, 0),
    ...            D12=z(0, 1), C2=np.ones((1, 1)), D21=z(1, 0), D22=z(1, 1))
    >>> search_contraction(lin, 0.9).verified
    True

    A contracting Jordan block whose metric spans eight orders of magnitude:

    >>> jordan = dict(lin, A=np.array([[0.9, 1e4], [0.0, 0.9]]), B2=np.ones((2, 1)), C1=z(0, 2),
    ...               C2=np.ones((1, 2)), B1=z(2, 0))
    >>> search_contraction(jordan, balance=False).verified, search_contraction(jordan).verified
    (False, True)
    """
    return _with_fallback(lambda s: _search_contraction_once(model, alpha_bar, s, margin, verbose, scs_eps, balance,
                                                             warm_start), solver)


def _search_contraction_once(model, alpha_bar, solver, margin, verbose, scs_eps, balance, warm_start) -> SDPResult:
    """One solve of :func:`search_contraction` with one solver."""
    import cvxpy as cp
    model_matrices = as_matrices(model)
    M, scaling = _balanced(model_matrices, balance)
    n, q = M.n, M.q
    k = 2 * n + q
    chosen = choose_solver([k], solver)
    if n == 0 and q == 0:
        return _finish(model_matrices, np.zeros((0, 0)), np.zeros(0), alpha_bar, None, chosen, "trivial", 0.0,
                       _balance_note(None))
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
    status, dt = _solve(prob, chosen, verbose, scs_eps, warm_start)
    return _recover(model_matrices, M, scaling, E, Pc, lam, alpha_bar, None, chosen, status, dt)


def _recover(M, Mb, scaling, E, Pc, lam, alpha_bar, gamma, solver, status, dt, extra=None):
    """The solver's point (in the coordinates of ``Mb``, ``scaling`` (t, s) from the model's, or None)
    mapped back to the model's own coordinates, and re-checked: in the balanced coordinates when the
    certificate maps back exactly, else in the model's."""
    n, q = M.n, M.q
    extra = {**_balance_note(scaling), **(extra or {})}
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
    P = 0.5 * (P + P.T)
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(lv))):
        return SDPResult(False, None, None, alpha_bar, gamma, solver, status, dt, extra=extra)
    if scaling is None:
        return _finish(M, P, lv, alpha_bar, gamma, solver, status, dt, extra)
    # x̃ = x / t: the metric x̃ᵀP̃x̃ is xᵀ(P̃ / (t tᵀ))x, and Λ̃ = SΛS (w = s w̃)
    t, s = scaling
    P_model, lam_model = P / t[:, None] / t[None, :], lv / s ** 2
    exact = (np.array_equal(P_model * t[:, None] * t[None, :], P) and np.array_equal(lam_model * s ** 2, lv)
             and np.all(np.isfinite(P_model)) and np.all(np.isfinite(lam_model)))
    if not exact:
        extra.update(_balance_note(scaling, checked_balanced=False))
        return _finish(M, P_model, lam_model, alpha_bar, gamma, solver, status, dt, extra)
    extra.update(_balance_note(scaling, checked_balanced=True))
    return _finish(Mb, P, lv, alpha_bar, gamma, solver, status, dt, extra, model_point=(P_model, lam_model))


def _finish(M, P, lam, alpha_bar, gamma, solver, status, dt, extra=None, model_point=None):
    """Check (P, λ) on the matrices ``M``; ``model_point`` is the same certificate in the model's own
    coordinates when ``M`` is the model in exactly scaled ones."""
    chk = check_certificate(M, P, lam, alpha_bar, gamma=gamma)
    if model_point is None:
        return SDPResult(chk.verified, P, lam, alpha_bar, gamma, solver, status, dt, chk, extra or {})
    return SDPResult(chk.verified, *model_point, alpha_bar, gamma, solver, status, dt, chk, extra or {},
                     checked_point=(M, P, lam))


def search_lipschitz(model, gamma: Optional[float] = None, alpha_bar: float = 1.0, *, solver: Optional[str] = None,
                     margin: float = 1e-7, verbose: bool = False, scs_eps: float = 1e-5,
                     balance: Optional[bool] = None) -> SDPResult:
    """Certify a Lipschitz bound: the smallest γ (``gamma=None``) or a given one.

    Implicit Schur form, jointly linear in (E, 𝒫, λ, γ), size 2n+q+m+p::

        [[K_γ,  C_yᵀ,  (EG)ᵀ],
         [C_y,  γI,    0    ],   ⪰ margin·I,   K_γ = [[E+Eᵀ−𝒫/ᾱ², −C1ᵀΛ, 0], [−ΛC1, W, −ΛD12], [0, −D12ᵀΛ, γI]]
         [EG,   0,     𝒫    ]]

    The SDP is solved to a loose tolerance (its point is a hint); the returned γ is then the
    smallest value at which the recovered (P, λ) passes the rigorous explicit check
    (:func:`tightest_gamma`), so solver inaccuracy costs tightness, never soundness. ``balance`` as in
    :func:`search_contraction`: the SDP in balanced coordinates, the check there or in the model's own.

    A gain far from 1 makes the γI and I/γ blocks ill-conditioned however the state is scaled: a large one
    defeats the solver, a small one is swamped by the margin the SDP asks for (a bound 40× loose at
    γ ≈ 2·10⁻⁸, measured). So where the gain of the model's linearisation at the origin lies outside
    [1/16, 16] (``balance`` not False), the search runs with the output in other units, ỹ = b·y, b the power
    of two nearest the inverse of that gain: a bound γ̃ checked for ỹ is the bound γ̃ / b for y, exactly
    (``extra["output_scale"]`` = b; the check's own γ is γ̃). If that search fails, the model is searched
    as given.

    With SCS, a point that fails the re-check, or proves a γ more than ``SCS_RETRY_GAP`` = 1 % above the SDP's
    own, is searched once more at the tolerance ``SCS_RETRY_EPS`` = 10⁻⁷, and the smaller verified γ kept
    (``extra["scs_retry"]``: why, both tries' γ, which was kept; ``solve_time_s`` is both tries').
    """
    model_matrices = as_matrices(model)
    b = None if balance is False else _output_normaliser(model_matrices)
    scaled = None if b is None else _exactly_rescaled(model_matrices, np.ones(model_matrices.n),
                                                       np.ones(model_matrices.q), b)
    if scaled is not None:
        res = _with_fallback(lambda s: _search_lipschitz(scaled, None if gamma is None else float(gamma) * b,
                                                         alpha_bar, s, margin, verbose, scs_eps, balance), solver)
        if res.verified:
            res.gamma = res.gamma / b            # exact: b is a power of two
            res.extra["output_scale"] = b
            where, P, lam = res.checked_point    # checked on the model with ỹ = b·y, whether balanced or not
            res.checked_point = (scaled if where is None else where, P, lam)
            if "sdp_gamma" in res.extra:
                res.extra["sdp_gamma"] /= b
            return res
    return _with_fallback(lambda s: _search_lipschitz(model_matrices, gamma, alpha_bar, s, margin, verbose, scs_eps,
                                                      balance), solver)


def _output_normaliser(M) -> Optional[float]:
    """The power of two nearest 1 / (peak gain of the model's linearisation at the origin, slope 1, else
    slope 0, on a frequency grid), or None when that gain is within [1/16, 16] or not finite."""
    n, q = M.n, M.q
    try:
        K = np.linalg.solve(np.eye(q) - M.D11, np.eye(q)) if q else np.zeros((0, 0))
        A, B, C, D = (M.A + M.B1 @ K @ M.C1, M.B2 + M.B1 @ K @ M.D12, M.C2 + M.D21 @ K @ M.C1,
                      M.D22 + M.D21 @ K @ M.D12)
        if n and max(abs(np.linalg.eigvals(A))) >= 1.0:
            A, B, C, D = M.A, M.B2, M.C2, M.D22
            if max(abs(np.linalg.eigvals(A))) >= 1.0:
                return None
        gain = frequency_peak(A, B, C, D, points=65)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.isfinite(gain) or gain <= 0.0 or 1 / AUTO_BALANCE_LIMIT <= gain <= AUTO_BALANCE_LIMIT:
        return None
    return float(np.exp2(-np.round(np.log2(gain))))


def riccati_lipschitz(model, lower: Optional[float] = None,
                      steps: tuple = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)) -> SDPResult:
    """Certify the ℓ2 gain of a linear system (a model with no hidden units) from the bounded-real Riccati equation.

    For x⁺ = A x + B u, y = C x + D u with A Schur and γ above its H∞ norm, the stabilising solution X of the
    discrete Riccati equation X = AᵀXA + CᵀC + εI + (AᵀXB + CᵀD)(γ²I − DᵀD − BᵀXB)⁻¹(BᵀXA + DᵀC) gives the
    Lipschitz LMI's P = X / γ with margin; no SDP is solved. γ is tried at ``lower`` · (1 + δ) for each δ of
    ``steps`` in turn (``lower``: the H∞ norm's lower bound, by default :func:`frequency_peak`), each P with the
    smallest γ at which it passes the rigorous check (:func:`tightest_gamma`), until one passes within 10⁻⁵ of
    the γ it was solved for; the smallest γ that passed is returned. Near a
    lightly damped pole, where the SDP's solvers stop several per cent above the norm (measured: 100.75 against
    a norm of 94.107 at spectral radius 0.99988), this lands within 10⁻⁵ of it.

    Returns an :class:`SDPResult` (``solver="riccati"``, ``extra["step"]`` = the δ used, ``extra["epsilon"]`` the
    margin ε, ``extra["margin_share"]`` the share of δ it costs at most); ``verified`` is False where no step passes
    (A not Schur, or a lower bound far below the norm), the model has hidden units, or no Riccati solution exists.
    ᾱ is 1.
    """
    from scipy.linalg import solve_discrete_are
    M = as_matrices(model)
    t0 = time.perf_counter()
    n, m = M.n, M.m
    lam = np.zeros(0)
    if M.q or n == 0 or not all(np.isfinite(X).all() for X in (M.A, M.B2, M.C2, M.D22)):
        return SDPResult(False, None, None, 1.0, None, "riccati", "not a linear system with a state", 0.0)
    A, B, C, D = M.A, M.B2, M.C2, M.D22
    if max(abs(np.linalg.eigvals(A))) >= 1.0:
        return SDPResult(False, None, None, 1.0, None, "riccati", "A is not Schur", 0.0)
    if lower is None:
        lower = frequency_peak(A, B, C, D)
    CtC = C.T @ C
    floor = max(float(lower), float(np.linalg.norm(D, 2)) if D.size else 0.0, 1e-300)
    # εI in the state block buys the strict margin the rounding-aware check needs, at a price: it adds an output
    # √ε·x, whose gain is √ε times the state's peak gain h from u. ε = c·δ·γ²/h² keeps the price at a share c of
    # the step δ. A fixed ε (10⁻⁹‖CᵀC‖) passed only 2.5 % above the norm on a pole at 0.999, and on one at 0.9999
    # (h far larger at DC) passed only 1.0001× above it, or left no Riccati solution (both measured)
    h = max(frequency_peak(A, B, np.eye(n), np.zeros((n, m))), 1e-300)
    found = None
    for step in steps:
        g1 = floor * (1.0 + step)
        for share in (0.3, 0.03, 0.003):
            eps = share * step * (floor / h) * (floor / h)     # products, not **: inf on overflow, not an exception
            if not math.isfinite(eps) or not math.isfinite(g1 * g1):
                continue
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    X = solve_discrete_are(A, B, CtC + eps * np.eye(n), D.T @ D - g1 * g1 * np.eye(m),
                                           s=C.T @ D)
            except (np.linalg.LinAlgError, ValueError):
                continue
            if not np.isfinite(X).all():
                continue
            P = 0.5 * (X + X.T) / g1
            best = tightest_gamma(M, P, lam, 1.0, hint=g1, rtol=1e-6)   # each probe is cheap: no SDP
            if best is None or (found is not None and best >= found.gamma):
                continue
            res = _finish(M, P, lam, 1.0, best, "riccati", "solved", time.perf_counter() - t0,
                          {"step": step, "epsilon": eps, "margin_share": share, "lower": float(lower)})
            if res.verified:
                found = res
            if found is not None and found.gamma <= g1 * (1.0 + 1e-5):   # as tight as this step allows
                found.solve_time_s = time.perf_counter() - t0
                return found
    if found is not None:
        found.solve_time_s = time.perf_counter() - t0
        return found
    return SDPResult(False, None, None, 1.0, None, "riccati", "no step passed the check", time.perf_counter() - t0,
                     extra={"lower": float(lower)})


def frequency_grid(eigenvalues, points: int) -> np.ndarray:
    """``points`` frequencies evenly in [0, π] joined by the angles of a discrete-time system's eigenvalues (where
    lightly damped peaks sit), sorted and unique: where :func:`frequency_peak` and
    :func:`contraction.certificate_limits` look for a frequency response's largest gain."""
    return np.unique(np.concatenate([np.linspace(0.0, np.pi, points), np.abs(np.angle(np.asarray(eigenvalues)))]))


def frequency_peak(A, B, C, D, points: int = 513) -> float:
    """The largest singular value found of the frequency response C (zI − A)⁻¹ B + D of a discrete-time system on
    the unit circle: a grid of ``points`` frequencies in [0, π] joined by the angles of A's eigenvalues (where lightly
    damped peaks sit), the best four refined by a bounded scalar search between their neighbours. A lower bound on
    the H∞ norm (each value is the gain at some frequency); for A Schur."""
    from scipy.optimize import minimize_scalar
    A, B, C, D = (np.asarray(X, dtype=np.float64) for X in (A, B, C, D))
    n = A.shape[0]
    if n == 0:
        return float(np.linalg.norm(D, 2)) if D.size else 0.0
    eye = np.eye(n)

    def gain(w):
        w = np.atleast_1d(np.asarray(w, dtype=float))
        G = C[None] @ np.linalg.solve(np.exp(1j * w)[:, None, None] * eye[None] - A[None],
                                      np.broadcast_to(B, w.shape + B.shape)) + D[None]
        return np.linalg.norm(G, ord=2, axis=(1, 2))

    w = frequency_grid(np.linalg.eigvals(A), points)
    g = gain(w)
    best = float(g.max())
    for k in np.argsort(g)[-4:]:
        lo, hi = w[max(k - 1, 0)], w[min(k + 1, len(w) - 1)]
        if hi > lo:
            r = minimize_scalar(lambda x: -gain(x)[0], bounds=(lo, hi), method="bounded",
                                options={"xatol": 1e-12 * max(1.0, hi)})
            best = max(best, float(gain(r.x)[0]))
    return best


def _search_lipschitz(model_matrices, gamma, alpha_bar, solver, margin, verbose, scs_eps, balance) -> SDPResult:
    """One γ search of :func:`search_lipschitz` on ``model_matrices`` as they are, searched once more at SCS's
    tolerance ``SCS_RETRY_EPS`` when SCS's point fails the re-check or proves a γ more than ``SCS_RETRY_GAP``
    above the SDP's own (then the smaller verified γ of the two tries is kept)."""
    res = _search_lipschitz_once(model_matrices, gamma, alpha_bar, solver, margin, verbose, scs_eps, balance)
    if res.solver != "SCS" or scs_eps <= SCS_RETRY_EPS:
        return res
    if not res.verified:
        reason = "the point failed the re-check"
    elif gamma is None and res.gamma > res.extra.get("sdp_gamma", math.inf) * (1 + SCS_RETRY_GAP):
        reason = f"the point proves γ {res.gamma / res.extra['sdp_gamma'] - 1:.2%} above the SDP's"
    else:
        return res
    retry = _search_lipschitz_once(model_matrices, gamma, alpha_bar, res.solver, margin, verbose, SCS_RETRY_EPS,
                                   balance)
    kept = retry if retry.verified and (not res.verified or retry.gamma < res.gamma) else res
    kept.extra["scs_retry"] = {"reason": reason, "first_eps": scs_eps, "first_status": res.status,
                               "first_gamma": res.gamma if res.verified else None, "eps": SCS_RETRY_EPS,
                               "retry_gamma": retry.gamma if retry.verified else None,
                               "kept": "retry" if kept is retry else "first"}
    kept.solve_time_s = res.solve_time_s + retry.solve_time_s
    return kept


def _search_lipschitz_once(model_matrices, gamma, alpha_bar, solver, margin, verbose, scs_eps,
                           balance) -> SDPResult:
    """One SDP solve of :func:`_search_lipschitz` at one tolerance."""
    import cvxpy as cp
    M, scaling = _balanced(model_matrices, balance)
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
        return _recover(model_matrices, M, scaling, E, Pc, lam, alpha_bar, float(gamma), chosen, status, dt)
    gv = g.value
    if gv is None or not np.isfinite(gv):
        return SDPResult(False, None, None, alpha_bar, None, chosen, status, dt, extra=_balance_note(scaling))
    sdp_gamma = float(gv)
    # The SDP point is only a hint: with (P, λ) fixed, find the smallest γ the rigorous check accepts.
    res = _recover(model_matrices, M, scaling, E, Pc, lam, alpha_bar, None, chosen, status, dt,
                   extra={"sdp_gamma": sdp_gamma})
    if res.P is None:
        return res
    t0 = time.perf_counter()
    where, P_checked, lam_checked = res.checked_point
    where = model_matrices if where is None else where
    best = tightest_gamma(where, P_checked, lam_checked, alpha_bar, hint=sdp_gamma)
    if best is None:
        res.verified = False
        return res
    extra = {**{k: v for k, v in res.extra.items() if k != "sdp_gamma"}, "sdp_gamma": sdp_gamma,
             "refine_s": round(time.perf_counter() - t0, 3)}
    model_point = (res.P, res.multiplier) if where is not model_matrices else None
    return _finish(where, P_checked, lam_checked, alpha_bar, best, chosen, status, dt, extra, model_point)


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
                          verbose: bool = False, balance: Optional[bool] = None,
                          callback: Optional[Callable[[int, Optional[int], SDPResult], None]] = None,
                          method: Optional[str] = None, lower: Optional[float] = None) -> SDPResult:
    """Smallest certifiable ᾱ on (0, 1] (the problem is quasi-convex in ᾱ); each probe is verified.

    Parameters
    ----------
    model : Explicit, mapping of arrays, or ExplicitMatrices
    tol : float
        ``"bisection"``: width of the final bracket, so the returned ᾱ is within ``tol`` of the smallest one the
        solver certifies. ``"centers"``: it stops when a step gains less than ``tol``/4 (each step gains about
        half of what is left, so the rest is then about ``tol``/4; no lower end is proved).
    solver, margin, verbose, balance
        As in :func:`search_contraction`.
    callback : callable, optional
        ``callback(probe, probes, result)`` after each probe: its number (1-based), the number of probes the
        search makes (bisection: ``1 + ⌈log₂((1 − lower)/tol)⌉``, fewer when the first, ᾱ = 1, fails; centers:
        None, not known in advance) and its :class:`SDPResult` (``result.alpha_bar`` the rate probed,
        ``result.verified`` the re-check). For a progress display: at paper size (LMI size 320) a
        search takes minutes.
    lower : float, optional
        A rate below which no certificate exists, e.g. ``contraction.certificate_limits(model).rate_lower``: the
        bisection's bracket starts there instead of at 0, which saves the probes below it (infeasible ones, the
        slow kind for an interior-point solver). Ignored by ``"centers"``, which probes only feasible rates.
    method : {"bisection", "centers"}, optional
        ``"bisection"`` halves a bracket, probing rates on both sides of the answer. ``"centers"`` (the method
        of centres for this generalised eigenvalue problem) probes only rates a certificate already proves: each
        probe's point, the most interior one the barrier finds, is sharpened by :func:`contraction.sharpest_rate`
        with (P, Λ) fixed, and that rate is the next probe. Every probe is then feasible and starts from the last
        point, which suits the barrier method, whose infeasible probes near the boundary are its slow ones
        (paper size: 64–108 s each against 56 s for a first feasible one, measured). ``None``: centers with
        ``solver="BARRIER"``, bisection otherwise (SCS's and Clarabel's points are not central, so the sharpened
        rate gains little per step).

    Returns
    -------
    SDPResult
        The certificate of the smallest verified rate (or the failed ᾱ = 1 probe); ``extra["probes"]`` lists
        every probe as ``{"alpha_bar", "verified", "status", "wall_s"}``, ``extra["bisection_probes"]`` their
        number (under either method), ``extra["method"]`` the method and ``extra["total_solve_time_s"]`` the
        solvers' time.

    Examples
    --------
    >>> import torch, ren
    >>> net = ren.ContractingREN(1, 2, 4, 1, alpha_bar=0.9, seed=0, dtype=torch.float64)
    >>> seen = []
    >>> res = best_contraction_rate(net.explicit(torch.float64).detach(), tol=0.01,
    ...                             callback=lambda i, k, r: seen.append((i, k, r.verified)))
    >>> res.verified, res.alpha_bar < 0.9, len(seen), seen[0]   # built at 0.9; the SDP finds a sharper rate
    (True, True, 8, (1, 8, True))
    """
    return _with_fallback(lambda s: _best_contraction_rate(model, tol, s, margin, verbose, balance, callback, method,
                                                           lower), solver)


def _best_contraction_rate(model, tol, solver, margin, verbose, balance, callback, method, lower=None) -> SDPResult:
    """:func:`best_contraction_rate` with one solver."""
    chosen = choose_solver([2 * as_matrices(model).n + as_matrices(model).q], solver)
    method = method or ("centers" if chosen == "BARRIER" else "bisection")
    if method not in ("bisection", "centers"):
        raise SDPError(f"unknown method {method!r} (bisection or centers)")
    floor = 0.0 if lower is None or not np.isfinite(lower) else min(max(float(lower), 0.0), 1.0)
    width, steps = 1.0 - floor, 0
    while width > tol:
        width, steps = 0.5 * width, steps + 1
    planned = 1 + steps if method == "bisection" else None
    log = []
    warm = {}  # the barrier's point at one probe starts the next (same model, same variables)

    def probe(alpha):
        t0 = time.perf_counter()
        # the chosen solver by name: a probe the barrier cannot certify is an answer of the search, not a failure
        # to fall back from
        res = search_contraction(model, alpha, solver=chosen, margin=margin, verbose=verbose, balance=balance,
                                 warm_start=warm)
        log.append({"alpha_bar": alpha, "verified": bool(res.verified), "status": res.status,
                    "wall_s": round(time.perf_counter() - t0, 3)})
        if callback is not None:
            callback(len(log), planned if log[0]["verified"] else 1, res)
        return res

    best = probe(1.0)
    total = best.solve_time_s
    if best.verified and method == "centers":
        from .lmi import sharpest_rate
        while len(log) < CENTERS_MAX_PROBES:
            where, P, lam = best.checked_point
            nxt = sharpest_rate(model if where is None else where, P, lam, best.alpha_bar, decimals=6).alpha_bar
            if best.alpha_bar - nxt < 0.25 * tol:  # each step gains about half the rest: stop within ~tol/4
                break
            res = probe(nxt)
            total += res.solve_time_s
            if not res.verified:
                break
            best = res
    elif best.verified:
        lo, hi = floor, 1.0
        while hi - lo > tol:
            mid = 0.5 * (lo + hi)
            res = probe(mid)
            total += res.solve_time_s
            if res.verified:
                hi, best = mid, res
            else:
                lo = mid
    best.extra.update(bisection_probes=len(log), total_solve_time_s=total, probes=log, method=method,
                      bracket_floor=floor)
    return best
