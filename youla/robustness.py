"""Robustness under model mismatch: a small-gain check of the loop through Q.

With a mismatch ΔG = G − Ĝ, the surprise x̃ = ΔG(x, u) + d depends on the command, so a loop
exists: Q's output a → (true plant under k) → x̃ → Q. A sufficient condition for the augmented loop
to inherit incremental stability is the incremental small-gain condition γ_Q · γ_Δ < 1, where
γ_Q is Q's certified incremental ℓ2 gain (times the gain of the feature map) and γ_Δ the
incremental ℓ2 gain of the channel a ↦ x̃ of the base closed loop with the true plant.

Assumptions (stated in every report):
1. the base closed loop (true plant with k) is incrementally stable from (d, a) to x;
2. γ_Δ is *estimated*: input pairs found by power iteration and gradient ascent over a finite horizon from the
   given initial states give a lower bound on the true gain, so a "holds" verdict is evidence,
   not a proof; a "fails" verdict (γ_Q·γ̂_Δ ≥ 1) is conclusive that the condition cannot be used;
3. the gains are incremental ℓ2 gains over the same horizon, with both copies sharing x0 and d.

Where the loop is linear — true plant and nominal model :class:`youla.plants.LinearPlant`, base controller
:class:`youla.plants.LinearStateFeedback` or, with a state of its own (integral action, a compensator),
:class:`youla.plants.LinearDynamicFeedback` — the channel a ↦ x̃ is itself a linear system, and its gain over
every horizon and initial state is bounded by a *certificate* instead: the bounded-real lemma's P, from its
Riccati equation (:func:`contraction.riccati_lipschitz`) or else by :func:`contraction.search_lipschitz`, re-checked
by the same rounding-aware test as every other certificate (:func:`mismatch_gain_bound`). Assumption 1 is then
checked too (that LMI holds only if the base closed loop is Schur), and a "holds" verdict proves γ_Q · γ_Δ < 1
(``method="certified"``, the default for such loops).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

__all__ = ["SmallGainReport", "MismatchGainBound", "mismatch_channel", "linear_mismatch_channel",
           "mismatch_gain_bound", "small_gain_check"]

ASSUMPTIONS = ("base closed loop with the true plant incrementally stable from (d, a) to x; "
               "gamma_delta is a power-iteration/gradient-ascent LOWER bound over the horizon and initial states given; "
               "incremental l2 gains over the same horizon, both copies sharing x0 and d")
ASSUMPTIONS_CERTIFIED = ("linear loop: true plant, nominal model, base controller and observer (if any) exactly as "
                         "given; gamma_delta bounded over every horizon and initial state by a checked bounded-real "
                         "certificate, which also proves the base closed loop stable; both copies sharing x0, r and d")


@dataclass
class SmallGainReport:
    """The small-gain condition γ_Q · γ_Δ < 1 for the loop through Q, and how much of it is proven.

    ``method`` is ``"estimate"`` (γ_Δ from below by power-iteration and gradient-ascent input pairs: "holds" is
    evidence, "fails" conclusive) or ``"certified"`` (linear loops: γ_Δ from above by a checked certificate,
    ``gamma_delta_bound``, and from below by the channel's gain at sampled frequencies,
    ``gamma_delta_estimate``). With a bound, ``holds`` is True when γ_Q · bound < 1 (proven), False when
    γ_Q · estimate ≥ 1 (the condition cannot be used) and None in between or when Q has no bound.
    ``gamma_q_source``: ``"checked"`` (Q's REN certificate re-checked at γ_Q), ``"declared"`` (the operator's
    bound, not re-checked here) or ``"given"`` (the caller's number). ``through_features``: γ̂_Δ is the gain up
    to Q's input (the features of the surprise), not up to the surprise. ``gamma_q_floor``: where given, a γ_Q
    below which no certificate of Q's form exists (same units as ``gamma_q``); ``fails_for_any_certificate``
    then says whether floor · γ̂_Δ ≥ 1 (or the base loop is unstable): the condition fails for every such
    certificate, not only for this one.
    """

    gamma_q: Optional[float]
    gamma_delta_estimate: float
    product: Optional[float]
    holds: Optional[bool]
    horizon: Optional[int]
    pairs: int
    assumptions: str = ASSUMPTIONS
    method: str = "estimate"
    gamma_delta_bound: Optional[float] = None
    gamma_q_source: Optional[str] = None
    base_spectral_radius: Optional[float] = None
    through_features: bool = False
    gamma_q_floor: Optional[float] = None

    @property
    def fails_for_any_certificate(self) -> Optional[bool]:
        if self.gamma_q_floor is None:
            return None
        unstable = self.base_spectral_radius is not None and self.base_spectral_radius >= 1
        return bool(unstable or self.gamma_q_floor * self.gamma_delta_estimate >= 1.0)

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    def __str__(self) -> str:
        src = f" ({self.gamma_q_source})" if self.gamma_q_source else ""
        if self.method == "certified" and self.base_spectral_radius is not None and self.base_spectral_radius >= 1:
            return (f"small-gain: the base closed loop with the true plant is unstable (spectral radius "
                    f"{self.base_spectral_radius:.4g} ≥ 1), so γ_Δ is infinite: FAILS")
        if self.method == "certified":
            g = (f"γ_Δ ≤ {self.gamma_delta_bound:.4g} (certified; ≥ {self.gamma_delta_estimate:.4g} at sampled "
                 f"frequencies)")
            if self.gamma_q is None:
                return f"small-gain: {g}; Q has no Lipschitz bound"
            if self.holds:
                return f"small-gain: γ_Q = {self.gamma_q:.4g}{src} × {g} → {self.product:.4g} < 1: holds (certified)"
            if self.holds is False:
                return (f"small-gain: γ_Q = {self.gamma_q:.4g}{src} × {g} → "
                        f"{self.gamma_q * self.gamma_delta_estimate:.4g} ≥ 1 at a sampled frequency: FAILS")
            return (f"small-gain: γ_Q = {self.gamma_q:.4g}{src} × {g} → {self.product:.4g} ≥ 1: not shown "
                    f"(between the bounds)")
        if self.gamma_q is None:
            return f"small-gain: γ̂_Δ = {self.gamma_delta_estimate:.4g}; Q has no certified Lipschitz bound"
        verdict = "holds (estimated)" if self.holds else "FAILS"
        to = " (to Q's input)" if self.through_features else ""
        return (f"small-gain: γ_Q = {self.gamma_q:.4g}{src} × γ̂_Δ{to} = {self.gamma_delta_estimate:.4g} "
                f"→ {self.product:.4g} {'<' if self.holds else '≥'} 1: {verdict}")


def mismatch_channel(plant, controller, x0, a_seq, refs=None, disturbances=None, through_features: bool = False):
    """Surprises x̃ (B, T, n) of the base loop with the true ``plant`` when Q's output is ``a_seq``; with
    ``through_features``, Q's inputs ``controller.features(x̃, r)`` (B, T, input_dim) instead. Under output feedback
    (:class:`youla.OutputFeedback`) the loop flies on the observer's estimate and x̃ is the estimate's surprise."""
    from .observer import split_observer
    inner, observer = split_observer(controller)
    nominal = inner.nominal
    x = x0
    seen_prev = u_prev = None
    base_state = inner.base.initial_state(x0.shape[0], x0.dtype, x0.device) if inner.dynamic_base else None
    out = []
    for t in range(a_seq.shape[1]):
        seen = x if observer is None else controller.estimate(seen_prev, u_prev, observer.measure(x))
        s = torch.zeros_like(seen) if seen_prev is None else seen - nominal.step(seen_prev, u_prev)
        r = None if refs is None else refs[:, t]
        out.append(inner.features(s, r) if through_features else s)
        base_state, u = inner.base_step(base_state, seen, r, a_seq[:, t])
        d = None if disturbances is None else disturbances[:, t]
        seen_prev, u_prev = seen, u
        x = plant.step(x, u, d)
    return torch.stack(out, 1)


def linear_mismatch_channel(plant, controller):
    """The channel a ↦ x̃ as explicit matrices (no hidden units) where the loop is linear, else None.

    With x⁺ = A x + B u + d (true plant), x̂⁺ = Â x + B̂ u (nominal) and the base controller
    ξ⁺ = A_k ξ + B_k (x − r), u = C_k ξ + D_k (x − r) + a (:class:`youla.plants.LinearDynamicFeedback`; a
    :class:`youla.plants.LinearStateFeedback` is ξ-free with D_k = −K), the increments of two copies sharing x0,
    r and d obey, with z = (x, ξ),

        δz⁺ = [[A + B D_k, B C_k], [B_k, A_k]] δz + [B; 0] δa,
        δx̃⁺ = [ΔA + ΔB D_k, ΔB C_k] δz + ΔB δa,      ΔA = A − Â, ΔB = B − B̂:

    a linear system from δa_t to δx̃_{t+1} (x̃_0 = 0), whose ℓ2 gain is the incremental gain of the channel over
    every horizon and initial state.

    Under output feedback (:class:`youla.OutputFeedback` with a :class:`youla.LinearObserver` y = C x, gain L) the
    base flies on the estimate x̂, predicted by the nominal model and corrected, x̂⁺ = (I − LC)(Â x̂ + B̂ u)
    + LC (A x + B u), and x̃⁺ = LC (A x + B u − Â x̂ − B̂ u) is the innovation through L. With z = (x, x̂, ξ),
    M = (I − LC) B̂ + LC B and u = D_k x̂ + C_k ξ + a:

        δz⁺ = [[A, B D_k, B C_k], [LC A, (I − LC) Â + M D_k, M C_k], [0, B_k, A_k]] δz + [B; M; 0] δa,
        δx̃⁺ = [LC A, LC (ΔB D_k − Â), LC ΔB C_k] δz + LC ΔB δa.

    For an exact model x̃ depends on the estimation error x − x̂ alone, which δa does not move: the gain is zero.
    """
    from contraction.lmi import ExplicitMatrices
    from .observer import LinearObserver, split_observer
    from .plants.linear import LinearDynamicFeedback, LinearPlant, LinearStateFeedback

    inner, observer = split_observer(controller)
    base, nominal = inner.base, inner.nominal
    if not (isinstance(plant, LinearPlant) and isinstance(nominal, LinearPlant) and not inner.inside
            and isinstance(base, (LinearStateFeedback, LinearDynamicFeedback))
            and (observer is None or isinstance(observer, LinearObserver))):
        return None
    A, B = plant.A, plant.B
    A_k, B_k, C_k, D_k = base.matrices()
    n, m = B.shape
    q = A_k.shape[0]
    if nominal.A.shape != A.shape or nominal.B.shape != B.shape or D_k.shape != (m, n) or B_k.shape != (q, n):
        raise ValueError(f"the linear loop's sizes do not match: plant A {A.shape}, B {B.shape}; nominal A "
                         f"{nominal.A.shape}, B {nominal.B.shape}; base controller's gain on x {D_k.shape}, "
                         f"its state's input map {B_k.shape}")
    dA, dB = A - nominal.A, B - nominal.B
    if observer is None:
        A_cl = np.block([[A + B @ D_k, B @ C_k], [B_k, A_k]])
        B_cl = np.vstack([B, np.zeros((q, m))])
        C_cl = np.hstack([dA + dB @ D_k, dB @ C_k])
        D_cl = dB.copy()
    else:
        if observer.C.shape[1] != n:
            raise ValueError(f"the observer's C has {observer.C.shape[1]} columns, the plant {n} states")
        LC = observer.L @ observer.C
        Ah, Bh, I_n = nominal.A, nominal.B, np.eye(n)
        M = (I_n - LC) @ Bh + LC @ B
        A_cl = np.block([[A, B @ D_k, B @ C_k], [LC @ A, (I_n - LC) @ Ah + M @ D_k, M @ C_k],
                         [np.zeros((q, n)), B_k, A_k]])
        B_cl = np.vstack([B, M, np.zeros((q, m))])
        C_cl = np.hstack([LC @ A, LC @ (dB @ D_k - Ah), LC @ dB @ C_k])
        D_cl = LC @ dB
    z = A_cl.shape[0]
    return ExplicitMatrices(A=A_cl, B1=np.zeros((z, 0)), B2=B_cl, C1=np.zeros((0, z)), D11=np.zeros((0, 0)),
                            D12=np.zeros((0, m)), C2=C_cl, D21=np.zeros((n, 0)), D22=D_cl)


@dataclass
class MismatchGainBound:
    """The ℓ2 gain of a linear mismatch channel: ``bound`` (certified from above; None where no certificate
    was found) and ``lower`` (its largest singular value found over frequencies in [0, π], a lower bound);
    ``stable`` is whether the base closed loop (A − BK for a static gain) is Schur (spectral radius
    ``spectral_radius``);
    ``result`` the :class:`contraction.SDPResult` of the search (None where the loop is unstable or has no
    mismatch)."""

    bound: Optional[float]
    lower: float
    stable: bool
    spectral_radius: float
    result: object = None


def mismatch_gain_bound(plant, controller, *, solver: Optional[str] = None) -> MismatchGainBound:
    """Certify an upper bound on the incremental ℓ2 gain of the channel a ↦ x̃ of a linear loop.

    The bounded-real lemma for :func:`linear_mismatch_channel`: its Riccati equation just above the frequency
    response's peak (:func:`contraction.riccati_lipschitz`) or, where that gives no certificate or ``solver``
    names an SDP solver, :func:`contraction.search_lipschitz` finds (P, γ), and the rounding-aware check
    re-verifies them; γ is the smallest value (to 10⁻⁶ relative after the Riccati equation, 10⁻⁴ after an SDP)
    at which that fixed P passes
    (``result.solver`` says which found it). A perfect model (ΔA = ΔB = 0) has gain 0 exactly. Raises
    ``ValueError`` where the loop is not linear.

    Examples
    --------
    >>> import numpy as np, ren, youla
    >>> from youla.plants import LinearPlant
    >>> plant = LinearPlant([[0, 1], [0, -0.5]], [[0], [1]], dt=0.1)
    >>> nominal = LinearPlant([[0, 1], [0, -0.3]], [[0], [1.3]], dt=0.1)
    >>> q = youla.RENOperator(ren.LipschitzREN(2, 4, 8, 1, gamma=1.0))
    >>> ctrl = youla.YoulaController(nominal.lqr(np.eye(2), np.eye(1)), nominal, q)
    >>> g = youla.mismatch_gain_bound(plant, ctrl)
    >>> g.stable, g.lower <= g.bound <= 1.001 * g.lower
    (True, True)
    """
    M = linear_mismatch_channel(plant, controller)
    if M is None:
        raise ValueError("mismatch_gain_bound needs a linear loop: true plant and nominal model LinearPlant, "
                         "base controller LinearStateFeedback or LinearDynamicFeedback (Q added to its command)")
    if not all(np.isfinite(getattr(M, k)).all() for k in ("A", "B2", "C2", "D22")):
        raise ValueError("the linear loop's matrices are not finite")
    rho = float(max(abs(np.linalg.eigvals(M.A)))) if M.n else 0.0
    if rho >= 1.0:
        return MismatchGainBound(None, float("inf"), False, rho)
    if not (M.C2.any() or M.D22.any()):
        return MismatchGainBound(0.0, 0.0, True, rho)
    from contraction.sdp import frequency_peak, riccati_lipschitz, search_lipschitz
    lower = frequency_peak(M.A, M.B2, M.C2, M.D22)
    res = riccati_lipschitz(M, lower) if solver is None else None
    if res is None or not res.verified or res.gamma > 1.01 * lower:
        # the SDP where the Riccati equation gives no certificate, or only a loose one, or where it is asked for
        sdp = search_lipschitz(M, solver=solver)
        if res is None or not res.verified or (sdp.verified and sdp.gamma < res.gamma):
            res = sdp
    return MismatchGainBound(float(res.gamma) if res.verified else None, lower, True, rho, res)


def _checked_gamma_q(operator):
    """Q's Lipschitz bound and where it comes from: a RENOperator's REN certificate re-checked at its γ
    (float64, rounding-aware), else the operator's declared bound."""
    gamma = getattr(operator, "lipschitz_bound", None)
    if gamma is None:
        return None, None
    children = getattr(operator, "operators", None)
    if children is not None:   # a weighted sum: its bound Σ|cᵢ|γᵢ stands once every γᵢ does
        checked = [_checked_gamma_q(c) for c in children]
        if any(g is None for g, _ in checked):
            return None, "a summand's REN certificate failed its check"
        return float(gamma), ("checked" if all(src == "checked" for _, src in checked) else "declared")
    inner = getattr(operator, "operator", None)
    if inner is not None and getattr(inner, "lipschitz_bound", None) == gamma:
        # a wrapper that keeps its operator's bound by construction (frames, group averages, low-pass inputs)
        return _checked_gamma_q(inner)
    model = getattr(operator, "ren", None)
    if model is not None and hasattr(model, "certificate"):
        from contraction.lmi import check_certificate
        cert, ren_gamma = model.certificate(), getattr(model, "gamma", None)
        if ren_gamma is not None:
            with torch.no_grad():
                explicit = model.explicit(torch.float64)
            if check_certificate(explicit, cert.P, cert.multiplier, cert.alpha_bar, gamma=float(ren_gamma)).verified:
                return float(gamma), "checked"
            return None, "REN certificate failed its check"
    return float(gamma), "declared"


def small_gain_check(plant, controller, x0=None, horizon: int = 100, *, gamma_q: Optional[float] = None,
                     feature_gain: float = 1.0, a_scale: float = 1.0, disturbances=None, refs=None,
                     iters: int = 60, lr: float = 0.05, seed: int = 0, method: Optional[str] = None,
                     solver: Optional[str] = None, through_features: bool = False,
                     power_iters: int = 8, gamma_q_floor: Optional[float] = None) -> SmallGainReport:
    """Bound or estimate γ_Δ of the channel a ↦ x̃ and compare γ_Q · γ_Δ with 1.

    Parameters
    ----------
    plant : Plant
        The true plant (the mismatch is between it and ``controller.nominal``).
    controller : YoulaController
    x0 : tensor (B, n)
        Initial states of the estimate's input pairs (unused by the certificate).
    horizon : int
        Steps of the estimate's rollouts.
    gamma_q : float, optional
        Q's Lipschitz bound. Default: ``controller.operator.lipschitz_bound`` — for a REN operator checked
        against its certificate (``gamma_q_source``) — times ``feature_gain``, the Lipschitz constant of
        the features in the surprise.
    iters, lr, power_iters, a_scale, seed : the estimate's effort
        ``power_iters`` steps of power iteration on the channel's Jacobian at a random input of size ``a_scale``
        (each step's central difference is a real input pair), then ``iters`` steps of Adam (step ``lr·a_scale``)
        on the input and its increment.
    method : {None, "certified", "estimate"}
        ``"certified"``: the bounded-real certificate of :func:`mismatch_gain_bound` (linear loops only;
        ``ValueError`` otherwise). ``"estimate"``: power-iteration and gradient-ascent input pairs over ``horizon``
        from ``x0`` (a lower bound). None: certified where the loop is linear, else the estimate.
    through_features : bool
        Estimate the gain of a ↦ ``controller.features(x̃, r)``, Q's own input, instead of a ↦ x̃ (then
        ``feature_gain`` must stay 1): tighter where the features weigh the surprise's components unequally,
        since the product of the two gains is then not needed. The estimate only.
    gamma_q_floor : float, optional
        A γ below which no certificate of Q's form exists (``contraction.certificate_limits``' ``gain_lower``, in
        the units of ``gamma_q``); times ``feature_gain`` it gives the report's ``fails_for_any_certificate``.
    """
    if through_features and (feature_gain != 1.0 or method == "certified"):
        raise ValueError("through_features estimates the gain up to Q's input: feature_gain stays 1 and the "
                         "method is the estimate")
    if through_features:
        method = "estimate"
    linear = linear_mismatch_channel(plant, controller) is not None
    if method is None:
        method = "certified" if linear else "estimate"
    if method not in ("certified", "estimate"):
        raise ValueError(f"method must be None, 'certified' or 'estimate', not {method!r}")
    if gamma_q is None:
        gamma_q, source = _checked_gamma_q(controller.operator)
    else:
        source = "given"
    gq = None if gamma_q is None else float(gamma_q) * feature_gain
    floor = None if gamma_q_floor is None else float(gamma_q_floor) * feature_gain
    if method == "certified":
        g = mismatch_gain_bound(plant, controller, solver=solver)
        prod = None if gq is None or g.bound is None else gq * g.bound
        refuted = not g.stable or (gq is not None and gq * g.lower >= 1.0)
        holds = True if prod is not None and prod < 1.0 else (False if refuted else None)
        return SmallGainReport(gq, g.lower, prod, holds, None, 0, ASSUMPTIONS_CERTIFIED, "certified", g.bound, source,
                               g.spectral_radius, gamma_q_floor=floor)
    if x0 is None:
        raise ValueError("the estimate needs initial states x0 (B, n)")
    best = _estimate_gain(plant, controller, x0.double(), horizon, a_scale, disturbances, refs, iters, lr, seed,
                          through_features, power_iters)
    prod = None if gq is None else gq * best
    return SmallGainReport(gq, best, prod, None if prod is None else prod < 1.0, horizon, x0.shape[0],
                           gamma_q_source=source, through_features=through_features, gamma_q_floor=floor)


def _unit_rows(v):
    n = torch.linalg.norm(v.flatten(1), dim=1).clamp_min(1e-300)
    return v / n.view(-1, *([1] * (v.dim() - 1)))


def _power_directions(channel, a, iters, h):
    """Per batch row, the direction of the largest local gain of ``channel`` at ``a`` by power iteration on JᵀJ:
    J v by central differences (each a real input pair, a±h·v, whose ratio is a lower bound too), Jᵀ w by
    one backward pass. Returns (best pair ratio seen, directions (B, T, p))."""
    g = torch.Generator().manual_seed(1)
    v = _unit_rows(torch.randn(a.shape, generator=g, dtype=a.dtype))
    best = 0.0
    for _ in range(iters):
        with torch.no_grad():
            jv = (channel(a + h * v) - channel(a - h * v)) / (2 * h)
        best = max(best, float(torch.linalg.norm(jv.flatten(1), dim=1).max()))   # |δx̃| / |δa|, |v| = 1
        a_req = a.detach().requires_grad_()
        out = channel(a_req)
        if not out.requires_grad:
            break
        (jtjv,) = torch.autograd.grad(out, a_req, grad_outputs=jv)
        if not torch.isfinite(jtjv).all() or not jtjv.flatten(1).abs().sum(1).gt(0).all():
            break
        v = _unit_rows(jtjv)
    return best, v


def _estimate_gain(plant, controller, x0, horizon, a_scale, disturbances, refs, iters, lr, seed,
                   through_features=False, power_iters: int = 8) -> float:
    """The largest ratio |δx̃| / |δa| seen over input pairs (a lower bound): first along the direction of the
    largest local gain at a sampled input (power iteration), then refined by gradient ascent on both the input
    and the increment (which also finds gains that saturations make larger for finite increments)."""
    g = torch.Generator().manual_seed(seed)
    B = x0.shape[0]
    p = controller.operator.output_dim
    a0 = torch.randn(B, horizon, p, generator=g, dtype=torch.float64) * a_scale
    da0 = torch.randn(B, horizon, p, generator=g, dtype=torch.float64) * 0.1 * a_scale

    def channel(a_seq):
        return mismatch_channel(plant, controller, x0, a_seq, refs, disturbances, through_features)

    best, v = _power_directions(channel, a0, power_iters, 1e-4 * a_scale) if power_iters else (0.0, None)
    if v is not None:   # start the refinement along that direction, at the random increment's size
        da0 = v * torch.linalg.norm(da0.flatten(1), dim=1).view(-1, 1, 1)
    a, da = a0.clone().requires_grad_(), da0.clone().requires_grad_()
    opt = torch.optim.Adam([a, da], lr=lr * a_scale)
    for _ in range(iters):
        s1, s2 = channel(a), channel(a + da)
        ratio = torch.linalg.norm((s1 - s2).flatten(1), dim=1) / torch.linalg.norm(da.flatten(1), dim=1)
        best = max(best, float(ratio.detach().max()))
        if not ratio.requires_grad:  # the channel does not depend on a (perfect model)
            break
        opt.zero_grad()
        (-ratio.sum()).backward()
        opt.step()
    return best
