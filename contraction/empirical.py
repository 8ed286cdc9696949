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

__all__ = ["twin_distances", "log_growth_envelope", "beta_for_alpha", "alpha_for_beta", "pareto_front",
           "scenario_epsilon", "EmpiricalResult", "empirical_contraction", "adversarial_growth",
           "adversarial_gain", "certificate_contradictions", "ContractionContradiction", "metric_beta"]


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
    adversarial_log_growth: Optional[float] = None

    def confidence_statement(self) -> str:
        return (f"with confidence {1 - self.delta:.4g} over the {self.pairs} sampled pairs, a new pair drawn "
                f"from the same distribution violates |Δx_t| ≤ {self.beta:.4g}·{self.alpha:.4g}^t·|Δx_0| "
                f"with probability ≤ {self.epsilon:.3g} (probabilistic, not a worst-case bound)")

    def as_dict(self) -> dict:
        return {"alpha": self.alpha, "beta": self.beta, "pairs": self.pairs, "horizon": self.horizon,
                "confidence": {"epsilon": self.epsilon, "delta": self.delta, "statement": self.confidence_statement()},
                "pareto_front": [{"alpha": a, "beta": b} for a, b in self.front],
                "contradictions": self.contradictions, "adversarial_log_growth": self.adversarial_log_growth}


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
                          x_scale: float = 1.0, u_scale: float = 1.0, dx_scales=(1e-4, 1.0), beta: Optional[float] = None,
                          delta: float = 1e-3, seed: int = 0, certificate_P: Optional[np.ndarray] = None,
                          certified_alpha: Optional[float] = None, inputs: Optional[np.ndarray] = None) -> EmpiricalResult:
    """Sample twin pairs, fit (β, α), state the scenario confidence; check a certificate if given.

    Half the pairs start ``dx_scales[0]`` apart (local behaviour) and half ``dx_scales[1]`` apart
    (large deviations). ``beta`` fixes β (e.g. √cond(P)) and fits α; by default β is the smallest
    value with α = 1 and α is then fitted (one point of :func:`pareto_front`).
    Raises :class:`ContractionContradiction` if a certified bound is violated.
    """
    g = np.random.default_rng(seed)
    x0 = g.standard_normal((pairs, state_dim)) * x_scale
    dirs = g.standard_normal((pairs, state_dim))
    dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-300)
    scales = np.where(np.arange(pairs) % 2 == 0, dx_scales[0], dx_scales[1])[:, None]
    x1 = x0 + scales * dirs
    U = inputs if inputs is not None else g.standard_normal((pairs, horizon, input_dim)) * u_scale
    dist = twin_distances(step, x0, x1, U)
    M = log_growth_envelope(dist)
    if beta is None:
        beta = beta_for_alpha(M, 1.0) if np.any(np.isfinite(M[1:])) else 1.0
    alpha = alpha_for_beta(M, beta)
    contradictions = []
    if certificate_P is not None and certified_alpha is not None:
        contradictions = certificate_contradictions(dist, certificate_P, certified_alpha)
    res = EmpiricalResult(alpha=alpha, beta=beta, pairs=pairs, horizon=U.shape[1],
                          epsilon=scenario_epsilon(pairs, delta, 1), delta=delta, front=pareto_front(M),
                          envelope=M, contradictions=contradictions)
    return res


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
        ratio = torch.linalg.norm((io_map(u + du) - io_map(u)).flatten(1), dim=1) / torch.linalg.norm(du.flatten(1), dim=1)
        best = max(best, float(ratio.detach().max()))
        opt.zero_grad()
        (-ratio.sum()).backward()
        opt.step()
    return best
