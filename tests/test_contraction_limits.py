"""``contraction.limits``: lower ends no LMI certificate can beat, found at fixed activation slopes."""
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import ren
from contraction.limits import _Slopes, certificate_limits, slope_linearisation
from contraction.lmi import as_matrices, sharpest_rate
from contraction.sdp import best_contraction_rate, frequency_peak


def _scalar(a, b1, c1, d11=0.0):
    z = np.zeros((1, 1))
    return {"A": np.array([[a]]), "B1": np.array([[b1]]), "B2": np.array([[1.0]]), "C1": np.array([[c1]]),
            "D11": np.array([[d11]]), "D12": z, "C2": np.array([[1.0]]), "D21": z, "D22": z}


@pytest.mark.parametrize("a, b1, c1", [(0.5, 1.0, 0.3), (0.5, 1.0, -1.2), (-0.2, 0.5, 0.5), (0.6, 0.0, 1.0)])
def test_rate_lower_end_of_a_scalar_model_is_exact_and_the_sdp_meets_it(a, b1, c1):
    # one state, one unit: A_J = a + b1·c1·j, so max over j ∈ [0, 1] is max(|a|, |a + b1 c1|), and a scalar
    # quadratic certificate proves every rate above it: the SDP's best rate must close the gap from above
    exact = max(abs(a), abs(a + b1 * c1))
    lim = certificate_limits(_scalar(a, b1, c1), gain=False)
    assert lim.rate_lower == pytest.approx(exact, abs=1e-12)
    best = best_contraction_rate(as_matrices(_scalar(a, b1, c1)), tol=1e-3)
    assert best.verified and exact - 1e-12 <= best.alpha_bar <= exact + 2e-3


def test_a_model_with_a_slope_that_destabilises_it_has_no_certificate_of_this_form():
    # ρ(A) = 0.5 but the slope j = 1 makes it 1.1: tanh's slopes never reach 1 everywhere, yet the LMIs cover
    # j = 1, so no certificate of this form exists, and the SDP must not find one
    lim = certificate_limits(_scalar(0.5, 1.0, 0.6))
    assert not lim.certifiable and lim.rate_lower == pytest.approx(1.1, abs=1e-12) and lim.gain_lower is None
    assert not best_contraction_rate(as_matrices(_scalar(0.5, 1.0, 0.6)), tol=1e-2).verified


def test_the_linear_model_at_fixed_slopes_is_the_jacobian_of_the_step():
    # independent of the formula: at a state and input, the step's Jacobians are A_J, B_J, C_J, D_J with
    # j = tanh'(v) at the equilibrium there
    net = ren.ContractingREN(3, 4, 12, 2, seed=3, dtype=torch.float64)
    E = net.explicit(torch.float64).detach()
    x = torch.randn(4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    u = torch.randn(3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    b = E.bv + E.C1 @ x + E.D12 @ u
    w = torch.zeros(12, dtype=torch.float64)
    for i in range(12):   # D11 strictly lower triangular: one sweep solves w = tanh(b + D11 w)
        w[i] = torch.tanh(b[i] + E.D11[i] @ w)
    slopes = (1 - w ** 2).numpy()
    A, B, C, D = slope_linearisation(E, slopes)
    Jx = torch.autograd.functional.jacobian(lambda z: E.step(z, u)[0], x).numpy()
    Ju = torch.autograd.functional.jacobian(lambda z: E.step(x, z)[0], u).numpy()
    Cx = torch.autograd.functional.jacobian(lambda z: E.step(z, u)[1], x).numpy()
    Du = torch.autograd.functional.jacobian(lambda z: E.step(x, z)[1], u).numpy()
    for mine, theirs in ((A, Jx), (B, Ju), (C, Cx), (D, Du)):
        np.testing.assert_allclose(mine, theirs, atol=1e-12)


@pytest.mark.parametrize("kind", ["rate", "gain"])
def test_gradients_in_the_slopes_match_finite_differences(kind):
    net = ren.LipschitzREN(3, 5, 16, 2, gamma=2.0, seed=4, dtype=torch.float64)
    lin = _Slopes(as_matrices(net.explicit(torch.float64)))
    j = np.random.default_rng(0).uniform(0.2, 0.8, 16)
    f = getattr(lin, kind)
    _, g = f(j)
    for i in (0, 7, 15):
        e = np.zeros(16)
        e[i] = 1e-6
        assert g[i] == pytest.approx((f(j + e)[0] - f(j - e)[0]) / 2e-6, rel=1e-4, abs=1e-8)



@pytest.mark.parametrize("period", [2, 3])
def test_the_switching_gains_gradient_matches_finite_differences_of_the_grids_largest_value(period):
    """The gradient is taken at the grid point where σ̄ is largest only; it must be the gradient of the grid's
    maximum itself (on a model and slopes whose peak is not at frequency 0, the grid's first point)."""
    net = ren.LipschitzREN(3, 5, 16, 2, gamma=2.0, seed=18, dtype=torch.float64)
    lin = _Slopes(as_matrices(net.explicit(torch.float64)))
    j = np.random.default_rng(period).uniform(0.2, 0.8, 16 * period)
    value, g = lin.switching_gain(j)
    assert value == lin.switching_gain(j, with_gradient=False)[0]
    assert value > 1.005 * lin.switching_gain(j, points=1, with_gradient=False)[0]
    through_grid = lin.switching_gain(j, gradient_through="grid")   # the backward pass through every point
    assert through_grid[0] == pytest.approx(value, rel=1e-14)   # σ̄ with a graph rounds apart: an ulp or two
    np.testing.assert_allclose(g, through_grid[1], rtol=1e-10, atol=1e-13)
    for i in (0, 9, 16 * period - 1):
        e = np.zeros(16 * period)
        e[i] = 1e-6
        fd = (lin.switching_gain(j + e, with_gradient=False)[0] - lin.switching_gain(j - e, with_gradient=False)[0])
        assert g[i] == pytest.approx(fd / 2e-6, rel=1e-4, abs=1e-8)

def test_the_gain_lower_end_is_a_frequency_peak_at_its_slopes_and_the_ascent_beats_its_starts():
    net = ren.LipschitzREN(3, 6, 16, 2, gamma=2.0, seed=5, dtype=torch.float64)
    M = as_matrices(net.explicit(torch.float64))
    lim = certificate_limits(M, products=1)   # constant slopes only: the floor is one linear model's norm
    assert lim.gain_lower == pytest.approx(frequency_peak(*slope_linearisation(M, lim.gain_slopes[0])), rel=1e-9)
    prod = np.eye(6)
    for row in lim.rate_slopes:   # the product A_Jk ⋯ A_J1, rebuilt factor by factor
        prod = slope_linearisation(M, row)[0] @ prod
    assert lim.rate_lower == pytest.approx(max(abs(np.linalg.eigvals(prod))) ** (1 / len(lim.rate_slopes)), rel=1e-9)
    for j in (np.zeros(16), np.ones(16), np.full(16, 0.5)):   # the ascent gains on every start it was given
        A, B, C, D = slope_linearisation(M, j)
        assert lim.rate_lower >= max(abs(np.linalg.eigvals(A))) and lim.gain_lower >= frequency_peak(A, B, C, D)


def test_products_of_slope_choices_raise_the_lower_end_and_stay_below_the_sdp_rate():
    # a product of two linear models contracts slower than either: a sharper lower end, which the SDP's
    # verified best rate must still respect (the two ends come from independent computations)
    net = ren.LipschitzREN(3, 4, 16, 2, gamma=2.0, seed=11, dtype=torch.float64)
    M = as_matrices(net.explicit(torch.float64))
    single = certificate_limits(M, gain=False, products=1)
    lim = certificate_limits(M, gain=False, products=3)
    assert lim.extra["product_length"] > 1 and lim.rate_lower > single.rate_lower + 0.05
    best = best_contraction_rate(M, tol=1e-3)
    assert best.verified and lim.rate_lower <= best.alpha_bar


@settings(max_examples=12, deadline=None)
@given(kind=st.sampled_from(["contracting", "lipschitz"]), seed=st.integers(0, 10_000),
       n=st.integers(1, 6), q=st.integers(1, 16), scale=st.floats(0.5, 3.0))
def test_no_certificate_proves_less_than_the_lower_ends(kind, seed, n, q, scale):
    # the search tries to break the models' own certificates: a slope choice whose linear model contracts
    # slower than the certified rate, or amplifies more than the certified γ, would show a wrong certificate
    if kind == "contracting":
        net = ren.ContractingREN(2, n, q, 2, alpha_bar=0.95, seed=seed, dtype=torch.float64)
        gamma = None
    else:
        gamma = float(scale)
        net = ren.LipschitzREN(2, n, q, 2, gamma=gamma, seed=seed, dtype=torch.float64)
    with torch.no_grad():   # larger weights than the initialisation's: the certificate must hold for every value
        for p in net.parameters():
            p.mul_(scale)
    M = as_matrices(net.explicit(torch.float64))
    cert = net.certificate()
    rate = sharpest_rate(M, cert.P, cert.multiplier, cert.alpha_bar, decimals=8)
    assert rate.check.verified
    lim = certificate_limits(M, iterations=40)
    assert lim.certifiable and lim.rate_lower <= rate.alpha_bar
    if gamma is not None:
        assert lim.gain_lower <= gamma * (1 + 1e-9)


def test_bad_slopes_are_refused():
    with pytest.raises(ValueError, match="slopes"):
        slope_linearisation(_scalar(0.5, 1.0, 0.3), [1.5])
    with pytest.raises(ValueError, match="start"):
        certificate_limits(_scalar(0.5, 1.0, 0.3), starts=[np.zeros(2)])


def test_without_hidden_units_the_lower_ends_are_the_linear_models_own():
    z = np.zeros
    A = np.array([[0.5, 1.0], [0.0, 0.7]])
    M = {"A": A, "B1": z((2, 0)), "B2": np.ones((2, 1)), "C1": z((0, 2)), "D11": z((0, 0)), "D12": z((0, 1)),
         "C2": np.ones((1, 2)), "D21": z((1, 0)), "D22": z((1, 1))}
    lim = certificate_limits(M)
    assert lim.rate_lower == pytest.approx(0.7, abs=1e-12)
    assert lim.gain_lower == pytest.approx(12.0, rel=1e-9)   # the DC gain C (I − A)⁻¹ B, the peak here


def test_without_a_state_the_gain_floor_lies_below_the_feedforward_certificate():
    from contraction.feedforward import feedforward_lipschitz, feedforward_matrices
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 8), torch.nn.Tanh(),
                              torch.nn.Linear(8, 2)).double()
    lim = certificate_limits(feedforward_matrices(net))
    bound = feedforward_lipschitz(net)
    assert lim.rate_lower == 0.0 and bound.verified and 0.0 < lim.gain_lower <= bound.gamma


def test_slopes_switching_between_two_choices_raise_the_gain_floor_and_stay_below_the_sdp_bound():
    from contraction.sdp import search_lipschitz
    M = as_matrices(ren.LipschitzREN(3, 4, 16, 2, gamma=2.0, seed=0, dtype=torch.float64).explicit(torch.float64))
    lin = _Slopes(M)
    constant = certificate_limits(M, products=1)
    # the lifted system of a "switching" between equal slopes is the constant one: the same norm
    j = constant.gain_slopes[0]
    assert lin.switching_gain(np.concatenate([j, j]), points=513, with_gradient=False)[0] == pytest.approx(
        frequency_peak(*slope_linearisation(M, j)), rel=1e-3)
    lim = certificate_limits(M)
    assert lim.extra["gain_product_length"] == 2 and lim.gain_lower > constant.gain_lower * 1.01
    best = search_lipschitz(M)
    assert best.verified and lim.gain_lower <= best.gamma


def _periodic_operator_gain(M, slopes, horizon):
    """The largest singular value of the input-to-output map over ``horizon`` steps from x = 0 of the model whose
    slopes switch through the rows of ``slopes``, formed as one matrix by simulating each unit input: a lower
    estimate of its ℓ2 gain, written independently of the lifting."""
    lins = [slope_linearisation(M, j) for j in slopes]
    n, m = lins[0][1].shape
    p = lins[0][2].shape[0]
    op = np.zeros((horizon * p, horizon * m))
    for s in range(horizon):
        for i in range(m):
            x, u = np.zeros(n), np.zeros(m)
            for t in range(s, horizon):
                A, B, C, D = lins[t % len(lins)]
                u[:] = 0.0
                if t == s:
                    u[i] = 1.0
                op[t * p:(t + 1) * p, s * m + i] = C @ x + D @ u
                x = A @ x + B @ u
    return np.linalg.norm(op, 2)


def test_the_lifted_gain_of_three_switching_slopes_is_the_periodic_models_gain():
    # the lifting (x_{t+k} from x_t and k inputs) against the periodic model's operator over a long horizon, formed
    # by simulation; the two lower estimates of the same ℓ2 gain must agree (the horizon's from below)
    M = as_matrices(ren.ContractingREN(3, 4, 6, 2, seed=2, dtype=torch.float64).explicit(torch.float64))
    slopes = np.random.default_rng(0).uniform(0.0, 1.0, (3, M.q))
    lifted = _Slopes(M).switching_gain(slopes.reshape(-1), points=4097, with_gradient=False)[0]
    simulated = _periodic_operator_gain(M, slopes, horizon=240)
    assert simulated <= lifted * (1 + 1e-9) and simulated == pytest.approx(lifted, rel=2e-3)
    # the order of the slopes within the period matters to the lifting only through a shift: a rotation of the
    # cycle is the same model started one step later, with the same gain
    rotated = _Slopes(M).switching_gain(np.roll(slopes, 1, axis=0).reshape(-1), points=4097, with_gradient=False)[0]
    assert rotated == pytest.approx(lifted, rel=1e-6)


def test_longer_switching_periods_only_raise_the_gain_floor_and_stay_below_the_sdp_bound():
    from contraction.sdp import search_lipschitz
    M = as_matrices(ren.LipschitzREN(3, 4, 16, 2, gamma=2.0, seed=0, dtype=torch.float64).explicit(torch.float64))
    by_period = [certificate_limits(M, switching=k) for k in (1, 2, 3, 4)]
    assert by_period[0].extra["gain_product_length"] == 1 and by_period[1].extra["gain_product_length"] == 2
    # the same draws up to each period, so a longer one can only add; a cycle is reported where it adds
    floors = [lim.gain_lower for lim in by_period]
    assert floors == sorted(floors) and floors[1] > floors[0] * 1.01
    for k, lim in enumerate(by_period, 1):
        assert lim.gain_slopes.shape[0] == lim.extra["gain_product_length"] <= k
    assert certificate_limits(M).gain_lower == floors[2]      # the default is products' 3
    best = search_lipschitz(M)
    assert best.verified and floors[-1] <= best.gamma


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_a_switching_period_that_is_not_a_whole_number_from_one_is_refused(bad):
    with pytest.raises(ValueError, match="switching"):
        certificate_limits(_scalar(0.5, 1.0, 0.3), switching=bad)
