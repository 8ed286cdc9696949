"""Empirical contraction tests: twin trajectories, fitted (β, α), scenario confidence, falsification.

Claim checked: |x¹_t − x²_t| ≤ β αᵗ |x¹_0 − x²_0| for two copies of a system driven by the SAME
input and disturbance sequence. For a system given as a step function
``step(x, u) -> x_next`` (or ``-> (x_next, y)``) on batches (N, n) × (N, m), torch or numpy.

Statistics: ℓ_{i,t} = log(|Δx_{i,t}| / |Δx_{i,0}|), envelope M_t = maxᵢ ℓ_{i,t};
β̂(α) = exp(maxₜ (M_t − t log α)); α̂(β) = exp(max_{t≥1} (M_t − log β)/t); the Pareto front is the
upper concave hull of {(t, M_t)}. Confidence is the scenario approach (Campi & Garatti): a
probabilistic statement about new pairs drawn from the same distribution, not a worst-case bound.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import torch

from ._blas import one_blas_thread

__all__ = ["twin_distances", "log_growth_envelope", "beta_for_alpha", "alpha_for_beta", "pareto_front",
           "scenario_epsilon", "EmpiricalResult", "empirical_contraction", "adversarial_growth",
           "adversarial_gain", "certificate_contradictions", "ContractionContradiction", "metric_beta",
           "metric_directions", "adversarial_bound_share", "FixedPointTest", "fixed_point_test"]


class ContractionContradiction(AssertionError):
    """Simulation violated a bound that a certificate proves: a bug somewhere, never noise."""


def _to_torch(a):
    return a if isinstance(a, torch.Tensor) else torch.as_tensor(np.asarray(a, dtype=np.float64))


def _above_rounding(xa: torch.Tensor, xb: torch.Tensor, d: torch.Tensor, rounding_floor: float) -> torch.Tensor:
    """Pairs whose distance ``d`` is above rounding level, |Δx| > rounding_floor·(1 + |x|): below it |Δx| is noise."""
    with torch.no_grad():
        scale = 1.0 + torch.maximum(torch.linalg.norm(xa, dim=1), torch.linalg.norm(xb, dim=1))
        return d.detach() > rounding_floor * scale


def metric_beta(P: np.ndarray) -> float:
    """β = √cond(P): the factor a contraction certificate in the metric P puts on |Δx_0| (1 for an empty P)."""
    P = np.asarray(P, dtype=np.float64)
    if P.size == 0:
        return 1.0
    ev = np.linalg.eigvalsh(0.5 * (P + P.T))
    return math.sqrt(ev[-1] / ev[0]) if ev[0] > 0 else math.inf


def twin_distances(step: Callable, x0_a, x0_b, inputs, rounding_floor: float = 1e-13) -> np.ndarray:
    """Distances |Δx_t| for pairs sharing ``inputs`` ((N, T, m)); returns (N, T+1), NaN once a pair
    reaches rounding level (|Δx| ≤ rounding_floor·(1 + |x|)), so 0/0 ratios never count."""
    xa, xb = _to_torch(x0_a).double(), _to_torch(x0_b).double()
    U = _to_torch(inputs).double()
    N, T = U.shape[0], U.shape[1]
    out = np.full((N, T + 1), np.nan)
    alive = np.ones(N, dtype=bool)
    with torch.no_grad():
        for t in range(T + 1):
            d = torch.linalg.norm(xa - xb, dim=1)
            alive &= _above_rounding(xa, xb, d, rounding_floor).numpy()
            out[alive, t] = d.numpy()[alive]
            if t == T or not alive.any():
                break
            ra, rb = step(xa, U[:, t]), step(xb, U[:, t])
            xa = _to_torch(ra[0] if isinstance(ra, tuple) else ra).double()
            xb = _to_torch(rb[0] if isinstance(rb, tuple) else rb).double()
    return out


def log_growth_envelope(dist: np.ndarray) -> np.ndarray:
    """M_t = maxᵢ log(|Δx_{i,t}| / |Δx_{i,0}|) over pairs still above rounding level; (T+1,)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ell = np.log(dist / dist[:, :1])
    M = np.nanmax(np.where(np.isfinite(ell), ell, -np.inf), axis=0)
    return M


def beta_for_alpha(M: np.ndarray, alpha: float) -> float:
    """Smallest β (≥ 1) with M_t ≤ log β + t log α for all t."""
    t = np.arange(len(M))
    ok = np.isfinite(M)
    return float(math.exp(max(0.0, float(np.max(M[ok] - t[ok] * math.log(alpha))))))


def alpha_for_beta(M: np.ndarray, beta: float) -> float:
    """Smallest α with M_t ≤ log β + t log α for all t ≥ 1."""
    t = np.arange(len(M))
    ok = np.isfinite(M) & (t >= 1)
    if not ok.any():
        return 0.0
    return float(math.exp(float(np.max((M[ok] - math.log(beta)) / t[ok]))))


def pareto_front(M: np.ndarray) -> list:
    """Minimal (α, β) pairs: one per edge of the upper concave hull of {(t, M_t)} from (0, 0)."""
    pts = [(0.0, 0.0)] + [(float(t), float(m)) for t, m in enumerate(M) if t >= 1 and np.isfinite(m)]
    hull = []
    for p in pts:
        while len(hull) >= 2:
            (x1, y1), (x2, y2) = hull[-2], hull[-1]
            if (y2 - y1) * (p[0] - x1) <= (p[1] - y1) * (x2 - x1):
                hull.pop()
            else:
                break
        hull.append(p)
    front = []
    for (x1, y1), (x2, y2) in zip(hull, hull[1:]):
        slope = (y2 - y1) / (x2 - x1)
        front.append((math.exp(slope), math.exp(max(0.0, y1 - slope * x1))))
    return front


def scenario_epsilon(pairs: int, delta: float = 1e-3, fitted_params: int = 1) -> float:
    """Violation level ε: with confidence 1 − δ, a new pair violates the fitted bound w.p. ≤ ε.

    One fitted parameter (α for a fixed β, or β for a fixed α): (1 − ε)ᴺ ≤ δ. Two (α and β
    jointly): (1 − ε)ᴺ + Nε(1 − ε)ᴺ⁻¹ ≤ δ. Solved by bisection.
    """
    if pairs <= fitted_params:
        return 1.0

    def tail(eps):
        if fitted_params == 1:
            return (1 - eps) ** pairs
        return (1 - eps) ** pairs + pairs * eps * (1 - eps) ** (pairs - 1)

    lo, hi = 0.0, 1.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if tail(mid) > delta:
            lo = mid
        else:
            hi = mid
    return hi


@dataclass
class EmpiricalResult:
    """Fitted (β, α) of twin-trajectory tests, with confidence and the worst pairs found."""

    alpha: float
    beta: float
    pairs: int
    horizon: int
    epsilon: float
    delta: float
    front: list
    envelope: np.ndarray
    contradictions: list = field(default_factory=list)
    directed_pairs: int = 0
    bound_share: Optional[dict] = None

    def confidence_statement(self) -> str:
        return (f"with confidence {1 - self.delta:.4g} over the {self.pairs} sampled pairs, a new pair drawn "
                f"from the same distribution violates |Δx_t| ≤ {self.beta:.4g}·{self.alpha:.4g}^t·|Δx_0| "
                f"with probability ≤ {self.epsilon:.3g} (probabilistic, not a worst-case bound)")

    def as_dict(self) -> dict:
        return {"alpha": self.alpha, "beta": self.beta, "pairs": self.pairs, "horizon": self.horizon,
                "confidence": {"epsilon": self.epsilon, "delta": self.delta, "statement": self.confidence_statement()},
                "pareto_front": [{"alpha": a, "beta": b} for a, b in self.front],
                "contradictions": self.contradictions, "directed_pairs": self.directed_pairs,
                "bound_share": self.bound_share}


def certificate_contradictions(dist: np.ndarray, P: np.ndarray, alpha_bar: float, rtol: float = 1e-6) -> list:
    """Pairs and times where |Δx_t|/|Δx_0| > √cond(P)·ᾱᵗ — impossible for a valid certificate."""
    beta = metric_beta(P)
    if not math.isfinite(beta):
        return []
    bound = beta * alpha_bar ** np.arange(dist.shape[1])
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = dist / dist[:, :1]
    bad = np.argwhere(ratio > bound * (1 + rtol) + 1e-12)
    return [{"pair": int(i), "t": int(t), "ratio": float(ratio[i, t]), "bound": float(bound[t])} for i, t in bad[:20]]


def empirical_contraction(step: Callable, state_dim: int, input_dim: int, *, pairs: int = 2000, horizon: int = 100,
                          x_scale: float = 1.0, u_scale: float = 1.0, dx_scales=(1e-4, 1.0),
                          beta: Optional[float] = None,
                          delta: float = 1e-3, seed: int = 0, certificate_P: Optional[np.ndarray] = None,
                          certified_alpha: Optional[float] = None, inputs: Optional[np.ndarray] = None,
                          dx_directions: Optional[np.ndarray] = None) -> EmpiricalResult:
    """Sample twin pairs, fit (β, α), state the scenario confidence; check a certificate if given.

    Half the pairs start ``dx_scales[0]`` apart (local behaviour) and half ``dx_scales[1]`` apart
    (large deviations). ``beta`` fixes β (e.g. √cond(P)) and fits α; by default β is the smallest
    value with α = 1 and α is then fitted (one point of :func:`pareto_front`).

    ``dx_directions`` (k, n): 2k more pairs start along these directions, each at both scales, from random x0 and
    with the sampled pairs' inputs. Why: in n dimensions a random direction has a component of only ~1/√n along any
    given one, so sampled pairs rarely start where growth is largest; a metric P's eigenvectors are where its bound
    √cond(P)·ᾱᵗ can be tight, and :func:`metric_directions` gives them. The directed pairs are not a random sample:
    they are checked against the certificate, but (β, α) and the scenario confidence come from the sampled pairs
    alone. ``bound_share`` (with a certificate): the largest share of the certified bound that the sampled and the
    directed pairs reached (1 would be the bound attained). A violation of the certified bound, impossible for a
    valid certificate, is listed in ``contradictions`` (``verify.certify`` withdraws its verdict on any); a
    ``"pair"`` index from ``pairs`` on is a directed pair's.
    """
    g = np.random.default_rng(seed)
    x0 = g.standard_normal((pairs, state_dim)) * x_scale
    dirs = g.standard_normal((pairs, state_dim))
    dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-300)
    scales = np.where(np.arange(pairs) % 2 == 0, dx_scales[0], dx_scales[1])[:, None]
    x1 = x0 + scales * dirs
    U = inputs if inputs is not None else g.standard_normal((pairs, horizon, input_dim)) * u_scale
    directed = 0
    if dx_directions is not None:   # drawn after the sampled pairs, which stay what they were without directions
        D = np.asarray(dx_directions, dtype=np.float64)
        if D.ndim != 2 or D.shape[1] != state_dim or not np.all(np.isfinite(D)):
            raise ValueError(f"dx_directions must be a finite (k, {state_dim}) array, got shape {D.shape}")
        D = D[np.linalg.norm(D, axis=1) > 0]
        D = np.repeat(D / np.linalg.norm(D, axis=1, keepdims=True), 2, axis=0)
        directed = D.shape[0]
        xd = g.standard_normal((directed, state_dim)) * x_scale
        sd = np.where(np.arange(directed) % 2 == 0, dx_scales[0], dx_scales[1])[:, None]
        x0, x1 = np.vstack([x0, xd]), np.vstack([x1, xd + sd * D])
        U = np.concatenate([np.asarray(U), np.asarray(U)[np.arange(directed) % pairs]])
    dist = twin_distances(step, x0, x1, U)
    M = log_growth_envelope(dist[:pairs])
    if beta is None:
        beta = beta_for_alpha(M, 1.0) if np.any(np.isfinite(M[1:])) else 1.0
    alpha = alpha_for_beta(M, beta)
    contradictions, share = [], None
    if certificate_P is not None and certified_alpha is not None:
        contradictions = certificate_contradictions(dist, certificate_P, certified_alpha)
        share = _bound_share(dist, certificate_P, certified_alpha, pairs)
    return EmpiricalResult(alpha=alpha, beta=beta, pairs=pairs, horizon=U.shape[1],
                           epsilon=scenario_epsilon(pairs, delta, 1), delta=delta, front=pareto_front(M),
                           envelope=M, contradictions=contradictions, directed_pairs=directed, bound_share=share)


def _bound_share(dist: np.ndarray, P: np.ndarray, alpha_bar: float, sampled: int) -> Optional[dict]:
    """max over pairs and t ≥ 1 of (|Δx_t|/|Δx_0|) / (√cond(P)·ᾱᵗ), for the sampled rows and the directed rest."""
    beta = metric_beta(P)
    if not math.isfinite(beta) or dist.shape[1] < 2:
        return None
    with np.errstate(invalid="ignore", divide="ignore"):
        share = (dist[:, 1:] / dist[:, :1]) / (beta * alpha_bar ** np.arange(1, dist.shape[1]))

    def top(rows):
        return float(np.nanmax(rows)) if rows.size and np.any(np.isfinite(rows)) else None
    return {"sampled": top(share[:sampled]), "directed": top(share[sampled:])}


def adversarial_bound_share(step: Callable, P: np.ndarray, alpha_bar: float, input_dim: int, *, horizon: int = 30,
                            iters: int = 40, dx: float = 1e-3, seed: int = 0) -> dict:
    """The largest share of a certificate's bound √cond(P)·ᾱᵗ that gradient ascent on twin pairs reaches.

    One pair per eigenvector of P (:func:`metric_directions`), from random x0 (n,) and inputs (horizon, m), the
    pair's offset, start and shared inputs fixed in size only (``dx`` is the offset's starting length; the ascent
    moves it and x0): :func:`adversarial_growth` at rate ``alpha_bar``, then exp(best − log β). A share above 1 is a
    contradiction of the certificate, which cannot hold for a valid one; near 1 the bound is tight somewhere.
    Returns ``{"share", "pairs", "horizon", "iters"}``.
    """
    D = metric_directions(P)
    g = np.random.default_rng(seed)
    x0 = g.standard_normal(D.shape)
    U = g.standard_normal((D.shape[0], horizon, input_dim))
    best = adversarial_growth(step, x0, dx * D, U, iters=iters, alpha=alpha_bar)
    share = math.exp(best - math.log(metric_beta(P))) if math.isfinite(best) else 0.0
    return {"share": share, "pairs": int(D.shape[0]), "horizon": int(horizon), "iters": int(iters)}


def metric_directions(P: np.ndarray) -> np.ndarray:
    """The eigenvectors of the metric P (n, n) as rows (n, n), largest eigenvalue first: the starting directions
    along which a contraction certificate's Euclidean bound |Δx_t| ≤ √cond(P)·ᾱᵗ·|Δx_0| can be tight.

    Examples
    --------
    >>> import numpy as np
    >>> metric_directions(np.diag([1.0, 9.0]))
    array([[0., 1.],
           [1., 0.]])
    """
    P = np.asarray(P, dtype=np.float64)
    _, V = np.linalg.eigh(0.5 * (P + P.T))
    return np.ascontiguousarray(V[:, ::-1].T)


def adversarial_growth(step: Callable, x0, dx0, inputs, *, iters: int = 100, lr: float = 0.05,
                       alpha: float = 1.0, optimise_inputs: bool = False, rounding_floor: float = 1e-13) -> float:
    """Gradient ascent on max_t [log(|Δx_t| / |Δx_0|) − t·log α] over initial pairs (torch-differentiable ``step``).

    With ``alpha`` a certified rate and β = √cond(P) of its certificate, a result above log β breaks the bound
    |Δx_t| ≤ β·αᵗ·|Δx_0|; with the default α = 1 it is the largest log growth. ``optimise_inputs`` lets the
    search move the (shared) input sequence too. As in :func:`twin_distances`, a pair stops counting once
    it reaches rounding level (|Δx_t| ≤ rounding_floor·(1 + |x_t|)): below it |Δx_t| is rounding noise, and
    against a fast rate αᵗ that noise would read as growth. Returns the largest value found (a lower bound
    on the true worst case).
    """
    xa = _to_torch(x0).double().clone().requires_grad_()
    d = _to_torch(dx0).double().clone().requires_grad_()
    U = _to_torch(inputs).double().clone().requires_grad_(optimise_inputs)
    opt = torch.optim.Adam([xa, d] + ([U] if optimise_inputs else []), lr=lr)
    log_alpha = math.log(alpha)
    best = -math.inf
    for _ in range(iters):
        x1, x2 = xa, xa + d
        d0 = torch.linalg.norm(d, dim=1)
        worst = torch.full_like(d0, -math.inf)
        alive = torch.ones_like(d0, dtype=torch.bool)
        for t in range(U.shape[1]):
            r1, r2 = step(x1, U[:, t]), step(x2, U[:, t])
            x1 = r1[0] if isinstance(r1, tuple) else r1
            x2 = r2[0] if isinstance(r2, tuple) else r2
            dt = torch.linalg.norm(x1 - x2, dim=1)
            alive = alive & _above_rounding(x1, x2, dt, rounding_floor)
            if not bool(alive.any()):
                break
            term = torch.log(torch.where(alive, dt, d0) / d0) - (t + 1) * log_alpha
            worst = torch.where(alive, torch.maximum(worst, term), worst)
        best = max(best, float(worst.detach().max()))
        counted = torch.isfinite(worst)
        if not bool(counted.any()):
            break
        opt.zero_grad()
        (-worst[counted].sum()).backward()
        opt.step()
    return best


def adversarial_gain(io_map: Callable, u0, du0, *, iters: int = 200, lr: float = 0.05) -> float:
    """Lower bound on the incremental ℓ2 gain of ``io_map(u_seq (N, T, m)) -> y_seq (N, T, p)``
    by gradient ascent on ‖Δy‖/‖Δu‖ over input pairs."""
    u = _to_torch(u0).double().clone().requires_grad_()
    du = _to_torch(du0).double().clone().requires_grad_()
    opt = torch.optim.Adam([u, du], lr=lr)
    best = 0.0
    for _ in range(iters):
        change = torch.linalg.norm((io_map(u + du) - io_map(u)).flatten(1), dim=1)
        ratio = change / torch.linalg.norm(du.flatten(1), dim=1)
        best = max(best, float(ratio.detach().max()))
        opt.zero_grad()
        (-ratio.sum()).backward()
        opt.step()
    return best


@dataclass
class FixedPointTest:
    """Fixed points of an explicit model under constant inputs, and the spectral radius of its Jacobian there.

    A model that contracts (|Δx_t| ≤ β αᵗ |Δx_0|, α < 1, for every pair under the same input) has at each fixed
    point x* of a constant input a Jacobian with spectral radius ρ ≤ α < 1: a pair x*, x* + εv along an eigenvector
    v of |λ| = ρ separates as ρᵗ ε for as long as ε ρᵗ stays small, and no β αᵗ bounds that. So one fixed point
    with ρ ≥ 1 *refutes* contraction (``refuted``), in any metric, constant or not. ``points`` holds every distinct
    fixed point found: its ``state`` x* and ``input`` u (lists), their norms, the residual |f(x*, u) − x*|, ρ, the
    eigenvalue of largest modulus and ‖∂f/∂x‖₂; ``skipped`` says why nothing was tried. At a point on relu's kink,
    where there is no Jacobian, ρ is the largest growth λ along a ray that one linear piece maps into itself, flown
    through the model (a point's ``kink`` entry; see :func:`_cone_growth`): it refutes in the same way.
    """

    points: list
    max_spectral_radius: Optional[float]
    refuted: bool
    tolerance: float
    skipped: Optional[str] = None

    @property
    def worst(self) -> Optional[dict]:
        """The fixed point of largest ρ, or None."""
        return max(self.points, key=lambda p: p["spectral_radius"]) if self.points else None

    def as_dict(self) -> dict:
        return {"refuted": self.refuted, "max_spectral_radius": self.max_spectral_radius, "tolerance": self.tolerance,
                "points": self.points, "skipped": self.skipped}


def _slopes(v: np.ndarray, activation: str):
    """σ'(v), and whether σ is differentiable at every entry (relu is not at 0)."""
    if activation == "tanh":
        return 1.0 - np.tanh(v) ** 2, True
    if activation == "relu":
        return (v > 0).astype(np.float64), bool(np.all(np.abs(v) > 1e-9 * (1.0 + np.abs(v).max(initial=0.0))))
    if activation == "identity":
        return np.ones_like(v), True
    raise ValueError(f"unknown activation {activation!r}")


_NUMPY_ACTIVATIONS = {"tanh": np.tanh, "relu": lambda t: np.maximum(t, 0.0), "identity": lambda t: t}


def _rowwise_equilibrium(b: np.ndarray, D11: np.ndarray, activation: str) -> np.ndarray:
    """w = σ(b + D11 w) for the rows of b (B, q), D11 strictly lower triangular: neuron i needs only those before it."""
    act = _NUMPY_ACTIVATIONS[activation]
    w = np.empty_like(b)
    for i in range(b.shape[1]):
        w[:, i] = act(b[:, i] + w[:, :i] @ D11[i, :i])
    return w


class _ExplicitMap:
    """x⁺ = A x + B1 w + B2 u + bx, w = σ(C1 x + D11 w + D12 u + bv) with D11 strictly lower triangular, on numpy
    float64; ``solve(b) -> w`` solves w = σ(b + D11 w) for rows b (default: row by row)."""

    def __init__(self, M: dict, activation: str, solve: Optional[Callable] = None):
        self.M, self.activation = M, activation
        self.solve = solve if solve is not None else (lambda b: _rowwise_equilibrium(b, M["D11"], activation))

    def equilibrium(self, X: np.ndarray, U: np.ndarray):
        """(v, w), each (B, q), for the rows of X (B, n), U (B, m)."""
        M = self.M
        b = X @ M["C1"].T + U @ M["D12"].T + M["bv"]
        w = self.solve(b)
        return b + w @ M["D11"].T, w

    def step(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """x⁺ for the rows of X, U."""
        M = self.M
        _, w = self.equilibrium(X, U)
        return X @ M["A"].T + w @ M["B1"].T + U @ M["B2"].T + M["bx"]

    def jacobian(self, s: np.ndarray, pre_activation: bool = False):
        """∂f/∂x of the piece where σ has the slopes ``s`` (q,); with ``pre_activation``, (∂f/∂x, ∂v/∂x).

        ∂v/∂x only on request: its q × q product is numpy's, between scipy's triangular solves, and the two libraries'
        own BLAS thread pools each waited for the other's spinning threads (4 ms a call here, twice a Newton step:
        10× the fixed-point search's time at paper size; contraction/_blas.py, benchmarks/bench_blas_threads.py)."""
        from scipy.linalg import solve_triangular
        M = self.M
        q = M["D11"].shape[0]
        if not q:
            J = M["A"] + 0.0
            return (J, np.zeros((0, M["A"].shape[0]))) if pre_activation else J
        # ∂w/∂x = (I − diag(s) D11)⁻¹ diag(s) C1; the matrix is unit lower triangular as D11 is strictly lower
        dw = solve_triangular(np.eye(q) - s[:, None] * M["D11"], s[:, None] * M["C1"], lower=True, unit_diagonal=True)
        J = M["A"] + M["B1"] @ dw
        return (J, M["C1"] + M["D11"] @ dw) if pre_activation else J

    def step_and_jacobian(self, x: np.ndarray, u: np.ndarray):
        """f(x, u), ∂f/∂x and whether σ is differentiable at this state."""
        M = self.M
        v, w = (r[0] for r in self.equilibrium(x[None], u[None]))
        s, smooth = _slopes(v, self.activation)
        fx = M["A"] @ x + M["B1"] @ w + M["B2"] @ u + M["bx"]
        return fx, self.jacobian(s), smooth


@one_blas_thread
def fixed_point_test(matrices: dict, activation: str = "tanh", *, inputs=None, starts: int = 4, seed: int = 0,
                     iterations: int = 40, forward_steps: int = 50, margin: float = 1e-6,
                     equilibrium: Optional[Callable] = None) -> FixedPointTest:
    """Look for fixed points x* = f(x*, u) by Newton's method and measure ρ(∂f/∂x) there (float64).

    ``matrices``: explicit A, B1, B2, C1, D11 (strictly lower triangular), D12, C2, D21, D22 and optional biases
    bx, bv, by, as numpy arrays. ``inputs``: the constant inputs to try, (k, m); by default u = 0 and one input of
    unit scale. From x = 0 and ``starts`` random states per input (scales 0.1–10, seeded), and from each of them
    after ``forward_steps`` steps of the model, Newton on f(x, u) − x with a backtracking step. A point counts when
    its residual is ≤ 10⁻¹⁰ (1 + |x*|) and σ is differentiable there, or, on relu's kink, when a ray of one of the
    linear pieces meeting there is mapped into itself (its growth flown through the model).
    ``equilibrium(b) -> w``: a solver of w = σ(b + D11 w) for rows b (B, q) (numpy in and out), e.g. a compiled
    one; by default a row-by-row numpy solve. ``refuted`` when some point has ρ ≥ 1 + ``margin``·max(1, ‖∂f/∂x‖₂):
    the margin keeps the rounding of float64 eigenvalues (and of x*) from reading a ρ just below 1 as one above it.
    Finding no such point shows nothing: a search, not a proof of contraction.

    Examples
    --------
    >>> import numpy as np
    >>> M = dict(A=np.array([[0.0]]), B1=np.array([[2.0]]), B2=np.zeros((1, 1)), C1=np.array([[1.0]]),
    ...          D11=np.zeros((1, 1)), D12=np.zeros((1, 1)), C2=np.zeros((1, 1)), D21=np.zeros((1, 1)),
    ...          D22=np.zeros((1, 1)))
    >>> t = fixed_point_test(M)      # x⁺ = 2 tanh(x): x* = 0 is a fixed point with slope 2
    >>> t.refuted, round(t.max_spectral_radius, 6)
    (True, 2.0)
    """
    if activation not in _NUMPY_ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; expected one of {sorted(_NUMPY_ACTIVATIONS)}")
    M = {k: np.asarray(v, dtype=np.float64) for k, v in matrices.items()}
    n, q, m = M["A"].shape[0], M["D11"].shape[0], M["B2"].shape[1]
    for name, size in (("bx", n), ("bv", q), ("by", M["C2"].shape[0])):
        M.setdefault(name, np.zeros(size))
    if n == 0:
        return FixedPointTest([], None, False, margin, skipped="the model has no state")
    if np.any(np.triu(M["D11"]) != 0):
        return FixedPointTest([], None, False, margin, skipped="D11 is not strictly lower triangular")
    g = np.random.default_rng(seed)
    if inputs is None:
        U = np.vstack([np.zeros((1, m)), g.standard_normal((1, m))])
    else:
        U = np.asarray(inputs, dtype=np.float64)
        U = U[None] if U.ndim == 1 else U
        if U.ndim != 2 or U.shape[1] != m or not np.all(np.isfinite(U)):
            raise ValueError(f"inputs must be finite, of shape (m,) or (k, m) with m = {m}, got {np.shape(inputs)}")
    with np.errstate(all="ignore"):   # a state that overflows on the way is dropped, not warned about
        points = _fixed_points(_ExplicitMap(M, activation, equilibrium), U, g, starts, iterations, forward_steps)
    refuted = any(p["spectral_radius"] >= 1.0 + margin * max(1.0, p["jacobian_norm"]) for p in points)
    rho = max((p["spectral_radius"] for p in points), default=None)
    return FixedPointTest(points, rho, refuted, margin)


def _newton(f: _ExplicitMap, x: np.ndarray, u: np.ndarray, iterations: int):
    """Newton on f(x, u) − x = 0 from x, each step backtracked until it lowers the residual; returns
    (x, ∂f/∂x at x, whether σ is differentiable there, the residual norm)."""
    n = x.shape[0]
    fx, F, smooth = f.step_and_jacobian(x, u)
    r = fx - x
    for _ in range(iterations):
        if np.linalg.norm(r) <= 1e-13 * (1.0 + np.linalg.norm(x)):
            break
        try:
            dx = np.linalg.solve(F - np.eye(n), -r)
        except np.linalg.LinAlgError:   # singular: the least-squares step
            dx = np.linalg.lstsq(F - np.eye(n), -r, rcond=None)[0]
        t = 1.0
        for _ in range(30):
            x_new = x + t * dx
            fx_new, F_new, smooth_new = f.step_and_jacobian(x_new, u)
            if np.linalg.norm(fx_new - x_new) < np.linalg.norm(r):
                break
            t *= 0.5
        else:
            break
        x, F, smooth, r = x_new, F_new, smooth_new, fx_new - x_new
    return x, F, smooth, float(np.linalg.norm(r))


def _fixed_points(f: _ExplicitMap, U, g, starts, iterations, forward_steps) -> list:
    """The distinct fixed points Newton reaches for each constant input in U (see :func:`fixed_point_test`)."""
    n, m = f.M["A"].shape[0], U.shape[1]
    points = []
    for u in U:
        # Newton from random states finds repelling fixed points as well as attracting ones, each in its own basin;
        # the same states simulated forward first land near the attracting ones
        scales = np.geomspace(0.1, 10.0, max(starts, 0))
        X = np.vstack([np.zeros((1, n))] + [g.standard_normal((1, n)) * s for s in scales])
        X_run = X.copy()
        for _ in range(forward_steps):
            X_run = f.step(X_run, np.broadcast_to(u, (X.shape[0], m)))
        for x in np.vstack([X, X_run[np.all(np.isfinite(X_run), axis=1)]]):
            try:
                x, F, smooth, res = _newton(f, x, u, iterations)
            except np.linalg.LinAlgError:   # a start whose linear algebra broke down (non-finite on the way)
                continue
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(F)) and res <= 1e-10 * (1.0 + np.linalg.norm(x))):
                continue
            if any(np.linalg.norm(x - np.asarray(p["state"])) <= 1e-8 * (1.0 + np.linalg.norm(x)) and
                   np.array_equal(u, np.asarray(p["input"])) for p in points):
                continue
            point = {"state": x.tolist(), "input": u.tolist(), "state_norm": float(np.linalg.norm(x)),
                     "input_norm": float(np.linalg.norm(u)), "residual": res}
            if smooth:
                eig = np.linalg.eigvals(F)
                k = int(np.argmax(np.abs(eig)))
                point.update(spectral_radius=float(abs(eig[k])), eigenvalue=[float(eig[k].real), float(eig[k].imag)],
                             jacobian_norm=float(np.linalg.norm(F, 2)))
            else:
                growth = _cone_growth(f, x, u)
                if growth is None:   # σ not differentiable here and no growth along a cone shown: nothing counted
                    continue
                point.update(growth)
            points.append(point)
    return points


#: the most kinked neurons whose slope patterns (2^k) :func:`_cone_growth` tries
MAX_KINKED_NEURONS = 10


def _cone_growth(f: _ExplicitMap, x: np.ndarray, u: np.ndarray, steps: int = 20) -> Optional[dict]:
    """At a fixed point x* on relu's kink: the largest growth a pair x*, x* + εd shows along a cone of one linear piece.

    Near x* the model is piecewise linear: the neurons at the kink (v_i = 0) pick slope 0 or 1 by the sign of
    their pre-activation's change, the others keep theirs. For each pattern s of the kinked slopes, an eigenvector d
    of that piece's Jacobian J_s with a real eigenvalue λ > 0 whose direction keeps every kinked neuron strictly on
    its pattern's side (∂v_i·d > 0 where s_i = 1, < 0 where s_i = 0) spans a ray that the model maps into itself:
    f(x* + εd) = x* + ελd for small ε, so the pair separates as λᵗ and no contraction at a rate below λ holds, in
    any metric. The growth is then flown: the pair from x*, x* + εd through the model's own step for up to ``steps``
    steps must separate by λ^steps (to 10⁻⁶ either way), or the point is not counted. Returns the point's fields as
    :class:`FixedPointTest` lists them (``spectral_radius`` = the largest such λ, ``kink`` = how many neurons sit
    at the kink, how many patterns were tried, the ray's ``direction`` d and the growth flown), or None where no
    ray was found or more than :data:`MAX_KINKED_NEURONS` neurons are kinked.
    """
    v = f.equilibrium(x[None], u[None])[0][0]
    s0, _ = _slopes(v, f.activation)
    kinked = np.flatnonzero(np.abs(v) <= 1e-9 * (1.0 + np.abs(v).max(initial=0.0)))
    if f.activation != "relu" or not 0 < len(kinked) <= MAX_KINKED_NEURONS:
        return None
    best = None
    for pattern in range(2 ** len(kinked)):
        s = s0.copy()
        s[kinked] = [(pattern >> i) & 1 for i in range(len(kinked))]
        J, dv = f.jacobian(s, pre_activation=True)
        eig, vec = np.linalg.eig(J)
        for lam, d in zip(eig, vec.T):
            if abs(lam.imag) > 1e-12 * max(1.0, abs(lam)) or lam.real <= 0 or (best and lam.real <= best[0]):
                continue
            d = np.real(d)
            change = dv @ d
            tol = 1e-9 * max(1.0, float(np.abs(change).max(initial=0.0)))
            for sign in (1.0, -1.0):
                if np.all(np.where(s[kinked] > 0, sign * change[kinked] > tol, sign * change[kinked] < -tol)):
                    best = (float(lam.real), sign * d, J)
                    break
    if best is None:
        return None
    lam, d, J = best
    # the ray, flown: at most ``steps`` steps and as many as keep λᵗ within 10^±3, from ε small enough that the pair
    # stays on the piece while it grows, and large enough that rounding (10⁻¹⁶ of |x*|) stays below 10⁻⁷ of it.
    # d's own rounding has components along the piece's other eigenvectors, which grow faster where their
    # eigenvalues are larger (r = max|μ| / λ > 1): few enough steps that r^steps·10⁻¹⁶ stays below 10⁻⁷
    if lam != 1.0:
        steps = int(min(steps, max(1, math.floor(math.log(1e3) / abs(math.log(lam))))))
    r = float(np.abs(np.linalg.eigvals(J)).max()) / lam
    if r > 1.0 + 1e-12:
        steps = int(min(steps, max(1, math.floor(math.log(1e9) / math.log(r)))))
    eps = 1e-6 * (1.0 + float(np.linalg.norm(x))) / max(1.0, lam ** steps)
    xa, xb = x[None].copy(), (x + eps * d)[None]
    for _ in range(steps):
        xa, xb = f.step(xa, u[None]), f.step(xb, u[None])
    grown = float(np.linalg.norm(xb - xa)) / (eps * float(np.linalg.norm(d)))
    if not abs(grown / lam ** steps - 1.0) <= 1e-6:   # off the ray, or off the piece: not what was claimed
        return None
    return {"spectral_radius": lam, "eigenvalue": [lam, 0.0], "jacobian_norm": float(np.linalg.norm(J, 2)),
            "kink": {"neurons": int(len(kinked)), "patterns": 2 ** len(kinked), "direction": d.tolist(),
                     "flown_growth": grown, "flown_steps": steps}}
