"""Direct (free) parameters of a REN and the machinery every REN type shares.

Vocabulary (as in RobustNeuralNetworks.jl): *direct* parameters are unconstrained tensors the
optimiser updates; each REN type maps them to an *implicit* model satisfying its certificate LMI
by construction (``_implicit``), and :func:`ren.explicit.implicit_to_explicit` maps that to the
*explicit* model that is evaluated. The guarantee holds for every value of the direct parameters.
"""
from __future__ import annotations

import contextlib
import contextvars
import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch
from torch import nn

from .errors import RENConstructionError
from .explicit import Explicit, explicit_rollout, explicit_step, implicit_to_explicit, activation_fn

__all__ = ["REN", "Certificate", "check_sizes", "real_number"]

_INITS = ("random", "long_memory")


@dataclass
class Certificate:
    """Closed-form certificate of a REN's explicit model, float64.

    ``P`` (n, n) and the multiplier ``multiplier`` (q,) (Λ = diag) satisfy the explicit-form LMI of
    ``kind`` ('contracting', 'lipschitz', 'general', 'passive') for rate ``alpha_bar``, and for
    Lipschitz / (Q, S, R) types the supply given by ``gamma`` or ``(Q, S, R)``.
    """

    kind: str
    P: np.ndarray
    multiplier: np.ndarray
    alpha_bar: float
    gamma: Optional[float] = None
    Q: Optional[np.ndarray] = None
    S: Optional[np.ndarray] = None
    R: Optional[np.ndarray] = None
    extra: dict = field(default_factory=dict)


_NO_DRAW = object()   # the "generator" of a model built only to receive saved parameters
_ALLOCATE_ONLY = contextvars.ContextVar("ren_allocate_only", default=False)


@contextlib.contextmanager
def _allocating_only():
    """REN types built inside get zero direct parameters of the right shapes and draw no random numbers: for a
    model whose every parameter is then overwritten (:func:`ren.io.model_from_config`). So loading a file does
    not advance torch's global random generator, and does not pay for an initialisation it discards."""
    token = _ALLOCATE_ONLY.set(True)
    try:
        yield
    finally:
        _ALLOCATE_ONLY.reset(token)


def _randn(*shape: int, gen) -> torch.Tensor:
    """Standard normal float64 draws from ``gen`` (None: torch's global generator); zeros for :data:`_NO_DRAW`."""
    if gen is _NO_DRAW:
        return torch.zeros(*shape, dtype=torch.float64)
    return torch.randn(*shape, generator=gen, dtype=torch.float64)


def _glorot(rows: int, cols: int, gen) -> torch.Tensor:
    std = math.sqrt(2.0 / max(rows + cols, 1))
    return _randn(rows, cols, gen=gen) * std


def real_number(name: str, value) -> float:
    """``value`` as a float, or :class:`RENConstructionError` naming ``name`` for what is no real number (None, a
    string, a bool, a complex) — rather than the TypeError of ``float()`` or a comparison deep in the constructor."""
    if isinstance(value, (bool, str, bytes, complex)) or np.iscomplexobj(value) or not hasattr(value, "__float__"):
        raise RENConstructionError(f"{name} must be a real number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):     # e.g. a tensor of more than one element
        raise RENConstructionError(f"{name} must be a real number, got {value!r}") from None


def check_sizes(input_dim, state_dim, hidden_dim, output_dim) -> None:
    """Raise :class:`RENConstructionError` unless the four sizes are non-negative integers with an input or an
    output. Each REN type calls it before it builds anything from the sizes."""
    for name, val in (("input_dim", input_dim), ("state_dim", state_dim),
                      ("hidden_dim", hidden_dim), ("output_dim", output_dim)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 0:
            raise RENConstructionError(f"{name} must be a non-negative integer, got {val!r}")
    if input_dim + output_dim == 0:
        raise RENConstructionError("a REN needs at least one input or output")


class REN(nn.Module):
    """Base class: a Recurrent Equilibrium Network with a certificate by construction.

    Parameters
    ----------
    input_dim, state_dim, hidden_dim, output_dim : int
        m, n, q, p. Any may be zero except that a REN with ``input_dim == 0`` has no use.
    alpha_bar : float, default 1.0
        Contraction-rate bound ᾱ ∈ (0, 1]: V(Δx⁺) ≤ ᾱ² V(Δx) for equal inputs (ᾱ = 1: contracting
        but with no prescribed rate beyond the strictness of the LMI).
    activation : {'tanh', 'relu', 'identity'}
        Elementwise nonlinearity, slope-restricted to [0, 1].
    bias : bool, default True
        With ``False`` the model has no biases and maps zero state and zero input to zero for every
        parameter value (required of a Youla operator).
    init : {'random', 'long_memory'}
        'long_memory' starts with A ≈ 0.95 ᾱ I (slow modes), useful for long-horizon tasks.
    polar : bool, default True
        Polar parameterisation H0 = ρ² XᵀX / ‖X‖²_F + εI with a trainable scalar ρ.
    zero_output_init : bool, default False
        Start with C2 = 0, D21 = 0 and D22 = 0 where the type allows, so y ≡ by at initialisation.
    eps : float, default 1e-6
        Strictness margin: H0 = G + ε·(1 + tr(G)/N)·I with G = XᵀX (or its polar form), N = 2n+q.
    seed : int, optional
        Seed of the initialisation (otherwise torch's global generator).
    dtype : torch.dtype, default torch.float32
        Dtype of the direct parameters.
    """

    kind = "base"

    def __init__(self, input_dim: int, state_dim: int, hidden_dim: int, output_dim: int, *,
                 alpha_bar: float = 1.0, activation: str = "tanh", bias: bool = True,
                 init: str = "random", polar: bool = True, zero_output_init: bool = False,
                 eps: float = 1e-6, seed: Optional[int] = None, dtype: torch.dtype = torch.float32):
        super().__init__()
        check_sizes(input_dim, state_dim, hidden_dim, output_dim)
        alpha_bar, eps = real_number("alpha_bar", alpha_bar), real_number("eps", eps)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise RENConstructionError(f"seed must be an integer or None, got {seed!r}")
        seed = None if seed is None else int(seed)         # torch's generator takes a Python int only
        if not (0.0 < alpha_bar <= 1.0):
            raise RENConstructionError(f"alpha_bar must lie in (0, 1], got {alpha_bar}")
        try:
            activation_fn(activation)
        except ValueError as exc:
            raise RENConstructionError(str(exc)) from None
        if init not in _INITS:
            raise RENConstructionError(f"init must be one of {_INITS}, got {init!r}")
        if not (eps > 0.0 and math.isfinite(eps)):
            raise RENConstructionError(f"eps must be positive, got {eps}")
        self.input_dim, self.state_dim = int(input_dim), int(state_dim)
        self.hidden_dim, self.output_dim = int(hidden_dim), int(output_dim)
        self.alpha_bar, self.activation, self.eps = alpha_bar, activation, float(eps)
        self.has_bias, self.polar, self.init_scheme = bool(bias), bool(polar), init
        self.zero_output_init = bool(zero_output_init)
        self._state: Optional[torch.Tensor] = None
        self._cache_key = None
        self._cache: Optional[Explicit] = None
        if _ALLOCATE_ONLY.get():
            gen = _NO_DRAW
        else:
            gen = torch.Generator().manual_seed(seed) if seed is not None else None
        self._init_direct(gen, dtype)

    # -- direct parameters ---------------------------------------------------------------------
    def _init_direct(self, gen, dtype) -> None:
        n, q, m, p = self.state_dim, self.hidden_dim, self.input_dim, self.output_dim
        N = 2 * n + q
        if gen is _NO_DRAW:
            X = torch.zeros(N, N, dtype=torch.float64)
        elif self.init_scheme == "long_memory":
            X = self._long_memory_X(gen)
        else:
            X = _randn(N, N, gen=gen) / math.sqrt(max(N, 1))
        par = lambda t: nn.Parameter(t.to(dtype))  # noqa: E731
        self.X = par(X)
        if self.polar:
            self.polar_scale = par(torch.linalg.norm(X).reshape(()) if N > 0 else torch.ones(()))
        self.Y1 = par(_glorot(n, n, gen) if self.init_scheme == "random" else torch.zeros(n, n, dtype=torch.float64))
        self.B2 = par(_glorot(n, m, gen))
        self.D12 = par(_glorot(q, m, gen))
        zero = self.zero_output_init
        self.C2 = par(torch.zeros(p, n, dtype=torch.float64) if zero else _glorot(p, n, gen))
        self.D21 = par(torch.zeros(p, q, dtype=torch.float64) if zero else _glorot(p, q, gen))
        if self.has_bias:
            self.bx = par(torch.zeros(n, dtype=torch.float64))
            self.bv = par(torch.zeros(q, dtype=torch.float64))
            self.by = par(torch.zeros(p, dtype=torch.float64))
        self._init_output(gen, dtype)

    def _init_output(self, gen, dtype) -> None:
        """Type-specific direct parameters of the feedthrough D22."""

    def _long_memory_X(self, gen) -> torch.Tensor:
        """X with XᵀX + εI = H for E = I/ᾱ², 𝒫 = I, F = 0.95 ᾱ E, so A = E⁻¹F = 0.95 ᾱ I.

        Positive definite because the (x, x⁺) Schur complement is 2E − 𝒫/ᾱ² − FᵀF·… = 0.0975/ᾱ² > 0;
        small random C1, B1, D11 couple the neurons in.
        """
        n, q = self.state_dim, self.hidden_dim
        a = self.alpha_bar
        E = torch.eye(n, dtype=torch.float64) / a ** 2
        F = 0.95 * a * E
        Pcal = torch.eye(n, dtype=torch.float64)
        D11 = torch.tril(torch.randn(q, q, generator=gen, dtype=torch.float64), -1) * (0.2 / math.sqrt(max(q, 1)))
        W = 2.0 * torch.eye(q, dtype=torch.float64) - D11 - D11.T
        C1 = torch.randn(q, n, generator=gen, dtype=torch.float64) * (0.02 / math.sqrt(max(n, 1)))
        B1 = torch.randn(n, q, generator=gen, dtype=torch.float64) * (0.02 / math.sqrt(max(q, 1)))
        H = torch.zeros(2 * n + q, 2 * n + q, dtype=torch.float64)
        H[:n, :n] = 2 * E - Pcal / a ** 2
        H[n:n + q, :n] = -C1
        H[:n, n:n + q] = -C1.T
        H[n:n + q, n:n + q] = W
        H[n + q:, :n] = F
        H[:n, n + q:] = F.T
        H[n + q:, n:n + q] = B1
        H[n:n + q, n + q:] = B1.T
        H[n + q:, n + q:] = Pcal
        H = H - self.eps * torch.eye(2 * n + q, dtype=torch.float64)
        try:
            L = torch.linalg.cholesky(H)
        except RuntimeError as exc:  # pragma: no cover - the blocks above are chosen to be definite
            raise RENConstructionError(f"long-memory initialisation is not definite: {exc}") from exc
        return L.T.contiguous()

    def _direct(self, dtype) -> dict:
        """Direct parameters cast to ``dtype`` (differentiable), biases as zeros when absent."""
        n, q, p = self.state_dim, self.hidden_dim, self.output_dim
        d = {name: prm.to(dtype) for name, prm in self.named_parameters(recurse=False)}
        if not self.has_bias:
            dev = self.X.device
            d["bx"] = torch.zeros(n, dtype=dtype, device=dev)
            d["bv"] = torch.zeros(q, dtype=dtype, device=dev)
            d["by"] = torch.zeros(p, dtype=dtype, device=dev)
        return d

    def _H0(self, d: dict) -> torch.Tensor:
        X = d["X"]
        N = X.shape[0]
        eye = torch.eye(N, dtype=X.dtype, device=X.device)
        G = X.T @ X
        if self.polar and N > 0:
            G = d["polar_scale"] ** 2 * G / (X * X).sum()
        # Scale-aware strictness: ε relative to the mean eigenvalue of G (and at least ε), so the
        # margin of the certificate does not vanish relative to rounding when the weights grow.
        scale = 1.0 + torch.diagonal(G).sum().detach() / max(N, 1)
        return G + self.eps * scale * eye

    def _X_for_H0(self, H0: torch.Tensor):
        """Direct ``X`` (and ``polar_scale`` when polar), float64, whose :meth:`_H0` is ``H0``.

        Inverts H0 = G + ε(1 + tr(G)/N)·I; raises :class:`RENConstructionError` when the G this
        needs is not positive definite.
        """
        H0 = 0.5 * (H0 + H0.T).to(torch.float64)
        N = H0.shape[0]
        trace_G = (torch.diagonal(H0).sum() - self.eps * N) / (1.0 + self.eps)
        G = H0 - self.eps * (1.0 + trace_G / max(N, 1)) * torch.eye(N, dtype=torch.float64)
        try:
            X = torch.linalg.cholesky(G).T.contiguous()
        except RuntimeError:
            raise RENConstructionError("H0 − ε·I is not positive definite: no direct X reaches it") from None
        return X, (torch.linalg.norm(X).reshape(()) if self.polar else None)

    def _implicit(self, d: dict):
        """Return ``(H, D22)`` for this type. Subclasses implement it."""
        raise NotImplementedError

    # -- explicit model and certificate --------------------------------------------------------
    def _build(self, dtype):
        if dtype is None:
            dtype = self.X.dtype
        d = self._direct(dtype)
        # Every matrix inverted on the way (E, the Cayley transforms' I + M, …) is invertible in exact arithmetic for
        # every parameter value; one singular in this precision means parameters of absurd scale (a file's ×10²⁰)
        try:
            H, D22 = self._implicit(d)
            H = 0.5 * (H + H.T)
            return implicit_to_explicit(H, d["Y1"], d["B2"], d["D12"], d["C2"], d["D21"], D22,
                                        d["bx"], d["bv"], d["by"], self.alpha_bar,
                                        self.state_dim, self.hidden_dim, self.activation)
        except torch.linalg.LinAlgError as exc:
            largest = max((float(v.detach().abs().max()) for v in d.values() if v.numel()), default=0.0)
            reason = str(exc).split(":")[0] if ":" in str(exc) else type(exc).__name__
            raise RENConstructionError(
                f"the direct parameters (largest |entry| {largest:.3g}) cannot be built into an explicit model in "
                f"{dtype}: a matrix that is invertible in exact arithmetic is singular here ({reason})") from None

    def explicit(self, dtype: Optional[torch.dtype] = None) -> Explicit:
        """The explicit model, computed from the direct parameters (differentiable).

        Compute it once per rollout. ``dtype=torch.float64`` for certification.
        """
        return self._build(dtype)[0]

    def certificate(self) -> Certificate:
        """The closed-form certificate (P = Eᵀ𝒫⁻¹E, Λ) and the prescribed bounds, in float64."""
        with torch.no_grad():
            _, E, Pcal, lam = self._build(torch.float64)
            P = E.T @ torch.linalg.solve(Pcal, E) if self.state_dim > 0 else E
            P = 0.5 * (P + P.T)
        return self._make_certificate(P.cpu().numpy(), lam.cpu().numpy())

    def _make_certificate(self, P, lam) -> Certificate:
        return Certificate(kind=self.kind, P=P, multiplier=lam, alpha_bar=self.alpha_bar)

    # -- simulation ----------------------------------------------------------------------------
    def rollout(self, x0: Optional[torch.Tensor], u_seq: torch.Tensor, explicit: Optional[Explicit] = None):
        """Simulate ``u_seq`` ((T, m) or (B, T, m)) from ``x0`` (None: zeros).

        Returns ``(y_seq, x_final)``. The explicit model is computed once for the whole rollout,
        in the dtype of ``u_seq``.
        """
        E = explicit if explicit is not None else self.explicit(u_seq.dtype)
        return explicit_rollout(E, x0, u_seq)

    def forward(self, u_seq: torch.Tensor, x0: Optional[torch.Tensor] = None):
        """Same as :meth:`rollout`, with arguments ordered as in torch RNNs."""
        return self.rollout(x0, u_seq)

    def _cached_explicit(self, dtype) -> Explicit:
        key = (dtype, torch.is_grad_enabled(),
               tuple((id(p), p._version) for p in self.parameters()))
        if key != self._cache_key:
            self._cache = self.explicit(dtype)
            self._cache_key = key
        return self._cache

    def reset(self, batch_size: Optional[int] = None, x0: Optional[torch.Tensor] = None) -> None:
        """Reset the persistent state used by :meth:`step` (zeros, or ``x0``)."""
        if x0 is not None:
            self._state = x0
        elif batch_size is None:
            self._state = torch.zeros(self.state_dim, dtype=self.X.dtype, device=self.X.device)
        else:
            self._state = torch.zeros(batch_size, self.state_dim, dtype=self.X.dtype, device=self.X.device)

    def step(self, u: torch.Tensor) -> torch.Tensor:
        """Advance the persistent state by one input ``u`` ((m,) or (B, m)); return ``y``.

        The explicit model is cached until a parameter changes (e.g. an optimiser step) or the
        grad mode changes.
        """
        if self._state is None or self._state.shape[:-1] != u.shape[:-1]:
            self.reset(None if u.dim() == 1 else u.shape[0])
        E = self._cached_explicit(u.dtype)
        x_next, y = explicit_step(E, self._state.to(u.dtype), u)
        self._state = x_next
        return y

    @property
    def state(self) -> Optional[torch.Tensor]:
        """The persistent state advanced by :meth:`step`."""
        return self._state

    # -- description ---------------------------------------------------------------------------
    def config(self) -> dict:
        """Plain-data description (type, sizes, bounds, options) used by :func:`ren.save`."""
        return {
            "type": self.kind,
            "input_dim": self.input_dim, "state_dim": self.state_dim,
            "hidden_dim": self.hidden_dim, "output_dim": self.output_dim,
            "alpha_bar": self.alpha_bar, "activation": self.activation, "bias": self.has_bias,
            "init": self.init_scheme, "polar": self.polar, "zero_output_init": self.zero_output_init,
            "eps": self.eps, **self._extra_config(),
        }

    def _extra_config(self) -> dict:
        return {}

    def extra_repr(self) -> str:
        return (f"input_dim={self.input_dim}, state_dim={self.state_dim}, hidden_dim={self.hidden_dim}, "
                f"output_dim={self.output_dim}, alpha_bar={self.alpha_bar}")
