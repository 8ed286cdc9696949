"""Lipschitz REN: incremental ℓ2 gain ≤ γ (and contraction rate ᾱ).

The (Q, S, R) = (−I/γ, 0, γI) case of :class:`ren.general.GeneralREN`:
V(Δx⁺) − ᾱ²V(Δx) ≤ γ‖Δu‖² − ‖Δy‖²/γ, hence ‖Δy‖ ≤ γ‖Δu‖ over any horizon (plus a term from
the initial states). D22 = γN with ‖N‖ < 1, or 0.
"""
from __future__ import annotations

import math

import numpy as np

from .direct import Certificate
from .errors import RENConstructionError
from .general import GeneralREN

__all__ = ["LipschitzREN"]


class LipschitzREN(GeneralREN):
    """REN with incremental ℓ2 gain (Lipschitz bound) γ.

    Parameters
    ----------
    input_dim, state_dim, hidden_dim, output_dim : int
        m, n, q, p.
    gamma : float
        The Lipschitz bound γ > 0.
    **options
        ``alpha_bar``, ``d22_zero`` and the options of :class:`ren.direct.REN`.

    Examples
    --------
    >>> import torch, ren
    >>> model = ren.LipschitzREN(input_dim=3, state_dim=4, hidden_dim=16, output_dim=2, gamma=2.0)
    >>> model.certificate().gamma
    2.0
    """

    kind = "lipschitz"

    def __init__(self, input_dim, state_dim, hidden_dim, output_dim, *, gamma: float, **options):
        gamma = float(gamma)
        if not (gamma > 0.0 and math.isfinite(gamma)):
            raise RENConstructionError(f"gamma must be positive and finite, got {gamma}")
        self.gamma = gamma
        p, m = int(output_dim), int(input_dim)
        super().__init__(input_dim, state_dim, hidden_dim, output_dim,
                         Q=-np.eye(p) / gamma, S=np.zeros((m, p)), R=gamma * np.eye(m), **options)

    def _make_certificate(self, P, lam):
        cert = super()._make_certificate(P, lam)
        cert.gamma = self.gamma
        return cert

    def _extra_config(self):
        return {"gamma": self.gamma, "d22_zero": self.d22_zero, "feedthrough_margin": self.feedthrough_margin}
