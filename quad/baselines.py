"""End-to-end neural policy baseline for the "learning with a prior on stability" experiment.

The policy maps the tracking error, attitude, rates and reference acceleration directly to the
four rotor thrusts (an MLP, 2 × 64 tanh, sigmoid output scaled to [0, u_max]); no base controller,
no stability structure. It is trained with the same rollouts, loss and trainer as NGTC, with or
without a curriculum (horizon and disturbance magnitude ramped up over the first half).
"""
from __future__ import annotations

import os
from typing import Union

import numpy as np
import torch
from torch import nn

from .params import QuadParams

__all__ = ["EndToEndPolicy", "POLICY_KIND", "save_policy", "load_policy", "EndToEndController"]

POLICY_KIND = "end-to-end-policy"   # the ``kind`` field of a file written by :func:`save_policy`
FEATURES = 19


class EndToEndPolicy(nn.Module):
    """x (B, 17) and the DFBC reference r (B, 14) → rotor thrusts (B, 4) [N] in [0, u_max].

    ``hidden``: width of both hidden layers. The network starts near hover thrust, so the first rollouts fly.

    Examples
    --------
    >>> import torch
    >>> pi = EndToEndPolicy(hidden=8)
    >>> tuple(pi(torch.zeros(2, 17), torch.zeros(2, 14)).shape)
    (2, 4)
    """

    def __init__(self, params: QuadParams = QuadParams(), hidden: int = 64, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.params = params
        self.hidden = hidden
        self.net = nn.Sequential(nn.Linear(FEATURES, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, 4))
        with torch.no_grad():  # start near hover thrust
            self.net[-1].weight.mul_(0.01)
            hover = params.mass * params.gravity / 4 / params.u_max
            self.net[-1].bias.fill_(float(torch.logit(torch.tensor(hover))))

    def forward(self, x, r):
        # the last three features are zeros: the policy is not shown the rotor states (they are the controller's own
        # past commands, lagged); kept as zero columns so that every saved policy file has FEATURES inputs
        feats = torch.cat([(x[:, 0:3] - r[:, 0:3]) / 2.0, (x[:, 3:6] - r[:, 3:6]) / 5.0, x[:, 6:10],
                           x[:, 10:13] / 10.0, r[:, 6:9] / 20.0, x[:, 13:16] * 0], dim=1)
        return torch.sigmoid(self.net(feats)) * self.params.u_max


def save_policy(policy: EndToEndPolicy, path: Union[str, os.PathLike], metadata: dict = None) -> None:
    """Write ``policy`` as plain data (``kind``, ``hidden``, the weights, ``metadata``): :func:`load_policy` reads it
    back with ``torch.load(weights_only=True)``, so loading it never runs code from the file. The vehicle parameters
    are not stored: the policy flies the vehicle it is loaded for (the nominal one unless told otherwise)."""
    state = {k: v.detach().to(torch.float64).clone() for k, v in policy.net.state_dict().items()}
    torch.save({"kind": POLICY_KIND, "hidden": int(policy.hidden), "state_dict": state,
                "metadata": dict(metadata or {})}, path)


def load_policy(path: Union[str, os.PathLike], params: QuadParams = QuadParams()) -> EndToEndPolicy:
    """The policy :func:`save_policy` wrote to ``path`` (float64), for the vehicle ``params``.

    Raises :class:`ren.errors.RENFileError` (one line) for a file that is not such a policy: missing or unsafe, of
    another kind, with weights missing, of the wrong shape or not finite.
    """
    from ren.errors import RENFileError
    from ren.io import load_payload
    obj = load_payload(path)
    if obj.get("kind") != POLICY_KIND:
        raise RENFileError(f"{path}: not an end-to-end policy file (kind {obj.get('kind')!r}, "
                           f"expected {POLICY_KIND!r})")
    hidden = obj.get("hidden")
    if isinstance(hidden, bool) or not isinstance(hidden, int) or not 1 <= hidden <= 4096:
        raise RENFileError(f"{path}: 'hidden' must be an integer in 1–4096, got {hidden!r}")
    state = obj.get("state_dict")
    with torch.random.fork_rng(devices=[]):   # the constructor seeds torch's global generator; a load must not
        policy = EndToEndPolicy(params, hidden=hidden).to(torch.float64)
    expected = policy.net.state_dict()
    if not isinstance(state, dict) or set(state) != set(expected):
        have = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise RENFileError(f"{path}: 'state_dict' must hold {sorted(expected)}, got {have}")
    for name, ref in expected.items():
        value = state[name]
        if not isinstance(value, torch.Tensor) or tuple(value.shape) != tuple(ref.shape):
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise RENFileError(f"{path}: weight {name!r} must be a tensor of shape {tuple(ref.shape)}, got {shape}")
        if not value.is_floating_point() or not bool(torch.isfinite(value).all()):
            raise RENFileError(f"{path}: weight {name!r} is not a finite floating-point tensor")
    policy.net.load_state_dict({k: v.to(torch.float64) for k, v in state.items()})
    return policy.eval()


class EndToEndController:
    """An end-to-end policy for the evaluation harness (``e2e:PATH``): ``control(x (17,), t, trajectory) -> u (4,)``
    [N], the policy evaluated in float64 on the DFBC reference at t (tabulated once per trajectory, as for DFBC)."""

    def __init__(self, policy: EndToEndPolicy, params: QuadParams = QuadParams()):
        from .trajectories import GridReference
        self.policy = policy.to(torch.float64).eval()
        self._reference = GridReference(lambda tr, t: tr.reference(t), params.dt)

    def reset(self):
        pass

    def control(self, x, t, traj):
        r = np.asarray(self._reference(traj, t), dtype=np.float64)[:14]
        with torch.no_grad():
            u = self.policy(torch.as_tensor(np.asarray(x, dtype=np.float64)[None]), torch.as_tensor(r[None]))
        return u[0].numpy()
