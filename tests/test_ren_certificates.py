"""Property tests: each REN type's guarantee holds for every drawn parameter set.

The LMIs checked are the explicit-form ones of :mod:`contraction.lmi` (built from A, B1, … only),
not the construction's own H, so a wrong direct → explicit map cannot pass by construction.
"""
import numpy as np
import pytest
import torch
from hypothesis import example, given, strategies as st

import ren
from contraction.lmi import check_certificate
from conftest import KINDS, build, ren_specs, supply_matrices


def _check(model):
    cert = model.certificate()
    E = model.explicit(torch.float64).detach()
    Q, S, R = (None, None, None) if cert.kind == "contracting" else supply_matrices(cert, model.input_dim, model.output_dim)
    return cert, check_certificate(E, cert.P, cert.multiplier, cert.alpha_bar, Q=Q, S=S, R=R)


@given(ren_specs())
# found by CI (2026-12-24): γ = 0.1 at scale 1, Λ spread over 54–3000 beside a supply term of 5·10⁻⁴; the Lipschitz
# LMI's relative margin was 1.2·10⁻¹⁵ as it stands (not verifiable in float64) and 5·10⁻⁹ once Jacobi-scaled
@example({"kind": "lipschitz", "m": 1, "n": 0, "q": 8, "p": 4, "alpha_bar": 1.0, "polar": False, "d22_zero": False,
          "activation": "tanh", "seed": 170, "scale": 1.0, "gamma": 0.1})
def test_closed_form_certificate_satisfies_explicit_lmis(spec):
    cert, chk = _check(build(spec))
    assert chk.P_positive.verified, chk.P_positive
    assert chk.multiplier_positive
    assert chk.well_posed.verified
    assert chk.contraction.verified, chk.contraction
    if cert.kind != "contracting":
        assert chk.supply.verified, chk.supply


@given(ren_specs(scales=(3.0, 10.0, 30.0)))
def test_extreme_weights_are_never_contradicted(spec):
    """With every weight ×3–30 the explicit LMI can be too ill-conditioned to verify in float64
    (relative margins ~1e-16 were seen). The verifier may then say "not verified", but the LMI must
    never be found indefinite beyond the rounding bound: the guarantee itself is not broken."""
    _, chk = _check(build(spec))
    for res in (chk.P_positive, chk.well_posed, chk.contraction, chk.supply):
        if res is not None and not res.verified:
            assert res.lambda_min >= -res.tau, res


@pytest.mark.parametrize("kind", KINDS)
def test_certificate_holds_at_paper_size(kind):
    spec = dict(kind=kind, m=96, n=32, q=256, p=96 if kind == "passive" else 3, alpha_bar=1.0, polar=True,
                d22_zero=False, activation="tanh", seed=3, scale=1.0, gamma=1.0, rho=0.5, nu=0.1,
                Q=-np.eye(3), S=np.zeros((96, 3)), R=np.eye(96))
    _, chk = _check(build(spec, randomise=False))
    assert chk.verified


def _V(P, dx):
    return np.einsum("bi,ij,bj->b", dx, P, dx)


@given(ren_specs(), st.sampled_from([1, 2, 17, 100]))
def test_twin_trajectories_contract_at_alpha_bar_in_P_norm(spec, steps):
    """V(Δx_t) ≤ ᾱ^{2t} V(Δx_0) for two trajectories with the same inputs, checked every step."""
    model = build(spec)
    if model.state_dim == 0:
        return
    cert = model.certificate()
    E = model.explicit(torch.float64).detach()
    g = torch.Generator().manual_seed(spec["seed"])
    B = 16
    x1 = torch.randn(B, model.state_dim, generator=g, dtype=torch.float64) * 3
    x2 = x1 + torch.randn(B, model.state_dim, generator=g, dtype=torch.float64) * 10.0 ** torch.randint(-3, 2, (B, 1), generator=g)
    u = torch.randn(B, steps, model.input_dim, generator=g, dtype=torch.float64) * 5
    V0 = _V(cert.P, (x1 - x2).numpy())
    for t in range(steps):
        Vprev = _V(cert.P, (x1 - x2).numpy())
        x1, _ = E.step(x1, u[:, t])
        x2, _ = E.step(x2, u[:, t])
        V = _V(cert.P, (x1 - x2).numpy())
        live = Vprev > 1e-20 * (1 + np.abs(x1.numpy()).max()) ** 2
        # one step, and the whole horizon so far; slack for float64 rounding of the states
        assert np.all(V[live] <= cert.alpha_bar ** 2 * Vprev[live] * (1 + 1e-8) + 1e-24)
        assert np.all(V[live] <= cert.alpha_bar ** (2 * (t + 1)) * V0[live] * (1 + 1e-7) + 1e-22)


@given(ren_specs(kinds=("lipschitz", "general", "passive")))
def test_one_step_supply_inequality(spec):
    """V(Δx⁺) − ᾱ²V(Δx) ≤ s(Δy, Δu) for arbitrary pairs of states and inputs."""
    model = build(spec)
    cert = model.certificate()
    Q, S, R = supply_matrices(cert, model.input_dim, model.output_dim)
    E = model.explicit(torch.float64).detach()
    g = torch.Generator().manual_seed(spec["seed"])
    B = 64
    n, m = model.state_dim, model.input_dim
    x1 = torch.randn(B, n, generator=g, dtype=torch.float64) * 2
    x2 = x1 + torch.randn(B, n, generator=g, dtype=torch.float64)
    u1 = torch.randn(B, m, generator=g, dtype=torch.float64) * 2
    u2 = u1 + torch.randn(B, m, generator=g, dtype=torch.float64)
    xa, ya = E.step(x1, u1)
    xb, yb = E.step(x2, u2)
    dx, dxp = (x1 - x2).numpy(), (xa - xb).numpy()
    dy, du = (ya - yb).numpy(), (u1 - u2).numpy()
    lhs = _V(cert.P, dxp) - cert.alpha_bar ** 2 * _V(cert.P, dx)
    s = np.einsum("bi,ij,bj->b", dy, Q, dy) + 2 * np.einsum("bi,ij,bj->b", du, S, dy) + np.einsum("bi,ij,bj->b", du, R, du)
    scale = 1 + np.abs(_V(cert.P, dxp)) + _V(cert.P, dx) + np.abs(s) + (du ** 2).sum(1) + (dy ** 2).sum(1)
    assert np.all(lhs <= s + 1e-9 * scale)


def _gain(model, E, du, u0, T):
    y1, _ = E.rollout(None, u0)
    y2, _ = E.rollout(None, u0 + du)
    return torch.linalg.norm((y1 - y2).flatten(1), dim=1) / torch.linalg.norm(du.flatten(1), dim=1)


@given(ren_specs(kinds=("lipschitz",)))
def test_empirical_gain_below_gamma(spec):
    model = build(spec)
    E = model.explicit(torch.float64).detach()
    g = torch.Generator().manual_seed(spec["seed"])
    T = 30
    u0 = torch.randn(32, T, model.input_dim, generator=g, dtype=torch.float64) * 3
    du = torch.randn(32, T, model.input_dim, generator=g, dtype=torch.float64) * 10.0 ** torch.randint(-3, 1, (32, 1, 1), generator=g)
    assert torch.all(_gain(model, E, du, u0, T) <= spec["gamma"] * (1 + 1e-9))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("sizes", [(3, 4, 12, 2), (2, 3, 8, 5), (4, 2, 6, 4)])
def test_gradient_ascent_worst_case_gain_below_gamma(seed, sizes):
    """Adversarial: maximise ‖Δy‖/‖Δu‖ over input pairs by gradient ascent; the bound must survive."""
    gamma = 1.5
    model = ren.LipschitzREN(*sizes, gamma=gamma, seed=seed, dtype=torch.float64)
    with torch.no_grad():  # a less benign point than the initialisation
        for prm in model.parameters():
            prm.mul_(2.0)
    E = model.explicit(torch.float64).detach()
    g = torch.Generator().manual_seed(seed)
    T = 20
    u0 = (torch.randn(16, T, sizes[0], generator=g, dtype=torch.float64)).requires_grad_()
    du = (0.5 * torch.randn(16, T, sizes[0], generator=g, dtype=torch.float64)).requires_grad_()
    opt = torch.optim.Adam([u0, du], lr=0.05)
    best = 0.0
    for _ in range(150):
        ratio = _gain(model, E, du, u0, T)
        best = max(best, ratio.max().item())
        opt.zero_grad()
        (-ratio.sum()).backward()
        opt.step()
    assert best <= gamma * (1 + 1e-9)
    assert best > 0.05 * gamma  # the search found something: it is not a vacuous check


@given(ren_specs(kinds=("lipschitz",), scales=(1.0, 3.0)), st.sampled_from([1.0, 3.0]))
def test_rescaled_lipschitz_ren_is_certified_at_its_new_bound(spec, widen):
    """After :meth:`ren.LipschitzREN.rescaled` the closed-form certificate of the new direct
    parameters passes the independent LMI re-check at the new γ (not only the old one)."""
    model = build(spec)
    _, before = _check(model)
    new = model.rescaled(spec["gamma"] * widen, widen)  # output × widen: the new bound is tight
    cert, chk = _check(new)
    assert cert.gamma == spec["gamma"] * widen
    for old, res in ((before.well_posed, chk.well_posed), (before.contraction, chk.contraction),
                     (before.supply, chk.supply)):
        if old.verified and old.lambda_min >= 10 * old.tau:  # a certificate the original had is not lost
            assert res.verified, (old, res)
        else:
            # too ill-conditioned to verify in float64, or verified within 10× its rounding bound (found: λ_min
            # 1.56 τ, lost after the exact rescaling by the rounding of the new products): never contradicted
            assert res.lambda_min >= -res.tau, res
