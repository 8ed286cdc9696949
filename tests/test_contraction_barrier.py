"""contraction.barrier: the log-barrier method on problems whose answers are known, and on the package's LMIs
beside Clarabel."""
import numpy as np
import pytest
import scipy.sparse as sp
import torch
from hypothesis import given, settings, strategies as st

import ren
from contraction import barrier
from contraction.sdp import search_contraction, search_lipschitz


def _svec(S: np.ndarray) -> np.ndarray:
    """SCS's vectorisation: upper triangle row by row, off-diagonal entries × √2."""
    r, c = np.triu_indices(S.shape[0])
    return np.where(r == c, 1.0, np.sqrt(2.0)) * S[r, c]


def _lmax_problem(S: np.ndarray):
    """min t s.t. tI − S ⪰ 0: s = b − A t with b = −svec(S), A = −svec(I)."""
    k = S.shape[0]
    return np.array([1.0]), -_svec(np.eye(k))[:, None], -_svec(S)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 7), st.integers(0, 2 ** 31 - 1))
def test_largest_eigenvalue_is_found_to_the_gap_it_reports(k, seed):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((k, k)) * 10.0 ** rng.uniform(-2, 2)
    S = 0.5 * (X + X.T)
    res = barrier.solve_conic(*_lmax_problem(S), 0, [k])
    exact = float(np.linalg.eigvalsh(S)[-1])
    assert res.status == "optimal"
    # a strictly feasible point above the optimum by no more than the gap bound (and some rounding)
    assert exact < res.objective <= exact + res.gap_bound + 1e-9 * max(1.0, abs(exact))



@settings(max_examples=20, deadline=None)
@given(st.integers(2, 30), st.sampled_from([1e6, 1e9, 1e12]), st.integers(0, 2 ** 31 - 1))
def test_the_gap_it_reports_holds_where_the_objective_is_far_above_its_rounding(k, scale, seed):
    """At large τ·|cᵀx| a centring stops once the decrease a Newton step predicts is below the objective's rounding
    (``NEWTON_ROUNDING``): the point must still be strictly feasible and within the reported gap of the optimum."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((k, k)) * scale
    S = 0.5 * (X + X.T)
    res = barrier.solve_conic(*_lmax_problem(S), 0, [k])
    exact = float(np.linalg.eigvalsh(S)[-1])
    assert res.status == "optimal"
    assert exact < res.objective <= exact + res.gap_bound + 1e-9 * abs(exact)
    assert res.gap_bound <= 1e-8 * max(1.0, abs(res.objective))

@settings(max_examples=25, deadline=None)
@given(st.integers(2, 9), st.integers(1, 4), st.floats(0.05, 0.6), st.booleans(), st.integers(0, 2 ** 31 - 1))
def test_low_rank_factors_rebuild_every_coefficient_matrix(k, m, density, with_identity, seed):
    """F_j = Σ_t (e_p bᵀ + b e_pᵀ) must equal mat(A_j) exactly whatever the sparsity pattern, diagonal included;
    a variable whose F_j = c·I (phase I's t) is kept as (j, c), with no terms."""
    rng = np.random.default_rng(seed)
    rows = k * (k + 1) // 2
    A = sp.random(rows, m, density=density, random_state=rng, data_rvs=rng.standard_normal).tocsc()
    if with_identity:
        A = sp.hstack([A, sp.csc_matrix(-2.5 * _svec(np.eye(k))[:, None])]).tocsc()
        m += 1
    b = rng.standard_normal(rows)
    cone = barrier._PsdCone(k, A, b)
    if with_identity:
        assert (m - 1, -2.5) in cone.identity
    r, c = np.triu_indices(k)
    for j in range(m):
        F = np.zeros((k, k))
        col = A[:, j].toarray().ravel() * np.where(r == c, 1.0, 1 / np.sqrt(2.0))
        F[r, c] = col
        F[c, r] = col
        rebuilt = sum((cj * np.eye(k) for i, cj in cone.identity if i == j), np.zeros((k, k)))
        assert not (any(i == j for i, _ in cone.identity) and np.any(cone.variables == j))   # one or the other
        run = np.flatnonzero(cone.variables == j)
        if run.size:
            start = cone.starts[run[0]]
            stop = cone.starts[run[0] + 1] if run[0] + 1 < len(cone.starts) else len(cone.p)
            for t in range(start, stop):
                e = np.zeros(k)
                e[cone.p[t]] = 1.0
                rebuilt += np.outer(e, cone.V[:, t]) + np.outer(cone.V[:, t], e)
        np.testing.assert_allclose(rebuilt, F, atol=1e-14)


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 9), st.integers(1, 6), st.floats(0.05, 0.9), st.integers(0, 2 ** 31 - 1))
def test_the_cones_hessian_is_the_trace_formula_for_every_run_of_terms(k, m, density, seed):
    """tr(W F_i W F_j) and tr(W F_j), formed from the dense F_j, whatever the number of terms each variable has
    (none, one, several): the rank-2 products and the sums over each variable's run of terms."""
    rng = np.random.default_rng(seed)
    r, c = np.triu_indices(k)
    A = sp.random(k * (k + 1) // 2, m, density=density, random_state=rng, data_rvs=rng.standard_normal).tocsc()
    cone = barrier._PsdCone(k, A, np.zeros(k * (k + 1) // 2))
    X = rng.standard_normal((k, k))
    W = X @ X.T + 0.1 * np.eye(k)
    F = []
    for j in range(m):
        Fj = np.zeros((k, k))
        col = A[:, j].toarray().ravel() * np.where(r == c, 1.0, 1 / np.sqrt(2.0))
        Fj[r, c] = col
        Fj[c, r] = col
        F.append(Fj)
    g, H = cone.grad_hess(W)
    scale = max(1.0, np.abs(H).max())
    for i in range(m):
        assert g[i] == pytest.approx(np.trace(W @ F[i]), abs=1e-12 * max(1.0, np.abs(g).max()))
        for j in range(m):
            assert H[i, j] == pytest.approx(np.trace(W @ F[i] @ W @ F[j]), abs=1e-12 * scale)



@settings(max_examples=40, deadline=None)
@given(st.integers(1, 8), st.lists(st.sampled_from(["empty", "entry", "diagonal", "row", "dense", "identity",
                                                    "uneven_diagonal"]), min_size=1, max_size=7),
       st.integers(0, 2 ** 31 - 1))
def test_the_cones_hessian_adds_the_trace_formula_whatever_kinds_of_terms_it_has(k, kinds, seed):
    """The Hessian takes single-entry terms by gathers, the others by a product over the rows they use, and c·I
    by traces: every mix of them (all of one kind, none of either, variables with no terms) must add exactly
    tr(W F_i W F_j) and tr(W F_j) to what ``g`` and ``H`` already hold, and nothing to the variables the cone does
    not have."""
    rng = np.random.default_rng(seed)
    r, c = np.triu_indices(k)
    rows = k * (k + 1) // 2
    m = len(kinds)
    A = np.zeros((rows, m))
    for j, kind in enumerate(kinds):
        if kind == "entry":          # one off-diagonal (or, for k = 1, diagonal) entry: a single-entry term
            A[rng.integers(rows), j] = rng.standard_normal()
        elif kind == "diagonal":     # several diagonal entries: one single-entry term each
            d = np.flatnonzero(r == c)
            A[rng.choice(d, size=rng.integers(1, d.size + 1), replace=False), j] = rng.standard_normal()
        elif kind == "row":          # a row and column of the LMI: one term whose vector spreads over rows
            p = rng.integers(k)
            sel = (r == p) | (c == p)
            A[sel, j] = rng.standard_normal(int(sel.sum()))
        elif kind == "dense":
            A[:, j] = rng.standard_normal(rows)
        elif kind == "identity":     # c·I: its Hessian entries by traces, no terms
            A[r == c, j] = rng.standard_normal()
        elif kind == "uneven_diagonal":   # the whole diagonal, not one value: terms, not c·I
            A[r == c, j] = rng.standard_normal() + np.arange(k)
    cone = barrier._PsdCone(k, sp.csc_matrix(A), np.zeros(rows))
    X = rng.standard_normal((k, k))
    W = X @ X.T + 0.1 * np.eye(k)
    F = []
    for j in range(m):
        Fj = np.zeros((k, k))
        col = A[:, j] * np.where(r == c, 1.0, 1 / np.sqrt(2.0))
        Fj[r, c] = col
        Fj[c, r] = col
        F.append(Fj)
    g0, H0 = rng.standard_normal(m), rng.standard_normal((m, m))
    g, H = g0.copy(), H0.copy()
    cone.add_grad_hess(W, g, H)
    g_exact = np.array([np.trace(W @ Fi) for Fi in F])
    H_exact = np.array([[np.trace(W @ Fi @ W @ Fj) for Fj in F] for Fi in F])
    scale = max(1.0, np.abs(H_exact).max())
    np.testing.assert_allclose(g - g0, g_exact, rtol=0, atol=1e-12 * max(1.0, np.abs(g_exact).max()))
    np.testing.assert_allclose(H - H0, H_exact, rtol=0, atol=1e-12 * scale)
    empty = [j for j, kind in enumerate(kinds) if kind == "empty"]
    assert np.array_equal(g[empty], g0[empty]) and np.array_equal(H[empty], H0[empty])
    assert np.array_equal(H[:, empty], H0[:, empty])

def test_gradient_and_hessian_match_finite_differences():
    rng = np.random.default_rng(3)
    k, m = 5, 4
    A = sp.random(k * (k + 1) // 2, m, density=0.4, random_state=rng, data_rvs=rng.standard_normal)
    b = _svec(np.eye(k) * 3.0)
    lp_A = rng.standard_normal((2, m))
    prob = barrier._Conic(np.zeros(m), sp.vstack([sp.csr_matrix(lp_A), A]), np.concatenate([[4.0, 4.0], b]),
                          2, [k])
    x = 0.05 * rng.standard_normal(m)
    phi, cache = prob.value(x)
    g, H = prob.grad_hess(x, cache)
    h = 1e-6
    for i in range(m):
        e = np.zeros(m)
        e[i] = h
        gp = prob.grad_hess(x + e, prob.value(x + e)[1])[0]
        gm = prob.grad_hess(x - e, prob.value(x - e)[1])[0]
        np.testing.assert_allclose((prob.value(x + e)[0] - prob.value(x - e)[0]) / (2 * h), g[i], rtol=1e-6)
        np.testing.assert_allclose((gp - gm) / (2 * h), H[:, i], rtol=1e-5, atol=1e-8)


def test_an_infeasible_lmi_is_reported_infeasible():
    # find x with diag(x, −x − 1) ⪰ 0: none exists
    A = -np.array([[1.0], [0.0], [-1.0]])
    b = np.array([0.0, 0.0, -1.0])
    res = barrier.solve_conic(np.zeros(1), A, b, 0, [2])
    assert res.status == "infeasible" and res.x is None


def test_a_feasibility_problem_ends_well_inside_its_cone():
    # x ⪰ 0 scalar cone, diag(x, 2 − x) ⪰ 0: phase I ends at t ≤ −floor/2 or at the most interior point
    A = -np.array([[1.0], [0.0], [-1.0]])
    b = np.array([0.0, 0.0, 2.0])
    res = barrier.solve_conic(np.zeros(1), A, b, 0, [2])
    assert res.status == "optimal"
    assert 0.4 < res.x[0] < 1.6


def test_other_cones_are_refused():
    import cvxpy as cp
    x = cp.Variable(2)
    prob = cp.Problem(cp.Minimize(cp.norm(x, 2)), [x[0] == 1])
    with pytest.raises(barrier.BarrierUnsupported):
        barrier.solve_problem(prob)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lipschitz_bound_matches_clarabel_and_verifies(seed):
    net = ren.LipschitzREN(3, 4, 10, 2, gamma=2.0, seed=seed, dtype=torch.float64)
    M = net.explicit(torch.float64).detach()
    ours = search_lipschitz(M, solver="BARRIER")
    ref = search_lipschitz(M, solver="CLARABEL")
    assert ours.verified and ref.verified
    assert ours.status == "optimal"
    assert abs(ours.extra["sdp_gamma"] / ref.extra["sdp_gamma"] - 1) < 1e-5
    assert ours.gamma <= 2.0 * (1 + 1e-4)   # the construction's own bound is feasible for the SDP


def test_contraction_probes_agree_with_clarabel_either_side_of_the_rate():
    net = ren.ContractingREN(2, 4, 8, 2, alpha_bar=0.9, seed=5, dtype=torch.float64)
    M = net.explicit(torch.float64).detach()
    assert search_contraction(M, 0.9, solver="BARRIER").verified
    # far below the spectral radius of A no metric exists; both solvers must say so
    rho = float(np.max(np.abs(np.linalg.eigvals(M.numpy()["A"]))))
    low = 0.5 * rho
    ours, ref = search_contraction(M, low, solver="BARRIER"), search_contraction(M, low, solver="CLARABEL")
    assert not ours.verified and not ref.verified
    assert ours.status == "infeasible"


def test_rate_bisection_with_warm_starts_finds_clarabels_rate():
    from contraction.sdp import best_contraction_rate
    net = ren.ContractingREN(2, 4, 8, 2, alpha_bar=0.95, seed=3, dtype=torch.float64)
    M = net.explicit(torch.float64).detach()
    ours = best_contraction_rate(M, tol=1e-2, solver="BARRIER", method="bisection")
    ref = best_contraction_rate(M, tol=1e-2, solver="CLARABEL")
    assert ours.verified and ref.verified and ref.extra["method"] == "bisection"
    assert abs(ours.alpha_bar - ref.alpha_bar) <= 1e-2 + 1e-12
    assert ours.check.verified and ours.alpha_bar < 0.95


@pytest.mark.parametrize("seed", [3, 4])
def test_method_of_centres_probes_only_proved_rates_and_ends_near_the_bisections(seed):
    from contraction.sdp import best_contraction_rate
    net = ren.ContractingREN(2, 4, 8, 2, alpha_bar=0.95, seed=seed, dtype=torch.float64)
    M = net.explicit(torch.float64).detach()
    seen = []
    ours = best_contraction_rate(M, tol=1e-3, solver="BARRIER", callback=lambda i, k, r: seen.append((i, k)))
    ref = best_contraction_rate(M, tol=1e-3, solver="CLARABEL")
    probes = ours.extra["probes"]
    assert ours.extra["method"] == "centers" and ours.verified and ours.check.verified
    assert all(p["verified"] for p in probes)          # every probe a rate the last certificate proved
    rates = [p["alpha_bar"] for p in probes]
    assert all(b < a for a, b in zip(rates, rates[1:]))
    assert ours.alpha_bar == rates[-1]
    assert seen == [(i + 1, None) for i in range(len(probes))]
    # the bisection's answer lies within tol of the solver's boundary; the centres' within about tol/4 of it
    assert ours.alpha_bar <= ref.alpha_bar + 1e-3


def test_an_unknown_rate_method_is_refused():
    from contraction.sdp import SDPError, best_contraction_rate
    net = ren.ContractingREN(1, 2, 2, 1, alpha_bar=0.9, seed=0, dtype=torch.float64)
    with pytest.raises(SDPError, match="unknown method"):
        best_contraction_rate(net.explicit(torch.float64).detach(), method="newton")


def test_a_warm_start_of_another_length_is_ignored_and_the_point_is_written_back():
    net = ren.ContractingREN(2, 3, 6, 2, alpha_bar=0.9, seed=1, dtype=torch.float64)
    M = net.explicit(torch.float64).detach()
    warm = {"x": np.ones(3)}
    assert search_contraction(M, 0.95, solver="BARRIER", warm_start=warm).verified
    assert warm["x"].shape != (3,)
    again = search_contraction(M, 0.93, solver="BARRIER", warm_start=warm)
    assert again.verified and again.status == "optimal"


@pytest.mark.parametrize("x0", [1e-6, 1e-3, 0.5, 3.0])
def test_extended_steps_reach_the_same_centre_in_fewer_newton_steps(x0, monkeypatch):
    """min x − log x from far below its centre x* = 1: a full Newton step at most doubles x (x ← 2x − x²), so plain
    Newton needs a step per doubling; doubling an accepted full step must get there in fewer, and to the same point.
    From above the centre (x0 = 3) the doubled step overshoots and must be refused, not taken."""
    prob = barrier._Conic([1.0], np.array([[-1.0]]), np.array([0.0]), 1, [])
    found = {}
    for extend_max in (1.0, barrier.EXTEND_MAX):
        monkeypatch.setattr(barrier, "EXTEND_MAX", extend_max)
        x, steps, _, _, extended, _ = barrier._center(prob, np.array([x0]), 1.0, 400, tol=1e-12)
        found[extend_max] = (float(x[0]), steps, extended)
    (x_plain, n_plain, e_plain), (x_ext, n_ext, e_ext) = found[1.0], found[barrier.EXTEND_MAX]
    assert e_plain == 0 and x_plain == pytest.approx(1.0, abs=1e-5) and x_ext == pytest.approx(1.0, abs=1e-5)
    if x0 < 1e-2:
        assert e_ext >= 1 and n_ext <= n_plain // 2
    else:
        assert n_ext <= n_plain
