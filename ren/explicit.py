"""The explicit REN model, the shared implicit → explicit map, and the acyclic equilibrium layer.

Explicit model (σ elementwise, slope-restricted to [0, 1])::

    x⁺ = A x + B1 w + B2 u + bx
    v  = C1 x + D11 w + D12 u + bv,    w = σ(v)
    y  = C2 x + D21 w + D22 u + by          (y uses the CURRENT x)

Shapes: x (B, n), u (B, m), w (B, q), y (B, p); sequences are batch-first (B, T, ·).
D11 is strictly lower triangular, so the equilibrium is solved exactly in q sequential steps.
"""
from __future__ import annotations

import ctypes
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from ._kernel import ACTIVATION_CODES, load_kernel

__all__ = [
    "Explicit",
    "EXPLICIT_FIELDS",
    "implicit_to_explicit",
    "equilibrium",
    "equilibrium_unrolled",
    "activation_fn",
    "explicit_step",
    "explicit_rollout",
    "NumpyStepper",
    "BoundStep",
    "with_input_low_pass",
]

EXPLICIT_FIELDS = ("A", "B1", "B2", "C1", "D11", "D12", "C2", "D21", "D22", "bx", "bv", "by")


def activation_fn(name: str):
    """The torch function for an activation name ('tanh', 'relu', 'identity')."""
    if name == "tanh":
        return torch.tanh
    if name == "relu":
        return torch.relu
    if name == "identity":
        return lambda v: v
    raise ValueError(f"unknown activation {name!r}; expected one of {sorted(ACTIVATION_CODES)}")


@dataclass
class Explicit:
    """Explicit REN matrices (torch tensors) and the activation name.

    Fields follow the paper's notation; ``bx``, ``bv``, ``by`` are vectors of length n, q, p.
    """

    A: torch.Tensor
    B1: torch.Tensor
    B2: torch.Tensor
    C1: torch.Tensor
    D11: torch.Tensor
    D12: torch.Tensor
    C2: torch.Tensor
    D21: torch.Tensor
    D22: torch.Tensor
    bx: torch.Tensor
    bv: torch.Tensor
    by: torch.Tensor
    activation: str = "tanh"

    @property
    def sizes(self) -> dict:
        """``{'input_dim': m, 'state_dim': n, 'hidden_dim': q, 'output_dim': p}``."""
        return {"input_dim": self.B2.shape[1], "state_dim": self.A.shape[0],
                "hidden_dim": self.D11.shape[0], "output_dim": self.C2.shape[0]}

    def to(self, dtype=None, device=None) -> "Explicit":
        kw = {f: getattr(self, f).to(dtype=dtype, device=device) for f in EXPLICIT_FIELDS}
        return Explicit(**kw, activation=self.activation)

    def d11_transposed(self) -> torch.Tensor:
        """``D11.T`` detached and contiguous, what the equilibrium's backward reads; made once per D11 (a step-by-step
        rollout calls :func:`explicit_step` with the same model at every step), again if D11 is replaced or
        written in place."""
        cached = self.__dict__.get("_d11t")   # (the D11 it was made from, its version, D11.T)
        if cached is None or cached[0] is not self.D11 or cached[1] != self.D11._version:
            cached = (self.D11, self.D11._version, self.D11.detach().T.contiguous())
            self.__dict__["_d11t"] = cached
        return cached[2]

    def detach(self) -> "Explicit":
        return Explicit(**{f: getattr(self, f).detach() for f in EXPLICIT_FIELDS}, activation=self.activation)

    def numpy(self) -> dict:
        """The matrices as float64 numpy arrays, keyed by field name."""
        return {f: getattr(self, f).detach().to(torch.float64).cpu().numpy() for f in EXPLICIT_FIELDS}

    def step(self, x: torch.Tensor, u: torch.Tensor):
        """One step; returns ``(x_next, y)``. See :func:`explicit_step`."""
        return explicit_step(self, x, u)

    def rollout(self, x0: Optional[torch.Tensor], u_seq: torch.Tensor):
        """Simulate a sequence; returns ``(y_seq, x_final)``. See :func:`explicit_rollout`."""
        return explicit_rollout(self, x0, u_seq)

    def stepper(self, weights: str = "float64") -> "NumpyStepper":
        """A fast single-instance stepper for deployment (numpy in, numpy out; ``weights`` see
        :class:`NumpyStepper`)."""
        return NumpyStepper(self, weights)


def implicit_to_explicit(H, Y1, B2_imp, D12_imp, C2, D21, D22, bx, bv, by, alpha_bar, n, q, activation):
    """Shared map from the implicit parameters to the explicit model and its closed-form certificate.

    ``H`` ((2n+q) × (2n+q), symmetric positive definite) is partitioned with block sizes (n, q, n)::

        𝒫 = H33,  F = H31,  B1ᵢ = H32,  C1ᵢ = −H21
        E = ½ (H11 + 𝒫/ᾱ² + Y1 − Y1ᵀ),   Λ = ½ diag(H22),   D11ᵢ = −tril(H22, −1)
        A = E⁻¹F, B1 = E⁻¹B1ᵢ, B2 = E⁻¹B2ᵢ,  C1 = Λ⁻¹C1ᵢ, D11 = Λ⁻¹D11ᵢ, D12 = Λ⁻¹D12ᵢ

    Returns ``(explicit, E, Pcal, lam)``; the certificate of the explicit model is
    ``P = Eᵀ 𝒫⁻¹ E`` with multiplier ``Λ = diag(lam)``.
    """
    H11 = H[:n, :n]
    H21 = H[n:n + q, :n]
    H22 = H[n:n + q, n:n + q]
    H31 = H[n + q:, :n]
    H32 = H[n + q:, n:n + q]
    Pcal = H[n + q:, n + q:]
    E = 0.5 * (H11 + Pcal / alpha_bar ** 2 + Y1 - Y1.T)
    lam = 0.5 * torch.diagonal(H22)
    D11_imp = -torch.tril(H22, -1)
    C1_imp = -H21
    if n > 0:
        # One solve for all three E⁻¹ products.
        AB = torch.linalg.solve(E, torch.cat([H31, H32, B2_imp], dim=1))
        A, B1, B2 = AB[:, :n], AB[:, n:n + q], AB[:, n + q:]
    else:
        A, B1, B2 = H31, H32, B2_imp
    inv_lam = (1.0 / lam).unsqueeze(1)
    explicit = Explicit(A=A, B1=B1, B2=B2, C1=inv_lam * C1_imp, D11=inv_lam * D11_imp,
                        D12=inv_lam * D12_imp, C2=C2, D21=D21, D22=D22, bx=bx, bv=bv, by=by,
                        activation=activation)
    return explicit, E, Pcal, lam


# ----------------------------------------------------------------------------------------------
# Equilibrium layer

def _ptr(t: torch.Tensor):
    return t.data_ptr()


def _forward_torch(b, D11, act):
    q = b.shape[1]
    w = torch.empty_like(b)
    for i in range(q):
        w[:, i] = act(b[:, i] + w[:, :i] @ D11[i, :i])
    return w


def _backward_torch(w, D11, g, act_name):
    J = _slope(w, act_name)
    q = w.shape[1]
    y = torch.empty_like(g)
    for i in range(q - 1, -1, -1):
        y[:, i] = J[:, i] * (g[:, i] + y[:, i + 1:] @ D11[i + 1:, i])
    return y


def _slope(w, act_name):
    if act_name == "tanh":
        return 1.0 - w * w
    if act_name == "relu":
        return (w > 0).to(w.dtype)
    return torch.ones_like(w)


def _kernel_ok(t: torch.Tensor) -> bool:
    return t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)


def _eq_forward(b: torch.Tensor, D11: torch.Tensor, act_name: str) -> torch.Tensor:
    lib = load_kernel()
    if lib is None or not _kernel_ok(b):
        return _forward_torch(b, D11, activation_fn(act_name))
    b = b.contiguous()
    D11 = D11.to(b.dtype).contiguous()
    w = torch.empty_like(b)
    fn = lib.ren_eq_forward_f64 if b.dtype == torch.float64 else lib.ren_eq_forward_f32
    fn(b.shape[0], b.shape[1], _ptr(D11), _ptr(b), _ptr(w), ACTIVATION_CODES[act_name])
    return w


def _eq_backward(w, D11T, g, act_name):
    lib = load_kernel()
    if lib is None or not _kernel_ok(w):
        return _backward_torch(w, D11T.T, g, act_name)
    g = g.contiguous().to(w.dtype)
    y = torch.empty_like(w)
    fn = lib.ren_eq_backward_f64 if w.dtype == torch.float64 else lib.ren_eq_backward_f32
    fn(w.shape[0], w.shape[1], _ptr(D11T), _ptr(w), _ptr(g), _ptr(y), ACTIVATION_CODES[act_name])
    return y


class _AcyclicEquilibrium(torch.autograd.Function):
    """w = σ(D11 w + b), D11 strictly lower triangular; backward by the implicit-function theorem."""

    @staticmethod
    def forward(ctx, b, D11, D11T, act_name):
        w = _eq_forward(b.detach(), D11.detach(), act_name)
        ctx.act_name = act_name
        ctx.save_for_backward(w, D11T.detach())
        return w

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        w, D11T = ctx.saved_tensors
        y = _eq_backward(w, D11T, g, ctx.act_name)  # y = dL/dv
        grad_b = y if ctx.needs_input_grad[0] else None
        grad_D11 = torch.tril(y.T @ w, -1) if ctx.needs_input_grad[1] else None
        return grad_b, grad_D11, None, None


def equilibrium(b: torch.Tensor, D11: torch.Tensor, activation: str = "tanh",
                D11T: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Solve ``w = σ(D11 w + b)`` exactly for strictly lower-triangular ``D11``.

    Parameters
    ----------
    b : (B, q) tensor
        The input-dependent part ``C1 x + D12 u + bv``.
    D11 : (q, q) tensor
        Strictly lower triangular (entries on and above the diagonal are ignored).
    activation : str
        'tanh', 'relu' or 'identity'.
    D11T : (q, q) tensor, optional
        ``D11.T`` made contiguous; pass it when calling once per time step with the same D11.

    Returns
    -------
    w : (B, q) tensor, differentiable in ``b`` and ``D11`` (compiled backward).

    Examples
    --------
    >>> import torch
    >>> D = torch.tril(torch.randn(4, 4, dtype=torch.float64), -1)
    >>> b = torch.randn(2, 4, dtype=torch.float64)
    >>> w = equilibrium(b, D)
    >>> bool(torch.allclose(w, torch.tanh(w @ D.T + b)))
    True
    """
    if b.shape[-1] == 0:
        return b.clone()
    if not (torch.is_grad_enabled() and (b.requires_grad or D11.requires_grad)):
        return _eq_forward(b, D11, activation)
    if D11T is None:   # only the backward reads it: a q = 256 copy costs more than the forward solve of a small batch
        D11T = D11.detach().T.contiguous()
    return _AcyclicEquilibrium.apply(b, D11, D11T, activation)


def equilibrium_unrolled(b: torch.Tensor, D11: torch.Tensor, activation: str = "tanh") -> torch.Tensor:
    """Reference: the same sequential solve as plain torch ops (autograd through the loop)."""
    act = activation_fn(activation)
    cols = []
    for i in range(b.shape[1]):
        v = b[:, i]
        if i > 0:
            v = v + torch.stack(cols, dim=1) @ D11[i, :i]
        cols.append(act(v))
    return torch.stack(cols, dim=1) if cols else b.clone()


# ----------------------------------------------------------------------------------------------
# Step and rollout

def _as_batch(t: torch.Tensor, ndim: int):
    if t.dim() == ndim - 1:
        return t.unsqueeze(0), True
    if t.dim() != ndim:
        raise ValueError(f"expected a tensor with {ndim - 1} or {ndim} dimensions, got shape {tuple(t.shape)}")
    return t, False


def _check_width(what: str, t: torch.Tensor, width: int, shape: str) -> None:
    """A ValueError that names the model's size, instead of torch's error from inside a product."""
    if t.shape[-1] != width:
        raise ValueError(f"{what} must have shape {shape} with the last size {width} (the model's), "
                         f"got {tuple(t.shape)}")


def explicit_step(E: Explicit, x: torch.Tensor, u: torch.Tensor):
    """One REN step. ``x`` (n,) or (B, n), ``u`` (m,) or (B, m) → ``(x_next, y)``, same batching."""
    u_b, unbatched = _as_batch(u, 2)
    _check_width("u", u_b, E.B2.shape[1], "(m,) or (B, m)")
    if x is None:
        x = torch.zeros(u_b.shape[0], E.A.shape[0], dtype=u_b.dtype, device=u_b.device)
    x_b, _ = _as_batch(x, 2)
    _check_width("x", x_b, E.A.shape[0], "(n,) or (B, n)")
    b = torch.addmm(E.bv, x_b, E.C1.T) + u_b @ E.D12.T
    w = equilibrium(b, E.D11, E.activation, E.d11_transposed() if torch.is_grad_enabled() else None)
    x_next = torch.addmm(E.bx, x_b, E.A.T) + w @ E.B1.T + u_b @ E.B2.T
    y = torch.addmm(E.by, x_b, E.C2.T) + w @ E.D21.T + u_b @ E.D22.T
    if unbatched:
        return x_next[0], y[0]
    return x_next, y


def explicit_rollout(E: Explicit, x0: Optional[torch.Tensor], u_seq: torch.Tensor, solver=None):
    """Simulate from ``x0`` ((n,) / (B, n), or None for zeros) over ``u_seq`` ((T, m) / (B, T, m)).

    ``solver`` replaces the equilibrium solve (e.g. :func:`equilibrium_unrolled` as a reference).

    Returns ``(y_seq, x_final)`` with ``y_seq`` (T, p) / (B, T, p). The input terms of all time
    steps are one matrix product; each step then costs two small products and the equilibrium.
    """
    u_b, unbatched = _as_batch(u_seq, 3)
    _check_width("u_seq", u_b, E.B2.shape[1], "(T, m) or (B, T, m)")
    Bsz, T, m = u_b.shape
    n, q, p = E.A.shape[0], E.D11.shape[0], E.C2.shape[0]
    if x0 is None:
        x = torch.zeros(Bsz, n, dtype=u_b.dtype, device=u_b.device)
    else:
        x, _ = _as_batch(x0, 2)
        _check_width("x0", x, n, "(n,) or (B, n)")
        if x.shape[0] not in (1, Bsz):
            raise ValueError(f"x0 has {x.shape[0]} rows for {Bsz} input sequences (1 or {Bsz} expected)")
        x = x.expand(Bsz, n) if x.shape[0] == 1 and Bsz > 1 else x
    # Input contributions and biases for every step at once, split per step with unbind: the
    # backward of unbind is one stack, whereas indexing pre[:, t] allocates and fills a full-size
    # zero gradient per step (measured: 80 % of a paper-size training rollout).
    flat = u_b.reshape(Bsz * T, m)
    pre_v = torch.addmm(E.bv, flat, E.D12.T).reshape(Bsz, T, q).unbind(1)
    U_out = torch.cat([E.B2, E.D22], dim=0)
    pre_o = torch.addmm(torch.cat([E.bx, E.by]), flat, U_out.T).reshape(Bsz, T, n + p).unbind(1)
    M_out_T = torch.cat([torch.cat([E.A, E.B1], 1), torch.cat([E.C2, E.D21], 1)], 0).T  # (n+q, n+p)
    C1T = E.C1.T
    D11T = E.d11_transposed() if torch.is_grad_enabled() else None   # read by a backward only
    ys = []
    for t in range(T):
        b = torch.addmm(pre_v[t], x, C1T)
        w = equilibrium(b, E.D11, E.activation, D11T) if solver is None else solver(b, E.D11, E.activation)
        out = torch.addmm(pre_o[t], torch.cat([x, w], dim=1), M_out_T)
        x, y = out[:, :n], out[:, n:]
        ys.append(y)
    y_seq = torch.stack(ys, dim=1) if ys else torch.zeros(Bsz, 0, p, dtype=u_b.dtype, device=u_b.device)
    if unbatched:
        return y_seq[0], x[0]
    return y_seq, x


def with_input_low_pass(E: Explicit, channels: int, pole: float) -> Explicit:
    """E behind a first-order low-pass on its first ``channels`` (= d) inputs, as one explicit model of the same
    form: state [x; f] (n + d), f the filter's last output, the input u; E is fed
    [ρ f + (1 − ρ) u[:d], u[d:]] and the filter's state becomes that first part. So the cascade steps in the same
    kernel as E (no extra operation per step), and any certificate search for explicit models applies to it as a
    whole. With ρ the pole and κ = 1 − ρ::

        A' = [[A, ρ B2_d], [0, ρ I]]      B1' = [[B1], [0]]      B2' = [[κ B2_d, B2_r], [κ I, 0]]
        C1' = [C1, ρ D12_d]               D12' = [κ D12_d, D12_r]
        C2' = [C2, ρ D22_d]               D22' = [κ D22_d, D22_r]     (D11, D21, bv, by as E's; bx' = [bx; 0])

    (``_d``: the first d columns, ``_r``: the rest).

    >>> import ren
    >>> E = ren.LipschitzREN(3, 4, 5, 2, gamma=1.0).explicit()
    >>> with_input_low_pass(E, 2, 0.5).sizes
    {'input_dim': 3, 'state_dim': 6, 'hidden_dim': 5, 'output_dim': 2}
    """
    d, m = int(channels), E.B2.shape[1]
    if not 0 < d <= m or not 0.0 <= float(pole) < 1.0:
        raise ValueError(f"a low-pass needs 1 ≤ channels ≤ {m} and a pole in [0, 1), got {channels}, {pole}")
    rho, kappa = float(pole), 1.0 - float(pole)
    like = dict(dtype=E.A.dtype, device=E.A.device)
    n, q = E.A.shape[0], E.D11.shape[0]
    eye, zeros = torch.eye(d, **like), lambda *shape: torch.zeros(*shape, **like)

    def split(M):   # the input matrix M with its filtered columns × κ, and its ρ-weighted part for the state f
        return torch.cat([kappa * M[:, :d], M[:, d:]], dim=1), rho * M[:, :d]

    B2, B2_f = split(E.B2)
    D12, D12_f = split(E.D12)
    D22, D22_f = split(E.D22)
    return Explicit(A=torch.cat([torch.cat([E.A, B2_f], 1), torch.cat([zeros(d, n), rho * eye], 1)]),
                    B1=torch.cat([E.B1, zeros(d, q)]),
                    B2=torch.cat([B2, torch.cat([kappa * eye, zeros(d, m - d)], 1)]),
                    C1=torch.cat([E.C1, D12_f], 1), D11=E.D11, D12=D12,
                    C2=torch.cat([E.C2, D22_f], 1), D21=E.D21, D22=D22,
                    bx=torch.cat([E.bx, zeros(d)]), bv=E.bv, by=E.by, activation=E.activation)


class NumpyStepper:
    """Single-instance float64 REN for deployment: ``x_next, y = stepper.step(x, u)``.

    Uses the compiled kernel (one call per step, no torch), or numpy if it is unavailable.
    The stepper also keeps a state: ``y = stepper(u)`` advances ``stepper.x``.

    ``weights="float32"`` stores the matrices and computes the step in float32 (inputs and outputs stay
    float64 arrays): 0.52× the float64 pair's time at NGTC's size on one machine here
    (``benchmarks/bench_ren.py``), from eight lanes per vector instead of four — float32 matrices with float64
    arithmetic, half the bytes, were measured no faster. Its result is not the float64 REN's (the certificate
    is about that one), so it is not the default.
    """

    def __init__(self, explicit: Explicit, weights: str = "float64"):
        if weights not in ("float64", "float32"):
            raise ValueError(f"weights must be 'float64' or 'float32', not {weights!r}")
        dt = np.float32 if weights == "float32" else np.float64
        self.explicit, self.weights = explicit, weights   # what it steps, e.g. to build a cascade's stepper
        M = {k: v.astype(dt) for k, v in explicit.numpy().items()}
        self.n, self.q = M["A"].shape[0], M["D11"].shape[0]
        self.m, self.p = M["B2"].shape[1], M["C2"].shape[0]
        self.act_code = ACTIVATION_CODES[explicit.activation]
        self.activation = explicit.activation
        self._Cin = np.ascontiguousarray(np.hstack([M["C1"], M["D12"]]))
        self._bv = np.ascontiguousarray(M["bv"])
        self._D11 = np.ascontiguousarray(np.tril(M["D11"], -1))
        self._Cout = np.ascontiguousarray(np.block([[M["A"], M["B1"], M["B2"]], [M["C2"], M["D21"], M["D22"]]]))
        self._bout = np.ascontiguousarray(np.concatenate([M["bx"], M["by"]]))
        self._dtype = dt
        self._lib = load_kernel()
        self._bound = {}
        if self._lib is not None:
            suffix = "f32" if dt is np.float32 else "f64"
            self._fn_packed = getattr(self._lib, "ren_step_batch_packed_" + suffix)
            # D11's strict lower triangle in the kernel's blocked layout (ren/csrc/equilibrium.cpp)
            self._D11_packed = np.zeros(getattr(self._lib, "ren_packed_d11_size_" + suffix)(self.q), dtype=dt)
            getattr(self._lib, "ren_pack_d11_" + suffix)(self.q, self._D11.ctypes.data, self._D11_packed.ctypes.data)
            self._work_len = getattr(self._lib, "ren_step_work_size_" + suffix)(self.n, self.q, self.m)
            self._static = (self.n, self.q, self.m, self.p, self._Cin.ctypes.data, self._bv.ctypes.data,
                            self._D11_packed.ctypes.data, self._Cout.ctypes.data, self._bout.ctypes.data)
        self.x = np.zeros(self.n)

    def _new_buffers(self, B):
        # reading an array's address (``.ctypes.data``) costs about a microsecond a time, and a ctypes call
        # converts each argument anew, so the 15 arguments go as one array behind one pointer
        x = np.zeros((B, self.n), dtype=self._dtype)
        u = np.zeros((B, self.m), dtype=self._dtype)
        out = np.zeros((B, self.n + self.p), dtype=self._dtype)
        work = np.zeros((B, self._work_len), dtype=self._dtype)
        args = np.array([B, *self._static, x.ctypes.data, u.ctypes.data, out.ctypes.data, work.ctypes.data,
                         self.act_code], dtype=np.int64)
        return x, u, out, ctypes.c_void_p(args.ctypes.data), (work, args)

    def bound(self, B: int) -> "BoundStep":
        """B instances' step on arrays of their own (:class:`BoundStep`): for a caller that writes the inputs
        and reads the outputs in place, with no argument conversion or copy per step."""
        return BoundStep(self, B)

    def step(self, x: np.ndarray, u: np.ndarray):
        """``(x_next, y)`` for state ``x`` (n,) and input ``u`` (m,), float64."""
        x, u = np.asarray(x), np.asarray(u)
        if x.shape != (self.n,) or u.shape != (self.m,):
            raise ValueError(f"expected x ({self.n},) and u ({self.m},), got {x.shape} and {u.shape}")
        xb, yb = self.step_batch(x[None], u[None])
        return xb[0], yb[0]

    def step_batch(self, x: np.ndarray, u: np.ndarray):
        """``(x_next (B, n), y (B, p))`` for B instances at once, states ``x`` (B, n) and inputs ``u`` (B, m),
        float64 — one kernel call, each matrix element read once for a pair of instances (a symmetrised Q
        steps two)."""
        x, u = np.asarray(x), np.asarray(u)
        B = x.shape[0] if x.ndim else 0
        if x.shape != (B, self.n) or u.shape != (B, self.m):
            raise ValueError(f"expected x (B, {self.n}) and u (B, {self.m}), got {x.shape} and {u.shape}")
        step = self._bound.get(B)
        if step is None:
            step = self._bound[B] = self.bound(B)   # once per batch size: the arrays and the call's arguments
        step.x[...] = x     # copies (and casts) into the step's own arrays; inputs never alias outputs
        step.u[...] = u
        step()
        out = step.out.astype(np.float64)   # a fresh array: the step's buffer is overwritten next call
        return out[:, :self.n], out[:, self.n:]

    def _step_numpy(self, x, u):
        q = self.q
        b = self._Cin @ np.concatenate([x, u]) + self._bv
        w = np.zeros(q, dtype=self._dtype)
        act = {"tanh": np.tanh, "relu": lambda v: np.maximum(v, 0.0), "identity": lambda v: v}[self.activation]
        for i in range(q):
            w[i] = act(b[i] + self._D11[i, :i] @ w[:i])
        return self._Cout @ np.concatenate([x, w, u]) + self._bout

    def reset(self, x0: Optional[np.ndarray] = None) -> None:
        self.x = np.zeros(self.n) if x0 is None else np.array(x0, dtype=np.float64)

    def __call__(self, u: np.ndarray) -> np.ndarray:
        self.x, y = self.step(self.x, u)
        return y


class BoundStep:
    """A stepper's step for B instances on fixed arrays (float64; float32 for ``weights="float32"``): write
    ``x`` (B, n) and ``u`` (B, m), call, read
    ``out`` (B, n + p) = [x_next, y] per instance. The arrays are this object's own (the kernel's, when it is
    compiled) and are overwritten by every call; ``out``'s state part is not copied back into ``x``.

    >>> import ren
    >>> st = ren.LipschitzREN(2, 3, 4, 1, gamma=1.0).explicit().stepper()
    >>> step = st.bound(2)
    >>> step.u[:] = 1.0
    >>> step()
    >>> step.out.shape
    (2, 4)
    """

    def __init__(self, stepper: NumpyStepper, B: int):
        self._stepper = stepper
        if stepper._lib is None:
            self.x = np.zeros((B, stepper.n), dtype=stepper._dtype)
            self.u = np.zeros((B, stepper.m), dtype=stepper._dtype)
            self.out = np.zeros((B, stepper.n + stepper.p), dtype=stepper._dtype)
            self._args = None
        else:
            self.x, self.u, self.out, self._args, self._keep = stepper._new_buffers(B)
            self._fn = stepper._fn_packed

    def __call__(self) -> None:
        if self._args is not None:
            self._fn(self._args)
            return
        for b in range(self.x.shape[0]):
            self.out[b] = self._stepper._step_numpy(self.x[b], self.u[b])
