"""The acyclic equilibrium layer: exactness, compiled backward vs finite differences and autograd."""
import pytest
import torch
from hypothesis import given, strategies as st

import ren
from ren import explicit as ex


def _problem(B, q, dtype, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    b = torch.randn(B, q, generator=g, dtype=torch.float64) * 2
    D = torch.tril(torch.randn(q, q, generator=g, dtype=torch.float64), -1) * scale / max(q, 1) ** 0.5
    return b.to(dtype), D.to(dtype)


@given(st.integers(1, 70), st.integers(0, 40), st.sampled_from(["tanh", "relu", "identity"]),
       st.sampled_from([torch.float32, torch.float64]), st.integers(0, 10 ** 6))
def test_equilibrium_residual_at_rounding_level(B, q, act, dtype, seed):
    b, D = _problem(B, q, dtype, seed, scale=0.5 if act == "identity" else 2.0)
    w = ren.equilibrium(b, D, act)
    assert w.shape == (B, q)
    if q == 0:
        return
    resid = w - ex.activation_fn(act)(w @ torch.tril(D, -1).T + b)
    tol = 64 * torch.finfo(dtype).eps * (1 + w.abs().max().item())
    assert resid.abs().max().item() <= tol


@pytest.mark.parametrize("act", ["tanh", "relu"])
def test_compiled_backward_matches_finite_differences(act):
    b, D = _problem(5, 12, torch.float64, 1, scale=1.5)
    b.requires_grad_()
    D.requires_grad_()
    fn = lambda b_, D_: ren.equilibrium(b_, torch.tril(D_, -1), act)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (b, D), eps=1e-6, atol=1e-7, rtol=1e-6)


@given(st.integers(1, 40), st.integers(1, 30), st.sampled_from(["tanh", "relu"]), st.integers(0, 10 ** 6))
def test_compiled_backward_matches_unrolled_autograd(B, q, act, seed):
    b, D = _problem(B, q, torch.float64, seed, scale=2.0)
    g = torch.Generator().manual_seed(seed + 7)
    cot = torch.randn(B, q, generator=g, dtype=torch.float64)
    grads = []
    for solver in (ren.equilibrium, ren.equilibrium_unrolled):
        bb, DD = b.clone().requires_grad_(), D.clone().requires_grad_()
        w = solver(bb, torch.tril(DD, -1), act)
        (w * cot).sum().backward()
        dgrad = DD.grad if DD.grad is not None else torch.zeros_like(DD)  # unused when q = 1
        grads.append((w.detach(), bb.grad, dgrad))
    for a, c in zip(grads[0], grads[1]):
        assert torch.allclose(a, c, atol=1e-12, rtol=1e-10)


@pytest.mark.skipif(not ren.kernel_available(), reason="compiled kernel unavailable")
def test_compiled_kernel_matches_pure_torch_fallback():
    for dtype in (torch.float32, torch.float64):
        b, D = _problem(37, 50, dtype, 3, scale=2.0)
        w_c = ex._eq_forward(b, D, "tanh")
        w_t = ex._forward_torch(b, D, torch.tanh)
        assert torch.allclose(w_c, w_t, atol=10 * torch.finfo(dtype).eps, rtol=0)
        g = torch.randn_like(b)
        y_c = ex._eq_backward(w_c, D.T.contiguous(), g, "tanh")
        y_t = ex._backward_torch(w_c, D, g, "tanh")
        assert torch.allclose(y_c, y_t, atol=100 * torch.finfo(dtype).eps, rtol=1e-4)


@pytest.mark.skipif(not ren.kernel_available(), reason="compiled kernel unavailable")
@given(st.integers(1, 40), st.integers(1, 80), st.sampled_from(["tanh", "relu", "identity"]),
       st.sampled_from([torch.float32, torch.float64]), st.integers(0, 10 ** 6))
def test_the_two_neuron_kernel_computes_what_the_rowwise_kernel_computes(B, q, act, dtype, seed):
    """Odd and even q (the last row alone), partial sample tiles, every activation: the pairwise accumulation
    keeps each neuron's sum in the row-wise order, so the two differ by rounding of multiply-adds at most."""
    from ren._kernel import load_kernel
    b, D = _problem(B, q, dtype, seed, scale=0.5 if act == "identity" else 2.0)
    D = D.contiguous()
    w_row = torch.empty_like(b)
    suffix = "f64" if dtype == torch.float64 else "f32"
    getattr(load_kernel(), "ren_eq_forward_rowwise_" + suffix)(B, q, ex._ptr(D), ex._ptr(b), ex._ptr(w_row),
                                                               ex.ACTIVATION_CODES[act])
    w = ex._eq_forward(b, D, act)
    assert torch.allclose(w, w_row, atol=16 * q * torch.finfo(dtype).eps * (1 + w_row.abs().max().item()), rtol=0)


def test_float32_and_float64_agree():
    b, D = _problem(20, 64, torch.float64, 5, scale=1.0)
    w64 = ren.equilibrium(b, D)
    w32 = ren.equilibrium(b.float(), D.float())
    assert torch.allclose(w32.double(), w64, atol=1e-5)


def test_a_step_gradient_follows_d11_when_it_is_written_in_place_or_replaced():
    """explicit_step keeps D11.T for the backward between steps; a changed D11 must not reuse a stale one."""
    g = torch.Generator().manual_seed(5)
    E = ren.ContractingREN(3, 4, 6, 2).explicit().detach().to(torch.float64)
    x = torch.randn(2, 4, generator=g, dtype=torch.float64)
    u = torch.randn(2, 3, generator=g, dtype=torch.float64)

    def gradient_and_reference(E):
        xs = x.clone().requires_grad_()
        x_next, y = ex.explicit_step(E, xs, u)
        (x_next.sum() + y.sum()).backward()
        xr = x.clone().requires_grad_()
        b = xr @ E.C1.T + u @ E.D12.T + E.bv
        w = ren.equilibrium_unrolled(b, E.D11, E.activation)
        ((xr @ E.A.T + w @ E.B1.T + u @ E.B2.T + E.bx).sum() + (xr @ E.C2.T + w @ E.D21.T + u @ E.D22.T).sum()).backward()
        return xs.grad, xr.grad

    for change in (None, "in place", "replaced"):
        if change == "in place":
            with torch.no_grad():
                E.D11.mul_(-3.0)
        elif change == "replaced":
            E.D11 = torch.tril(torch.randn(6, 6, generator=g, dtype=torch.float64), -1)
        got, want = gradient_and_reference(E)
        assert torch.allclose(got, want, atol=1e-12, rtol=1e-10), change
