"""The small-gain estimate of ``youla.small_gain_check``: power iteration on the channel's Jacobian against gradient
ascent alone, by the gain each finds (a lower bound: higher is better) and its time.

- Random linear loops (``youla.plants.LinearPlant`` under LQR, 3 states, 2 inputs, mismatch 0.1): the estimate over
  30 steps as a share of the exact gain of that horizon (the largest singular value of the channel's Toeplitz matrix);
  the certified bound ``youla.mismatch_gain_bound`` beside it.
- The certified bound itself, on the same loops and on loops under LQR with integral action (``LinearPlant.lqi``, a
  base controller with a state; mismatch 0.3, whose slow poles sit near the unit circle): the bounded-real
  Riccati equation (``contraction.riccati_lipschitz``, the default) against the SDP (``contraction.search_lipschitz``,
  Clarabel), each re-checked, as a ratio to the frequency response's peak (a lower bound: 1 is exact) and by time;
  and the same on the integral-action loops whose spectral radius lies in [0.999, 1), lightly damped, and on LQR
  loops under output feedback (one random output measured through the nominal model's Kalman observer,
  ``youla.OutputFeedback``: the channel through the estimate, 6 states).
- The quadrotor (the shipped NGTC, ``quad.experiments.small_gain``'s setting: four Lissajous, 1 s, a_Q of size
  0.1 m/s², the gain up to Q's input) under τ_mot ×1.3 and mass ×1.3: the estimate as a share of the best found by
  any variant.

Variants (power-iteration steps, Adam steps): (0, 10), (0, 30) — the estimator before power iteration —, (8, 0),
(16, 0), (8, 10) — the default. Interleaved per case; one CPU thread.

Run: ``python benchmarks/bench_small_gain.py [--quick]``; writes benchmarks/results/bench_small_gain.json.
"""
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import quick_run, write  # noqa: E402
import youla  # noqa: E402
from youla.plants import LinearPlant  # noqa: E402

VARIANTS = ((0, 10), (0, 30), (8, 0), (16, 0), (8, 10))
HORIZON = 30


def _linear_loop(seed, integral=False, observed=False):
    rng = np.random.default_rng(seed)
    A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 2))
    plant = LinearPlant(A, B, dt=0.1)
    mismatch = 0.3 if integral else 0.1
    nominal = LinearPlant(A + mismatch * rng.normal(size=(3, 3)), B + mismatch * rng.normal(size=(3, 2)), dt=0.1)
    base = (nominal.lqi(np.eye(3), np.eye(2), rng.normal(size=(1, 3)), [[0.5]]) if integral
            else nominal.lqr(np.eye(3), np.eye(2)))
    ctrl = youla.YoulaController(base, nominal, youla.ZeroOperator(3, 2))
    if observed:   # one random output measured, through the nominal model's Kalman observer
        ctrl = youla.OutputFeedback(ctrl, nominal.kalman(rng.normal(size=(1, 3)), 0.1 * np.eye(3), [[0.01]]))
    return plant, ctrl


def _certificates(quick):
    """Riccati against SDP on the channel of stable loops of both kinds: bound / frequency peak, and seconds."""
    from contraction.sdp import frequency_peak, riccati_lipschitz, search_lipschitz
    rows = {}
    for kind, integral, observed, min_rho in (
            ("lqr", False, False, 0.0), ("integral action", True, False, 0.0),
            ("integral action, spectral radius in [0.999, 1)", True, False, 0.999),
            ("lqr on a Kalman observer of one output", False, True, 0.0)):
        found = []
        for seed in range(20000):
            plant, ctrl = _linear_loop(seed, integral, observed)
            M = youla.linear_mismatch_channel(plant, ctrl)
            rho = float(max(abs(np.linalg.eigvals(M.A))))
            if not min_rho <= rho < 1:
                continue
            lower = frequency_peak(M.A, M.B2, M.C2, M.D22)
            ric, t_ric = _timed(lambda: riccati_lipschitz(M, lower))
            sdp, t_sdp = _timed(lambda: search_lipschitz(M, solver="CLARABEL"))
            found.append({"seed": seed, "spectral_radius": rho, "frequency_peak": lower,
                          "riccati": {"verified": ric.verified, "ratio": ric.gamma / lower if ric.verified else None,
                                      "s": t_ric},
                          "sdp": {"verified": sdp.verified, "ratio": sdp.gamma / lower if sdp.verified else None,
                                  "s": t_sdp}})
            if len(found) == (4 if quick else 12):
                break
        summary = {}
        for method in ("riccati", "sdp"):
            ratios = [r[method]["ratio"] for r in found if r[method]["verified"]]
            summary[method] = {"verified": len(ratios), "of": len(found),
                               "ratio_median": statistics.median(ratios) if ratios else None,
                               "ratio_max": max(ratios) if ratios else None,
                               "median_s": statistics.median(r[method]["s"] for r in found)}
        rows[kind] = {"loops": found, "summary": summary}
    return rows


def _exact_gain(plant, ctrl, T):
    n, p = plant.state_dim, ctrl.operator.output_dim
    a = torch.eye(T * p, dtype=torch.float64).reshape(T * p, T, p)
    with torch.no_grad():
        x = youla.robustness.mismatch_channel(plant, ctrl, torch.zeros(T * p, n, dtype=torch.float64), a)
    return float(np.linalg.svd(x.reshape(T * p, T * n).numpy().T, compute_uv=False)[0])


def _timed(fn):
    t0 = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - t0


def main():
    quick = quick_run(__doc__)
    out = {"variants": [f"power {p}, adam {a}" for p, a in VARIANTS]}
    # linear loops: against the exact gain of the horizon
    shares = {v: [] for v in out["variants"]}
    times = {v: [] for v in out["variants"]}
    cert = []
    seeds = [s for s in range(40) if youla.mismatch_gain_bound(*_linear_loop(s)).stable][:4 if quick else 12]
    for seed in seeds:
        plant, ctrl = _linear_loop(seed)
        exact = _exact_gain(plant, ctrl, HORIZON)
        x0 = torch.randn(4, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        for (p, a), name in zip(VARIANTS, out["variants"]):
            rep, dt = _timed(lambda: youla.small_gain_check(plant, ctrl, x0, HORIZON, method="estimate",
                                                            power_iters=p, iters=a))
            shares[name].append(rep.gamma_delta_estimate / exact)
            times[name].append(dt)
        bound = youla.mismatch_gain_bound(plant, ctrl)
        cert.append({"seed": seed, "exact_30_steps": exact, "certified_bound": bound.bound,
                     "frequency_lower_bound": bound.lower})
    out["linear"] = {"loops": len(seeds), "horizon": HORIZON, "certified": cert,
                     "share_of_exact": {v: {"min": min(s), "median": statistics.median(s)} for v, s in shares.items()},
                     "median_s": {v: statistics.median(t) for v, t in times.items()}}
    out["certificate"] = _certificates(quick)
    # the quadrotor: against the best any variant finds
    from quad.distill import _controller
    from quad.dynamics import QuadDynamics
    from quad.ngtc import ngtc_reference
    from quad.params import QuadParams, apply_mismatch
    from quad.trajectories import make_trajectory
    P = QuadParams()
    ngtc = _controller("models/ngtc.pt", P)
    trajs = [make_trajectory(f"lissajous_{i}", P) for i in range(4)]
    t = np.arange(100) * P.dt
    refs = torch.as_tensor(np.stack([ngtc_reference(tr, t) for tr in trajs]))
    x0 = torch.as_tensor(np.stack([tr.initial_state(P) for tr in trajs]))
    out["quadrotor"] = {}
    for mismatch in (("tau_x1.3",) if quick else ("tau_x1.3", "mass_x1.3")):
        plant = QuadDynamics(apply_mismatch(P, mismatch), drag=True, motor_lag=True)
        rows = {}
        for (p, a), name in zip(VARIANTS, out["variants"]):
            rep, dt = _timed(lambda: youla.small_gain_check(plant, ngtc.youla, x0, 100, refs=refs, a_scale=0.1,
                                                            power_iters=p, iters=a, through_features=True))
            rows[name] = {"gamma_delta_estimate": rep.gamma_delta_estimate, "wall_s": dt}
        best = max(r["gamma_delta_estimate"] for r in rows.values())
        for r in rows.values():
            r["share_of_best"] = r["gamma_delta_estimate"] / best
        out["quadrotor"][mismatch] = rows
    write("bench_small_gain", out)


if __name__ == "__main__":
    main()
