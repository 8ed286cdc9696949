"""Certificates of contraction and incremental gain, checked rigorously in float64.

- :mod:`contraction.lmi` — the explicit-form LMIs of a REN-like model (contraction at rate ᾱ,
  incremental (Q, S, R) supply, Lipschitz γ), with a bound on the error of forming each one;
  :func:`check_certificate` verifies a given (P, Λ), :func:`sharpest_rate` lowers ᾱ as far as a
  fixed (P, Λ) allows.
- :mod:`contraction.psd` — the rounding-aware positive-definiteness test every verdict rests on.
- :mod:`contraction.sdp` — certificate search by SDP (cvxpy; Clarabel where it fits, the barrier method below
  where it does not, SCS as fallback and option), every solver answer re-verified by :mod:`contraction.psd`.
- :mod:`contraction.barrier` — a log-barrier interior-point method for these LMIs (``solver="BARRIER"``),
  Newton on the few variables with the Hessian formed from low-rank coefficient matrices: no dense block of
  the cone's size, so it runs at paper size, where Clarabel does not fit.
- :mod:`contraction.feedforward` — a feed-forward network as an explicit model without a state, so that the
  Lipschitz search certifies it (LipSDP-Neuron, re-checked in float64), bracketed by a gradient-ascent lower bound.
- :mod:`contraction.limits` — lower ends no certificate of these LMIs can beat: the spectral radius and H∞ norm of
  the model with its activation's slopes fixed, maximised over the slopes (how far a found ᾱ or γ can still be
  from the best one; where a slope choice is unstable, no certificate of this form exists).
- :mod:`contraction.empirical` — twin trajectories, fitted (β, α) in |Δx_t| ≤ β αᵗ |Δx_0|, scenario
  confidence, falsification of a certified bound, and :func:`fixed_point_test`, which refutes contraction
  outright where a fixed point's Jacobian has spectral radius ≥ 1 (on relu's kink: where a linear piece stretches a
  ray from it by λ ≥ 1 per step).

Names are imported lazily, so ``import contraction`` does not import cvxpy until an SDP is asked for.

Examples
--------
>>> import ren, contraction
>>> model = ren.LipschitzREN(2, 4, 8, 1, gamma=2.0, seed=0)
>>> cert = model.certificate()
>>> chk = contraction.check_certificate(model.explicit(), cert.P, cert.multiplier, cert.alpha_bar, gamma=2.0)
>>> chk.verified
True
"""
from importlib import import_module

_SUBMODULES = {
    "lmi": ("LMI", "ExplicitMatrices", "as_matrices", "well_posedness_lmi", "contraction_lmi", "qsr_lmi",
            "lipschitz_lmi", "check_certificate", "CertificateCheck", "RateCheck", "sharpest_rate"),
    "psd": ("PDResult", "verify_pd", "gamma_k", "UNIT_ROUNDOFF"),
    "sdp": ("SDPResult", "search_contraction", "search_lipschitz", "best_contraction_rate", "tightest_gamma",
            "choose_solver", "clarabel_memory_estimate", "balance_scaling", "frequency_grid", "frequency_peak",
            "riccati_lipschitz", "SDPError"),
    "empirical": ("twin_distances", "log_growth_envelope", "beta_for_alpha", "alpha_for_beta", "pareto_front",
                  "scenario_epsilon", "EmpiricalResult", "empirical_contraction", "adversarial_growth",
                  "adversarial_gain", "certificate_contradictions", "ContractionContradiction", "metric_beta",
                  "metric_directions", "adversarial_bound_share", "FixedPointTest", "fixed_point_test"),
    "barrier": ("BarrierResult", "BarrierUnsupported", "solve_conic", "solve_problem"),
    "feedforward": ("feedforward_matrices", "feedforward_lipschitz", "FeedforwardBound", "UnsupportedLayer"),
    "limits": ("CertificateLimits", "LimitsUnavailable", "certificate_limits", "slope_linearisation"),
}
_WHERE = {name: mod for mod, names in _SUBMODULES.items() for name in names}

__all__ = [name for names in _SUBMODULES.values() for name in names]


def __getattr__(name):
    if name in _SUBMODULES:
        return import_module(f".{name}", __name__)
    if name in _WHERE:
        return getattr(import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module 'contraction' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
