"""SDP certificate search: finds certificates that exist, refuses where none can exist, re-verifies."""
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import ren
from contraction.lmi import as_matrices, check_certificate
from contraction.sdp import (balance_scaling, best_contraction_rate, choose_solver, clarabel_memory_estimate,
                             search_contraction, search_lipschitz)
from conftest import build, ren_specs


def _linear(A, B=None, C=None):
    n = A.shape[0]
    B = np.ones((n, 1)) if B is None else B
    C = np.ones((1, n)) if C is None else C
    z = lambda r, c: np.zeros((r, c))  # noqa: E731
    return dict(A=A, B1=z(n, 0), B2=B, C1=z(0, n), D11=z(0, 0), D12=z(0, B.shape[1]), C2=C, D21=z(C.shape[0], 0),
                D22=z(C.shape[0], B.shape[1]))


@settings(max_examples=10)
@given(ren_specs(max_dim=4, max_hidden=6))
def test_every_ren_type_is_certified_by_sdp(spec):
    model = build(spec)
    E = model.explicit(torch.float64).detach()
    res = search_contraction(E, spec["alpha_bar"])
    assert res.verified, res.summary()
    assert res.check.contraction.verified  # the re-check, not the status, is what counted


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sdp_gamma_is_at_most_the_prescribed_gamma(seed):
    gamma = 2.5
    model = ren.LipschitzREN(3, 4, 10, 2, gamma=gamma, seed=seed, dtype=torch.float64)
    res = search_lipschitz(model.explicit(torch.float64).detach())
    assert res.verified
    assert res.gamma <= gamma * (1 + 1e-3)


def test_perturbed_ren_is_not_certified():
    model = ren.ContractingREN(3, 4, 8, 2, seed=0)
    E = model.explicit(torch.float64).numpy()
    E["A"] = E["A"] + 1.5 * np.eye(4)
    for solver in ("CLARABEL", "SCS"):
        assert not search_contraction(E, 1.0, solver=solver).verified


@given(st.integers(1, 5), st.integers(0, 10 ** 6), st.floats(0.1, 0.95))
@settings(max_examples=10)
def test_linear_system_best_rate_is_its_spectral_radius(n, seed, rho):
    g = np.random.default_rng(seed)
    V = g.standard_normal((n, n)) + 3 * np.eye(n)
    A = V @ np.diag(rho * np.linspace(1.0, 0.3, n)) @ np.linalg.inv(V)
    res = best_contraction_rate(_linear(A), tol=1e-3)
    assert res.verified
    assert rho - 1e-9 <= res.alpha_bar <= rho + 5e-3


@given(st.integers(0, 10 ** 6), st.sampled_from([1e-2, 1e-3]), st.booleans())
@settings(max_examples=8, deadline=None)
def test_the_best_rate_is_the_smallest_probe_that_verified_and_every_probe_is_reported(seed, tol, perturb):
    model = ren.ContractingREN(2, 3, 6, 2, alpha_bar=0.9, seed=seed % 1000, dtype=torch.float64)
    M = model.explicit(torch.float64).numpy()
    if perturb:   # no longer the metric the parameterisation built in
        g = np.random.default_rng(seed)
        M = {k: v * (1.0 + 0.05 * g.standard_normal(v.shape)) for k, v in M.items()}
    seen = []
    res = best_contraction_rate(M, tol=tol, callback=lambda i, k, r: seen.append((i, k, r.alpha_bar, r.verified)))
    probes = res.extra["probes"]
    assert [(p["alpha_bar"], p["verified"]) for p in probes] == [(a, v) for _, _, a, v in seen]
    assert [i for i, _, _, _ in seen] == list(range(1, res.extra["bisection_probes"] + 1))
    if not res.verified:   # the ᾱ = 1 probe failed: nothing else was tried
        assert len(seen) == 1 and seen[0][1] == 1
        return
    assert all(k == len(seen) for _, k, _, _ in seen)   # the announced count is the count made
    verified = [a for _, _, a, v in seen if v]
    failed = [a for _, _, a, v in seen if not v]
    assert res.alpha_bar == min(verified)
    assert all(a < res.alpha_bar for a in failed)   # bisection: nothing below the answer verified
    assert not failed or res.alpha_bar - max(failed) <= tol
    assert check_certificate(M, res.P, res.multiplier, res.alpha_bar).verified   # the answer is a true certificate


@pytest.mark.parametrize("seed", [0, 1])
def test_a_bracket_started_at_the_lower_end_finds_the_same_rate_with_fewer_probes(seed):
    from contraction.limits import certificate_limits
    M = as_matrices(ren.LipschitzREN(2, 3, 8, 2, gamma=2.0, seed=seed, dtype=torch.float64).explicit(torch.float64))
    lower = certificate_limits(M, gain=False).rate_lower
    plain = best_contraction_rate(M, tol=1e-3)
    started = best_contraction_rate(M, tol=1e-3, lower=lower)
    assert plain.verified and started.verified and lower <= started.alpha_bar
    assert abs(started.alpha_bar - plain.alpha_bar) <= 1e-3   # both within tol of the smallest certifiable rate
    assert started.extra["bisection_probes"] < plain.extra["bisection_probes"] == 11
    assert started.extra["bracket_floor"] == lower and plain.extra["bracket_floor"] == 0.0


def _spoil_the_first_solve(monkeypatch, spoil):
    """Make ``spoil(result)`` change the first SDP solve of each γ search; returns the (solver, tolerance) calls."""
    from contraction import sdp
    calls = []
    real = sdp._search_lipschitz_once

    def once(M, gamma, alpha_bar, solver, margin, verbose, scs_eps, balance):
        res = real(M, gamma, alpha_bar, solver, margin, verbose, scs_eps, balance)
        calls.append((res.solver, scs_eps))
        if len(calls) == 1:
            spoil(res)
        return res

    monkeypatch.setattr(sdp, "_search_lipschitz_once", once)
    return calls


def test_scs_gamma_search_that_fails_its_check_is_searched_again_at_a_tighter_tolerance(monkeypatch):
    # the mechanism: a failed SCS point is searched once more at SCS_RETRY_EPS, a failed Clarabel point is not
    from contraction import sdp

    def fail(res):
        res.verified = False

    calls = _spoil_the_first_solve(monkeypatch, fail)
    model = _linear(np.array([[0.5, 0.2], [0.0, 0.3]]))
    res = search_lipschitz(model, solver="SCS", balance=False)
    assert calls == [("SCS", 1e-5), ("SCS", sdp.SCS_RETRY_EPS)] and res.verified
    assert res.extra["scs_retry"]["first_eps"] == 1e-5 and res.extra["scs_retry"]["kept"] == "retry"
    calls.clear()
    res = search_lipschitz(model, solver="CLARABEL", balance=False)
    assert calls == [("CLARABEL", 1e-5)] and not res.verified and "scs_retry" not in res.extra


def test_an_scs_bound_far_above_the_sdps_own_is_searched_again_and_the_smaller_verified_one_kept(monkeypatch):
    from contraction import sdp

    def loosen(res):   # a looser bound that still holds (γ only grows the LMI's margin)
        res.gamma *= 1.05

    calls = _spoil_the_first_solve(monkeypatch, loosen)
    res = search_lipschitz(_linear(np.array([[0.5, 0.2], [0.0, 0.3]])), solver="SCS", balance=False)
    retry = res.extra["scs_retry"]
    assert calls == [("SCS", 1e-5), ("SCS", sdp.SCS_RETRY_EPS)] and res.verified and retry["kept"] == "retry"
    assert res.gamma == retry["retry_gamma"] < retry["first_gamma"] and "above the SDP's" in retry["reason"]


def test_scs_certifies_a_gamma_on_a_ren_where_its_loose_point_failed_the_check():
    # benchmarks/bench_sdp_solvers.py, size 72, model 2: SCS at 10⁻⁵ returned "optimal" and a point that failed
    # the re-check (scs 3.4.0). Whatever SCS's version does with the first try, the bound must come out, tight
    net = ren.ContractingREN(4, 16, 32, 4, alpha_bar=0.95, seed=64_002, dtype=torch.float64)
    M = as_matrices(net.explicit(torch.float64).detach())
    scs = search_lipschitz(M, solver="SCS")
    clarabel = search_lipschitz(M, solver="CLARABEL")
    assert scs.verified and clarabel.verified
    assert check_certificate(M, scs.P, scs.multiplier, 1.0, gamma=scs.gamma).verified
    assert clarabel.gamma * (1 - 1e-3) <= scs.gamma <= clarabel.gamma * (1 + 1e-3)


def test_unstable_linear_system_is_not_certified():
    res = search_contraction(_linear(np.array([[1.05, 0.3], [0.0, 0.5]])), 1.0)
    assert not res.verified


def test_solver_choice_follows_clarabel_memory_estimate():
    assert choose_solver([40]) == "CLARABEL"
    assert clarabel_memory_estimate([320]) > 1e10
    assert choose_solver([320]) == "BARRIER"
    assert choose_solver([320], "clarabel") == "CLARABEL"
    assert choose_solver([320], "scs") == "SCS"


def test_where_the_default_barrier_certifies_nothing_scs_searches_again(monkeypatch):
    import contraction.barrier as barrier
    import contraction.sdp as sdp
    monkeypatch.setattr(sdp, "CLARABEL_MEMORY_LIMIT", 0.0)   # the barrier is the default at every size

    def fails(problem, **kwargs):
        raise barrier.BarrierUnsupported("forced")
    monkeypatch.setattr(barrier, "solve_problem", fails)
    M = ren.LipschitzREN(2, 3, 6, 2, gamma=2.0, seed=0, dtype=torch.float64).explicit(torch.float64).detach()
    lip = search_lipschitz(M)
    assert lip.verified and lip.solver == "SCS"
    assert lip.extra["fallback"] == {"from": "BARRIER", "status": "solver_error: forced", "to": "SCS",
                                     "verified": True}
    assert search_contraction(M, 1.0).extra["fallback"]["to"] == "SCS"
    rate = best_contraction_rate(M, tol=0.05)
    assert rate.verified and rate.solver == "SCS" and rate.extra["method"] == "bisection"
    # a solver asked for by name is not second-guessed
    assert not search_lipschitz(M, solver="BARRIER").verified


def _in_units(model, t, s):
    """The same model with its state in units x = diag(t) x̃ and its hidden units w = diag(s) w̃."""
    M = as_matrices(model)
    return dict(A=M.A * t[None, :] / t[:, None], B1=M.B1 * s[None, :] / t[:, None], B2=M.B2 / t[:, None],
                C1=M.C1 * t[None, :] / s[:, None], D11=M.D11 * s[None, :] / s[:, None], D12=M.D12 / s[:, None],
                C2=M.C2 * t[None, :], D21=M.D21 * s[None, :], D22=M.D22)


@settings(max_examples=10)
@given(ren_specs(kinds=("contracting", "lipschitz"), max_dim=4, max_hidden=6),
       st.lists(st.integers(-12, 12), min_size=4, max_size=4), st.lists(st.integers(-6, 6), min_size=6, max_size=6))
def test_the_sdp_verdict_and_lipschitz_bound_do_not_depend_on_the_state_units(spec, state_exp, hidden_exp):
    """Powers of two make the rescaled model exactly the same system in other units: contraction and the
    LMI's best Lipschitz bound are the same there, so the search must find them again (scales spread up to
    2²⁴ on the state and 2¹² on the hidden units), and the certificate it returns must hold for the
    rescaled matrices themselves, checked here independently of the search."""
    spec = dict(spec, n=max(spec["n"], 1))
    E = build(spec).explicit(torch.float64).detach().numpy()
    t = np.exp2(np.array(state_exp[:spec["n"]], dtype=float))
    s = np.exp2(np.array(hidden_exp[:spec["q"]], dtype=float))
    units = _in_units(E, t, s)
    res = search_contraction(units, spec["alpha_bar"])
    assert res.verified, res.summary()
    _check_independently(units, res, spec["alpha_bar"], None)
    other_units = search_lipschitz(units)
    assert other_units.verified, other_units.summary()
    _check_independently(units, other_units, 1.0, other_units.gamma)
    # balanced from either set of units, the two searches solve the same problem up to a power of two in
    # each scale (Osborne's iteration stops anywhere within a factor 2 of balance), so they agree closely
    given_units, other_units = search_lipschitz(E, balance=True), search_lipschitz(units, balance=True)
    assert given_units.verified and other_units.verified, (given_units.summary(), other_units.summary())
    assert other_units.gamma <= 1.01 * given_units.gamma and given_units.gamma <= 1.01 * other_units.gamma


@settings(max_examples=10)
@given(ren_specs(kinds=("contracting", "lipschitz"), max_dim=4, max_hidden=6), st.integers(-40, 40))
def test_the_lipschitz_bound_scales_with_the_units_of_the_output_and_nothing_else(spec, output_exp):
    """y in other units, ỹ = 2ᵏ·y, k up to ±40: the bound must be 2ᵏ times the bound for y (within 1 %), which
    for large |k| the solver reaches only with the output put back in units of gain ~1 (as given, a large
    gain fails, a small one comes out loose)."""
    spec = dict(spec, n=max(spec["n"], 1))
    E = build(spec).explicit(torch.float64).detach().numpy()
    b = 2.0 ** output_exp
    units = dict(E, C2=E["C2"] * b, D21=E["D21"] * b, D22=E["D22"] * b)
    own, other = search_lipschitz(E), search_lipschitz(units)
    assert own.verified and other.verified, (own.summary(), other.summary())
    assert other.gamma <= 1.01 * b * own.gamma and b * own.gamma <= 1.01 * other.gamma
    _check_independently(units, other, 1.0, other.gamma)


def _check_independently(model, res, alpha_bar, gamma):
    """The returned certificate proves the claim about ``model`` itself: checked on the model's own matrices,
    or on matrices that are the model in power-of-two coordinates and the certificate mapped there, each
    link checked bit for bit here."""
    where, P, lam = res.checked_point
    b = res.extra.get("output_scale", 1.0)       # the γ search may have run with the output as ỹ = b·y
    if b != 1.0:
        assert np.log2(b) % 1 == 0
        model = {k: v * b if k in ("C2", "D21", "D22") else v for k, v in as_matrices(model).__dict__.items()}
        gamma = gamma * b
    as_is = as_matrices(model)
    if where is None or all(np.array_equal(getattr(where, k), getattr(as_is, k)) for k in as_is.__dict__):
        assert where is None or (np.array_equal(P, res.P) and np.array_equal(lam, res.multiplier))
        assert check_certificate(model, res.P, res.multiplier, alpha_bar, gamma=gamma).verified
        return
    t, s = balance_scaling(model)
    assert np.all(np.log2(np.concatenate([t, s])) % 1 == 0)
    scaled = as_matrices(_in_units(model, t, s))
    for name in ("A", "B1", "B2", "C1", "D11", "D12", "C2", "D21", "D22"):
        assert np.array_equal(getattr(where, name), getattr(scaled, name)), name
    assert np.array_equal(P, res.P * t[:, None] * t[None, :]) and np.array_equal(lam, res.multiplier * s ** 2)
    assert check_certificate(where, P, lam, alpha_bar, gamma=gamma).verified


def test_a_badly_scaled_jordan_block_is_certified_only_in_balanced_coordinates_with_its_true_rate_and_gain():
    """x⁺ = [[0.9, 10⁴], [0, 0.9]] x + [1, 1]ᵀ u contracts (ρ = 0.9), but its metrics span eight orders of
    magnitude: the solver, given it as it is, says infeasible. Balanced, the search finds ᾱ at the spectral
    radius and γ at the system's peak gain (its DC gain |C (I − A)⁻¹ B| = 10⁶ + 20), a sound bound that is
    at least the gain of every frequency on a grid."""
    A = np.array([[0.9, 1e4], [0.0, 0.9]])
    jordan = _linear(A)
    t, s = balance_scaling(jordan)
    assert t[0] / t[1] >= 2 ** 6 and s.shape == (0,)
    assert not search_contraction(jordan, 1.0, balance=False).verified
    res = best_contraction_rate(jordan, tol=1e-3)
    assert res.verified and res.extra["balanced"]
    assert 0.9 <= res.alpha_bar <= 0.91   # near ρ a Jordan block's metric blows up like 1/(ᾱ − ρ)²
    lip = search_lipschitz(jordan)
    assert lip.verified and lip.extra["balanced"]
    w = np.linspace(0.0, np.pi, 2001)
    peak = max(abs((np.ones((1, 2)) @ np.linalg.solve(np.exp(1j * f) * np.eye(2) - A, np.ones((2, 1))))[0, 0])
               for f in w)
    assert peak == pytest.approx(1e6 + 20, rel=1e-9)
    assert peak <= lip.gamma <= 1.01 * peak
    # 10⁹: the metric spans twenty orders of magnitude, past float64 in the model's own coordinates; the
    # check in balanced ones still proves contraction
    wider = _linear(np.array([[0.9, 1e9], [0.0, 0.9]]))
    res = search_contraction(wider, 1.0)
    assert res.verified and res.extra["checked_in"].startswith("balanced")
    assert not search_contraction(wider, 1.0, balance=False).verified


@pytest.mark.parametrize("off_diagonal", [1e6, 1e9])
def test_a_gain_too_large_for_the_solver_is_found_with_the_output_in_other_units(off_diagonal):
    """γ = 10⁸ + 20 and 10¹¹ + 20 (the DC gains): the γI and I/γ blocks defeat the solver in any state
    coordinates, and a failed search says where it was solved and nothing of where it was checked. With
    ỹ = b·y (b = 2⁻²⁷, 2⁻³⁷ from the linearisation's gain) the bound is found, checked for ỹ, and is the
    bound for y divided by b exactly; checked here link by link."""
    A = np.array([[0.9, off_diagonal], [0.0, 0.9]])
    jordan = _linear(A)
    peak = abs((np.ones((1, 2)) @ np.linalg.solve(np.eye(2) - A, np.ones((2, 1))))[0, 0])
    assert peak == pytest.approx(100 * off_diagonal + 20, rel=1e-9)
    as_given = search_lipschitz(jordan, balance=False)
    assert not as_given.verified and "checked_in" not in as_given.extra
    lip = search_lipschitz(jordan)
    assert lip.verified and peak <= lip.gamma <= 1.01 * peak
    b = lip.extra["output_scale"]
    assert b == 2.0 ** -round(np.log2(peak))
    where, P, lam = lip.checked_point
    in_units = dict(jordan, C2=jordan["C2"] * b)
    t, s = balance_scaling(in_units)
    scaled = as_matrices(_in_units(in_units, t, s))
    assert all(np.array_equal(getattr(where, k), getattr(scaled, k)) for k in ("A", "B2", "C2", "D22"))
    assert np.array_equal(P, lip.P * t[:, None] * t[None, :])
    assert check_certificate(where, P, lam, 1.0, gamma=lip.gamma * b).verified
    assert not check_certificate(where, P, lam, 1.0, gamma=0.99 * peak * b).verified   # no bound below the gain


def test_a_well_scaled_model_is_solved_as_given_unless_balancing_is_asked_for():
    """``balance=None`` leaves a model whose balancing scales lie in [1/16, 16] as it is (so the certificates
    of well-scaled models, the shipped one among them, are what they were); ``True`` balances it anyway."""
    model = ren.ContractingREN(3, 4, 8, 2, seed=0, dtype=torch.float64).explicit(torch.float64).detach()
    t, s = balance_scaling(model)
    d = np.concatenate([t, s])
    assert np.all(np.log2(d) == np.round(np.log2(d)))   # powers of two
    assert np.all((1 / 16 <= d) & (d <= 16))
    assert search_contraction(model, 1.0).extra["balanced"] is False
    forced = search_contraction(model, 1.0, balance=True)
    assert forced.verified and forced.extra["balanced"] is (not np.all(d == 1.0))
    assert search_contraction(model, 1.0, balance=False).extra["balanced"] is False
    one_state_in_other_units = search_contraction(_in_units(model, np.array([1.0, 1.0, 2.0 ** 10, 1.0]), np.ones(8)), 1.0)
    assert one_state_in_other_units.verified and one_state_in_other_units.extra["balanced"]


def _toeplitz_gain(A, B, C, D, T):
    """The exact ℓ2 gain of the system over T steps from rest: the largest singular value of its block Toeplitz
    matrix of Markov parameters D, CB, CAB, … (independent of any Riccati or LMI algebra)."""
    n, m = B.shape
    p = C.shape[0]
    markov, AkB = [D], B
    for _ in range(T - 1):
        markov.append(C @ AkB)
        AkB = A @ AkB
    Tm = np.zeros((T * p, T * m))
    for i in range(T):
        for j in range(i + 1):
            Tm[i * p:(i + 1) * p, j * m:(j + 1) * m] = markov[i - j]
    return np.linalg.svd(Tm, compute_uv=False)[0]


@settings(max_examples=12, deadline=None)   # 300 more under two seeds passed (2026-12-24)
@given(st.integers(0, 10 ** 6), st.integers(1, 4), st.integers(1, 2), st.integers(1, 2),
       st.sampled_from([0.5, 0.9, 0.99, 0.999, 0.9999]))
def test_the_riccati_gain_certificate_holds_over_every_horizon_and_sits_on_the_frequency_peak(seed, n, m, p, rho):
    from contraction.sdp import frequency_peak, riccati_lipschitz
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= rho / max(abs(np.linalg.eigvals(A)))          # spectral radius rho: lightly damped poles at 0.999+
    B, C, D = rng.normal(size=(n, m)), rng.normal(size=(p, n)), rng.normal(size=(p, m)) * rng.integers(0, 2)
    model = _linear(A, B, C)
    model["D22"] = D
    res = riccati_lipschitz(model)
    peak = frequency_peak(A, B, C, D)
    assert res.verified and res.solver == "riccati", res
    assert check_certificate(model, res.P, res.multiplier, 1.0, gamma=res.gamma).verified   # checked again here
    assert _toeplitz_gain(A, B, C, D, 200) <= res.gamma * (1 + 1e-9)    # above the gain of a long horizon
    assert peak <= res.gamma * (1 + 1e-9) and res.gamma <= peak * (1 + 1e-4)   # and on the norm
    # a lower bound given too low still gives a sound bound, or none; too high, a sound and looser one
    for lower in (0.5 * peak, 3.0 * peak):
        other = riccati_lipschitz(model, lower)
        if other.verified:
            assert other.gamma >= peak * (1 - 1e-9)


def test_the_riccati_gain_certificate_refuses_an_unstable_system_and_a_model_with_hidden_units():
    from contraction.sdp import riccati_lipschitz
    unstable = riccati_lipschitz(_linear(np.array([[1.01]])))
    assert not unstable.verified and "not Schur" in unstable.status
    model = ren.LipschitzREN(2, 3, 4, 1, gamma=1.0, seed=0, dtype=torch.float64).explicit(torch.float64).detach()
    hidden = riccati_lipschitz(model)
    assert not hidden.verified and hidden.P is None
