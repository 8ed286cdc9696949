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


def learning_with_prior(iterations: int = 150, batch: int = 32, horizon: int = 100, seed: int = 0,
                        dataset: int = 256) -> dict:
    """NGTC against an end-to-end policy (with and without a curriculum), trained here with one
    loss, one dataset and one disturbance sampler, so only the policy class differs.

    Every learner: Lissajous references (NGTC's training set, seed ``seed``), rollouts of
    ``horizon`` steps of the nominal plant from the flat state, a random constant force < 20 N per
    rollout, the log cost of :mod:`quad.train` with no gradient from diverged rollouts. The
    curriculum ramps horizon and force magnitude up over the first half. Logged: loss curve,
    fraction of diverged rollouts (cost > 1) at the start and at the end, wall time.
    """
    import torch
    import youla
    from .baselines import EndToEndPolicy
    from .dynamics import QuadDynamics
    from .ngtc import NGTCController, make_q
    from .params import QuadParams
    from .train import DIVERGED, NGTCTrainConfig, build_dataset, closed_loop_costs, rollout_loss
    from .trajectories import flat_state
    torch.set_num_threads(1)
    P = QuadParams()
    cfg = NGTCTrainConfig(batch=batch, horizon=horizon, dataset=dataset, seed=seed)
    trajs, refs = build_dataset(cfg, P)
    plant = QuadDynamics(P, drag=False, motor_lag=True)

    def e2e(policy):
        return lambda: (None, lambda state, x, r: (None, policy(x, r[:, :14])))

    def ngtc(ctrl):
        return lambda: (ctrl.youla.initial_state(batch, torch.float32), ctrl.youla.step_fn(torch.float32))

    q = make_q(seed, cfg.gamma, torch.float32)
    ngtc_ctrl = NGTCController(q, P, cfg.output_scale)
    learners = (("end_to_end", EndToEndPolicy(P, seed=seed), False, None),
                ("end_to_end_curriculum", EndToEndPolicy(P, seed=seed), True, None),
                ("ngtc", ngtc_ctrl.operator, False, ngtc(ngtc_ctrl)))
    out = {}
    for name, module, curriculum, make_step in learners:
        make_step = make_step or e2e(module)
        diverged = []

        def loss(it, gen, curriculum=curriculum, diverged=diverged, make_step=make_step):
            frac = min(1.0, (it + 1) / (0.5 * iterations)) if curriculum else 1.0
            H = max(10, int(horizon * frac))
            idx = torch.randint(0, len(trajs), (batch,), generator=gen)
            start = torch.randint(0, refs.shape[1] - H - 1, (batch,), generator=gen)
            r = torch.stack([refs[i, s:s + H + 1] for i, s in zip(idx.tolist(), start.tolist())]).float()
            x = torch.as_tensor(np.stack([flat_state(trajs[i], s * P.dt, P) for i, s in zip(idx.tolist(), start.tolist())])).float()
            d = torch.randn(batch, 3, generator=gen)
            f = d / d.norm(dim=1, keepdim=True) * torch.rand(batch, 1, generator=gen) * cfg.force_max * frac
            state, step = make_step()
            c, _ = closed_loop_costs(state, step, plant, x, r, f[:, None].expand(batch, H, 3),
                                     torch.zeros(batch, H, 3), P)
            diverged.append(float((~(c.detach() < DIVERGED)).float().mean()))  # NaN counts
            return rollout_loss(c)

        tr = youla.Trainer(module, loss, youla.TrainConfig(iterations=iterations, lr=2e-3, grad_clip=10.0, log_every=5,
                                                           checkpoint_every=0, progress=False, seed=seed))
        hist = tr.train()
        out[name] = {"loss": [(h["iteration"], h["loss"]) for h in hist if "loss" in h],
                     "diverged_fraction_last20": float(np.mean(diverged[-20:])),
                     "diverged_fraction_first20": float(np.mean(diverged[:20])), "wall_s": hist[-1]["wall_s"]}
    return out


def _plot_prior(res, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, v in res.items():
        if v["loss"]:
            it, l = zip(*v["loss"])
            ax.plot(it, l, label=k)
    ax.set(xlabel="iteration", ylabel="training loss (log cost per rollout)", title="learning with a prior on stability")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m quad.experiments")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("contraction", help="closed-loop twin-trajectory contraction, DFBC vs NGTC")
    c.add_argument("--controllers", default="dfbc,ngtc")
    c.add_argument("--pairs", type=int, default=40)
    c.add_argument("--out", required=True)
    pr = sub.add_parser("prior", help="learning with a prior on stability: NGTC vs an end-to-end policy")
    pr.add_argument("--iterations", type=int, default=150)
    pr.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if (args.cmd == "prior" and not 10 <= args.iterations <= 100_000) or (args.cmd == "contraction" and args.pairs < 2):
        print("error: --iterations must be in [10, 100000] and --pairs ≥ 2", file=sys.stderr)
        return 2
    if args.cmd == "prior":
        res = learning_with_prior(args.iterations)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2))
        _plot_prior(res, out.with_suffix(".png"))
        for k, v in res.items():
            last = v["loss"][-1][1] if v["loss"] else float("nan")
            extra = f", diverged rollouts {v['diverged_fraction_first20']:.0%} → {v['diverged_fraction_last20']:.0%}" if "diverged_fraction_last20" in v else ""
            print(f"{k}: final loss {last:.3f}{extra}")
        return 0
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
