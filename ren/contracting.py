"""Contracting REN: V(Δx⁺) ≤ ᾱ² V(Δx) for equal inputs, with H = H0 (any direct parameters)."""
from __future__ import annotations

import torch
from torch import nn

from .direct import REN, _glorot

__all__ = ["ContractingREN"]


class ContractingREN(REN):
    """REN contracting with rate bound ᾱ; the feedthrough D22 is free (or zero).

    Parameters
    ----------
    input_dim, state_dim, hidden_dim, output_dim : int
        m, n, q, p.
    alpha_bar : float, default 1.0
        Contraction-rate bound ᾱ ∈ (0, 1].
    d22_zero : bool, default False
        Fix D22 = 0 (no direct feedthrough).
    **options
        See :class:`ren.direct.REN`.

    Examples
    --------
    >>> import torch, ren
    >>> model = ren.ContractingREN(input_dim=2, state_dim=4, hidden_dim=8, output_dim=1, alpha_bar=0.9)
    >>> y, x = model.rollout(None, torch.randn(10, 2))
    >>> y.shape
    torch.Size([10, 1])
    """

    kind = "contracting"

    def __init__(self, input_dim, state_dim, hidden_dim, output_dim, *, d22_zero: bool = False, **options):
        self.d22_zero = bool(d22_zero)
        super().__init__(input_dim, state_dim, hidden_dim, output_dim, **options)

    def _init_output(self, gen, dtype):
        if not self.d22_zero:
            p, m = self.output_dim, self.input_dim
            D22 = torch.zeros(p, m, dtype=torch.float64) if self.zero_output_init else _glorot(p, m, gen)
            self.D22 = nn.Parameter(D22.to(dtype))

    def _implicit(self, d):
        H = self._H0(d)
        if self.d22_zero:
            D22 = torch.zeros(self.output_dim, self.input_dim, dtype=H.dtype, device=H.device)
        else:
            D22 = d["D22"]
        return H, D22

    def _extra_config(self):
        return {"d22_zero": self.d22_zero}
