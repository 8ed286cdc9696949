"""The best feed-forward in NGTC's channel, found per trajectory: what any a_Q could reach.

On a nominal plant the surprise is small, so NGTC's a_Q is in effect a feed-forward signal a(t)
added to DFBC's position loop. This module searches that signal directly for one known reference
(trajectory optimisation by back-propagation through the evaluation plant, drag included), which
answers a question the training runs cannot: is a target reachable by *any* a_Q, or is it beyond
the architecture? It is a reachability witness, not a controller — the signal is optimised for the
whole 10 s of one reference, with hindsight.

Parameterisation: a(t) = k_x δp + k_v δṗ + δp̈ for a cubic-spline offset δp(t) of the reference
(knots every ``knot_dt`` s) — a position-loop feed-forward written as "fly p_ref + δp". In that form the search
can start from a shrunk copy of the path (1.11 m on ``hor_loop_inf`` before any step) and a step
moves the flown path by about its own size; a free piecewise-linear a(t) started from zero only
went from 5.96 to 5.53 m in 10 Adam steps there (measured, 2026-12-15).
DFBC's body-rate feed-forward still uses the original reference's jerk, as it does under NGTC.
Rows start from :func:`quad.trajectories.scaled_copy` offsets; the best iterate of each row is kept
(the loss over 1000 steps is not smooth where rotors saturate).

Example
-------
>>> from quad.feedforward import optimal_feedforward
>>> from quad.trajectories import make_trajectory
>>> res = optimal_feedforward([make_trajectory("ver_loop_inf")], [0.95], iterations=0)
>>> round(res["rmse"][0], 2)   # iteration 0: the shrunk copy as a feed-forward
0.44
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np
import torch
from scipy.interpolate import BSpline

from .dfbc import DFBC
from .dynamics import QuadDynamics
from .params import QuadParams
from .trajectories import Trajectory, scaled_copy

__all__ = ["spline_basis", "optimal_feedforward", "fly_feedforward"]


def spline_basis(times: np.ndarray, duration: float, knot_dt: float, derivatives: int = 3):
    """Cubic B-spline basis on uniform knots over [0, duration]: a list of (len(times), K) matrices,
    the basis and its first ``derivatives − 1`` time derivatives."""
    deg = 3
    knots = np.concatenate([[0.0] * deg, np.arange(0.0, duration + 1e-9, knot_dt), [duration] * deg])
    k = len(knots) - deg - 1
    out = [np.zeros((len(times), k)) for _ in range(derivatives)]
    for j in range(k):
        c = np.zeros(k)
        c[j] = 1.0
        s = BSpline(knots, c, deg)
        for d in range(derivatives):
            out[d][:, j] = s.derivative(d)(times) if d else s(times)
    return out


def optimal_feedforward(trajs: Sequence[Trajectory], init_scales: Sequence[float], iterations: int = 30,
                        lr: float = 2e-3, knot_dt: float = 0.1, params: QuadParams = QuadParams(),
                        log=None) -> dict:
    """Search a(t) for each (trajectory, initial scale) row, batched.

    Returns ``{"rmse": [B], "a": (B, n, 3) ndarray [m/s²], "history": [[B] per iteration]}``; the
    RMSE [m] is the evaluation's (position to the reference, 10 ms steps, no cutoff) of each row's
    best iterate.
    """
    if len(trajs) != len(init_scales) or not trajs:
        raise ValueError("one initial scale per trajectory, at least one row")
    duration = trajs[0].duration
    if any(t.duration != duration for t in trajs):
        raise ValueError("all trajectories of a batch must have the same duration")
    dtype = torch.float64
    dfbc = DFBC(params)
    plant = QuadDynamics(params, drag=True, motor_lag=True)
    n = int(round(duration / params.dt))
    ts = np.arange(n + 1) * params.dt
    Bp, Bv, Ba = (torch.tensor(b, dtype=dtype) for b in spline_basis(ts[:n], duration, knot_dt))
    R = torch.stack([torch.tensor(t.reference(ts), dtype=dtype) for t in trajs], 1)     # (n+1, B, 14)
    x0 = torch.stack([torch.tensor(t.initial_state(params), dtype=dtype) for t in trajs])
    basis = Bp.numpy()
    c0 = [np.linalg.lstsq(basis, scaled_copy(t, s).sample(ts[:n])["p"] - t.sample(ts[:n])["p"], rcond=None)[0]
          for t, s in zip(trajs, init_scales)]
    theta = torch.tensor(np.array(c0), dtype=dtype, requires_grad=True)              # (B, K, 3)
    opt = torch.optim.Adam([theta], lr=lr)
    kx, kv = dfbc.gains.k_x, dfbc.gains.k_v
    zero = (0.0, 0.0, 0.0)
    B = len(trajs)
    best, best_a, history = [float("inf")] * B, [None] * B, []
    t0 = time.perf_counter()
    for it in range(iterations + 1):
        opt.zero_grad()
        a = (kx * torch.einsum("nk,bkd->bnd", Bp, theta) + kv * torch.einsum("nk,bkd->bnd", Bv, theta)
             + torch.einsum("nk,bkd->bnd", Ba, theta))
        x, sq = x0, []
        for k in range(n):
            x = plant.step(x, dfbc(x, R[k], a[:, k]), f_ext=zero, tau_ext=zero)
            sq.append(((x[:, :3] - R[k + 1, :, :3]) ** 2).sum(1))
        mse = torch.stack(sq, 1).mean(1)
        rm = mse.detach().sqrt().tolist()
        history.append(rm)
        for b in range(B):
            if rm[b] < best[b]:
                best[b], best_a[b] = rm[b], a[b].detach().numpy().copy()
        if log is not None:
            log(f"iteration {it}: rmse " + " ".join(f"{r:.3f}" for r in rm) + f"  ({time.perf_counter() - t0:.0f} s)")
        if it == iterations:
            break
        mse.sum().backward()
        with torch.no_grad():
            theta.grad[~torch.isfinite(theta.grad)] = 0.0
        opt.step()
    return {"rmse": best, "a": np.array(best_a), "history": history}


class _TabulatedFeedforward:
    """DFBC plus feed-forwards ``a`` (B, n, 3) tabulated on the control grid: the controller contract of
    :func:`quad.evaluate.fly` (``reset``, ``control(x, t, traj)``), for one state x (17,) (B = 1, DFBC's scalar
    path) or rows x (B, 17)."""

    def __init__(self, dfbc: DFBC, reference: np.ndarray, a: np.ndarray):
        self.dfbc, self.dt, self.reference, self.a = dfbc, dfbc.params.dt, reference, a

    def reset(self):
        pass

    def control(self, x, t, traj):
        k = int(round(t / self.dt))
        if x.ndim == 1:
            return self.dfbc.control(x, self.reference[k], self.a[0, k])
        return self.dfbc(x, np.broadcast_to(self.reference[k], (x.shape[0], self.reference.shape[1])), self.a[:, k])


def fly_feedforward(traj: Trajectory, a: np.ndarray, params: QuadParams = QuadParams()):
    """DFBC plus the tabulated feed-forward ``a`` (n, 3) [m/s²] on the evaluation plant (numpy, float64: drag,
    motor lag, no external force, from ``traj``'s initial state): the independent re-check of a search result.
    Returns rmse [m], max error [m], max body rate [rad/s] and the flown positions ``p`` (n + 1, 3) [m].

    A stack of signals ``a`` (k, n, 3) flies as k closed loops in one batch and returns a list of k such
    dicts; each row is flown exactly as it would be alone (tested bit for bit), in a fraction of the time.

    Examples
    --------
    >>> from quad.trajectories import make_trajectory
    >>> traj = make_trajectory("ver_loop_inf")
    >>> alone = fly_feedforward(traj, np.zeros((100, 3)))
    >>> both = fly_feedforward(traj, np.stack([np.zeros((100, 3)), np.ones((100, 3))]))
    >>> both[0]["rmse"] == alone["rmse"], both[1]["rmse"] != alone["rmse"]
    (True, True)
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim not in (2, 3) or a.shape[-1] != 3 or a.shape[-2] < 1:
        raise ValueError(f"a feed-forward is (n, 3) or a stack (k, n, 3) with n ≥ 1, got shape {a.shape}")
    signals = a if a.ndim == 3 else a[None]
    k, n = signals.shape[:2]
    from .evaluate import fly
    controller = _TabulatedFeedforward(DFBC(params), traj.reference(np.arange(n) * params.dt), signals)
    # one loop steps on Python floats (the plant's scalar path), ~2× faster than a row of one
    x0 = traj.initial_state(params) if k == 1 else np.repeat(traj.initial_state(params)[None], k, axis=0)
    xs = fly(controller, traj, x0, np.zeros((n, 3)), params).reshape(k, n + 1, 13)
    err = np.linalg.norm(xs[:, 1:, :3] - traj.sample(np.arange(1, n + 1) * params.dt)["p"], axis=-1)
    rate = np.linalg.norm(xs[:, 1:, 10:13], axis=-1)
    flights = [{"rmse": float(np.sqrt(np.mean(e ** 2))), "max_error": float(e.max()), "max_rate": float(w.max()),
                "p": p[:, :3]} for e, w, p in zip(err, rate, xs)]
    return flights if a.ndim == 3 else flights[0]
