"""Robustness under model mismatch: a small-gain check of the loop through Q.

With a mismatch ΔG = G − Ĝ, the surprise x̃ = ΔG(x, u) + d depends on the command, so a loop
exists: Q's output a → (true plant under k) → x̃ → Q. A sufficient condition for the augmented loop
to inherit incremental stability is the incremental small-gain condition γ_Q · γ_Δ < 1, where
γ_Q is Q's certified incremental ℓ2 gain (times the gain of the feature map) and γ_Δ the
incremental ℓ2 gain of the channel a ↦ x̃ of the base closed loop with the true plant.

Assumptions (stated in every report):
1. the base closed loop (true plant with k) is incrementally stable from (d, a) to x;
2. γ_Δ is *estimated*: sampled and gradient-ascent input pairs over a finite horizon from the
   given initial states give a lower bound on the true gain, so a "holds" verdict is evidence,
   not a proof; a "fails" verdict (γ_Q·γ̂_Δ ≥ 1) is conclusive that the condition cannot be used;
3. the gains are incremental ℓ2 gains over the same horizon, with both copies sharing x0 and d.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

__all__ = ["SmallGainReport", "mismatch_channel", "small_gain_check"]

ASSUMPTIONS = ("base closed loop with the true plant incrementally stable from (d, a) to x; "
               "gamma_delta is a sampled/gradient-ascent LOWER bound over the horizon and initial states given; "
               "incremental l2 gains over the same horizon, both copies sharing x0 and d")


@dataclass
class SmallGainReport:
    gamma_q: Optional[float]
    gamma_delta_estimate: float
    product: Optional[float]
    holds: Optional[bool]
    horizon: int
    pairs: int
    assumptions: str = ASSUMPTIONS

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    def __str__(self) -> str:
        if self.gamma_q is None:
            return f"small-gain: γ̂_Δ = {self.gamma_delta_estimate:.4g}; Q has no certified Lipschitz bound"
        verdict = "holds (estimated)" if self.holds else "FAILS"
        return (f"small-gain: γ_Q = {self.gamma_q:.4g} × γ̂_Δ = {self.gamma_delta_estimate:.4g} "
                f"→ {self.product:.4g} {'<' if self.holds else '≥'} 1: {verdict}")


def mismatch_channel(plant, controller, x0, a_seq, refs=None, disturbances=None):
    """Surprises x̃ (B, T, n) of the base loop with the true ``plant`` when Q's output is ``a_seq``."""
    base, nominal = controller.base, controller.nominal
    inside = controller.inside
    x = x0
    x_prev = u_prev = None
    out = []
    for t in range(a_seq.shape[1]):
        s = torch.zeros_like(x) if x_prev is None else x - nominal.step(x_prev, u_prev)
        out.append(s)
        r = None if refs is None else refs[:, t]
        a = a_seq[:, t]
        u = base(x, r, a) if inside else base(x, r, None) + a
        d = None if disturbances is None else disturbances[:, t]
        x_prev, u_prev = x, u
        x = plant.step(x, u, d)
    return torch.stack(out, 1)


def small_gain_check(plant, controller, x0, horizon: int = 100, *, gamma_q: Optional[float] = None,
                     feature_gain: float = 1.0, a_scale: float = 1.0, disturbances=None, refs=None,
                     iters: int = 60, lr: float = 0.05, seed: int = 0) -> SmallGainReport:
    """Estimate γ_Δ of the channel a ↦ x̃ and compare γ_Q · γ_Δ with 1.

    ``gamma_q`` defaults to ``controller.operator.lipschitz_bound`` (certified), times ``feature_gain``.
    """
    g = torch.Generator().manual_seed(seed)
    x0 = x0.double()
    B = x0.shape[0]
    p = controller.operator.output_dim
    a = (torch.randn(B, horizon, p, generator=g, dtype=torch.float64) * a_scale).requires_grad_()
    da = (torch.randn(B, horizon, p, generator=g, dtype=torch.float64) * 0.1 * a_scale).requires_grad_()
    opt = torch.optim.Adam([a, da], lr=lr * a_scale)
    best = 0.0
    for _ in range(iters):
        s1 = mismatch_channel(plant, controller, x0, a, refs, disturbances)
        s2 = mismatch_channel(plant, controller, x0, a + da, refs, disturbances)
        ratio = torch.linalg.norm((s1 - s2).flatten(1), dim=1) / torch.linalg.norm(da.flatten(1), dim=1)
        best = max(best, float(ratio.detach().max()))
        if not ratio.requires_grad:  # the channel does not depend on a (perfect model)
            break
        opt.zero_grad()
        (-ratio.sum()).backward()
        opt.step()
    if gamma_q is None:
        gamma_q = getattr(controller.operator, "lipschitz_bound", None)
    gq = None if gamma_q is None else float(gamma_q) * feature_gain
    prod = None if gq is None else gq * best
    return SmallGainReport(gq, best, prod, None if prod is None else prod < 1.0, horizon, B)
