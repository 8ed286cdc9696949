"""Experiments beyond the tables: closed-loop twin-trajectory contraction of the quadrotor.

    python -m quad.experiments contraction --out results/contraction/contraction.json

For each controller, pairs of closed loops fly the same reference (the horizontal loop) under the
same disturbance (a constant 5 N force with 20 % per-step noise), from initial states perturbed
by up to 0.5 m and 0.5 m/s; the distance of the plant states [p, v, q, Ω] is fitted to
|Δx_t| ≤ β αᵗ |Δx_0| with :mod:`contraction.empirical` (per 10 ms step), with the scenario confidence.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from contraction.empirical import alpha_for_beta, beta_for_alpha, log_growth_envelope, pareto_front, scenario_epsilon

__all__ = ["closed_loop_contraction", "main"]


def _fly(controller, traj, x0, forces, params):
    from .dynamics import QuadDynamics
    plant = QuadDynamics(params, drag=True, motor_lag=True)
    ctl = controller
    ctl.reset()
    x, xs = x0, [x0[:13]]
    for k in range(forces.shape[0]):
        x = plant.step_numpy(x, ctl.control(x, k * params.dt, traj), f_ext=forces[k])
        xs.append(x[:13])
    return np.array(xs)


def closed_loop_contraction(controllers=("dfbc", "ngtc"), pairs: int = 40, seconds: float = 5.0, seed: int = 0,
                            delta: float = 1e-2) -> dict:
    from .controllers import make_controller
    from .params import QuadParams
    from .trajectories import TRAJECTORIES
    P = QuadParams()
    traj = TRAJECTORIES["hor_loop"]
    steps = int(round(seconds / P.dt))
    g = np.random.default_rng(seed)
    out = {}
    for name in controllers:
        ctl = make_controller(name, P)
        dists = []
        gg = np.random.default_rng(seed)
        for _ in range(pairs):
            f = np.array([5.0, 0.0, 0.0]) * (1 + 0.2 * gg.standard_normal((steps, 1)))
            x0 = traj.initial_state(P)
            x1 = x0.copy()
            x1[0:3] += gg.uniform(-0.5, 0.5, 3)
            x1[3:6] += gg.uniform(-0.5, 0.5, 3)
            a, b = _fly(ctl, traj, x0, f, P), _fly(ctl, traj, x1, f, P)
            dists.append(np.linalg.norm(a - b, axis=1))
        D = np.array(dists)
        D = np.where(D > 1e-12, D, np.nan)
        M = log_growth_envelope(D)
        beta = beta_for_alpha(M, 1.0)
        out[name] = {"alpha_per_step": alpha_for_beta(M, 2.0 * beta), "beta": 2.0 * beta,
                     "alpha_per_second": alpha_for_beta(M, 2.0 * beta) ** (1 / P.dt),
                     "final_ratio_max": float(np.nanmax(D[:, -1] / D[:, 0])), "pairs": pairs, "horizon_steps": steps,
                     "confidence": {"epsilon": scenario_epsilon(pairs, delta), "delta": delta,
                                    "statement": "probabilistic (scenario approach), not a worst-case bound"},
                     "pareto_front": [{"alpha": a, "beta": b} for a, b in pareto_front(M)[:8]]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m quad.experiments")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("contraction", help="closed-loop twin-trajectory contraction, DFBC vs NGTC")
    c.add_argument("--controllers", default="dfbc,ngtc")
    c.add_argument("--pairs", type=int, default=40)
    c.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    try:
        res = closed_loop_contraction(tuple(a for a in args.controllers.split(",") if a), pairs=args.pairs)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    for k, v in res.items():
        print(f"{k}: α = {v['alpha_per_step']:.5f} per step ({v['alpha_per_second']:.3g} per s) for β = {v['beta']:.3g}; "
              f"max final ratio {v['final_ratio_max']:.3g} over {v['pairs']} pairs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
