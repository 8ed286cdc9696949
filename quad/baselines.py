"""End-to-end neural policy baseline for the "learning with a prior on stability" experiment.

The policy maps the tracking error, attitude, rates and reference acceleration directly to the
four rotor thrusts (an MLP, 2 × 64 tanh, sigmoid output scaled to [0, u_max]); no base controller,
no stability structure. It is trained with the same rollouts, loss and trainer as NGTC, with or
without a curriculum (horizon and disturbance magnitude ramped up over the first half).
"""
from __future__ import annotations

import torch
from torch import nn

from .params import QuadParams

__all__ = ["EndToEndPolicy"]


class EndToEndPolicy(nn.Module):
    def __init__(self, params: QuadParams = QuadParams(), hidden: int = 64, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.params = params
        self.net = nn.Sequential(nn.Linear(19, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 4))
        with torch.no_grad():  # start near hover thrust
            self.net[-1].weight.mul_(0.01)
            hover = params.mass * params.gravity / 4 / params.u_max
            self.net[-1].bias.fill_(float(torch.logit(torch.tensor(hover))))

    def forward(self, x, r):
        feats = torch.cat([(x[:, 0:3] - r[:, 0:3]) / 2.0, (x[:, 3:6] - r[:, 3:6]) / 5.0, x[:, 6:10],
                           x[:, 10:13] / 10.0, r[:, 6:9] / 20.0, x[:, 13:16] * 0], dim=1)
        return torch.sigmoid(self.net(feats)) * self.params.u_max
