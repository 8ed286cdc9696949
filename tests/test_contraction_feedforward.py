"""``contraction.feedforward``: a network's stateless explicit model is the network, and its certified Lipschitz
bound sits between what gradient ascent finds and the product of the weights' norms."""
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from torch import nn

from contraction.feedforward import UnsupportedLayer, feedforward_lipschitz, feedforward_matrices

# name → (module, the unit's function as this test writes it, the slope bound c by which the model divides it)
_ACTIVATIONS = {
    "tanh": (nn.Tanh, np.tanh, 1.0),
    "relu": (nn.ReLU, lambda v: np.maximum(v, 0.0), 1.0),
    "sigmoid": (nn.Sigmoid, lambda v: 1.0 / (1.0 + np.exp(-v)), 0.25),
    "leaky": (lambda: nn.LeakyReLU(0.1), lambda v: np.where(v > 0, v, 0.1 * v), 1.0),
    "elu": (nn.ELU, lambda v: np.where(v > 0, v, np.expm1(np.minimum(v, 0.0))), 1.0),
    "softplus": (nn.Softplus, lambda v: np.where(v > 20.0, v, np.logaddexp(0.0, v)), 1.0),   # torch's threshold
}


@st.composite
def networks(draw):
    """A random network: Linear layers with activations between them — sometimes none (two Linear in a row), sometimes
    two — and sometimes one at the end; zero biases, so that the explicit model (which has none) is the network."""
    m = draw(st.integers(1, 4))
    scale = draw(st.sampled_from((0.3, 1.0, 3.0)))
    seed = draw(st.integers(0, 2 ** 31 - 1))
    spec, width = [], m
    for _ in range(draw(st.integers(1, 3))):
        out = draw(st.integers(1, 6))
        spec.append(("linear", width, out))
        width = out
        acts = draw(st.sampled_from((0, 1, 1, 2)))
        spec += [("act", draw(st.sampled_from(sorted(_ACTIVATIONS)))) for _ in range(acts)]
    spec.append(("linear", width, draw(st.integers(1, 3))))
    if draw(st.booleans()):
        spec.append(("act", draw(st.sampled_from(sorted(_ACTIVATIONS)))))
    g = torch.Generator().manual_seed(seed)
    modules = []
    for item in spec:
        if item[0] == "linear":
            lin = nn.Linear(item[1], item[2], bias=False)
            with torch.no_grad():
                lin.weight.copy_(scale * torch.randn(item[2], item[1], generator=g) / np.sqrt(item[1]))
            modules.append(lin)
        else:
            modules.append(_ACTIVATIONS[item[1]][0]())
    return nn.Sequential(*modules).double(), spec


def _units(spec):
    """The hidden layers the model must have, written from the spec: (size, function, c) for each activation, and an
    identity layer (c = 1) for each Linear followed by another Linear."""
    units, width = [], None
    for k, item in enumerate(spec):
        if item[0] == "linear":
            width = item[2]
            if k + 1 < len(spec) and spec[k + 1][0] == "linear":
                units.append((width, lambda v: v, 1.0))
        else:
            units.append((width, *_ACTIVATIONS[item[1]][1:]))
    return units


def _explicit_output(M, units, u):
    """y = D21 w + D22 u with w solved layer by layer (D11 strictly block lower triangular), w_k = φ_k(v_k) / c_k."""
    w = np.zeros(M.q)
    start = 0
    for size, fn, c in units:
        block = slice(start, start + size)
        v = M.D11[block] @ w + M.D12[block] @ u
        assert not M.D11[block, start:].any()        # a layer reads only the layers before it
        w[block] = fn(v) / c
        start += size
    assert start == M.q
    return M.D21 @ w + M.D22 @ u


@settings(max_examples=25, deadline=None)
@given(networks(), st.integers(0, 2 ** 16))
def test_the_stateless_explicit_model_is_the_network_and_its_certified_bound_lies_between_the_bracket(case, seed):
    net, spec = case
    M = feedforward_matrices(net)
    assert M.n == 0 and M.A.shape == (0, 0)
    u = np.random.default_rng(seed).standard_normal((5, M.m)) * 3.0
    with torch.no_grad():
        y = net(torch.as_tensor(u)).numpy()
    units = _units(spec)
    for i in range(5):
        assert np.allclose(_explicit_output(M, units, u[i]), y[i], rtol=1e-12, atol=1e-12)
    bound = feedforward_lipschitz(net, starts=8, iters=15, seed=seed)
    assert bound.verified
    # gradient ascent finds Jacobian norms the function really has; the product of norms is a valid bound that
    # LipSDP's multipliers include (up to the search's 10⁻⁴ tolerance and margin)
    assert bound.lower <= bound.gamma * (1 + 1e-9)
    assert bound.gamma <= bound.product_bound * (1 + 1e-3)
    assert next(net.parameters()).dtype == torch.float64      # evaluated on a copy


def test_one_neuron_is_certified_at_its_exact_constant_and_a_linear_net_at_its_norm():
    net = nn.Sequential(nn.Linear(3, 1, bias=True), nn.Tanh(), nn.Linear(1, 1))
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([[1.0, 2.0, 2.0]]))
        net[2].weight.copy_(torch.tensor([[-0.5]]))
    bound = feedforward_lipschitz(net)
    assert 1.5 <= bound.gamma <= 1.5 * (1 + 1e-3) and bound.lower == pytest.approx(1.5, rel=1e-6)  # tanh′(0) = 1
    W = np.random.default_rng(0).standard_normal((3, 4))
    linear = feedforward_matrices([W])
    assert linear.q == 0 and np.array_equal(linear.D22, W)
    assert np.linalg.norm(W, 2) <= feedforward_lipschitz([W]).gamma <= np.linalg.norm(W, 2) * (1 + 1e-3)
    # two linear layers: an identity layer between them, so their product is never formed
    W2 = np.random.default_rng(1).standard_normal((2, 3))
    two = nn.Sequential(nn.Linear(4, 3, bias=False), nn.Linear(3, 2, bias=False)).double()
    with torch.no_grad():
        two[0].weight.copy_(torch.as_tensor(W))
        two[1].weight.copy_(torch.as_tensor(W2))
    M = feedforward_matrices(two)
    assert M.q == 3 and np.array_equal(M.D12, W) and np.array_equal(M.D21, W2)
    b = feedforward_lipschitz(two)
    assert np.linalg.norm(W2 @ W, 2) * (1 - 1e-9) <= b.lower <= b.gamma <= b.product_bound * (1 + 1e-3)


class _AdaptedLinear(nn.Linear):
    def forward(self, x):
        return super().forward(x) + 5.0 * x.sum(-1, keepdim=True)


def test_the_end_to_end_policy_network_is_certified_and_what_cannot_be_modelled_is_refused_by_name():
    from quad.baselines import EndToEndPolicy
    policy = EndToEndPolicy(seed=0)
    bound = feedforward_lipschitz(policy.net, starts=4, iters=10)
    assert bound.verified and bound.lower <= bound.gamma <= bound.product_bound * (1 + 1e-3)
    assert next(policy.parameters()).dtype == torch.float32          # the caller's network is not converted
    for net, reason in ((nn.Sequential(nn.Linear(2, 3), nn.GELU()), "GELU"),      # GELU's slope leaves [0, 1]
                        (nn.Sequential(nn.Tanh(), nn.Linear(2, 3)), "starts with an activation"),
                        (nn.Sequential(nn.Linear(2, 3), nn.Tanh(), nn.Linear(4, 1)), "reads 4 features"),
                        (nn.Sequential(nn.Linear(2, 3), nn.LeakyReLU(-0.5)), "LeakyReLU"),
                        (nn.Sequential(), "no layers"),
                        (nn.Sequential(_AdaptedLinear(2, 3), nn.Tanh()), "_AdaptedLinear")):   # not its weight
        with pytest.raises(UnsupportedLayer, match=reason):
            feedforward_matrices(net)
    nan = nn.Sequential(nn.Linear(3, 2), nn.Tanh(), nn.Linear(2, 1))
    with torch.no_grad():
        nan[0].weight[0, 0] = float("nan")
    with pytest.raises(ValueError, match="layer 0 .* not finite"):
        feedforward_lipschitz(nan)
    # what is the identity at evaluation adds no layer, and a batch-shaped layer (Flatten) still gets its lower bound
    wrapped = nn.Sequential(nn.Flatten(), nn.Sequential(nn.Linear(3, 4), nn.ReLU()), nn.Dropout(0.5), nn.Identity(),
                            nn.Linear(4, 2))
    b = feedforward_lipschitz(wrapped, starts=4, iters=10)
    assert feedforward_matrices(wrapped).q == 4 and b.verified and 0 < b.lower <= b.gamma
