"""Lipschitz REN: incremental ℓ2 gain ≤ γ (and contraction rate ᾱ).

The (Q, S, R) = (−I/γ, 0, γI) case of :class:`ren.general.GeneralREN`:
V(Δx⁺) − ᾱ²V(Δx) ≤ γ‖Δu‖² − ‖Δy‖²/γ, hence ‖Δy‖ ≤ γ‖Δu‖ over any horizon (plus a term from
the initial states). D22 = γN with ‖N‖ < 1, or 0.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .direct import check_sizes, real_number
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
        check_sizes(input_dim, state_dim, hidden_dim, output_dim)
        gamma = real_number("gamma", gamma)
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

    def rescaled(self, gamma: float, output_factor: float = 1.0) -> "LipschitzREN":
        """A LipschitzREN with bound ``gamma`` that computes ``output_factor`` × this model's output.

        Exact re-parameterisation, not a fit: the new direct parameters give the same explicit
        A, B, C1, D11, D12 and biases bx, bv, and c·C2, c·D21, c·D22, c·by (c = ``output_factor``),
        so for every input sequence y_new = c · y_old (to rounding). Its use: warm-start training in
        a larger (or smaller) Lipschitz class from a trained model, e.g. ``rescaled(2 * γ)`` keeps
        the function and doubles the headroom.

        The old certificate (P, Λ), scaled by s = c, certifies the new model when
        c²γ_old/γ ≤ s ≤ γ/γ_old, i.e. when c·γ_old ≤ γ; the margin left over is what the new
        direct X absorbs.

        Parameters
        ----------
        gamma : float
            The new Lipschitz bound γ > 0.
        output_factor : float, default 1.0
            c > 0, with c·γ_old ≤ γ.

        Raises
        ------
        RENConstructionError
            If c·γ_old > γ, c ≤ 0, or the margins are too thin to re-parameterise in float64.

        Examples
        --------
        >>> import torch, ren
        >>> m = ren.LipschitzREN(3, 4, 8, 2, gamma=1.0, seed=0)
        >>> wide = m.rescaled(gamma=2.0)
        >>> u = torch.randn(5, 3, dtype=torch.float64)
        >>> bool(torch.allclose(wide.double().rollout(None, u)[0], m.double().rollout(None, u)[0], atol=1e-6))
        True
        """
        gamma, c = real_number("gamma", gamma), real_number("output_factor", output_factor)
        if not (c > 0.0 and math.isfinite(c)):
            raise RENConstructionError(f"output_factor must be positive and finite, got {c}")
        if not (gamma > 0.0 and math.isfinite(gamma)):
            raise RENConstructionError(f"gamma must be positive and finite, got {gamma}")
        if c * self.gamma > gamma * (1.0 + 1e-12):
            raise RENConstructionError(f"output_factor·γ_old = {c * self.gamma:g} exceeds the new bound γ = {gamma:g}")
        cfg = self.config()
        sizes = {k: cfg.pop(k) for k in ("input_dim", "state_dim", "hidden_dim", "output_dim")}
        for k in ("type", "gamma", "Q", "S", "R"):
            cfg.pop(k, None)
        dtype = self.X.dtype  # the new direct parameters are stored in the old model's dtype
        new = LipschitzREN(**sizes, gamma=gamma, dtype=dtype, **cfg)
        with torch.no_grad():
            d = self._direct(torch.float64)
            H, D22 = self._implicit(d)
            H = 0.5 * (H + H.T)
            # the implicit model scales with the certificate (s = c): H, Y1, B2, D12 by c leave the
            # explicit A, B, C1, D11, D12 unchanged; the output matrices scale by c as asked
            nd = {"Y1": c * d["Y1"], "B2": c * d["B2"], "D12": c * d["D12"], "C2": c * d["C2"], "D21": c * d["D21"]}
            D22_new = c * D22
            H0_new = c * H - new._supply_terms(nd, D22_new)
            nd["X"], rho = new._X_for_H0(H0_new)
            if new.polar:
                nd["polar_scale"] = rho
            if not new.d22_zero:
                nd["X3"], nd["Y3"], nd["Z3"] = new._cayley_inverse(D22_new / gamma)
            if new.has_bias:
                nd.update(bx=d["bx"], bv=d["bv"], by=c * d["by"])
            for name, prm in new.named_parameters(recurse=False):
                prm.copy_(nd[name])
        return new

    def _extra_config(self):
        return {"gamma": self.gamma, "d22_zero": self.d22_zero, "feedthrough_margin": self.feedthrough_margin}
