"""Lipschitz bounds of feed-forward networks, certified by the machinery that certifies RENs.

A network ``x₁ = φ₀(W₀u + b₀), …, x_L = φ_{L−1}(W_{L−1}x_{L−1} + b_{L−1}), y = W_L x_L + b_L`` whose activations
are slope-restricted to [0, 1] is the explicit model of :mod:`contraction.lmi` *without a state* (n = 0): the
hidden units of every layer stacked into w, D11 strictly block lower triangular (layer k + 1 reads layer k), D12
the first layer, D21 the last. Its Lipschitz LMI is then LipSDP-Neuron (Fazlyab et al. 2019) — one multiplier per
neuron — and :func:`contraction.search_lipschitz` finds the smallest γ and re-checks it rigorously in float64,
never trusting the solver's status.

Activations with slopes in [0, 1]: ``Tanh``, ``ReLU``, ``ReLU6``, ``Hardtanh``, ``LeakyReLU`` (slope ≥ 0), ``ELU``
(α ≤ 1), ``Softplus``. ``Sigmoid`` and ``Hardsigmoid`` (slopes in [0, 1/4]) enter as 4σ, slope [0, 1], with the ¼
moved into the next layer's weights — exact, since ¼ is a power of two. ``Identity``, ``Dropout`` and ``Flatten`` are
skipped (the identity at evaluation). Two linear layers in a row get an identity layer between them (slope 1 lies in
[0, 1]), so their product is never rounded. Biases do not enter an incremental bound; weights that are not finite are
refused (ValueError).

Examples
--------
>>> import torch
>>> from torch import nn
>>> net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 8), nn.ReLU(), nn.Linear(8, 2))
>>> bound = feedforward_lipschitz(net)
>>> bound.verified, bound.lower <= bound.gamma <= bound.product_bound
(True, True)
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .lmi import ExplicitMatrices

__all__ = ["feedforward_matrices", "feedforward_lipschitz", "FeedforwardBound", "UnsupportedLayer"]


class UnsupportedLayer(TypeError):
    """A layer that is neither linear nor an activation slope-restricted to [0, c] (the message names it)."""


# activation name → the largest slope c (every one of these has slopes in [0, c]); c must be a power of two, so
# that dividing the unit by c (to make its slope [0, 1]) and multiplying the next weights by c are exact
_SLOPE = {"Tanh": 1.0, "ReLU": 1.0, "ReLU6": 1.0, "Hardtanh": 1.0, "Softplus": 1.0, "Sigmoid": 0.25,
          "Hardsigmoid": 0.25}


@dataclass
class FeedforwardBound:
    """A certified Lipschitz bound (2-norm in, 2-norm out) of a feed-forward network.

    Attributes
    ----------
    gamma : float or None
        The certified bound: the smallest γ at which the multipliers found pass the rigorous float64 check.
        None where none passed.
    verified : bool
    lower : float
        The largest Jacobian norm ‖∂y/∂u‖₂ found by gradient ascent from random inputs (only when the network was
        given as torch modules; else NaN): a lower bound on the Lipschitz constant.
    product_bound : float
        Π‖W_k‖₂ · Π c_k, the naive bound LipSDP should never exceed (up to its solver's tolerance).
    sdp : SDPResult
        The full result of :func:`contraction.search_lipschitz`.
    """

    gamma: Optional[float]
    verified: bool
    lower: float
    product_bound: float
    sdp: object


def _given_as_arrays(net) -> bool:
    return all(isinstance(a, np.ndarray) for a in list(net))


def _layers(net) -> list:
    """``[("linear", W) | ("act", name, c), …]`` from a torch ``nn.Sequential`` / list of modules, or from a list of
    weight arrays (tanh between consecutive ones). Modules are matched by their exact type: a subclass may override
    ``forward`` (a Linear with an adapter, say), and then its weight is not the map it computes."""
    items = list(net)
    if _given_as_arrays(items):
        out = []
        for k, W in enumerate(items):
            out.append(("linear", np.asarray(W, dtype=np.float64)))
            if k < len(items) - 1:
                out.append(("act", "Tanh", 1.0))
        return out
    from torch import nn
    out = []
    for module in items:
        name = type(module).__name__
        if type(module) is nn.Sequential:
            out += _layers(module)
        elif type(module) is nn.Linear:
            out.append(("linear", module.weight.detach().to("cpu").double().numpy().copy()))
        elif type(module) in (nn.Dropout, nn.Flatten, nn.Identity):
            continue      # the identity at evaluation; Flatten of a (batch, features) input changes nothing
        elif type(module) is nn.LeakyReLU and 0 <= module.negative_slope <= 1:
            out.append(("act", name, 1.0))
        elif type(module) is nn.ELU and 0 <= module.alpha <= 1:
            out.append(("act", name, 1.0))
        elif name in _SLOPE and type(module) is getattr(nn, name):
            out.append(("act", name, _SLOPE[name]))
        else:
            raise UnsupportedLayer(f"cannot model {name}: supported are Linear and activations with slopes in [0, c] "
                                   f"({', '.join(sorted(_SLOPE))}, LeakyReLU, ELU with α ≤ 1)")
    return out


def feedforward_matrices(net) -> ExplicitMatrices:
    """The stateless explicit model (n = 0) of a feed-forward network, for the LMIs of :mod:`contraction.lmi`.

    Parameters
    ----------
    net : torch.nn.Sequential, list of modules, or list of (out, in) weight arrays
        Linear layers and activations in order (weight arrays: tanh between consecutive ones).

    Returns
    -------
    ExplicitMatrices
        With A, B1, B2, C1, C2 empty; D11 (q, q), D12 (q, m), D21 (p, q), D22 (p, m), q the hidden units in all.
    """
    return _matrices(_layers(net))


def _matrices(layers: list) -> ExplicitMatrices:
    """:func:`feedforward_matrices` of the parsed layers (:func:`_layers`)."""
    if not layers:
        raise UnsupportedLayer("the network has no layers")
    for k, item in enumerate(layers):
        if item[0] == "linear" and not np.all(np.isfinite(item[1])):
            rows, cols = item[1].shape
            raise ValueError(f"layer {k} (Linear {cols} → {rows}) has weights that are not finite")
    # each hidden layer: (rows: its pre-activation's weights on the previous source, source index, size, c);
    # source -1 is the input u
    hidden, pending, source, width, scale = [], None, -1, None, 1.0
    for item in layers:
        if item[0] == "linear":
            W = item[1] * scale          # the previous unit was divided by c: its readers multiply by c (exact)
            if width is not None and W.shape[1] != width:
                raise UnsupportedLayer(f"a Linear layer reads {W.shape[1]} features where {width} arrive")
            if pending is not None:      # two linear maps in a row: an identity layer keeps their product unrounded
                hidden.append((pending, source, pending.shape[0], 1.0))
                source, scale = len(hidden) - 1, 1.0
                W = item[1]
            pending, width, scale = W, W.shape[0], 1.0
        else:
            _, _, c = item
            if pending is None:          # an activation applied directly to the input or to another activation
                if width is None:
                    raise UnsupportedLayer("the network starts with an activation: its input width is unknown")
                pending = np.eye(width) * scale
            hidden.append((pending, source, pending.shape[0], c))
            source, pending, scale = len(hidden) - 1, None, c
    m = layers[0][1].shape[1]            # the first layer is linear: an activation first was refused above
    offsets = np.cumsum([0] + [h[2] for h in hidden])
    q = int(offsets[-1])
    D11, D12 = np.zeros((q, q)), np.zeros((q, m))
    for k, (rows, src, size, _) in enumerate(hidden):
        block = slice(offsets[k], offsets[k + 1])
        if src < 0:
            D12[block] = rows
        else:
            D11[block, offsets[src]:offsets[src + 1]] = rows
    if pending is not None:              # the network ends with a linear layer
        p = pending.shape[0]
        D21, D22 = np.zeros((p, q)), np.zeros((p, m))
        if source < 0:
            D22[:] = pending
        else:
            D21[:, offsets[source]:offsets[source + 1]] = pending
    else:                                # it ends with an activation: y is that layer, times its c
        p = hidden[-1][2]
        D21, D22 = np.zeros((p, q)), np.zeros((p, m))
        D21[:, offsets[-2]:offsets[-1]] = np.eye(p) * scale
    z = np.zeros
    return ExplicitMatrices(A=z((0, 0)), B1=z((0, q)), B2=z((0, m)), C1=z((q, 0)), D11=D11, D12=D12, C2=z((p, 0)),
                            D21=D21, D22=D22)


def _product_bound(layers) -> float:
    return float(np.prod([np.linalg.norm(item[1], 2) if item[0] == "linear" else item[2] for item in layers]))


def _gradient_lower_bound(net, m: int, starts: int, iters: int, seed: int) -> float:
    """max ‖J(u)‖₂ over gradient ascent on the top singular value of the Jacobian from random inputs."""
    import torch
    g = torch.Generator().manual_seed(seed)
    modules = torch.nn.Sequential(*copy.deepcopy(list(net))).double().eval()   # the caller's network untouched
    best = 0.0
    for scale in (0.3, 1.0, 3.0):
        u = (scale * torch.randn(starts, m, generator=g, dtype=torch.float64)).requires_grad_(True)
        opt = torch.optim.Adam([u], lr=0.05 * scale)
        for _ in range(iters):
            # each input as a batch of one: layers such as Flatten expect a batch dimension
            J = torch.func.vmap(torch.func.jacrev(lambda x: modules(x.unsqueeze(0)).squeeze(0)))(u)
            top = torch.linalg.matrix_norm(J, ord=2)
            best = max(best, top.max().item())
            opt.zero_grad()
            (-top.sum()).backward()
            opt.step()
    return best


def feedforward_lipschitz(net, *, solver: Optional[str] = None, starts: int = 16, iters: int = 30,
                          seed: int = 0) -> FeedforwardBound:
    """Certify the Lipschitz bound of a feed-forward network (LipSDP-Neuron, re-checked in float64).

    Parameters
    ----------
    net : torch.nn.Sequential, list of modules, or list of weight arrays
        See :func:`feedforward_matrices`. The network itself is not changed (a float64 copy is evaluated).
    solver : str, optional
        As in :func:`contraction.search_lipschitz` (None: Clarabel where it fits, the barrier method otherwise).
    starts, iters, seed
        The gradient-ascent lower bound: ``starts`` random inputs at each of three scales, ``iters`` Adam steps.

    Returns
    -------
    FeedforwardBound
    """
    from .sdp import search_lipschitz
    layers = _layers(net)
    M = _matrices(layers)
    res = search_lipschitz(M, solver=solver)
    modules = not _given_as_arrays(net)
    lower = _gradient_lower_bound(net, M.m, starts, iters, seed) if modules and iters > 0 else float("nan")
    return FeedforwardBound(res.gamma if res.verified else None, bool(res.verified), lower, _product_bound(layers),
                            res)

