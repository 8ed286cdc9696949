"""REN models: explicit structure, rollout vs steps, dtypes, options, and refusal of bad requests."""
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import ren
from ren.errors import RENConstructionError
from conftest import build, ren_specs


@given(ren_specs())
def test_output_uses_current_state(spec):
    """y = C2 x + D21 w + D22 u + by with the CURRENT x (a defect of two public ports)."""
    model = build(spec)
    E = model.explicit(torch.float64).detach()
    g = torch.Generator().manual_seed(spec["seed"])
    x = torch.randn(4, model.state_dim, generator=g, dtype=torch.float64)
    u = torch.randn(4, model.input_dim, generator=g, dtype=torch.float64)
    x_next, y = E.step(x, u)
    w = ren.equilibrium(x @ E.C1.T + u @ E.D12.T + E.bv, E.D11, E.activation)
    assert torch.allclose(y, x @ E.C2.T + w @ E.D21.T + u @ E.D22.T + E.by, atol=1e-12)
    assert torch.allclose(x_next, x @ E.A.T + w @ E.B1.T + u @ E.B2.T + E.bx, atol=1e-12)
    assert torch.all(torch.triu(E.D11) == 0)  # acyclic


@given(ren_specs(), st.integers(1, 12))
def test_rollout_equals_step_by_step_and_persistent_state(spec, T):
    model = build(spec)
    g = torch.Generator().manual_seed(spec["seed"])
    u = torch.randn(3, T, model.input_dim, generator=g, dtype=torch.float64)
    x0 = torch.randn(3, model.state_dim, generator=g, dtype=torch.float64)
    y_roll, x_roll = model.rollout(x0, u)
    model.reset(x0=x0)
    with torch.no_grad():
        y_step = torch.stack([model.step(u[:, t]) for t in range(T)], dim=1)
    assert torch.allclose(y_roll, y_step, atol=1e-11)
    assert torch.allclose(x_roll, model.state, atol=1e-11)
    # unbatched input gives the batch-of-one answer
    y1, x1 = model.rollout(x0[0], u[0])
    assert torch.allclose(y1, y_roll[0], atol=1e-12) and torch.allclose(x1, x_roll[0], atol=1e-12)


def test_float32_and_float64_rollouts_agree():
    model = ren.LipschitzREN(4, 8, 32, 2, gamma=2.0, seed=0)
    u = torch.randn(2, 50, 4)
    y32, _ = model.rollout(None, u)
    y64, _ = model.rollout(None, u.double())
    assert y32.dtype == torch.float32 and y64.dtype == torch.float64
    assert torch.allclose(y32.double(), y64, atol=1e-4)


def test_numpy_stepper_matches_torch():
    model = ren.ContractingREN(5, 6, 20, 3, seed=2)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    E = model.explicit(torch.float64).detach()
    stepper = E.stepper()
    x = np.random.default_rng(0).standard_normal(6)
    u = np.random.default_rng(1).standard_normal(5)
    xn, y = stepper.step(x, u)
    xt, yt = E.step(torch.from_numpy(x), torch.from_numpy(u))
    assert np.allclose(xn, xt.numpy(), atol=1e-13) and np.allclose(y, yt.numpy(), atol=1e-13)
    with pytest.raises(ValueError):
        stepper.step(x, u[:2])


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 5), st.integers(0, 10 ** 6), st.booleans(), st.integers(1, 12), st.integers(1, 70),
       st.integers(1, 20))
def test_the_batched_numpy_step_is_the_single_step_of_every_instance(B, seed, compiled, n, q, m):
    # one kernel call for B instances (pairs share each matrix row, an odd one steps alone) against B single
    # steps and the torch step; the sizes vary so every vector-chunk tail of the kernel's dot products is hit;
    # compiled=False: the numpy fallback of the same method
    model = ren.LipschitzREN(m, n, q, 3, gamma=2.0, seed=seed % 100, dtype=torch.float64)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    E = model.explicit(torch.float64).detach()
    stepper = E.stepper()
    if not compiled:
        stepper._lib = None
    rng = np.random.default_rng(seed)
    X, U = rng.standard_normal((B, n)), 3 * rng.standard_normal((B, m))
    Xn, Y = stepper.step_batch(X, U)
    xt, yt = E.step(torch.from_numpy(X), torch.from_numpy(U))
    assert np.allclose(Xn, xt.numpy(), atol=1e-12) and np.allclose(Y, yt.numpy(), atol=1e-12)
    for b in range(B):
        xb, yb = stepper.step(X[b], U[b])
        assert np.allclose(Xn[b], xb, atol=1e-13) and np.allclose(Y[b], yb, atol=1e-13)
    with pytest.raises(ValueError):
        stepper.step_batch(X, np.hstack([U, U]))


@pytest.mark.parametrize("compiled", [True, False])
def test_a_float32_weights_stepper_computes_in_float32_and_stays_near_the_float64_ren(compiled):
    """``weights="float32"``: a 100-step rollout at NGTC's sizes departs from the float64 stepper by float32
    rounding — not zero (so the step really runs in float32), far below the output's size; the compiled kernel
    and the numpy fallback agree to float32 rounding; an unknown precision is refused."""
    model = ren.LipschitzREN(96, 32, 256, 3, gamma=3.0, seed=4, dtype=torch.float64)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    E = model.explicit(torch.float64).detach()
    s64, s32 = E.stepper(), E.stepper(weights="float32")
    if not compiled:
        s32._lib = None
    rng = np.random.default_rng(0)
    X64 = X32 = np.zeros((2, 32))
    dev, size = 0.0, 0.0
    for _ in range(100):
        U = 2 * rng.standard_normal((2, 96))
        X64, Y64 = s64.step_batch(X64, U)
        X32, Y32 = s32.step_batch(X32, U)
        assert X32.dtype == np.float64 and Y32.dtype == np.float64
        dev, size = max(dev, np.abs(Y32 - Y64).max()), max(size, np.abs(Y64).max())
    assert 0 < dev < 1e-4 * size
    x1, y1 = s32.step(X32[0], U[0])
    xb, yb = s32.step_batch(X32[:1], U[:1])
    assert np.allclose(y1, yb[0], rtol=0, atol=1e-5 * size)
    if compiled:
        fallback = E.stepper(weights="float32")
        fallback._lib = None
        assert np.allclose(fallback.step_batch(X32, U)[1], s32.step_batch(X32, U)[1], rtol=0, atol=1e-5 * size)
    with pytest.raises(ValueError, match="weights"):
        E.stepper(weights="float16")


def test_explicit_cache_follows_optimiser_steps():
    model = ren.ContractingREN(2, 3, 4, 1, seed=0)
    opt = torch.optim.SGD(model.parameters(), lr=0.5)
    u = torch.ones(1, 2)
    model.reset(1)
    model.step(u).sum().backward()
    opt.step()
    model.reset(1)
    with torch.no_grad():
        y_cached = model.step(u)
    _, y_fresh = model.explicit().step(torch.zeros(1, 3), u)
    assert torch.allclose(y_cached, y_fresh.detach())


@pytest.mark.parametrize("cls,kw", [(ren.ContractingREN, {}), (ren.LipschitzREN, {"gamma": 1.0})])
def test_no_bias_maps_zero_to_zero_for_any_parameters(cls, kw):
    model = cls(3, 4, 8, 2, bias=False, seed=0, **kw)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p))
    y, x = model.rollout(torch.zeros(4), torch.zeros(20, 3))
    assert torch.all(y == 0) and torch.all(x == 0)


@pytest.mark.parametrize("cls,kw", [(ren.ContractingREN, {}), (ren.LipschitzREN, {"gamma": 3.0})])
def test_zero_output_init_gives_zero_output(cls, kw):
    model = cls(3, 4, 8, 2, zero_output_init=True, seed=0, **kw)
    y, _ = model.rollout(None, torch.randn(5, 20, 3))
    assert y.abs().max().item() == 0.0


def test_long_memory_init_has_slow_modes():
    model = ren.ContractingREN(2, 6, 10, 1, init="long_memory", alpha_bar=0.9, seed=0)
    A = model.explicit(torch.float64).A.detach().numpy()
    rho = np.abs(np.linalg.eigvals(A)).max()
    assert 0.8 < rho < 0.9


@pytest.mark.parametrize("make", [
    lambda: ren.ContractingREN(2, 3, 4, 1, alpha_bar=1.5),
    lambda: ren.ContractingREN(2, 3, 4, 1, alpha_bar=0.0),
    lambda: ren.ContractingREN(-1, 3, 4, 1),
    lambda: ren.ContractingREN(2, 3, 4, 1, activation="sigmoid"),
    lambda: ren.LipschitzREN(2, 3, 4, 1, gamma=0.0),
    lambda: ren.LipschitzREN(2, 3, 4, 1, gamma=float("inf")),
    lambda: ren.GeneralREN(2, 3, 4, 2, Q=np.eye(2), S=np.zeros((2, 2)), R=np.eye(2)),           # Q not ≺ 0
    lambda: ren.GeneralREN(2, 3, 4, 2, Q=-np.eye(2), S=np.zeros((2, 2)), R=-np.eye(2)),         # R − SQ⁻¹Sᵀ not ≻ 0
    lambda: ren.GeneralREN(2, 3, 4, 2, Q=-np.eye(2), S=np.zeros((2, 2)), R=np.eye(3)),          # shape
    lambda: ren.GeneralREN(2, 3, 4, 2, Q=[[-1, 1], [0, -1]], S=np.zeros((2, 2)), R=np.eye(2)),  # asymmetric
    lambda: ren.PassiveREN(2, 3, 4, 2, rho=0.0),                                                # Q = 0
    lambda: ren.PassiveREN(2, 3, 4, 2, rho=1.0, nu=0.3),                                        # ν ≥ 1/(4ρ)
    lambda: ren.PassiveREN(2, 3, 4, 3, rho=1.0),                                                # m ≠ p
    # a bad size is the same typed error for every type, before any array is built from it
    lambda: ren.LipschitzREN(-1, 3, 4, 1, gamma=1.0),
    lambda: ren.LipschitzREN(2, 3, 4, 1.5, gamma=1.0),
    lambda: ren.GeneralREN(2, 3, 4, -2, Q=-np.eye(2), S=np.zeros((2, 2)), R=np.eye(2)),
    lambda: ren.PassiveREN(-2, 3, 4, -2, rho=1.0),
    lambda: ren.PassiveREN(2.0, 3, 4, 2, rho=1.0),
    # what is no real number is the same typed error, naming the argument, not float()'s TypeError
    lambda: ren.LipschitzREN(2, 3, 4, 1, gamma=None),
    lambda: ren.LipschitzREN(2, 3, 4, 1, gamma="3"),
    lambda: ren.LipschitzREN(2, 3, 4, 1, gamma=True),
    lambda: ren.LipschitzREN(2, 3, 4, 1, gamma=2 + 0j),
    lambda: ren.ContractingREN(2, 3, 4, 1, alpha_bar=None),
    lambda: ren.ContractingREN(2, 3, 4, 1, eps="1e-6"),
    lambda: ren.ContractingREN(2, 3, 4, 1, seed=1.5),
    lambda: ren.ContractingREN(2, 3, 4, 1, seed=True),
    lambda: ren.GeneralREN(2, 3, 4, 2, Q=-np.eye(2), S=np.zeros((2, 2)), R=np.eye(2), feedthrough_margin=None),
    lambda: ren.PassiveREN(2, 3, 4, 2, rho=torch.ones(2)),
])
def test_uncertifiable_requests_are_refused(make):
    with pytest.raises(RENConstructionError):
        make()


def test_numpy_and_torch_scalars_are_numbers_and_a_numpy_seed_draws_as_the_same_int():
    a = ren.LipschitzREN(2, 3, 4, 1, gamma=torch.tensor(2.0), seed=3)
    b = ren.LipschitzREN(2, 3, 4, 1, gamma=np.float32(2.0), seed=np.int64(3))
    assert a.gamma == b.gamma == 2.0 and all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters()))


@pytest.mark.parametrize("gamma", [1e-6, 1e20])
def test_outside_the_range_float64_can_verify_the_bound_is_not_claimed_and_contraction_still_is(gamma):
    # README, design notes: the Lipschitz LMI's margin falls as γ² below 1 while its rounding bound grows as 1/γ (and
    # as γ above): outside about [10⁻², 10⁸] the closed-form certificate may not verify. It must then say so
    from contraction.lmi import check_certificate
    model = ren.LipschitzREN(2, 3, 4, 1, gamma=gamma, seed=0)
    cert = model.certificate()
    chk = check_certificate(model.explicit(torch.float64), cert.P, cert.multiplier, cert.alpha_bar, gamma=gamma)
    assert not chk.supply.verified and not chk.verified and chk.contraction.verified


def test_an_input_or_state_of_the_wrong_size_is_refused_with_the_models_size():
    model = ren.LipschitzREN(2, 4, 8, 3, gamma=1.0, seed=0)
    E = model.explicit()
    for call, what in [(lambda: model.rollout(None, torch.randn(3, 5, 7)), "u_seq .* last size 2"),
                       (lambda: model.rollout(torch.zeros(3, 5), torch.randn(3, 5, 2)), "x0 .* last size 4"),
                       (lambda: model.rollout(torch.zeros(2, 4), torch.randn(3, 5, 2)), "2 rows for 3"),
                       (lambda: E.step(torch.zeros(1, 5), torch.zeros(1, 2)), "x .* last size 4"),
                       (lambda: model.step(torch.zeros(3)), "u .* last size 2")]:
        with pytest.raises(ValueError, match=what):
            call()
    y, x = model.rollout(torch.zeros(4), torch.randn(3, 5, 2))     # one initial state for every sequence
    assert y.shape == (3, 5, 3) and x.shape == (3, 4)


@given(ren_specs(kinds=("lipschitz",), scales=(0.3, 1.0, 3.0)), st.sampled_from([1.0, 1.5, 4.0]),
       st.sampled_from([1.0, 1.4]))
def test_rescaled_lipschitz_ren_computes_the_scaled_output(spec, widen, factor):
    """γ → widen·γ with output ×factor (factor ≤ widen): same function up to the factor, for random
    direct parameters (not only initialisations) and inputs large enough to saturate tanh."""
    model = build(spec)
    if factor > widen:
        with pytest.raises(RENConstructionError):
            model.rescaled(spec["gamma"] * widen, factor)
        return
    new = model.rescaled(spec["gamma"] * widen, factor)
    assert new.gamma == spec["gamma"] * widen and type(new) is ren.LipschitzREN
    u = torch.randn(3, 12, spec["m"], generator=torch.Generator().manual_seed(spec["seed"]), dtype=torch.float64) * 5
    x0 = torch.randn(3, spec["n"], dtype=torch.float64)
    y_old, x_old = model.rollout(x0, u)
    y_new, x_new = new.rollout(x0, u)
    scale = 1.0 + y_old.abs().amax().item()
    assert torch.allclose(y_new, factor * y_old, atol=1e-9 * scale, rtol=0)
    x_scale = 1.0 + (x_old.abs().max().item() if x_old.numel() else 0.0)
    assert torch.allclose(x_new, x_old, atol=1e-9 * x_scale, rtol=0)


def test_rescaled_into_a_smaller_class_and_refusals():
    """Halving the output fits the class γ/2 exactly; a bound the scaled model would exceed, a
    non-positive factor and a non-finite γ are refused."""
    model = ren.LipschitzREN(4, 3, 6, 2, gamma=2.0, seed=3, dtype=torch.float64)
    with torch.no_grad():
        model.C2.normal_(); model.D21.normal_(); model.X3.add_(0.3)
    half = model.rescaled(gamma=1.0, output_factor=0.5)
    u = torch.randn(2, 9, 4, dtype=torch.float64)
    assert torch.allclose(half.rollout(None, u)[0], 0.5 * model.rollout(None, u)[0], atol=1e-10)
    for gamma, factor in ((0.9, 0.5), (2.0, 0.0), (2.0, -1.0), (float("nan"), 1.0), (1.9, 1.0)):
        with pytest.raises(RENConstructionError):
            model.rescaled(gamma, factor)


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("B", [1, 2, 3])
def test_a_bound_step_computes_the_batched_step_in_its_own_arrays(compiled, B):
    # ren.BoundStep: inputs written in place, [x_next, y] read in place, equal to step_batch; its arrays are its own
    # (a step_batch call of the same stepper does not touch them)
    model = ren.LipschitzREN(7, 5, 19, 3, gamma=2.0, seed=B, dtype=torch.float64)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    stepper = model.explicit(torch.float64).detach().stepper()
    if not compiled:
        stepper._lib = None
    step = stepper.bound(B)
    rng = np.random.default_rng(B)
    X, U = rng.standard_normal((B, 5)), rng.standard_normal((B, 7))
    step.x[...], step.u[...] = X, U
    step()
    Xn, Y = stepper.step_batch(X, U)
    assert np.allclose(step.out, np.hstack([Xn, Y]), rtol=0, atol=1e-13)
    before = step.out.copy()
    stepper.step_batch(X + 1.0, U - 1.0)
    assert np.array_equal(step.out, before) and np.array_equal(step.x, X)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10 ** 6), st.floats(0.0, 0.95), st.integers(1, 3))
def test_a_ren_behind_an_input_low_pass_is_one_explicit_model_that_flies_the_cascade(seed, pole, channels):
    # ren.with_input_low_pass(E): its rollout from the zero state is the filter (written out here) followed by E,
    # and its compiled stepper steps the same sequence
    model = ren.LipschitzREN(3, 4, 6, 2, gamma=2.0, seed=seed % 1000, dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=p.dtype))
        E = model.explicit(torch.float64)
        C = ren.with_input_low_pass(E, channels, pole)
        u = torch.randn(2, 30, 3, generator=g, dtype=torch.float64)
        f, filtered = torch.zeros(2, channels, dtype=torch.float64), u.clone()
        for t in range(30):
            f = pole * f + (1 - pole) * u[:, t, :channels]
            filtered[:, t, :channels] = f
        y_cascade = E.rollout(None, filtered)[0]
        y = C.rollout(None, u)[0]
    assert C.sizes["state_dim"] == 4 + channels
    assert torch.allclose(y, y_cascade, atol=1e-12)
    st_, x = C.stepper(), np.zeros(4 + channels)
    for t in range(30):
        x, yt = st_.step(x, u[0, t].numpy())
    assert np.allclose(yt, y[0, -1].numpy(), atol=1e-10)
    assert np.allclose(x[4:], f[0].numpy(), atol=1e-12)   # the filter's state is the last part of the state
    with pytest.raises(ValueError, match="pole"):
        ren.with_input_low_pass(E, channels, 1.0)
