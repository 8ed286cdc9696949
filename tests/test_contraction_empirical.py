"""Empirical (β, α): fits on known envelopes, confidence formulas, and never contradicting a certificate."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import ren
from contraction.empirical import (adversarial_bound_share, adversarial_growth, alpha_for_beta, beta_for_alpha,
                                   certificate_contradictions, empirical_contraction, fixed_point_test,
                                   log_growth_envelope, metric_beta, metric_directions, pareto_front,
                                   scenario_epsilon, twin_distances)
from contraction.lmi import sharpest_rate
from contraction.sdp import search_contraction
from conftest import build, ren_specs


def test_fits_recover_a_geometric_envelope():
    t = np.arange(50)
    dist = np.vstack([3.0 * 0.8 ** t, 1.0 * 0.8 ** t])
    dist[:, 0] = 1.0
    M = log_growth_envelope(dist)
    assert alpha_for_beta(M, 3.0) == pytest.approx(0.8, rel=1e-12)
    assert beta_for_alpha(M, 0.8) == pytest.approx(3.0, rel=1e-12)
    for a, b in pareto_front(M):
        assert np.all(M <= math.log(b) + t * math.log(a) + 1e-12)


def test_scenario_epsilon_solves_its_equation():
    eps = scenario_epsilon(1000, 1e-3)
    assert (1 - eps) ** 1000 == pytest.approx(1e-3, rel=1e-6)
    eps2 = scenario_epsilon(1000, 1e-3, fitted_params=2)
    assert eps2 > eps
    assert (1 - eps2) ** 1000 + 1000 * eps2 * (1 - eps2) ** 999 == pytest.approx(1e-3, rel=1e-6)


@settings(max_examples=15)
@given(ren_specs(kinds=("contracting", "lipschitz")))
def test_empirical_alpha_never_exceeds_certified_alpha(spec):
    model = build(spec)
    if model.state_dim == 0:
        return
    cert = model.certificate()
    E = model.explicit(torch.float64).detach()
    ev = np.linalg.eigvalsh(cert.P)
    beta = math.sqrt(ev[-1] / ev[0])
    res = empirical_contraction(lambda x, u: E.step(x, u), model.state_dim, model.input_dim, pairs=200,
                                horizon=40, beta=beta, seed=spec["seed"], certificate_P=cert.P,
                                certified_alpha=cert.alpha_bar, x_scale=3.0, u_scale=3.0)
    assert res.contradictions == []
    assert res.alpha <= cert.alpha_bar * (1 + 1e-9)


def _random_nonlinear(n, m, q, seed, scale):
    """x⁺ = A x + B1 tanh(C1 x + D12 u) + B2 u: not contracting by construction."""
    g = np.random.default_rng(seed)
    M = dict(A=g.standard_normal((n, n)) * scale / math.sqrt(n), B1=g.standard_normal((n, q)) * scale / math.sqrt(q),
             B2=g.standard_normal((n, m)), C1=g.standard_normal((q, n)), D11=np.zeros((q, q)),
             D12=g.standard_normal((q, m)), C2=np.ones((1, n)), D21=np.zeros((1, q)), D22=np.zeros((1, m)))
    return M



def _explicit(M):
    """The torch explicit model of a random system from :func:`_random_nonlinear` (biases zero)."""
    n, q, p = M["A"].shape[0], M["D11"].shape[0], M["C2"].shape[0]
    z = lambda k: torch.zeros(k, dtype=torch.float64)  # noqa: E731
    return ren.Explicit(**{k: torch.as_tensor(v) for k, v in M.items()}, bx=z(n), bv=z(q), by=z(p))


@settings(max_examples=12, deadline=None)
@given(st.integers(1, 4), st.integers(1, 3), st.integers(0, 4), st.integers(0, 10 ** 6), st.floats(0.3, 1.5))
def test_contracting_verdict_and_its_sharpest_rate_are_never_contradicted(n, m, q, seed, scale):
    # the rate verify.certify reports is the sharpest one the certificate proves, with the β of the same P;
    # random twins, then gradient ascent over initial pairs AND the shared inputs, try to exceed β·aᵗ
    M = _random_nonlinear(n, m, q, seed, scale)
    res = search_contraction(M, 1.0)
    if not res.verified:
        return
    rate = sharpest_rate(M, res.P, res.multiplier, 1.0)
    assert rate.check.verified and rate.alpha_bar <= 1.0
    E = _explicit(M)
    step = lambda x, u: E.step(x, u)  # noqa: E731
    g = np.random.default_rng(seed)
    x0 = g.standard_normal((300, n)) * 3
    x1 = x0 + g.standard_normal((300, n)) * 10.0 ** g.integers(-4, 1, (300, 1))
    U = g.standard_normal((300, 60, m)) * 3
    dist = twin_distances(step, x0, x1, U)
    assert certificate_contradictions(dist, res.P, rate.alpha_bar) == []
    ev = np.linalg.eigvalsh(res.P)
    worst = adversarial_growth(step, x0[:16], (x1 - x0)[:16], U[:16, :20], iters=25, alpha=rate.alpha_bar,
                               optimise_inputs=True)
    assert worst <= 0.5 * math.log(ev[-1] / ev[0]) + 1e-6


def test_expanding_system_is_detected():
    A = torch.tensor([[1.1]], dtype=torch.float64)
    res = empirical_contraction(lambda x, u: x @ A.T + u, 1, 1, pairs=50, horizon=20, beta=1.0)
    assert res.alpha == pytest.approx(1.1, rel=1e-9)
    dist = np.vstack([1.1 ** np.arange(5)])
    assert certificate_contradictions(dist, np.eye(1), 1.0)  # would be a loud contradiction


def test_adversarial_search_breaks_an_overclaimed_rate_on_a_tight_system():
    # x⁺ = 0.9·R(θ)x: every pair shrinks by exactly 0.9 per step in the metric P = I, so the sharpest rate of
    # that certificate is 0.9 and a claim of 0.88 must fail — the search above is able to find a violation
    c, s = math.cos(0.7), math.sin(0.7)
    A = 0.9 * np.array([[c, -s], [s, c]])
    M = dict(A=A, B1=np.zeros((2, 0)), B2=np.ones((2, 1)), C1=np.zeros((0, 2)), D11=np.zeros((0, 0)),
             D12=np.zeros((0, 1)), C2=np.ones((1, 2)), D21=np.zeros((1, 0)), D22=np.zeros((1, 1)))
    rate = sharpest_rate(M, np.eye(2), np.zeros(0), 1.0)
    assert 0.9 < rate.alpha_bar <= 0.9002
    At = torch.as_tensor(A)
    step = lambda x, u: x @ At.T + u  # noqa: E731
    g = np.random.default_rng(0)
    x0, dx0, U = g.standard_normal((4, 2)), g.standard_normal((4, 2)), g.standard_normal((4, 20, 1))
    assert adversarial_growth(step, x0, dx0, U, iters=3, alpha=rate.alpha_bar) <= 1e-9
    assert adversarial_growth(step, x0, dx0, U, iters=3, alpha=0.88) > 0.1


def _scalar_map(slope: float, bias: float, activation: str = "tanh") -> dict:
    """x⁺ = slope·σ(x) + bias, one state, one neuron, one (unused) input."""
    z = np.zeros((1, 1))
    return dict(A=z, B1=np.array([[slope]]), B2=z, C1=np.array([[1.0]]), D11=z, D12=z, C2=z, D21=z, D22=z,
                bx=np.array([bias]), bv=np.zeros(1), by=np.zeros(1))


@pytest.mark.parametrize("bias", [0.0, 0.1, -0.3])
def test_a_fixed_point_whose_jacobian_expands_refutes_contraction_and_twins_started_there_separate(bias):
    # x⁺ = 2 tanh(x) + b has three fixed points: the middle one expands (slope > 1), the outer two attract
    t = fixed_point_test(_scalar_map(2.0, bias), inputs=np.zeros((1, 1)), starts=12, seed=1)
    assert t.refuted and len(t.points) == 3
    assert sorted(p["spectral_radius"] < 1 for p in t.points) == [False, True, True]
    for p in t.points:
        x = p["state"][0]
        assert 2 * math.tanh(x) + bias == pytest.approx(x, abs=1e-12)
        assert p["spectral_radius"] == pytest.approx(2 * (1 - math.tanh(x) ** 2), rel=1e-10)
    # what "refuted" claims, by simulation and not by the eigenvalue: a pair from the expanding point separates
    E = ren.Explicit(**{k: torch.as_tensor(v) for k, v in _scalar_map(2.0, bias).items()})
    x_star = t.worst["state"][0]
    dist = twin_distances(lambda x, u: E.step(x, u), [[x_star]], [[x_star + 1e-9]], np.zeros((1, 12, 1)))
    assert dist[0, -1] / dist[0, 0] > 100


def _flown_ray_growth(matrices: dict, point: dict) -> float:
    """|Δx_T| / |Δx_0| of the pair x*, x* + εd flown through ren.Explicit's own step (torch, not the test's numpy
    map), d the point's reported ray and T its flown steps."""
    E = ren.Explicit(**{k: torch.as_tensor(np.asarray(v, dtype=np.float64)) for k, v in matrices.items()},
                     activation="relu")
    x = torch.tensor([point["state"]], dtype=torch.float64)
    d = torch.tensor([point["kink"]["direction"]], dtype=torch.float64)
    u = torch.tensor([point["input"]], dtype=torch.float64)
    eps = 1e-6 * (1 + float(torch.linalg.norm(x))) / max(1.0, point["spectral_radius"] ** point["kink"]["flown_steps"])
    xa, xb = x, x + eps * d
    for _ in range(point["kink"]["flown_steps"]):
        xa, xb = E.step(xa, u)[0], E.step(xb, u)[0]
    return float(torch.linalg.norm(xb - xa) / (eps * torch.linalg.norm(d)))


def test_a_ray_that_relus_kink_stretches_refutes_contraction_and_the_pair_along_it_separates():
    # x⁺ = 2 relu(x): its one fixed point, 0, is the kink, where there is no Jacobian; but the piece x > 0 maps the
    # ray d = +1 into itself with λ = 2, so the pair 0, ε separates as 2ᵗ
    M = _scalar_map(2.0, 0.0)
    t = fixed_point_test(M, "relu", inputs=np.zeros((1, 1)), starts=8)
    assert t.refuted and len(t.points) == 1 and t.max_spectral_radius == 2.0
    p = t.points[0]
    assert p["kink"]["neurons"] == 1 and p["kink"]["patterns"] == 2 and p["kink"]["direction"][0] > 0
    assert _flown_ray_growth(M, p) == pytest.approx(2.0 ** p["kink"]["flown_steps"], rel=1e-9)
    # x⁺ = −2 relu(x) stretches no ray (the positive one flips sign, the negative one is flattened): nothing counted
    t = fixed_point_test(_scalar_map(-2.0, 0.0), "relu", starts=8)
    assert not t.refuted and t.points == []
    # two states, the second neuron fed by the first (D11): x⁺ = A x + B1 w. The piece where both neurons are on
    # stretches a ray by 1.5 only in the positive cone; the refutation must find that pattern and that sign
    M2 = dict(A=np.array([[0.2, 0.0], [0.0, 0.1]]), B1=np.array([[1.3, 0.0], [0.0, 0.5]]), B2=np.zeros((2, 1)),
              C1=np.eye(2), D11=np.array([[0.0, 0.0], [1.0, 0.0]]), D12=np.zeros((2, 1)), C2=np.zeros((1, 2)),
              D21=np.zeros((1, 2)), D22=np.zeros((1, 1)), bx=np.zeros(2), bv=np.zeros(2), by=np.zeros(1))
    t = fixed_point_test(M2, "relu", inputs=np.zeros((1, 1)), starts=8)
    assert t.refuted and t.max_spectral_radius == pytest.approx(1.5, rel=1e-12)
    p = t.points[0]
    assert p["kink"]["neurons"] == 2 and min(p["kink"]["direction"][0], 0.0) == 0.0
    assert _flown_ray_growth(M2, p) == pytest.approx(1.5 ** p["kink"]["flown_steps"], rel=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3), st.integers(1, 4), st.integers(0, 2 ** 31 - 1), st.floats(0.3, 2.0))
def test_every_ray_counted_at_relus_kink_grows_as_claimed_when_flown_through_the_model(n, q, seed, scale):
    # random relu models without biases, so the origin is a fixed point with every neuron on the kink; whatever
    # growth λ the test reports there, refuting or not, the pair along its ray must show when flown by ren.Explicit
    g = np.random.default_rng(seed)
    M = dict(A=scale * g.standard_normal((n, n)) / np.sqrt(n), B1=scale * g.standard_normal((n, q)),
             B2=np.zeros((n, 1)), C1=g.standard_normal((q, n)), D11=np.tril(g.standard_normal((q, q)), -1),
             D12=np.zeros((q, 1)), C2=np.zeros((1, n)), D21=np.zeros((1, q)), D22=np.zeros((1, 1)),
             bx=np.zeros(n), bv=np.zeros(q), by=np.zeros(1))
    t = fixed_point_test(M, "relu", inputs=np.zeros((1, 1)), starts=3, seed=seed % 2 ** 32)
    for p in t.points:
        if "kink" not in p:
            continue
        lam, steps = p["spectral_radius"], p["kink"]["flown_steps"]
        assert lam > 0 and p["eigenvalue"] == [lam, 0.0]
        assert _flown_ray_growth(M, p) == pytest.approx(lam ** steps, rel=1e-5)
    assert t.refuted == any(p["spectral_radius"] >= 1 + t.tolerance * max(1.0, p["jacobian_norm"]) for p in t.points)


def test_the_fixed_point_test_refutes_nothing_it_cannot_see():
    # x⁺ = Σ (2/11) relu(x) over eleven neurons is 2 relu(x) again, but eleven neurons sit at the kink: more patterns
    # than the test tries (2¹¹), so nothing is counted, nothing refuted — a search, not a proof either way; and a
    # model without state is skipped
    wide = dict(_scalar_map(2.0, 0.0), B1=np.full((1, 11), 2.0 / 11), C1=np.ones((11, 1)), D11=np.zeros((11, 11)),
                D12=np.zeros((11, 1)), D21=np.zeros((1, 11)), bv=np.zeros(11))
    t = fixed_point_test(wide, "relu", starts=8)
    assert not t.refuted and t.points == [] and t.max_spectral_radius is None
    M = _scalar_map(0.5, 0.0)
    M.update(A=np.zeros((0, 0)), B1=np.zeros((0, 1)), B2=np.zeros((0, 1)), C1=np.zeros((1, 0)), C2=np.zeros((1, 0)),
             bx=np.zeros(0))
    assert fixed_point_test(M).skipped == "the model has no state"
    cyclic = _scalar_map(0.5, 0.0)
    cyclic["D11"] = np.array([[0.2]])
    assert fixed_point_test(cyclic).skipped == "D11 is not strictly lower triangular"
    for bad in (np.zeros((2, 3)), np.array([np.nan]), np.zeros((1, 1, 1))):   # m = 1: (k, 1) inputs only
        with pytest.raises(ValueError, match="inputs must be"):
            fixed_point_test(_scalar_map(0.5, 0.0), inputs=bad)
    with pytest.raises(ValueError, match="unknown activation"):
        fixed_point_test(_scalar_map(0.5, 0.0), "sigmoid")


@settings(max_examples=20, deadline=None)
@given(ren_specs(kinds=("contracting", "lipschitz", "general", "passive")))
def test_a_contracting_ren_has_one_fixed_point_per_input_and_its_jacobian_there_is_within_the_certified_rate(spec):
    # contraction implies exactly one fixed point for each constant input, and ‖∂f/∂x‖_P ≤ ᾱ at every state, so
    # ρ(∂f/∂x) ≤ the sharpest certified rate there; the inputs are large (up to 3 per component) to leave the origin
    model = build(spec)
    if model.state_dim == 0:
        return
    cert = model.certificate()
    E = model.explicit(torch.float64).detach()
    rate = sharpest_rate(E, cert.P, cert.multiplier, cert.alpha_bar)
    assert rate.check.verified
    g = np.random.default_rng(spec["seed"] % 2 ** 32)
    U = np.vstack([np.zeros(model.input_dim), 3.0 * g.standard_normal((2, model.input_dim))])
    t = fixed_point_test(E.numpy(), model.activation, inputs=U, starts=5, seed=spec["seed"] % 2 ** 32)
    assert not t.refuted
    for p in t.points:
        x, u = torch.tensor(p["state"], dtype=torch.float64), torch.tensor(p["input"], dtype=torch.float64)
        x_next, _ = E.step(x, u)     # the model's own step, not the test's
        assert torch.linalg.norm(x_next - x) <= 1e-9 * (1 + torch.linalg.norm(x))
        assert p["spectral_radius"] <= rate.alpha_bar * (1 + 1e-9) + 1e-12
        if "kink" in p:   # relu's kink, no Jacobian: the ray's growth, flown through the model's own step
            steps = p["kink"]["flown_steps"]
            assert _flown_ray_growth(E.numpy(), p) == pytest.approx(p["spectral_radius"] ** steps, rel=1e-5)
            continue
        J = torch.autograd.functional.jacobian(lambda z: E.step(z, u)[0], x)   # the Jacobian by autograd
        assert p["spectral_radius"] == pytest.approx(float(np.abs(np.linalg.eigvals(J.numpy())).max()), abs=1e-9)
    if model.activation == "tanh":   # smooth everywhere: Newton finds the one fixed point of every input
        assert sorted(tuple(p["input"]) for p in t.points) == sorted(tuple(u) for u in U.tolist())


def test_a_compiled_equilibrium_solver_finds_the_same_fixed_points_as_the_row_by_row_one():
    from verify.certify import _compiled_equilibrium
    model = ren.LipschitzREN(5, 6, 40, 3, gamma=2.0, seed=3)
    M = model.explicit(torch.float64).detach().numpy()
    plain = fixed_point_test(M, "tanh", seed=2)
    fast = fixed_point_test(M, "tanh", seed=2, equilibrium=_compiled_equilibrium(M["D11"], "tanh"))
    assert len(plain.points) == len(fast.points) == 2     # one per input: u = 0 and one random input
    for a, b in zip(plain.points, fast.points):
        assert np.allclose(a["state"], b["state"], rtol=0, atol=1e-12)
        assert a["spectral_radius"] == pytest.approx(b["spectral_radius"], abs=1e-12)


def _shear(n=32, c=0.5):
    """x⁺ = 0.5·x + c·x₂·e₁ (+ u): the only growth is from e₂ into e₁, a direction a random start in n dimensions
    meets with a component of ~1/√n."""
    A = 0.5 * np.eye(n)
    A[0, 1] = c
    At = torch.as_tensor(A)
    return A, (lambda x, u: x @ At.T + u.sum(dim=1, keepdim=True) * 0.0)


def test_directed_pairs_find_the_violation_of_a_false_certificate_that_sampled_pairs_miss():
    """A false claim: P ≈ I (eigenvectors the coordinate axes) with ᾱ = 0.65, i.e. |Δx₁| ≤ 0.653·|Δx₀|. It fails
    only for starts near e₂ (|A e₂| = 0.707); 200 random starts in 32 dimensions stay below it (at most 0.97 of it
    over seeds 0–19)."""
    n = 32
    A, step = _shear(n)
    P = np.diag(np.linspace(1.0, 1.01, n))
    claim = dict(certificate_P=P, certified_alpha=0.65)
    sampled = empirical_contraction(step, n, 1, pairs=200, horizon=1, **claim)
    directed = empirical_contraction(step, n, 1, pairs=200, horizon=1, dx_directions=metric_directions(P), **claim)
    assert sampled.contradictions == [] and sampled.bound_share["sampled"] < 1.0
    assert directed.directed_pairs == 2 * n and directed.contradictions
    assert all(c["pair"] >= 200 for c in directed.contradictions)   # found by the directed pairs
    assert directed.bound_share["directed"] == pytest.approx(np.linalg.norm(A[:, 1]) / (0.65 * metric_beta(P)),
                                                             rel=1e-9)


def test_directed_pairs_leave_the_sampled_fit_and_its_confidence_unchanged():
    """The directed pairs are no random sample: (β, α), the envelope and ε must come from the sampled pairs alone."""
    n = 8
    _, step = _shear(n, c=3.0)
    plain = empirical_contraction(step, n, 1, pairs=64, horizon=10, seed=4)
    with_dirs = empirical_contraction(step, n, 1, pairs=64, horizon=10, seed=4, dx_directions=np.eye(n))
    assert with_dirs.directed_pairs == 2 * n and plain.directed_pairs == 0
    assert (with_dirs.alpha, with_dirs.beta, with_dirs.epsilon) == (plain.alpha, plain.beta, plain.epsilon)
    assert np.array_equal(with_dirs.envelope, plain.envelope, equal_nan=True)


@pytest.mark.parametrize("bad", [np.ones(8), np.ones((2, 7)), np.full((1, 8), np.nan)])
def test_directions_of_the_wrong_shape_or_not_finite_are_refused_by_name(bad):
    _, step = _shear(8)
    with pytest.raises(ValueError, match="dx_directions"):
        empirical_contraction(step, 8, 1, pairs=4, horizon=2, dx_directions=bad)


def test_gradient_ascent_breaks_a_false_claim_whose_worst_direction_is_no_eigenvector_of_the_metric():
    """x⁺ = 0.5·x + 0.5·e₁vᵀx, v = (e₁ + e₂ + e₃ + e₄)/2: growth ‖A‖₂ = 0.911 at most (0.866 along v), at most 0.75
    along any axis (the eigenvectors of P ≈ I). A claim of ᾱ = 0.8 (bound 0.804 at t = 1) survives the sampled and
    the directed pairs; the ascent from the axes must find the growth beyond it."""
    n = 32
    v = np.zeros(n)
    v[:4] = 0.5
    A = 0.5 * np.eye(n) + 0.5 * np.outer(np.eye(n)[0], v)
    At = torch.as_tensor(A)
    step = lambda x, u: x @ At.T + 0.0 * u.sum(dim=1, keepdim=True)   # noqa: E731
    P = np.diag(np.linspace(1.0, 1.01, n))
    plain = empirical_contraction(step, n, 1, pairs=200, horizon=1, certificate_P=P, certified_alpha=0.8,
                                  dx_directions=metric_directions(P))
    assert plain.contradictions == [] and max(plain.bound_share.values()) < 1.0
    adv = adversarial_bound_share(step, P, 0.8, 1, horizon=1, iters=60)
    assert adv["pairs"] == n and adv["share"] > 1.0 + 1e-3
    assert adv["share"] <= np.linalg.norm(A, 2) / (0.8 * metric_beta(P)) * (1 + 1e-9)   # never above the truth


def test_gradient_ascent_on_a_tight_certificate_reaches_the_bound_and_no_further():
    """x⁺ = 0.9·R(θ)x with P = I and ᾱ = 0.9: every pair attains the bound exactly, so the share is 1 to rounding —
    the contradiction threshold (share > 1 + 10⁻⁶ in verify.certify) must not fire on a valid, tight certificate."""
    c, s = math.cos(0.7), math.sin(0.7)
    At = torch.as_tensor(0.9 * np.array([[c, -s], [s, c]]))
    step = lambda x, u: x @ At.T + u   # noqa: E731
    adv = adversarial_bound_share(step, np.eye(2), 0.9, 2, horizon=20, iters=10)
    assert adv["share"] == pytest.approx(1.0, abs=1e-9)
