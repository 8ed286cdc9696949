"""Experiments beyond the tables: closed-loop twin-trajectory contraction of the quadrotor, learning
with a prior on stability, and what a reference-only feed-forward can reach on infeasible references.

    python -m quad.experiments contraction --out results/contraction/contraction.json
    python -m quad.experiments prior --out results/prior/prior.json
    python -m quad.experiments inner-copy --out results/inner_copy/inner_copy.json
    python -m quad.experiments feedforward-bound --out results/feedforward_bound/feedforward_bound.json
    python -m quad.experiments sensitivity --out results/sensitivity/sensitivity.json
    python -m quad.experiments neighbours --out results/neighbours/neighbours.json
    python -m quad.experiments eights --out results/eights/eights.json
    python -m quad.experiments mirror --out results/mirror/mirror.json
    python -m quad.experiments channels --out results/channels/channels.json
    python -m quad.experiments surprise-filter --out results/surprise_filter/surprise_filter.json
    python -m quad.experiments output-bound --out results/output_bound/output_bound.json
    python -m quad.experiments push-direction --out results/push_direction/push_direction.json
    python -m quad.experiments nmpc-labels --out results/nmpc_labels/nmpc_labels.json
    python -m quad.experiments nmpc-fit --out results/nmpc_fit/nmpc_fit.json
    python -m quad.experiments specialist-pair --candidates zero,A.pt,B.pt --out results/specialist_pair/specialist_pair.json
    python -m quad.experiments small-gain --out results/small_gain/small_gain.json
    python -m quad.experiments training-fit --config C --teacher T --models A,B --out results/training_fit/training_fit.json

For each controller, pairs of closed loops fly the same reference (the horizontal loop) under the
same disturbance (a constant 5 N force with 20 % per-step noise), from initial states perturbed
by up to 0.5 m and 0.5 m/s; the distance of the plant states [p, v, q, Ω] is fitted to
|Δx_t| ≤ β αᵗ |Δx_0| with :mod:`contraction.empirical` (per 10 ms step), with the scenario confidence.
"""
from __future__ import annotations

import json
import math
import os
import sys
from typing import Optional
from pathlib import Path

import numpy as np

from ren.errors import RENError
from contraction.empirical import alpha_for_beta, beta_for_alpha, log_growth_envelope, pareto_front, scenario_epsilon

from verify._cli import ArgumentParser
from ._paths import check_writable
from .evaluate import fly

__all__ = ["closed_loop_contraction", "learning_with_prior", "inner_copy", "feedforward_bound",
           "feedforward_sensitivity", "smooth_signals", "neighbours", "thrust_limited_eights", "mirror_symmetry",
           "q_channels", "surprise_filter", "output_bound", "push_direction", "row_norms", "with_size_of",
           "direction_agreement", "reference_frame", "frame_coordinates", "frame_components", "axis_parts",
           "plot_push_direction", "nmpc_label_margin", "nmpc_fit", "specialist_pair", "training_fit", "loop_group",
           "main", "save_q_checkpoint", "small_gain"]

INNER_COPY_SCALES = (1.0, 0.95, 0.9, 0.85, 0.8, 0.75, 0.7)
FEEDFORWARD_INITS = (1.0, 0.95, 0.85)  # scaled-copy offsets the search starts from (one row each)
LABEL_SCALES = (1.5, 1.2, 1.0, 0.8, 0.7, 0.5, 0.0)  # the NMPC label replayed × these (0: DFBC alone; > 1: too much)
LABEL_BLENDS = (0.25, 0.5, 1.0)          # the label moved this far towards the student's a_Q on the same flight
TWIN_BLENDS = (0.0, 0.5, 1.0)            # the same, for the gain to a feasible twin (0: the label, 1: the Q itself)
SURPRISE_FEATURES = 17                   # Q's first features: the scaled surprise; the rest: the reference window
TARGET_REDUCTION = 0.40                 # the NGTC target: ≥ 40 % below DFBC on each infeasible trajectory
SENSITIVITY_SIZES = (0.0, 0.05, 0.1, 0.25, 0.5, 1.0)  # m/s²: RMS of the random a_Q signals DFBC flies with
SENSITIVITY_FREQUENCIES_HZ = (0.2, 0.4, 0.6, 0.8, 1.0)  # the random signals' sines
SENSITIVITY_TRAJECTORIES = ("hor_loop", "ver_loop", "lemniscate", "hor_loop_inf", "ver_loop_inf", "lemniscate_inf")
NEIGHBOUR_RADII = (0.96, 0.98, 1.0, 1.02, 1.04)   # × the trajectory's size
NEIGHBOUR_SPEEDS = (0.97, 0.985, 1.0, 1.015, 1.03)  # × its speed
CHANNEL_TRAJECTORIES = ("hor_loop", "ver_loop", "lemniscate", "hor_loop_inf", "ver_loop_inf", "lemniscate_inf",
                        "circle_fig2")
CHANNEL_ROWS = (("DFBC", None), ("NGTC", "all"), ("Q on the reference alone", "reference"),
                ("Q on the surprise alone", "surprise"))   # (row, quad.ngtc.NGTCController's q_inputs)
SURPRISE_FILTER_TIME_CONSTANTS = (0.0, 0.01, 0.02, 0.05, 0.1)   # s: the surprise's low-pass (0: none, as trained)
OUTPUT_BOUND_RADII = (0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0)   # m/s²: the balls a_Q is projected on (beside no bound)
# push-direction: each infeasible trajectory's witness search restarts from the start and Adam step of
# feedforward-bound's best row for it (results/feedforward_bound/, 12-19), alone in its batch
PUSH_DIRECTION_STARTS = {"hor_loop_inf": (0.85, 2e-3), "ver_loop_inf": (0.95, 2e-3), "lemniscate_inf": (1.0, 5e-4)}
PUSH_DIRECTION_WINDOW_S = 2.0            # push-direction: the cosines also over a flight's first seconds
PUSH_FRAME_AXES = ("along_track", "along_thrust", "lateral")   # push-direction: the reference's frame, its rows
PUSH_SIGNALS = {"a_q": "Q's a_Q", "searched": "searched feed-forward", "nmpc": "NMPC's label"}   # push-direction
FIT_WINDOW_S = 2.5                       # training-fit: the relative a_Q error over a flight's first seconds


def closed_loop_contraction(controllers=("dfbc", "ngtc"), pairs: int = 40, seconds: float = 5.0, seed: int = 0,
                            delta: float = 1e-2, mismatch: str = "none") -> dict:
    """Twin-trajectory contraction of the whole closed loop: each controller flies ``hor_loop`` from two initial
    states (±0.5 m, ±0.5 m/s apart) under the same reference and the same 5 N force (20 % noise per step), ``pairs``
    times for ``seconds``; (β, α) fitted to the pairs' distances |Δx_t| ≤ β αᵗ |Δx_0| (α per 10 ms step),
    with a scenario-approach confidence (ε at ``delta``; a probabilistic statement, not a bound). ``mismatch``
    (a Table III row, :data:`quad.params.MISMATCHES`) changes the plant, not the controllers: where the small-gain
    condition cannot carry Q's certificate over (:func:`small_gain`), what the loop does is measured here.
    Returns ``{controller: {"alpha_per_step", "beta", "alpha_per_second", "final_ratio_max", "pareto_front",
    "confidence", ...}}``."""
    from .controllers import make_controller
    from .params import MISMATCHES, QuadParams, apply_mismatch
    from .trajectories import TRAJECTORIES
    if mismatch not in MISMATCHES:
        raise ValueError(f"unknown mismatch {mismatch!r}; expected one of {', '.join(MISMATCHES)}")
    P = QuadParams()
    plant_params = apply_mismatch(P, mismatch)
    traj = TRAJECTORIES["hor_loop"]
    steps = int(round(seconds / P.dt))
    out = {}
    built = {name: make_controller(name, P) for name in controllers}   # an unusable one fails before any flight
    for name, ctl in built.items():
        dists = []
        gg = np.random.default_rng(seed)
        for _ in range(pairs):
            f = np.array([5.0, 0.0, 0.0]) * (1 + 0.2 * gg.standard_normal((steps, 1)))
            x0 = traj.initial_state(plant_params)
            x1 = x0.copy()
            x1[0:3] += gg.uniform(-0.5, 0.5, 3)
            x1[3:6] += gg.uniform(-0.5, 0.5, 3)
            a, b = fly(ctl, traj, x0, f, plant_params), fly(ctl, traj, x1, f, plant_params)
            dists.append(np.linalg.norm(a - b, axis=1))
        D = np.array(dists)
        D = np.where(D > 1e-12, D, np.nan)
        M = log_growth_envelope(D)
        beta = beta_for_alpha(M, 1.0)
        out[name] = {"mismatch": mismatch, "alpha_per_step": alpha_for_beta(M, 2.0 * beta), "beta": 2.0 * beta,
                     "alpha_per_second": alpha_for_beta(M, 2.0 * beta) ** (1 / P.dt),
                     "final_ratio_max": float(np.nanmax(D[:, -1] / D[:, 0])), "pairs": pairs, "horizon_steps": steps,
                     "confidence": {"epsilon": scenario_epsilon(pairs, delta), "delta": delta,
                                    "statement": "probabilistic (scenario approach), not a worst-case bound"},
                     "pareto_front": [{"alpha": a, "beta": b} for a, b in pareto_front(M)[:8]]}
    return out


PRIOR_ITERATIONS = 600


# what the trained learners of ``prior`` fly afterwards: Table III's 30 Lissajous and Table II's feasible trajectories
PRIOR_FLIGHTS = tuple(f"lissajous_{i}" for i in range(30)) + ("hor_loop", "ver_loop", "lemniscate")


def learning_with_prior(iterations: int = PRIOR_ITERATIONS, batch: int = 32, horizon: int = 100, seed: int = 0,
                        dataset: int = 256, save_dir: Optional[Path] = None, flights=(), workers: int = 1) -> dict:
    """NGTC against an end-to-end policy (with and without a curriculum), trained here with one
    loss, one dataset and one disturbance sampler, so only the policy class differs.

    Every learner: Lissajous references (NGTC's training set, seed ``seed``), rollouts of
    ``horizon`` steps of the nominal plant from the flat state, a random constant force < 20 N per
    rollout, the log cost of :mod:`quad.train` with no gradient from diverged rollouts. The
    curriculum ramps horizon and force magnitude up over the first half. Logged: loss curve, final loss (the
    mean of the last ten logged), fraction of diverged rollouts (cost > 1) at the start and at the end, wall time.

    ``save_dir``: each trained learner is written there, ``<name>.pt`` — the end-to-end policies by
    :func:`quad.baselines.save_policy` (``e2e:PATH`` in the harness), NGTC's Q by :func:`ren.save` (``ngtc:PATH``;
    ``python -m verify.certify`` certifies it). ``flights``: trajectory names the saved learners then fly, with DFBC
    beside them, in the evaluation's conditions (:func:`quad.evaluate.evaluate`: drag, 10 s from hover, the 5 m crash
    rule); their records and a per-learner summary (crashes, RMSE mean ± std without the crashed runs) go in the
    result's ``"flights"``. Flights need ``save_dir``.
    """
    if flights and save_dir is None:
        raise ValueError("flying the trained learners needs save_dir: the harness flies them from their files")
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
        logged = [(h["iteration"], h["loss"]) for h in hist if "loss" in h]
        out[name] = {"loss": logged,
                     # one batch's loss is noisy (random windows and forces): the last ten logged, averaged
                     "final_loss": float(np.mean([v for _, v in logged[-10:]])) if logged else float("nan"),
                     "diverged_fraction_last20": float(np.mean(diverged[-20:])),
                     "diverged_fraction_first20": float(np.mean(diverged[:20])), "wall_s": hist[-1]["wall_s"]}
        if save_dir is not None:
            out[name]["file"] = str(_save_learner(name, module, q, Path(save_dir), iterations, seed))
    if flights:
        out["flights"] = _fly_learners(out, list(flights), workers)
    return out


def _save_learner(name: str, module, q, save_dir: Path, iterations: int, seed: int) -> Path:
    """Write one trained learner of :func:`learning_with_prior` as a file the harness flies and, for NGTC, certifies."""
    import ren
    from .baselines import save_policy
    save_dir.mkdir(parents=True, exist_ok=True)
    path = save_dir / f"{name}.pt"
    if name == "ngtc":
        ren.save(q, path)   # a bare REN file flies with the default wiring, the one trained here (a_Q × 10 m/s²)
    else:
        save_policy(module, path, metadata={"experiment": "prior", "learner": name, "iterations": iterations,
                                             "seed": seed})
    return path


def _fly_learners(res: dict, flights: list, workers: int) -> dict:
    """Fly DFBC and every saved learner of ``res`` on ``flights``; the runs and a summary per controller."""
    from .evaluate import evaluate
    specs = {"dfbc": "dfbc"}
    specs.update({name: f"{'ngtc' if name == 'ngtc' else 'e2e'}:{v['file']}" for name, v in res.items()})
    runs = evaluate(list(specs.values()), flights, ["none"], workers=workers, progress=False)
    summary = {}
    for name, spec in specs.items():
        mine = [r for r in runs if r["controller"] == spec]
        kept = [r["rmse"] for r in mine if not r["crashed"]]
        summary[name] = {"runs": len(mine), "crashed": sum(r["crashed"] for r in mine),
                         "rmse_mean": float(np.mean(kept)) if kept else None,
                         "rmse_std": float(np.std(kept)) if kept else None,
                         "crashed_trajectories": [r["trajectory"] for r in mine if r["crashed"]]}
    return {"trajectories": flights, "controllers": specs, "summary": summary,
            "runs": [{k: r[k] for k in ("controller", "trajectory", "rmse", "crashed", "steps")} for r in runs]}


def _prior_markdown(res: dict) -> str:
    learners = [k for k in res if k != "flights"]
    lines = ["# Learning with a prior on stability", "",
             "Training (one loss, dataset and disturbance sampler; only the policy class differs):", "",
             "| learner | final loss | diverged rollouts, first → last 20 iterations | wall [s] |", "|---|---|---|---|"]
    for k in learners:
        v = res[k]
        lines.append(f"| {k} | {v['final_loss']:.3f} | {v['diverged_fraction_first20']:.0%} → "
                     f"{v['diverged_fraction_last20']:.0%} | {v['wall_s']:.0f} |")
    fl = res.get("flights")
    if fl:
        names = fl["trajectories"]
        which = ("Table III's 30 Lissajous and Table II's three feasible trajectories"
                 if tuple(names) == PRIOR_FLIGHTS else ", ".join(f"`{n}`" for n in names))
        lines += ["", f"The trained learners flown afterwards, beside DFBC, on {len(names)} trajectories ({which}; "
                  "drag, 10 s from hover, 5 m crash rule):", "",
                  "| controller | crashed | RMSE [m] without the crashed runs |", "|---|---|---|"]
        for k, v in fl["summary"].items():
            rmse = "—" if v["rmse_mean"] is None else f"{v['rmse_mean']:.3f} ± {v['rmse_std']:.3f}"
            lines.append(f"| {k} | {v['crashed']} / {v['runs']} | {rmse} |")
    return "\n".join(lines) + "\n"


def _plot_prior(res, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, v in res.items():
        if k != "flights" and v["loss"]:
            it, l = zip(*v["loss"])
            ax.plot(it, l, label=k)
    ax.set(xlabel="iteration", ylabel="training loss (log cost per rollout)", title="learning with a prior on stability")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def inner_copy(trajectories=("hor_loop_inf", "ver_loop_inf", "lemniscate_inf"), scales=INNER_COPY_SCALES) -> dict:
    """DFBC flying shrunk copies of each reference (:func:`quad.trajectories.scaled_copy`: same centre,
    same phase), scored by the position RMSE [m] to the *original* reference, in the evaluation's
    conditions (drag, motor lag, from the original's hover start, 5 m crash rule lifted to 30 m).

    NGTC's Q sees the reference and the surprise, not the tracking error, so on a nominal plant its
    a_Q is in effect a feed-forward of the reference; one it can represent is the a_Q that turns
    DFBC into a tracker of such a copy, (a′ − a) + K_x (p′ − p) + K_v (v′ − v) (up to the rate
    feed-forward). The best scale is therefore a yardstick of what this family of feed-forwards
    reaches, not a bound on Q (which may do other things). Scale 1 (always flown, first) is DFBC on
    the reference itself.
    """
    from .controllers import make_controller
    from .params import QuadParams
    from .trajectories import TRAJECTORIES, feasibility_ratio, scaled_copy
    params = QuadParams()
    scales = (1.0,) + tuple(s for s in scales if s != 1.0)
    out = {}
    for name in trajectories:
        ref = TRAJECTORIES[name]
        n = int(round(ref.duration / params.dt))
        p_ref = ref.sample(np.arange(n + 1) * params.dt)["p"]
        rows = []
        for scale in scales:
            copy = scaled_copy(ref, scale)
            xs = fly(make_controller("dfbc", params), copy, ref.initial_state(params), np.zeros((n, 3)), params)
            errs = np.linalg.norm(xs[1:, :3] - p_ref[1:], axis=1)
            crashed = not bool(np.all(errs <= 30.0))  # NaN counts as a crash
            rows.append({"scale": scale, "thrust_ratio": feasibility_ratio(copy, params),
                         "rmse": float("nan") if crashed else float(np.sqrt(np.mean(errs ** 2))), "crashed": crashed})
        best = min((r for r in rows if not r["crashed"]), key=lambda r: r["rmse"])
        out[name] = {"rows": rows, "best_scale": best["scale"], "best_rmse": best["rmse"],
                     "dfbc_rmse": rows[0]["rmse"]}
    return out


def _inner_copy_markdown(res: dict) -> str:
    scales = [r["scale"] for r in next(iter(res.values()))["rows"]]
    lines = ["DFBC flying a copy of the reference shrunk about its centre (same phase); position RMSE [m] to the "
             "original reference, no cutoff (thrust ratio of the copy in brackets).", "",
             "| trajectory | " + " | ".join(f"×{s:.2f}" for s in scales) + " | best vs DFBC |",
             "|---|" + "---|" * (len(scales) + 1)]
    for name, v in res.items():
        cells = ["crash" if r["crashed"] else f"{r['rmse']:.2f} ({r['thrust_ratio']:.2f})" for r in v["rows"]]
        change = v["best_rmse"] / v["dfbc_rmse"] - 1.0
        lines.append(f"| {name} | " + " | ".join(cells) +
                     f" | {v['best_rmse']:.2f} at ×{v['best_scale']:.2f} ({change:+.0%} vs {v['dfbc_rmse']:.2f}) |")
    return "\n".join(lines) + "\n"


FEEDFORWARD_LRS = (2e-3, 5e-4)   # Adam step sizes, each from every start (one search per pair)
FEEDFORWARD_ITERATIONS = 150


def feedforward_bound(trajectories=("hor_loop_inf", "ver_loop_inf", "lemniscate_inf"), inits=FEEDFORWARD_INITS,
                      iterations: int = FEEDFORWARD_ITERATIONS, lrs=FEEDFORWARD_LRS, knot_dt: float = 0.1, log=None) -> dict:
    """The best feed-forward a(t) in NGTC's channel found per trajectory (:mod:`quad.feedforward`), from
    each scaled-copy offset in ``inits`` at each Adam step size in ``lrs``, every result re-flown in numpy
    (float64) by :func:`quad.feedforward.fly_feedforward`. A witness that a target is reachable by some a_Q,
    not a bound from below: the search is local, and it uses the whole reference with hindsight.

    Why two step sizes: the lemniscate's search is itself on a knife edge — from the reference (×1.00) at
    2·10⁻³ one run reached 0.31 m in 120 iterations and another, differing only in rounding (the batch it ran
    in), stayed at DFBC's 0.71 for 150; at 5·10⁻⁴ it reached 0.25. Each row keeps its best iterate, so more
    searches can only lower the best."""
    from .feedforward import fly_feedforward, optimal_feedforward
    from .params import QuadParams
    from .trajectories import TRAJECTORIES
    params = QuadParams()
    rows = [(name, s) for name in trajectories for s in inits]
    searches = [(lr, optimal_feedforward([TRAJECTORIES[n] for n, _ in rows], [s for _, s in rows], iterations, lr=lr,
                                         knot_dt=knot_dt, params=params, log=log)) for lr in lrs]
    out = {}
    for name in trajectories:
        found = [(lr, res, b, s) for lr, res in searches for b, (n, s) in enumerate(rows) if n == name]
        zero = np.zeros((int(round(TRAJECTORIES[name].duration / params.dt)), 3))
        dfbc, *checks = fly_feedforward(TRAJECTORIES[name], np.stack([zero] + [res["a"][b] for _, res, b, _ in found]),
                                        params)   # DFBC and every search's best, in one batch
        dfbc = dfbc["rmse"]
        runs = []
        for (lr, res, b, s), check in zip(found, checks):
            norms = np.linalg.norm(res["a"][b], axis=1)
            runs.append({"init_scale": s, "lr": lr, "rmse_search": res["rmse"][b], "rmse": check["rmse"],
                         "start_rmse": res["history"][0][b], "max_error": check["max_error"],
                         "max_rate": check["max_rate"], "a_mean": float(norms.mean()), "a_max": float(norms.max())})
        best = min(runs, key=lambda r: r["rmse"])
        out[name] = {"dfbc_rmse": dfbc, "target_rmse": (1 - TARGET_REDUCTION) * dfbc, "runs": runs,
                     "best_rmse": best["rmse"], "best_init_scale": best["init_scale"], "best_lr": best["lr"],
                     "reachable": bool(best["rmse"] <= (1 - TARGET_REDUCTION) * dfbc)}
    out["_settings"] = {"iterations": iterations, "inits": list(inits), "lrs": list(lrs), "knot_dt_s": knot_dt}
    return out


def _feedforward_markdown(res: dict) -> str:
    s = res["_settings"]
    heads = [f"×{x:.2f}, lr {lr:.0e}" for lr in s["lrs"] for x in s["inits"]]
    lines = [f"Best feed-forward a(t) in NGTC's channel (DFBC's position loop) found per trajectory: Adam on a "
             f"cubic-spline reference offset (knots {s['knot_dt_s']} s), {s['iterations']} iterations from each "
             "scaled-copy start at each step size, back-propagating through the evaluation plant (drag, motor lag); "
             "every result re-flown in numpy. Position RMSE [m], no cutoff, start → best iterate.", "",
             "| trajectory | DFBC | target (−40 %) | " + " | ".join(heads) + " | best | reached |",
             "|---|---|---|" + "---|" * len(heads) + "---|---|"]
    for name, v in res.items():
        if name.startswith("_"):
            continue
        cells = [f"{r['start_rmse']:.2f} → {r['rmse']:.2f}" for r in v["runs"]]
        lines.append(f"| {name} | {v['dfbc_rmse']:.2f} | {v['target_rmse']:.2f} | " + " | ".join(cells)
                     + f" | **{v['best_rmse']:.2f}** ({v['best_rmse'] / v['dfbc_rmse'] - 1:+.0%}) | "
                     + ("yes" if v["reachable"] else "no") + " |")
    lines += ["", "Feed-forward size of the best row, ‖a‖ mean / max [m/s²], and its peak body rate [rad/s]:", ""]
    for name, v in res.items():
        if name.startswith("_"):
            continue
        b = min(v["runs"], key=lambda r: r["rmse"])
        lines.append(f"- {name}: {b['a_mean']:.1f} / {b['a_max']:.1f}, {b['max_rate']:.0f} rad/s")
    return "\n".join(lines) + "\n"


def smooth_signals(count: int, steps: int, dt: float, rms: float, seed: int = 0,
                   frequencies=SENSITIVITY_FREQUENCIES_HZ):
    """``count`` random smooth signals (count, steps, 3) [m/s²]: per axis a sum of sines at ``frequencies`` [Hz]
    with Gaussian amplitudes and uniform phases, each signal scaled to RMS ``rms`` over its steps and axes."""
    import torch
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(steps, dtype=torch.float64)[None, :, None] * dt
    a = torch.zeros(count, steps, 3, dtype=torch.float64)
    for f in frequencies:
        amp = torch.randn(count, 1, 3, generator=g, dtype=torch.float64)
        phase = 2 * math.pi * torch.rand(count, 1, 3, generator=g, dtype=torch.float64)
        a += amp * torch.sin(2 * math.pi * f * t + phase)
    return a * (rms / a.pow(2).mean((1, 2), keepdim=True).sqrt().clamp(min=1e-12))


def feedforward_sensitivity(trajectories=SENSITIVITY_TRAJECTORIES, sizes=SENSITIVITY_SIZES, draws: int = 32,
                            seed: int = 0) -> dict:
    """How far a small a_Q moves DFBC's RMSE on each trajectory (names or :class:`Trajectory`): DFBC flies it with
    ``draws`` random smooth signals (:func:`smooth_signals`, 0.2–1 Hz) of each RMS size [m/s²] in NGTC's channel, on
    the evaluation plant
    (drag, motor lag, no cutoff: errors capped at 30 m per step), float64. Per size: the RMSE's median, 10th / 90th
    percentile and maximum [m]. A trajectory whose RMSE spreads under signals far smaller than any a_Q a learnt Q
    gets wrong is one where a single flight's RMSE says little about the Q. Size 0 is DFBC alone."""
    import torch
    from .distill import _controller, fly_feedforward
    from .dynamics import QuadDynamics
    from .params import QuadParams
    from .train import _reference_tensor
    from .trajectories import TRAJECTORIES
    params = QuadParams()
    plant, ctrl = QuadDynamics(params, drag=True, motor_lag=True), _controller("zero", params)
    out = {}
    for tr in trajectories:
        tr, name = (TRAJECTORIES[tr], tr) if isinstance(tr, str) else (tr, tr.name)
        refs = _reference_tensor([tr], params).to(torch.float64)
        steps = refs.shape[1] - 1
        signals = torch.cat([smooth_signals(draws, steps, params.dt, s, seed + k) for k, s in enumerate(sizes)])
        rows = signals.shape[0]
        x0 = torch.as_tensor(tr.initial_state(params))[None].repeat(rows, 1)
        rmse = fly_feedforward(ctrl, refs.repeat(rows, 1, 1), signals, x0, plant)[2].reshape(len(sizes), draws).numpy()
        out[name] = {"dfbc_rmse": float(rmse[0, 0]) if sizes[0] == 0 else None,
                     "rows": [{"rms": float(s), "median": float(np.median(r)), "p10": float(np.percentile(r, 10)),
                               "p90": float(np.percentile(r, 90)), "max": float(r.max())} for s, r in zip(sizes, rmse)]}
    out["_settings"] = {"draws": draws, "seed": seed, "sizes": list(sizes), "frequencies_hz": list(SENSITIVITY_FREQUENCIES_HZ)}
    return out


def _sensitivity_markdown(res: dict) -> str:
    s = res["_settings"]
    lines = [f"DFBC with {s['draws']} random smooth a_Q signals (0.2–1 Hz) per RMS size in NGTC's channel, evaluation "
             "plant, no cutoff. Position RMSE [m]: median (10th–90th percentile, max).", "",
             "| trajectory | " + " | ".join(f"{x:g} m/s²" for x in s["sizes"]) + " |",
             "|---|" + "---|" * len(s["sizes"])]
    for name, v in res.items():
        if not name.startswith("_"):
            lines.append(f"| {name} | " + " | ".join(f"{r['median']:.2f} ({r['p10']:.2f}–{r['p90']:.2f}, {r['max']:.2f})"
                                                     for r in v["rows"]) + " |")
    return "\n".join(lines) + "\n"


def neighbours(controllers=("dfbc", "ngtc"), trajectories=("hor_loop_inf", "ver_loop_inf", "lemniscate_inf"),
               radius_scales=NEIGHBOUR_RADII, speed_scales=NEIGHBOUR_SPEEDS) -> dict:
    """Each trajectory's neighbours (:func:`quad.trajectories.neighbour`: a grid of sizes × speeds around it, the trajectory itself
    in the middle) flown by each controller, RMSE as :func:`_capped_rmse` (no cutoff). Per controller: the
    RMSE at the centre, the neighbours' median, 10th / 90th percentiles, and, paired with DFBC on the same
    neighbour, the median ratio to DFBC and the fraction of neighbours at least ``TARGET_REDUCTION`` below DFBC.
    Why: a result on one trajectory near the rotor limit may be a knife edge (``sensitivity``); its neighbours
    say whether it holds for the family. DFBC is flown whether named or not."""
    from .params import QuadParams
    from .trajectories import TRAJECTORIES, neighbour
    params = QuadParams()
    specs = ("dfbc",) + tuple(c for c in controllers if c != "dfbc")
    ctrls = _controllers(specs, params)
    out = {}
    for name in trajectories:
        tr = TRAJECTORIES[name] if isinstance(name, str) else name
        pairs = [(r, v) for r in radius_scales for v in speed_scales]
        grid = [neighbour(tr, r, v) for r, v in pairs]
        centre = int(np.argmin([abs(r - 1) + abs(v - 1) for r, v in pairs]))   # the trajectory itself, if in the grid
        rmse = {spec: np.array([_capped_rmse(c, g, params) for g in grid]) for spec, c in ctrls.items()}
        base = rmse["dfbc"]
        out[tr.name] = {spec: {"centre": float(r[centre]), "median": float(np.median(r)),
                               "p10": float(np.percentile(r, 10)), "p90": float(np.percentile(r, 90)),
                               "median_ratio_to_dfbc": float(np.median(r / base)),
                               "fraction_target_met": float(np.mean(r <= (1 - TARGET_REDUCTION) * base)),
                               "rmse": r.tolist()} for spec, r in rmse.items()}
    out["_settings"] = {"radius_scales": list(radius_scales), "speed_scales": list(speed_scales),
                        "controllers": list(specs)}
    return out


def _neighbours_markdown(res: dict) -> str:
    s = res["_settings"]
    lines = [f"Each infeasible trajectory's {len(s['radius_scales']) * len(s['speed_scales'])} neighbours (size × "
             f"{s['radius_scales'][0]:g}–{s['radius_scales'][-1]:g}, speed × {s['speed_scales'][0]:g}–"
             f"{s['speed_scales'][-1]:g}), position RMSE [m], no cutoff; ratios paired with DFBC on the same neighbour.",
             "", "| trajectory | controller | centre | median (p10–p90) | median ratio to DFBC | ≥ 40 % below DFBC |",
             "|---|---|---|---|---|---|"]
    for name, v in res.items():
        if name.startswith("_"):
            continue
        for spec, r in v.items():
            lines.append(f"| {name} | {spec} | {r['centre']:.2f} | {r['median']:.2f} ({r['p10']:.2f}–{r['p90']:.2f}) | "
                         f"{r['median_ratio_to_dfbc']:.2f} | {r['fraction_target_met']:.0%} |")
    return "\n".join(lines) + "\n"


def _controllers(specs, params):
    """{spec: controller} for names of :func:`quad.controllers.make_controller` or ``ngtc:<checkpoint>``; an
    unknown name or an unusable checkpoint fails here, before any flight."""
    from .controllers import make_controller
    return {spec: make_controller(spec, params) for spec in specs}


def _capped_rmse(ctrl, tr, params) -> float:
    """Position RMSE [m] of ``ctrl`` flying ``tr`` from hover for its whole duration in the evaluation plant
    (drag, motor lag, no force; numpy path), each step's error capped at ``quad.distill.RMSE_CAP_M``."""
    from .distill import RMSE_CAP_M
    n = int(round(tr.duration / params.dt))
    xs = fly(ctrl, tr, tr.initial_state(params), np.zeros((n, 3)), params)
    e = np.linalg.norm(xs[1:, :3] - tr.sample(np.arange(1, n + 1) * params.dt)["p"], axis=1)
    return float(np.sqrt(np.mean(np.minimum(np.nan_to_num(e, nan=RMSE_CAP_M), RMSE_CAP_M) ** 2)))


def mirror_symmetry(controllers=("dfbc", "ngtc"), trajectories=("hor_loop", "ver_loop", "lemniscate", "hor_loop_inf",
                                                                "ver_loop_inf", "lemniscate_inf")) -> dict:
    """Each Table II trajectory and its mirror image (:func:`quad.trajectories.mirrored`, y → −y: the other
    sense of rotation) flown by each controller, RMSE as :func:`_capped_rmse` (no cutoff). The vehicle and DFBC
    are symmetric under the reflection; a Q whose window features are world-frame need not be, and the
    difference is what its training data taught it about each sense of rotation."""
    from .params import QuadParams
    from .trajectories import TRAJECTORIES, mirrored
    params = QuadParams()
    ctrls = _controllers(controllers, params)
    out = {}
    for spec, ctrl in ctrls.items():
        out[spec] = {name: {"rmse": _capped_rmse(ctrl, TRAJECTORIES[name], params),
                            "rmse_mirrored": _capped_rmse(ctrl, mirrored(TRAJECTORIES[name]), params)}
                     for name in trajectories}
    return out


def _mirror_markdown(res: dict) -> str:
    names = list(next(iter(res.values())))
    lines = ["Table II trajectories and their mirror images (y → −y), position RMSE [m] over 10 s from hover, "
             "no cutoff: original / mirrored.", "",
             "| controller | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for spec, rows in res.items():
        lines.append(f"| {spec} | " + " | ".join(f"{rows[n]['rmse']:.2f} / {rows[n]['rmse_mirrored']:.2f}"
                                              for n in names) + " |")
    return "\n".join(lines) + "\n"


def q_channels(model: str = "models/ngtc.pt", trajectories=CHANNEL_TRAJECTORIES, held_out: bool = True) -> dict:
    """What each of Q's two inputs contributes. Q (``model``, its own wiring) is flown as NGTC, shown the reference
    window alone (the surprise zeroed: a feed-forward of the reference) and shown the surprise alone (the window
    zeroed: a feedback of the plant's departure from the controller's model), beside DFBC alone
    (:data:`CHANNEL_ROWS`; ``q_inputs`` of :class:`quad.ngtc.NGTCController` — each row keeps Q's certificate).

    Flights (batched float64, :func:`quad.distill.fly`, each step's error capped at ``RMSE_CAP_M``, no cutoff, 10 s
    from hover): each of ``trajectories`` in the evaluation plant (drag, motor lag) and in a drag-free one — the
    controller's own model, where the surprise is zero, so NGTC and the reference-only row fly alike (the JSON keeps
    both as a check) and the plant's drag is what the surprise rows answer. With ``held_out``, also the selection
    draws (:func:`quad.selection.selection_draws`, 192 references) in the evaluation plant: the geometric-mean RMSE
    over all, within and beyond the rotor limit, and by family (:func:`_reference_kind` × within / beyond). Returns
    ``{"trajectories": {name: {row: {plant: RMSE}}}, "held_out": {row: {...}}, "held_out_groups": {group: {...}},
    "_settings": ...}``."""
    import torch
    from .distill import ZERO_TEACHER, _controller, fly
    from .dynamics import QuadDynamics
    from .ngtc import NGTCController, checkpoint_wiring, load_q
    from .params import QuadParams
    params = QuadParams()
    q, meta = load_q(model)   # before any flight: an unusable file fails here
    q = q.to(torch.float64)
    wiring = checkpoint_wiring(meta)
    ctrls = {row: (_controller(ZERO_TEACHER, params) if inputs is None else
                   NGTCController(q, params, *wiring, q_inputs=inputs)) for row, inputs in CHANNEL_ROWS}
    plants = {"drag": QuadDynamics(params, drag=True, motor_lag=True),
              "no drag": QuadDynamics(params, drag=False, motor_lag=True)}
    refs, x0 = _table_references(trajectories, params)
    rmse = {row: {plant: fly(c, refs, x0, p)[2].tolist() for plant, p in plants.items()} for row, c in ctrls.items()}
    out = {"trajectories": {name: {row: {plant: rmse[row][plant][i] for plant in plants} for row in ctrls}
                            for i, name in enumerate(trajectories)}}
    if held_out:
        out["held_out"], out["held_out_groups"] = _held_out_by_family(ctrls, plants["drag"])
    out["_settings"] = {"model": model, "rows": [r for r, _ in CHANNEL_ROWS], "plants": list(plants),
                        "output_scale": wiring[0], "symmetric": wiring[2]}
    return out


def _held_out_by_family(ctrls: dict, plant):
    """``ctrls`` ({row: :class:`quad.ngtc.NGTCController`}, one row named "DFBC") on the selection draws
    (:func:`quad.selection.selection_draws`, 192 references) in ``plant``: ({row: geometric-mean RMSE over all,
    within and beyond the rotor limit}, {family × within / beyond: count, each row's geometric mean and the
    references it flies above DFBC's RMSE})."""
    import torch
    from .distill import fly
    from .params import QuadParams
    from .selection import _geo, selection_draws, selection_trajectories
    params = QuadParams()
    drawn = selection_trajectories(params)
    draws = selection_draws(params, drawn)
    kinds = np.array([_reference_kind(t) for _, drawn_trajs in drawn for t in drawn_trajs])
    hard = torch.cat([h for *_, h in draws])
    held = {row: torch.cat([fly(c, d_refs, d_x0, plant)[2] for _, d_refs, d_x0, _ in draws]) for row, c in ctrls.items()}
    summary = {row: {"all": _geo(r), "feasible": _geo(r[~hard]), "beyond_rotor_limit": _geo(r[hard]),
                     "references": int(r.numel()), "beyond": int(hard.sum())} for row, r in held.items()}
    groups = {}
    for kind in ("Lissajous", "circle", "figure-eight"):
        for beyond, label in ((False, "within"), (True, "beyond")):
            m = torch.from_numpy(kinds == kind) & (hard == beyond)
            if m.any():
                groups[f"{kind}, {label}"] = {
                    "count": int(m.sum()),
                    "geo": {row: _geo(r[m]) for row, r in held.items()},
                    "above_dfbc": {row: int((r[m] > held["DFBC"][m]).sum()) for row, r in held.items()}}
    return summary, groups


def surprise_filter(model: str = "models/ngtc.pt", time_constants=SURPRISE_FILTER_TIME_CONSTANTS,
                    trajectories=CHANNEL_TRAJECTORIES, held_out: bool = True) -> dict:
    """Q (``model``, its own wiring, not retrained) flown with its surprise input low-passed at each of
    ``time_constants`` [s] (``surprise_time_constant`` of :class:`quad.ngtc.NGTCController`; 0: as trained), beside
    DFBC alone: the cascade keeps Q's certificate and bound, so each row is a certified controller. Flights as
    :func:`q_channels` (batched float64, evaluation plant, no cutoff, 10 s from hover): ``trajectories`` and, with
    ``held_out``, the selection draws by family. Why: beyond the rotor limit the surprise is what the learnt Q
    answers with its largest pushes (``docs/ngtc_experiments.md``, *A low-pass on the surprise*). Returns
    ``{"trajectories": {name: {row: RMSE}}, "held_out": …, "held_out_groups": …, "_settings": …}``."""
    from .params import QuadParams
    params = QuadParams()
    rows = {f"τ = {tau:g} s": {"surprise_time_constant": tau} for tau in time_constants}
    out, _ = _fly_wired_rows(model, rows, trajectories, held_out)
    out["_settings"].update({"time_constants_s": list(time_constants),
                             "poles": [tau / (tau + params.dt) for tau in time_constants]})
    return out


def output_bound(model: str = "models/ngtc.pt", radii=OUTPUT_BOUND_RADII, trajectories=CHANNEL_TRAJECTORIES,
                 held_out: bool = True) -> dict:
    """Q (``model``, its own wiring, not retrained) flown with a_Q projected onto the ball ‖a_Q‖ ≤ r for each of
    ``radii`` [m/s²] (``a_q_radius`` of :class:`quad.ngtc.NGTCController`), beside DFBC alone and Q unbounded; the projection keeps Q's certificate and bound, so each row is a certified controller. Flights as
    :func:`surprise_filter`, and for each trajectory also the mean and largest ‖a_Q‖ of the unbounded row. Why: does
    the learnt Q lose ``lemniscate_inf`` by pushing too hard, so that a bound (a guarantee in itself: the acceleration
    DFBC is asked for stays within r of its own) would keep it where DFBC is? Returns as :func:`surprise_filter`, plus
    ``"a_q_size"``: {name: {"mean": …, "max": …}} [m/s²]."""
    import torch
    rows = {"no bound": {}, **{f"r = {r:g} m/s²": {"a_q_radius": r} for r in radii}}
    out, a_q = _fly_wired_rows(model, rows, trajectories, held_out)
    size = torch.linalg.norm(a_q["no bound"].double(), dim=-1)   # (B, steps) [m/s²]
    out["a_q_size"] = {name: {"mean": float(size[i].mean()), "max": float(size[i].max())}
                       for i, name in enumerate(trajectories)}
    out["_settings"]["radii_m_s2"] = list(radii)
    return out


def _scaled_rows(x: np.ndarray):
    # each row scaled by its largest component before a norm: a row of 10⁻¹⁶⁰ squares into subnormals, and a plain
    # np.linalg.norm then loses digits in both the length and the direction
    peak = np.abs(x).max(axis=-1, keepdims=True)
    scaled = x / np.where(peak > 0, peak, 1.0)
    return peak, scaled, np.linalg.norm(scaled, axis=-1, keepdims=True)


def row_norms(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's Euclidean length (..., 1) and unit direction (the shape of ``x``, (..., k)), exact to rounding for
    rows of any size (no squares into subnormals, no overflow); the direction is zero where the row is.

    Examples
    --------
    >>> length, unit = row_norms(np.array([[3e-170, 4e-170, 0.0], [0.0, 0.0, 0.0]]))
    >>> length[:, 0].tolist(), unit[0].tolist(), unit[1].tolist()
    ([5e-170, 0.0], [0.6, 0.8, 0.0], [0.0, 0.0, 0.0])
    """
    peak, scaled, length = _scaled_rows(x)
    return peak * length, scaled / np.where(peak > 0, length, 1.0)


def with_size_of(size_source: np.ndarray, direction_source: np.ndarray) -> np.ndarray:
    """The signal with, at each step, the length of ``size_source`` and the direction of ``direction_source``
    (both (..., 3)): ‖s‖ · d / ‖d‖, and zero where d is zero (it has no direction there)."""
    size = row_norms(size_source)[0]
    peak, direction, length = _scaled_rows(direction_source)   # a zero row's direction is zero: so is the result
    return size * direction / np.where(peak > 0, length, 1.0)


def direction_agreement(a: np.ndarray, b: np.ndarray) -> dict:
    """How two signals (steps, 3) point: the mean over steps of cos∠(a_t, b_t) (steps where either is zero left
    out), the cosine of the whole signals as vectors (steps weighted by their size), the mean length ratio
    ‖a_t‖ / ‖b_t‖ and the relative distance ‖a − b‖ / ‖b‖. Lengths are taken as in :func:`row_norms`, so tiny
    signals keep their digits."""
    (na, ua), (nb, ub) = row_norms(a), row_norms(b)
    na, nb = na[:, 0], nb[:, 0]
    both = (na > 0) & (nb > 0)
    cos = (ua[both] * ub[both]).sum(1)
    whole_signal = lambda x: row_norms(x.reshape(1, -1))   # a signal as one vector: its length and direction
    whole = float((whole_signal(a)[1] * whole_signal(b)[1]).sum()) if na.any() and nb.any() else float("nan")
    distance = whole_signal(a - b)[0].item() / whole_signal(b)[0].item() if nb.any() else float("nan")
    with np.errstate(over="ignore"):   # a length ratio beyond 1.8e308 is inf, and that is its value
        ratio = float((na[both] / nb[both]).mean()) if both.any() else float("nan")
    return {"mean_cos": float(cos.mean()) if both.any() else float("nan"), "whole_cos": whole,
            "size_ratio": ratio, "relative_distance": float(distance)}


def reference_frame(traj, steps: int, dt: float, gravity: float, min_speed: float = 0.1):
    """The reference's own axes at each control step, (steps, 3, 3) with rows [along the track (v_ref), along the
    reference thrust (a_ref + g e_z, made orthogonal to the track), lateral (their cross product)], and the mask
    (steps,) of the steps where the frame is defined: speed ≥ ``min_speed`` [m/s] (a reference starting from hover has
    no track direction at its first steps) and a thrust not along the track."""
    s = traj.sample(np.arange(steps) * dt)
    speed = np.linalg.norm(s["v"], axis=1, keepdims=True)
    track = s["v"] / np.where(speed > 0, speed, 1.0)
    thrust = s["a"] + np.array([0.0, 0.0, gravity])
    thrust = thrust - (thrust * track).sum(1, keepdims=True) * track
    size = np.linalg.norm(thrust, axis=1, keepdims=True)
    thrust = thrust / np.where(size > 0, size, 1.0)
    defined = (speed[:, 0] >= min_speed) & (size[:, 0] > 1e-9)
    return np.stack([track, thrust, np.cross(track, thrust)], 1), defined


def frame_coordinates(a: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """``a`` (steps, 3) in the axes of ``frame`` (steps, 3, 3) (:func:`reference_frame`): (steps, 3)."""
    return np.einsum("nij,nj->ni", frame, a)


def frame_components(a: np.ndarray, b: np.ndarray, frame: np.ndarray, defined: np.ndarray) -> dict:
    """Per axis of ``frame`` (:func:`reference_frame`): the correlation Σ a_i b_i / √(Σ a_i² Σ b_i²) of the two
    signals' components over the steps where the frame is defined, and each signal's RMS and mean component [m/s²]."""
    ca, cb = (frame_coordinates(x[defined], frame[defined]) for x in (a, b))
    out = {}
    for i, axis in enumerate(PUSH_FRAME_AXES):
        x, y = ca[:, i], cb[:, i]
        norm = math.sqrt(float((x * x).sum()) * float((y * y).sum()))
        out[axis] = {"correlation": float((x * y).sum() / norm) if norm > 0 else float("nan"),
                     "a_rms": float(np.sqrt(np.mean(x * x))), "b_rms": float(np.sqrt(np.mean(y * y))),
                     "a_mean": float(x.mean()), "b_mean": float(y.mean())}
    return out


def axis_parts(a: np.ndarray, frame: np.ndarray, defined: np.ndarray) -> np.ndarray:
    """``a`` (steps, 3) split along the axes of ``frame`` (:func:`reference_frame`): (3, steps, 3), part i the
    component along axis i in world coordinates; zero where the frame is undefined (so a minus every part is a
    there and zero elsewhere)."""
    comp = frame_coordinates(a, frame) * defined[:, None]
    return np.stack([comp[:, i, None] * frame[:, i] for i in range(3)])


def push_direction(model: str = "models/ngtc.pt", starts=None, iterations: int = FEEDFORWARD_ITERATIONS,
                   window_s: float = PUSH_DIRECTION_WINDOW_S, nmpc: bool = True, log=None):
    """Is an infeasible trajectory lost by the direction of Q's push or by its size? On the evaluation plant NGTC
    flies as DFBC plus Q's a_Q(t) replayed as a feed-forward (to float32 rounding; the replay is reported beside
    the flight), so Q's push can be compared with signals that meet the target: the searched feed-forward
    (:func:`quad.feedforward.optimal_feedforward` from ``starts`` {trajectory: (copy scale, Adam step)}, each alone
    in its batch, ``iterations``) and, with ``nmpc``, the NMPC's label along its own flight
    (:func:`quad.distill.nmpc_labels`). For each witness w: DFBC flown with w, with Q's sizes in w's directions
    (‖a_Q‖ ŵ) and with w's sizes in Q's directions (‖w‖ â_Q), and how the two signals point
    (:func:`direction_agreement`, over the flight and its first ``window_s`` seconds; per axis of the reference's
    frame, :func:`frame_components`: a is Q's a_Q, b the witness), and each of the three signals flown along one axis
    of that frame only and without it (:func:`axis_parts`; ``"axes"``). Position RMSE [m], 10 s
    from hover, no cutoff. Returns ``(results, signals)``: signals {"<trajectory>/<a_q | searched | nmpc>":
    (steps, 3) float64 [m/s²]}, which the command writes beside the JSON, as ``--out`` with the suffix ``.npz``."""
    from .distill import _controller, fly_nmpc
    from .dynamics import QuadDynamics
    from .feedforward import fly_feedforward, optimal_feedforward
    from .params import QuadParams
    from .trajectories import TRAJECTORIES
    starts = dict(PUSH_DIRECTION_STARTS if starts is None else starts)
    names = list(starts)
    unknown = [n for n in names if n not in TRAJECTORIES]
    if unknown or not names:
        raise ValueError(f"push_direction needs named trajectories (of {', '.join(TRAJECTORIES)}), got {names}")
    params = QuadParams()
    flown, a_q = _fly_wired_rows(model, {"NGTC": {}}, names, held_out=False)
    a_q = a_q["NGTC"].double().numpy()
    window = int(round(window_s / params.dt))
    if nmpc:   # the NMPC's flights: its plant, references and the NGTC whose features they record
        plant, wired = QuadDynamics(params, drag=True, motor_lag=True), _controller(model, params)
        refs, x0 = _table_references(names, params)
    out, signals = {}, {}
    for i, name in enumerate(names):
        traj = TRAJECTORIES[name]
        frame, defined = reference_frame(traj, a_q.shape[1], params.dt, params.gravity)
        scale, lr = starts[name]
        searched = optimal_feedforward([traj], [scale], iterations, lr=lr, params=params, log=log)["a"][0]
        witnesses = {"searched": searched}
        if nmpc:
            witnesses["nmpc"] = fly_nmpc([traj], refs[i:i + 1], x0[i:i + 1], plant, wired, params)[1][0].double().numpy()
        # every signal this trajectory's row scores, flown in one batch (each row as it would fly alone)
        flights = {"a_q": a_q[i]}
        for label, sig in {"a_q": a_q[i], **witnesses}.items():   # each along one axis only, and without it
            for axis, part in zip(PUSH_FRAME_AXES, axis_parts(sig, frame, defined)):
                flights[label, axis, "only"], flights[label, axis, "without"] = part, sig - part
        for label, w in witnesses.items():
            flights[label] = w
            flights[label, "q_size"], flights[label, "w_size"] = with_size_of(a_q[i], w), with_size_of(w, a_q[i])
        rmse = dict(zip(flights, (f["rmse"] for f in fly_feedforward(traj, np.stack(list(flights.values())), params))))
        dfbc = flown["trajectories"][name]["DFBC"]
        row = {"dfbc_rmse": dfbc, "target_rmse": (1 - TARGET_REDUCTION) * dfbc,
               "ngtc_rmse": flown["trajectories"][name]["NGTC"],
               "a_q_replayed_rmse": rmse["a_q"],
               "a_q_mean": float(np.linalg.norm(a_q[i], axis=1).mean()), "witnesses": {}}
        signals[f"{name}/a_q"] = a_q[i]
        row["axes"] = {label: {axis: {"only": rmse[label, axis, "only"], "without": rmse[label, axis, "without"]}
                               for axis in PUSH_FRAME_AXES} for label in ("a_q", *witnesses)}
        for label, w in witnesses.items():
            signals[f"{name}/{label}"] = w
            row["witnesses"][label] = {
                "rmse": rmse[label],
                "q_size_witness_direction_rmse": rmse[label, "q_size"],
                "witness_size_q_direction_rmse": rmse[label, "w_size"],
                "w_mean": float(np.linalg.norm(w, axis=1).mean()),
                "agreement": direction_agreement(a_q[i], w),
                "agreement_window": direction_agreement(a_q[i, :window], w[:window]),
                "frame": frame_components(a_q[i], w, frame, defined)}
        out[name] = row
    out["_settings"] = {"model": model, "starts": {n: list(v) for n, v in starts.items()}, "iterations": iterations,
                        "window_s": window_s, "witnesses": ["searched"] + (["nmpc"] if nmpc else [])}
    return out, signals


def plot_push_direction(signals: dict, path, params=None) -> None:
    """``push-direction``'s figure: for each trajectory (rows) Q's a_Q and each witness in the reference's frame
    (columns: :data:`PUSH_FRAME_AXES`) over time [m/s²], on the control grid of ``params`` (default
    :class:`quad.params.QuadParams`); steps where the frame is undefined are left blank."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from .params import QuadParams
    from .trajectories import TRAJECTORIES
    params = QuadParams() if params is None else params
    dt, gravity = params.dt, params.gravity
    names = list(dict.fromkeys(k.split("/")[0] for k in signals))
    fig, axes = plt.subplots(len(names), len(PUSH_FRAME_AXES), figsize=(14, 3 * len(names)), squeeze=False, sharex=True)
    for r, name in enumerate(names):
        steps = signals[f"{name}/a_q"].shape[0]
        frame, defined = reference_frame(TRAJECTORIES[name], steps, dt, gravity)
        t = np.arange(steps) * dt
        for key, label in PUSH_SIGNALS.items():
            if f"{name}/{key}" not in signals:
                continue
            comp = frame_coordinates(signals[f"{name}/{key}"], frame)
            comp[~defined] = np.nan
            for c, axis in enumerate(PUSH_FRAME_AXES):
                axes[r, c].plot(t, comp[:, c], lw=1.5 if key == "a_q" else 0.9, label=label)
        for c, axis in enumerate(PUSH_FRAME_AXES):
            axes[r, c].set(title=f"{name}: {axis.replace('_', ' ')}", ylabel="m/s²")
    for c in range(len(PUSH_FRAME_AXES)):
        axes[-1, c].set(xlabel="t [s]")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _push_direction_markdown(res: dict) -> str:
    s = res["_settings"]
    names = PUSH_SIGNALS
    lines = [f"Is Q's push ({s['model']}) wrong in direction or in size? NGTC flies as DFBC plus its a_Q(t) replayed; "
             "each witness is a feed-forward that meets the target (searched per trajectory with hindsight, "
             f"{s['iterations']} Adam iterations; the NMPC's label along its own flight). DFBC flown with the witness, "
             "with Q's sizes in the witness's directions and with the witness's sizes in Q's directions. Position "
             "RMSE [m], 10 s from hover, no cutoff, evaluation plant; cos: mean over steps of cos∠(a_Q, w), whole "
             f"flight / first {s['window_s']:g} s.", "",
             "| trajectory | DFBC | target | NGTC (a_Q replayed) | witness w | w | ‖a_Q‖ ŵ | ‖w‖ â_Q | cos∠(a_Q, w) | "
             "mean ‖a_Q‖ / ‖w‖ [m/s²] |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, v in res.items():
        if name.startswith("_"):
            continue
        for label, w in v["witnesses"].items():
            lines.append(f"| {name} | {v['dfbc_rmse']:.2f} | {v['target_rmse']:.2f} | {v['ngtc_rmse']:.2f} "
                         f"({v['a_q_replayed_rmse']:.2f}) | {names.get(label, label)} | {w['rmse']:.2f} | "
                         f"{w['q_size_witness_direction_rmse']:.2f} | {w['witness_size_q_direction_rmse']:.2f} | "
                         f"{w['agreement']['mean_cos']:+.2f} / {w['agreement_window']['mean_cos']:+.2f} | "
                         f"{v['a_q_mean']:.1f} / {w['w_mean']:.1f} |")
    lines += ["", "In the reference's frame (along the track, along the reference thrust, lateral): the correlation of "
              "a_Q's and w's components over the flight; their mean and RMS, a_Q / w [m/s²].", "",
              "| trajectory | witness w | " + " | ".join(a.replace("_", " ") for a in PUSH_FRAME_AXES) + " |",
              "|---|---|" + "---|" * len(PUSH_FRAME_AXES)]
    for name, v in res.items():
        if name.startswith("_"):
            continue
        for label, w in v["witnesses"].items():
            lines.append(f"| {name} | {names.get(label, label)} | " + " | ".join(
                f"{c['correlation']:+.2f}; mean {c['a_mean']:+.2f} / {c['b_mean']:+.2f}, RMS {c['a_rms']:.2f} / "
                f"{c['b_rms']:.2f}" for c in (w["frame"][a] for a in PUSH_FRAME_AXES)) + " |")
    lines += ["", "Each push along one axis only / without that axis, flown by DFBC: position RMSE [m].", "",
              "| trajectory | push | full | " + " | ".join(a.replace("_", " ") for a in PUSH_FRAME_AXES) + " |",
              "|---|---|---|" + "---|" * len(PUSH_FRAME_AXES)]
    for name, v in res.items():
        if name.startswith("_"):
            continue
        full = {"a_q": v["a_q_replayed_rmse"], **{k: w["rmse"] for k, w in v["witnesses"].items()}}
        for label, axes in v["axes"].items():
            lines.append(f"| {name} | {names.get(label, label)} | {full[label]:.2f} | " + " | ".join(
                f"{axes[a]['only']:.2f} / {axes[a]['without']:.2f}" for a in PUSH_FRAME_AXES) + " |")
    return "\n".join(lines) + "\n"


def _table_references(trajectories, params):
    """NGTC's reference rows (steps + 1, B, 93) and start states (B, 17) of the named trajectories, float64."""
    import torch
    from .train import _reference_tensor
    from .trajectories import TRAJECTORIES
    trajs = [TRAJECTORIES[n] for n in trajectories]
    return (_reference_tensor(trajs, params).to(torch.float64),
            torch.as_tensor(np.stack([t.initial_state(params) for t in trajs])))


def _fly_wired_rows(model: str, rows: dict, trajectories, held_out: bool):
    """DFBC alone and Q (``model``, its checkpoint's wiring) as NGTC with each row's extra options of
    :class:`quad.ngtc.NGTCController` (``rows``: {label: options}), flown on ``trajectories`` (batched float64,
    evaluation plant, no cutoff, 10 s from hover) and, with ``held_out``, on the selection draws by family.
    Returns ``({"trajectories": {name: {row: RMSE}}, "held_out"…, "_settings": {"model", "rows"}}, {row: Q's output
    a_Q (B, steps, 3) [m/s²] on the trajectories, before any bound})``; DFBC's row has no a_Q."""
    import torch
    from .distill import ZERO_TEACHER, _controller, fly
    from .dynamics import QuadDynamics
    from .ngtc import NGTCController, checkpoint_wiring, load_q
    from .params import QuadParams
    params = QuadParams()
    q, meta = load_q(model)   # before any flight: an unusable file fails here
    q = q.to(torch.float64)
    wiring = checkpoint_wiring(meta)[:3]
    ctrls = {"DFBC": _controller(ZERO_TEACHER, params)}
    for label, options in rows.items():
        ctrls[label] = NGTCController(q, params, *wiring, **options)
    plant = QuadDynamics(params, drag=True, motor_lag=True)
    refs, x0 = _table_references(trajectories, params)
    flights = {row: fly(c, refs, x0, plant) for row, c in ctrls.items()}
    out = {"trajectories": {name: {row: float(flights[row][2][i]) for row in ctrls} for i, name in enumerate(trajectories)}}
    if held_out:
        out["held_out"], out["held_out_groups"] = _held_out_by_family(ctrls, plant)
    out["_settings"] = {"model": model, "rows": list(ctrls)}
    return out, {row: flights[row][1] for row in rows}


def _reference_kind(traj) -> str:
    """"Lissajous", "circle" or "figure-eight": the family a reference belongs to (loops by :func:`loop_group`,
    whatever their plane); "other" for anything else."""
    group = loop_group(traj)
    if group != "other":
        return "figure-eight" if group.endswith("eight") else "circle"
    return "Lissajous" if traj.description.startswith("Lissajous") else "other"


def _channels_markdown(res: dict) -> str:
    return _rows_markdown(res, f"What Q's two inputs contribute ({res['_settings']['model']}): NGTC, Q shown the "
                          "reference window alone (surprise zeroed: a feed-forward) and Q shown the surprise alone "
                          "(window zeroed: a feedback), beside DFBC. Position RMSE [m], 10 s from hover, no cutoff; in "
                          "brackets the same in a drag-free plant (the controller's own model: the surprise is zero "
                          "there, so NGTC flies as the reference-only row).",
                          lambda v: f"{v['drag']:.3f} ({v['no drag']:.3f})")


def _surprise_filter_markdown(res: dict) -> str:
    return _rows_markdown(res, f"Q ({res['_settings']['model']}, not retrained) with its surprise input low-passed at "
                          "time constant τ (τ = 0: as trained), beside DFBC; each row certified as Q is. Position RMSE "
                          "[m], 10 s from hover, no cutoff, evaluation plant.", lambda v: f"{v:.3f}")


def _output_bound_markdown(res: dict) -> str:
    sizes = res["a_q_size"]
    return _rows_markdown(res, f"Q ({res['_settings']['model']}, not retrained) with a_Q projected onto ‖a_Q‖ ≤ r, "
                          "beside DFBC; each row certified as Q is, the acceleration DFBC is asked for within r of its own. Position RMSE "
                          "[m], 10 s from hover, no cutoff, evaluation plant. Unbounded ‖a_Q‖ mean / max [m/s²]: "
                          + "; ".join(f"{name} {v['mean']:.1f} / {v['max']:.1f}" for name, v in sizes.items()) + ".",
                          lambda v: f"{v:.3f}")


def _rows_markdown(res: dict, caption: str, cell) -> str:
    """A table of ``res["trajectories"]`` (one column per row of ``res["_settings"]["rows"]``, each entry by
    ``cell``) after ``caption``, then the held-out tables."""
    rows = res["_settings"]["rows"]
    lines = [caption, "", "| trajectory | " + " | ".join(rows) + " |", "|---|" + "---|" * len(rows)]
    for name, v in res["trajectories"].items():
        lines.append(f"| {name} | " + " | ".join(cell(v[r]) for r in rows) + " |")
    return "\n".join(lines + _held_out_markdown(res, rows)) + "\n"


def _held_out_markdown(res: dict, rows) -> list:
    lines = []
    if "held_out" in res:
        h = res["held_out"]
        first = h[rows[0]]
        lines += ["", f"Held out (the selection draws, {first['references']} references, {first['beyond']} beyond the "
                  "rotor limit; evaluation plant): geometric-mean RMSE [m].", "",
                  "| | " + " | ".join(rows) + " |", "|---|" + "---|" * len(rows)]
        for key, label in (("all", "all"), ("feasible", "within the limit"),
                           ("beyond_rotor_limit", "beyond the limit")):
            lines.append(f"| {label} | " + " | ".join(f"{h[r][key]:.4f}" for r in rows) + " |")
        lines += ["", "By family (references drawn as circles, figure-eights or Lissajous; within / beyond the rotor "
                  "limit): geometric-mean RMSE [m], in brackets the references flown above DFBC's RMSE.", "",
                  "| family | count | " + " | ".join(rows) + " |", "|---|---|" + "---|" * len(rows)]
        for g, v in res.get("held_out_groups", {}).items():
            lines.append(f"| {g} | {v['count']} | " + " | ".join(
                f"{v['geo'][r]:.4f}" + ("" if r == rows[0] else f" ({v['above_dfbc'][r]})") for r in rows) + " |")
    return lines


def thrust_limited_eights(count: int = 24, controllers=("dfbc", "ngtc"), seed: int = 3_000_000) -> dict:
    """Which figure-eights beyond the rotor limit are limited by thrust, and who flies those.

    Part 1: the first ``count`` random figure-eights (:func:`quad.trajectories.random_loop`, seeds from ``seed``)
    at ratio 1.1–1.3 drawn as the training data draws them with the heading along the velocity (planes within
    25° of horizontal), with the thrust ratio of the same path at ψ ≡ 0. Part 2: the first ``count`` eights drawn with ``eight_heading="fixed"`` at ratio
    1.1–1.3 — thrust-limited, like ``lemniscate_inf`` — flown by each controller from hover in the evaluation
    plant (drag, motor lag, no force; numpy path), position RMSE [m] over 10 s with each step's error capped
    at 30 m. ``controllers``: names for :func:`quad.controllers.make_controller`, or ``ngtc:<checkpoint>``.
    """
    import dataclasses
    from .params import QuadParams
    from .trajectories import feasibility_ratio, random_loop
    params = QuadParams()
    ctrls = _controllers(controllers, params)

    def eights(heading, keep=lambda tr: True):
        out, k = [], seed
        while len(out) < count:
            tr = random_loop(k, params, max_ratio=1.3, min_ratio=1.1, eight_heading=heading)
            k += 1
            if "figure-eight" in tr.description and keep(tr):
                out.append(tr)
        return out

    yaw_limited = [{"name": tr.name, "description": tr.description, "heading": tr.heading,
                    "ratio": feasibility_ratio(tr, params),
                    "ratio_fixed_heading": feasibility_ratio(dataclasses.replace(tr, heading="fixed"), params)}
                   for tr in eights("velocity", lambda tr: tr.heading == "velocity")]
    fixed = eights("fixed")
    flown = {}
    for spec, ctrl in ctrls.items():
        rmse = [_capped_rmse(ctrl, tr, params) for tr in fixed]
        flown[spec] = {"rmse": rmse, "mean": float(np.mean(rmse)), "median": float(np.median(rmse)),
                       "above_1m": int(np.sum(np.array(rmse) > 1.0))}
    return {"yaw_limited": yaw_limited,
            "thrust_limited": {"references": [{"name": t.name, "description": t.description,
                                               "ratio": feasibility_ratio(t, params)} for t in fixed],
                               "controllers": flown}}


def _eights_markdown(res: dict) -> str:
    yl = res["yaw_limited"]
    lo, hi = min(r["ratio_fixed_heading"] for r in yl), max(r["ratio_fixed_heading"] for r in yl)
    lines = [f"{len(yl)} figure-eights at thrust ratio {min(r['ratio'] for r in yl):.2f}–{max(r['ratio'] for r in yl):.2f} "
             f"drawn as the training data draws them (heading along the velocity): at ψ ≡ 0 the same paths need "
             f"{lo:.2f}–{hi:.2f}·u_max — yaw-limited, not thrust-limited.", "",
             f"{len(res['thrust_limited']['references'])} thrust-limited eights (ψ ≡ 0, ratio 1.1–1.3), position RMSE [m], "
             "10 s from hover, no cutoff:", "", "| controller | mean | median | runs > 1 m |", "|---|---|---|---|"]
    for k, v in res["thrust_limited"]["controllers"].items():
        lines.append(f"| {k} | {v['mean']:.3f} | {v['median']:.3f} | {v['above_1m']} |")
    return "\n".join(lines) + "\n"


def nmpc_label_margin(model: str = "models/ngtc.pt", trajectories=("hor_loop_inf", "ver_loop_inf", "lemniscate_inf"),
                      window_s: float = 2.5) -> dict:
    """How far a Q is from flying like the NMPC, and what it can see, per trajectory.

    The NMPC's label (:func:`quad.distill.nmpc_labels` on its own flight) replayed as DFBC's feed-forward
    (:func:`quad.feedforward.fly_feedforward`) × each of ``LABEL_SCALES``, and moved towards the Q's own a_Q on the
    NMPC's features by each of ``LABEL_BLENDS`` (1: the Q's a_Q replayed): how precise a fit must be. Then the Q's
    own flight against the NMPC's, over the first ``window_s`` seconds: the feature difference split into the
    surprise and the reference window (state-independent: zero by construction), the difference of the NMPC's
    labels along the two flights, and their ratio — the a_Q gain per unit of feature a Q would need to produce both,
    against its bound output_scale × γ.
    """
    import torch
    from .distill import _controller, fly as fly_batch, fly_nmpc, nmpc_labels
    from .dynamics import QuadDynamics
    from .feedforward import fly_feedforward
    from .ngtc import checkpoint_wiring, load_q
    from .params import QuadParams
    from .train import _reference_tensor
    from .trajectories import TRAJECTORIES
    params = QuadParams()
    ctrl = _controller(model, params)
    q, meta = load_q(model)
    bound = float(q.gamma) * float(checkpoint_wiring(meta)[0])
    plant = QuadDynamics(params, drag=True, motor_lag=True)
    k = int(round(window_s / params.dt))
    out = {"_settings": {"model": model, "window_s": window_s, "a_q_gain_bound": bound}}
    for name in trajectories:
        tr = TRAJECTORIES[name]
        refs = _reference_tensor([tr], params).to(torch.float64)
        x0 = torch.as_tensor(tr.initial_state(params))[None]
        v_n, a_n, rmse_n = fly_nmpc([tr], refs, x0, plant, ctrl, params)
        v_q, _, rmse_q, x_q = fly_batch(ctrl, refs, x0, plant, states=True)
        with torch.no_grad():
            a_q = ctrl.operator.rollout(v_n.double()).float()
        a_nq = nmpc_labels(x_q, refs, params, [tr])   # the NMPC asked along the Q's own flight
        a = a_n[0].double().numpy()
        dv, da = (v_q - v_n)[0, :k], (a_nq - a_n)[0, :k]
        replays = [s * a for s in LABEL_SCALES] + [a + b * (a_q[0].double().numpy() - a) for b in LABEL_BLENDS]
        replayed = [f["rmse"] for f in fly_feedforward(tr, np.stack(replays), params)]   # one batch
        row = {"nmpc_rmse": float(rmse_n), "q_rmse": float(rmse_q),
               "replay": {f"{s:g}": r for s, r in zip(LABEL_SCALES, replayed)},
               "towards_q": {f"{b:g}": r for b, r in zip(LABEL_BLENDS, replayed[len(LABEL_SCALES):])},
               "q_relative_error": float(torch.linalg.norm(a_q - a_n) / torch.linalg.norm(a_n)),
               "q_relative_error_window": float(torch.linalg.norm(a_q[0, :k] - a_n[0, :k]) / torch.linalg.norm(a_n[0, :k])),
               "feature_diff_surprise": float(torch.linalg.norm(dv[:, :SURPRISE_FEATURES])),
               "feature_diff_reference": float(torch.linalg.norm(dv[:, SURPRISE_FEATURES:])),
               "label_diff": float(torch.linalg.norm(da)),
               "q_error_window_m": float(torch.linalg.norm(x_q[0, k, :3] - refs[0, k, :3]))}
        row["gain_needed"] = row["label_diff"] / max(row["feature_diff_surprise"] + row["feature_diff_reference"], 1e-12)
        twin = name.removesuffix("_inf")
        if twin != name and twin in TRAJECTORIES:   # the feasible twin, flown by the Q: what carrying both would take
            tt = TRAJECTORIES[twin]
            v_f, a_f, rmse_f = fly_batch(ctrl, _reference_tensor([tt], params).to(torch.float64),
                                         torch.as_tensor(tt.initial_state(params))[None], plant)[:3]
            gains = {}
            for b in TWIN_BLENDS:
                target = a_n + b * (a_q - a_n)
                gains[f"{b:g}"] = {f"{w:g}": float(torch.linalg.norm((target - a_f)[0, :n])
                                                  / torch.linalg.norm((v_n - v_f)[0, :n]))
                                   for w, n in ((window_s, k), (tr.duration, a_f.shape[1]))}
            row["twin"] = {"trajectory": twin, "q_rmse": float(rmse_f), "gain_needed": gains}
        out[name] = row
    return out


def _nmpc_labels_markdown(res: dict) -> str:
    s = res["_settings"]
    lines = [f"The NMPC's label replayed as DFBC's feed-forward, and {s['model']} against it; position RMSE [m], no "
             "cutoff.", "",
             "| trajectory | NMPC | Q | label ×" + " | label ×".join(f"{x:g}" for x in LABEL_SCALES)
             + " | " + " | ".join(f"{b:g} towards Q" for b in LABEL_BLENDS) + " |",
             "|---|---|---|" + "---|" * (len(LABEL_SCALES) + len(LABEL_BLENDS))]
    for name, v in res.items():
        if name.startswith("_"):
            continue
        lines.append(f"| {name} | {v['nmpc_rmse']:.2f} | {v['q_rmse']:.2f} | "
                     + " | ".join(f"{x:.2f}" for x in v["replay"].values()) + " | "
                     + " | ".join(f"{x:.2f}" for x in v["towards_q"].values()) + " |")
    lines += ["", f"Over the first {s['window_s']:g} s of the Q's own flight against the NMPC's (ℓ2 over the window): "
              f"Q's feature difference (surprise / reference window), the NMPC labels' difference [m/s²], their "
              f"ratio (the a_Q gain a Q would need for both; this Q's bound: {s['a_q_gain_bound']:g}), and the Q's "
              "relative a_Q error on the NMPC's own features (window / whole flight):", ""]
    for name, v in res.items():
        if name.startswith("_"):
            continue
        lines.append(f"- {name}: {v['feature_diff_surprise']:.3f} / {v['feature_diff_reference']:.3g}, "
                     f"{v['label_diff']:.1f}, gain {v['gain_needed']:.0f}; error {v['q_relative_error_window']:.0%} / "
                     f"{v['q_relative_error']:.0%} (position error at {s['window_s']:g} s: {v['q_error_window_m']:.2f} m)")
    twins = {n: v["twin"] for n, v in res.items() if not n.startswith("_") and "twin" in v}
    if twins:
        lines += ["", "Carrying an infeasible loop and its feasible twin in one Q: the a_Q gain between the Q's own "
                  "flight of the twin and the label moved that far towards the Q on the NMPC's flight (1: the Q itself, "
                  f"which its certificate bounds by {s['a_q_gain_bound']:g}), ℓ2 over the first "
                  f"{s['window_s']:g} s / the whole flight:", ""]
        for name, t in twins.items():
            lines.append(f"- {name} / {t['trajectory']} (Q flies the twin at {t['q_rmse']:.3f} m): " + ", ".join(
                f"{b} towards Q {'/'.join(f'{x:.1f}' for x in g.values())}" for b, g in t["gain_needed"].items()))
    return "\n".join(lines) + "\n"


def save_q_checkpoint(ctrl, cfg, path: Path, iteration: int, source: str) -> Path:
    """Write ``ctrl``'s Q (a :class:`quad.ngtc.NGTCController`) in the trainer's checkpoint format, with ``cfg``
    (a :class:`quad.distill.DistillConfig`) and the output scale as metadata, so that ``verify.certify`` reads it,
    :func:`quad.ngtc.load_q` gives back its class and wiring, and a config can start from it with ``init_from``."""
    from dataclasses import asdict
    from youla import TrainConfig, Trainer
    saver = Trainer(ctrl.q_operator, None, TrainConfig(progress=False),
                    metadata={"config": asdict(cfg), "output_scale": float(ctrl.q_operator.output_scale),
                              "source": source})
    saver.iteration = iteration
    return saver.save(Path(path), write_history=False)


def nmpc_fit(model: str = "models/ngtc.pt", config: str = "models/ngtc_config.json", iterations: int = 400,
             every: int = 100, batch: int = 16, lr: float = 1e-3, seed: int = 0, log=None,
             save_dir: Optional[str] = None) -> dict:
    """Fit ``model``'s Q (its class and wiring) to the NMPC's labels on the infeasible training loops of
    ``config``'s draw alone (plain mean squared error, Adam), and fly Table II's three infeasible loops and the
    feasible horizontal loop every ``every`` iterations. A question, not a recipe: with one consistent teacher
    on the loops beyond the rotor limit, does a certified Q generalise to loops it never saw — and what does
    it cost on a feasible one? The flights are from hover, 10 s, no cutoff (capped RMSE, :func:`quad.distill.fly`).
    """
    import time
    import torch
    from .distill import _controller, fly as fly_batch, fly_nmpc, load_distill_config
    from .dynamics import QuadDynamics
    from .ngtc import NGTCController, checkpoint_wiring, load_q, make_q
    from .params import QuadParams
    from .train import _draw_references, _reference_tensor, beyond_rotor_limit, read_config, warm_start
    from .trajectories import TRAJECTORIES
    from dataclasses import replace
    params = QuadParams()
    torch.manual_seed(seed)
    q0, meta = load_q(model)   # before the config, whose check loads every teacher
    cfg = load_distill_config(read_config(config), config)
    scale, _, symmetric, _ = checkpoint_wiring(meta)
    cfg = replace(cfg, init_from=model, gamma=float(q0.gamma), output_scale=scale, symmetric=symmetric)
    trajs = _draw_references(cfg.train_config(), params, cfg.references, offset=0)
    trajs = [t for t, h in zip(trajs, beyond_rotor_limit(trajs, params)) if h]
    if not trajs:
        raise ValueError(f"{config}: its draw has no reference beyond the rotor limit")
    plant = QuadDynamics(params, drag=True, motor_lag=True)
    start = _controller(model, params)
    t0 = time.perf_counter()

    def nmpc_data(ts):
        refs = _reference_tensor(ts, params).to(torch.float64)
        x0 = torch.as_tensor(np.stack([t.initial_state(params) for t in ts]))
        v, a, rmse = fly_nmpc(ts, refs, x0, plant, start, params)
        return refs, x0, v, a, rmse

    _, _, v, a, rmse = nmpc_data(trajs)
    tests = {name: nmpc_data([TRAJECTORIES[name]]) for name in ("hor_loop_inf", "ver_loop_inf", "lemniscate_inf", "hor_loop")}
    q = warm_start(cfg)
    ctrl = NGTCController(q, params, scale, symmetric=symmetric)
    opt = torch.optim.Adam(q.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    rel = lambda pred, label: float(torch.linalg.norm(pred - label) / torch.linalg.norm(label))
    rows = []
    for it in range(iterations + 1):
        if it % every == 0 or it == iterations:
            q64 = make_q(0, q.gamma, torch.float64)
            q64.load_state_dict({k: w.double() for k, w in q.state_dict().items()})
            c64 = NGTCController(q64, params, scale, symmetric=symmetric)
            with torch.no_grad():
                row = {"iteration": it, "train_relative_error": rel(ctrl.operator.rollout(v), a),
                       "flights": {n: {"rmse": float(fly_batch(c64, refs, x0, plant)[2][0]),
                                       "relative_error": rel(ctrl.operator.rollout(tv), ta)}
                                   for n, (refs, x0, tv, ta, _) in tests.items()}}
            rows.append(row)
            if save_dir is not None:
                save_q_checkpoint(ctrl, cfg, Path(save_dir) / f"it{it}.pt", it, source=f"nmpc-fit of {model}")
            if log:
                log(f"iteration {it}: " + ", ".join(f"{n} {f['rmse']:.2f} m" for n, f in row["flights"].items())
                    + f" ({time.perf_counter() - t0:.0f} s)")
        if it == iterations:
            break
        idx = torch.randint(len(trajs), (batch,), generator=g)
        opt.zero_grad()
        ((ctrl.operator.rollout(v[idx]) - a[idx]) ** 2).sum(-1).mean().backward()
        torch.nn.utils.clip_grad_norm_(q.parameters(), cfg.grad_clip)
        opt.step()
    return {"_settings": {"model": model, "config": config, "loops": len(trajs), "iterations": iterations,
                          "batch": batch, "lr": lr, "nmpc_rmse_training_loops": float(rmse.mean()),
                          "nmpc_rmse": {n: float(t[4][0]) for n, t in tests.items()}, "wall_s": time.perf_counter() - t0},
            "checkpoints": rows}


def _nmpc_fit_markdown(res: dict) -> str:
    s = res["_settings"]
    names = list(res["checkpoints"][0]["flights"])
    lines = [f"{s['model']}'s Q fitted to the NMPC's labels on the {s['loops']} infeasible training loops of "
             f"{s['config']}'s draw alone (plain MSE, batch {s['batch']}, lr {s['lr']:g}); position RMSE [m] from "
             "hover, 10 s, no cutoff; in brackets the relative a_Q error on the NMPC's own flight.", "",
             "| iteration | training loops (rel. error) | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names),
             "| NMPC | " + f"{s['nmpc_rmse_training_loops']:.2f} m mean | "
             + " | ".join(f"{s['nmpc_rmse'][n]:.2f}" for n in names) + " |"]
    for r in res["checkpoints"]:
        lines.append(f"| {r['iteration']} | {r['train_relative_error']:.2f} | "
                     + " | ".join(f"{r['flights'][n]['rmse']:.2f} ({r['flights'][n]['relative_error']:.2f})" for n in names) + " |")
    return "\n".join(lines) + "\n"


def loop_group(traj) -> str:
    """``"<plane> <kind>"`` of a loop from its description: plane horizontal / vertical / tilted (the tilt of
    :func:`quad.trajectories.random_loop`, or Table II's "horizontal" / "vertical"), kind circle / eight
    (Table II's Gerono lemniscates lie in the horizontal plane: horizontal eights); ``"other"`` for anything else
    (a Lissajous curve, the figure circles)."""
    import re
    from .trajectories import is_figure_eight
    d = traj.description
    kind = "eight" if is_figure_eight(traj) else "circle" if "circle" in d else None
    tilt = re.search(r"plane tilt (\d+)°", d)
    if tilt:
        plane = {0: "horizontal", 90: "vertical"}.get(int(tilt.group(1)), "tilted")
    elif d.startswith(("horizontal", "Gerono lemniscate")):
        plane = "horizontal"
    elif d.startswith("vertical"):
        plane = "vertical"
    else:
        plane = None
    return f"{plane} {kind}" if plane and kind else "other"


def training_fit(config: str, teacher: str, models, window_s: float = FIT_WINDOW_S) -> dict:
    """How well do ``models`` (Q checkpoints, ``"zero"``, ``"mirror:PATH"``) carry ``teacher``'s flights of the
    references beyond the rotor limit in ``config``'s training draw (a :mod:`quad.distill` config), beside
    Table II's three infeasible loops (never trained on)? Per loop group (:func:`loop_group`) and per Table II
    loop: the mean position RMSE [m] of each closed loop (clean plant, from hover, 10 s, capped as in
    :func:`quad.distill.fly`) and each model's relative a_Q error ‖a_model − a_teacher‖ / ‖a_teacher‖ over the
    first ``window_s`` s of the teacher's own flight. The question it answers: does a student that loses a loop it
    was taught lose it on the training references already (the fit) or only on new ones (generalisation)?
    ``teacher`` may be ``"nmpc"`` (its labels: :func:`quad.distill.nmpc_labels`, features as the first model's
    wiring sees the NMPC's flight).
    """
    import time
    import torch
    from .distill import NMPC_TEACHER, _controller, fly as fly_batch, fly_nmpc, load_distill_config
    from .dynamics import QuadDynamics
    from .params import QuadParams
    from .train import _draw_references, _reference_tensor, beyond_rotor_limit, read_config
    from .trajectories import TRAJECTORIES
    models = list(models)
    if not models:
        raise ValueError("training-fit needs at least one model")
    params = QuadParams()
    cfg = load_distill_config(read_config(config), config)
    drawn = _draw_references(cfg.train_config(), params, cfg.references, offset=0)
    trajs = [t for t, h in zip(drawn, beyond_rotor_limit(drawn, params)) if h]
    if not trajs:
        raise ValueError(f"{config}: its draw has no reference beyond the rotor limit")
    table = ("hor_loop_inf", "ver_loop_inf", "lemniscate_inf")
    trajs = trajs + [TRAJECTORIES[n] for n in table]
    refs = _reference_tensor(trajs, params).to(torch.float64)
    x0 = torch.as_tensor(np.stack([t.initial_state(params) for t in trajs]))
    plant = QuadDynamics(params, drag=True, motor_lag=True)
    t0 = time.perf_counter()
    controllers = [_controller(m, params) for m in models]
    if teacher == NMPC_TEACHER:
        v, a, teacher_rmse = fly_nmpc(trajs, refs, x0, plant, controllers[0], params)
    else:
        v, a, teacher_rmse = fly_batch(_controller(teacher, params), refs, x0, plant)
    steps = int(round(window_s / params.dt))
    label_norm = torch.linalg.norm(a[:, :steps].reshape(len(trajs), -1), dim=1)
    rmse, rel = {}, {}
    for name, ctrl in zip(models, controllers):
        rmse[name] = fly_batch(ctrl, refs, x0, plant)[2]
        with torch.no_grad():
            pred = ctrl.operator.rollout(v.double()).float()
        rel[name] = torch.linalg.norm((pred - a)[:, :steps].reshape(len(trajs), -1), dim=1) / label_norm.clamp(min=1e-9)
    rows = {}
    groups = [loop_group(t) for t in trajs[:-len(table)]] + list(table)
    for g in dict.fromkeys(groups):
        idx = torch.tensor([i for i, x in enumerate(groups) if x == g])
        rows[g] = {"count": len(idx), "teacher_rmse": float(teacher_rmse[idx].mean()),
                   "models": {m: {"rmse": float(rmse[m][idx].mean()), "relative_error": float(rel[m][idx].mean())}
                              for m in models}}
    return {"_settings": {"config": config, "teacher": teacher, "models": models, "training_loops": len(trajs) - len(table),
                          "window_s": window_s, "wall_s": time.perf_counter() - t0}, "groups": rows}


def _training_fit_markdown(res: dict) -> str:
    s = res["_settings"]
    models = s["models"]
    lines = [f"Teacher {s['teacher']} on the {s['training_loops']} training loops beyond the rotor limit of "
             f"{s['config']}'s draw, by group, and on Table II's infeasible loops; mean position RMSE [m] from hover, "
             f"10 s, no cutoff; in brackets each model's relative a_Q error over the first {s['window_s']:g} s of the "
             "teacher's own flight.", "",
             "| group | loops | teacher | " + " | ".join(models) + " |", "|---|---|---|" + "---|" * len(models)]
    for g, r in res["groups"].items():
        lines.append(f"| {g} | {r['count']} | {r['teacher_rmse']:.2f} | "
                     + " | ".join(f"{r['models'][m]['rmse']:.2f} ({r['models'][m]['relative_error']:.2f})" for m in models) + " |")
    return "\n".join(lines) + "\n"


PAIR_CHOICE_DRAW = (256, 90_000)   # (references, seed offset) Q_B is chosen on: no run and not the rule sees them
PAIR_TABLE2 = ("hor_loop_inf", "ver_loop_inf", "lemniscate_inf")


def specialist_pair(q_a: str = "models/ngtc.pt", candidates=("zero",), choice_draw=PAIR_CHOICE_DRAW,
                    margin: float = 0.01, z: float = 2.0, fresh_draw=None, diagnostic=PAIR_TABLE2, log=None) -> dict:
    """Two certified Qs chosen by the reference: Q_A (``q_a``) flies every reference within the rotor limit, Q_B every
    reference beyond it, as :func:`quad.train.beyond_rotor_limit` splits them (the thrust ratio of the whole
    reference ≥ 1.1, the split the training data uses). Each flight is DFBC with one certified Q, so the guarantee is
    that Q's. Why: every student trained on both kinds at once lost an infeasible loop or feasible precision, while a Q
    fitted to the NMPC's labels beyond the limit alone (:func:`nmpc_fit`) flew all three infeasible loops of Table II
    better than DFBC.

    Q_B is the candidate with the lowest geometric-mean RMSE on the references beyond the limit of ``choice_draw``
    ((count, seed offset), drawn as the selection draws are, seen by no run and not by the rule). The pair is then
    judged by the rule's held-out step against Q_A alone (:func:`quad.selection.rule_verdict` on the selection draws;
    the pair's RMSE is Q_A's within the limit and Q_B's beyond it), and Q_B and Q_A fly Table II's infeasible loops
    (10 s from hover, each step's error capped at 30 m, Table II without the cutoff) as a diagnostic. Flights in the
    evaluation plant. ``fresh_draw`` ((count, seed offset), or None): the rule's step also on references drawn
    there, for a candidate whose numbers on the selection draws were seen before it was named; the pair then
    qualifies only on both (``"fresh_rule"``, ``"qualifies"``). ``diagnostic``: the named trajectories flown
    afterwards (default Table II's infeasible loops; empty: none). Candidates may be ``PATH@surprise_tau=T``
    (:func:`quad.ngtc.split_low_pass`). Returns the choice scores, the rule's numbers and the flights; RMSEs in
    m."""
    import time
    import torch
    from .distill import _controller, fly as fly_batch
    from .dynamics import QuadDynamics
    from .params import QuadParams
    from .selection import SELECTION_DRAW, fresh_draw as selection_fresh_draw, held_out, paired_gain, rule_verdict, \
        selection_draws
    from .train import NGTCTrainConfig, _draw_references, _reference_tensor, beyond_rotor_limit
    from .trajectories import TRAJECTORIES
    candidates = list(dict.fromkeys(candidates))
    if not candidates:
        raise ValueError("specialist_pair needs at least one candidate for Q_B")
    t0 = time.perf_counter()
    say = log or (lambda m: None)
    params = QuadParams()
    plant = QuadDynamics(params, drag=True, motor_lag=True)
    geo = lambda r: float(torch.exp(torch.log(r.clamp(min=1e-6)).mean()))
    controllers = {path: _controller(path, params) for path in dict.fromkeys([q_a, *candidates])}  # all checked first

    def batch(trajs):
        return (_reference_tensor(trajs, params).to(torch.float64),
                torch.as_tensor(np.stack([t.initial_state(params) for t in trajs])))

    count, offset = choice_draw
    drawn = _draw_references(NGTCTrainConfig(**SELECTION_DRAW), params, count, offset=offset)
    beyond = [t for t, h in zip(drawn, beyond_rotor_limit(drawn, params)) if h]
    refs, x0 = batch(beyond)
    choice = {}
    for path in candidates:
        r = fly_batch(controllers[path], refs, x0, plant)[2]
        choice[path] = {"geo": geo(r), "rmse": r.tolist()}
        say(f"choice draw, {len(beyond)} references beyond the limit: {path} {choice[path]['geo']:.4f} m")
    q_b = min(candidates, key=lambda path: choice[path]["geo"])

    def judge(draws, label):
        hard = torch.cat([d[3] for d in draws])
        rmse = {}
        for path in dict.fromkeys([q_a, q_b]):
            rmse[path] = torch.cat([torch.tensor(d["rmse"]) for d in held_out(path, draws, params)["draws"].values()])
        pair = torch.where(hard, rmse[q_b], rmse[q_a])
        gain = paired_gain(pair, rmse[q_a])
        rule = {"score_q_a": geo(rmse[q_a]), "score_pair": geo(pair), **gain, "margin": margin, "z": z,
                "why_not": rule_verdict(gain, margin, z), "beyond_the_limit": int(hard.sum()),
                "beyond_q_a": geo(rmse[q_a][hard]), "beyond_q_b": geo(rmse[q_b][hard]),
                "rmse_pair": pair.tolist(), "beyond_rotor_limit": hard.tolist()}
        rule["qualifies"] = rule["why_not"] is None
        say(f"rule on {label}: pair {rule['score_pair']:.4f} against {rule['score_q_a']:.4f} m, ratio "
            f"{gain['ratio']:.3f} ± {gain['standard_error']:.3f}: {'qualifies' if rule['qualifies'] else rule['why_not']}")
        return rule

    rule = judge(selection_draws(params), "the selection draws")
    result = {"rule": rule}
    if fresh_draw is not None:
        result["fresh_rule"] = judge(selection_fresh_draw(*fresh_draw, params), "the fresh draw")
        result["fresh_rule"].update({"references_drawn": fresh_draw[0], "seed_offset": fresh_draw[1]})
    result["qualifies"] = all(r["qualifies"] for k, r in result.items() if k.endswith("rule"))
    flights = {}
    if diagnostic:
        refs, x0 = batch([TRAJECTORIES[name] for name in diagnostic])
        controllers.setdefault("zero", _controller("zero", params))   # DFBC alone, for scale
        flights = {path: dict(zip(diagnostic, fly_batch(controllers[path], refs, x0, plant)[2].tolist()))
                   for path in dict.fromkeys(["zero", q_a, q_b])}
    return {"_settings": {"q_a": q_a, "candidates": candidates, "choice_draw": {"references": count, "seed_offset": offset,
                                                                                  "beyond_the_limit": len(beyond)},
                          "wall_s": time.perf_counter() - t0},
            "choice": choice, "q_b": q_b, **result, "table2_infeasible": flights}


def _specialist_pair_markdown(res: dict) -> str:
    s = res["_settings"]
    lines = [f"Q_A `{s['q_a']}` within the rotor limit, Q_B beyond it (`quad.train.beyond_rotor_limit`). Q_B chosen on "
             f"the {s['choice_draw']['beyond_the_limit']} references beyond the limit among {s['choice_draw']['references']} "
             f"drawn from seed offset {s['choice_draw']['seed_offset']} (geometric-mean RMSE [m], evaluation plant, 10 s "
             "from hover):", "", "| candidate for Q_B | choice draw |", "|---|---|"]
    for path, c in sorted(res["choice"].items(), key=lambda kv: kv[1]["geo"]):
        lines.append(f"| `{path}`{' (chosen)' if path == res['q_b'] else ''} | {c['geo']:.4f} |")
    for key, where in (("rule", "the selection draws"), ("fresh_rule", "a fresh draw")):
        if key not in res:
            continue
        rule = res[key]
        drawn = f" drawn from seed offset {rule['seed_offset']}" if key == "fresh_rule" else ""
        lines += ["", f"The rule's held-out step on {where} ({rule['references']} references{drawn}, "
                  f"{rule['beyond_the_limit']} beyond the limit): the pair {rule['score_pair']:.4f} against Q_A alone "
                  f"{rule['score_q_a']:.4f} m (beyond the limit {rule['beyond_q_b']:.4f} against "
                  f"{rule['beyond_q_a']:.4f}), ratio {rule['ratio']:.3f} ± {rule['standard_error']:.3f}, lower on "
                  f"{rule['better_on']} of the {rule['beyond_the_limit']} beyond the limit: "
                  + ("passes" if rule["qualifies"] else f"fails ({rule['why_not']})") + "."]
    lines += ["", "The pair " + ("**qualifies**." if res["qualifies"] else "does not qualify.")]
    flights = res["table2_infeasible"]
    if not flights:
        return "\n".join(lines) + "\n"
    names = list(next(iter(flights.values())))
    what = "Table II's infeasible loops" if tuple(names) == PAIR_TABLE2 else "The diagnostic trajectories"
    lines += ["", f"{what}, RMSE [m], 10 s from hover, each step's error capped at 30 m (a diagnostic):",
              "", "| controller | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for path, row in flights.items():
        role = "DFBC" if path == "zero" else ("Q_B" if path == res["q_b"] else "Q_A")
        lines.append(f"| {role}: `{path}` | " + " | ".join(f"{row[n]:.2f}" for n in names) + " |")
    return "\n".join(lines) + "\n"


SMALL_GAIN_MISMATCHES = ("none", "drag_x1.5", "tau_x1.3", "mass_x0.7", "mass_x1.3", "force_10N", "force_15N")


def small_gain(model: str = "models/ngtc.pt", mismatches=SMALL_GAIN_MISMATCHES, references: int = 4,
               seconds: float = 1.0, a_scale: float = 0.1, power_iters: int = 8, iters: int = 10,
               floor_iterations: int = 100) -> dict:
    """Does the small-gain argument cover NGTC under Table III's mismatches? For each mismatch the true plant is the
    evaluation plant with it (drag, motor lag; the nominal model Ĝ has no drag, so even ``none`` has a mismatch),
    and :func:`youla.small_gain_check` estimates the incremental gain γ̂_Δ of the channel a_Q ↦ Q's input (the
    scaled surprise; the reference window cancels between the two copies) along the first ``references`` feasible
    Lissajous references of Table III, ``seconds`` from their start, with inputs a_Q of size ``a_scale`` [m/s²]
    around zero (power iteration, then gradient ascent). γ̂_Δ is a lower bound, so γ_Q · γ̂_Δ ≥ 1 proves that
    the condition cannot be used for this Q; below 1 it is evidence for small a_Q only. ``gamma_q_max`` = 1/γ̂_Δ:
    no Q with a larger bound can be covered. ``gamma_q_floor``: the smallest γ_Q any certificate of the REN's LMI
    form could give (:func:`contraction.certificate_limits`' gain lower end, through the same feature gain), so where
    ``gamma_q_floor`` · γ̂_Δ ≥ 1 no better certificate of this Q rescues the argument either (``floor_iterations``:
    that search's ascent steps).
    Returns ``{"mismatches": {name: {...}}, "_settings": {...}}``."""
    import torch
    import youla
    from .distill import _controller
    from .dynamics import QuadDynamics
    from .ngtc import ngtc_reference
    from .params import MISMATCHES, QuadParams, apply_mismatch
    from .trajectories import make_trajectory
    unknown = [m for m in mismatches if m not in MISMATCHES]
    if unknown:
        raise ValueError(f"unknown mismatch {unknown[0]!r}; expected one of {', '.join(MISMATCHES)}")
    if references < 1 or not 0.01 <= seconds <= 10.0 or not a_scale > 0:
        raise ValueError("need references ≥ 1, seconds in [0.01, 10], a_scale > 0")
    P = QuadParams()
    ngtc = _controller(model, P)   # Q in float64 with its checkpoint's wiring
    steps = int(round(seconds / P.dt))
    names = [f"lissajous_{i}" for i in range(references)]
    trajs = [make_trajectory(n, P) for n in names]
    t = np.arange(steps) * P.dt
    refs = torch.as_tensor(np.stack([ngtc_reference(tr, t) for tr in trajs]))
    x0 = torch.as_tensor(np.stack([tr.initial_state(P) for tr in trajs]))
    floor = _gain_floor(model, floor_iterations)
    # the operator's bound is γ_Q = s_out · γ (its wiring's scale times the REN's); the REN's floor takes the same scale
    q_bound = getattr(ngtc.youla.operator, "lipschitz_bound", None)
    q_floor = (None if floor is None or q_bound is None else floor["gain_lower"] * q_bound / floor["certified_gamma"])
    out = {}
    for name in mismatches:
        plant = QuadDynamics(apply_mismatch(P, name), drag=True, motor_lag=True)
        rep = youla.small_gain_check(plant, ngtc.youla, x0, steps, refs=refs, a_scale=a_scale, iters=iters,
                                     power_iters=power_iters, through_features=True, gamma_q_floor=q_floor)
        g = rep.gamma_delta_estimate
        out[name] = {"gamma_q": rep.gamma_q, "gamma_q_source": rep.gamma_q_source, "gamma_delta_estimate": g,
                     "product": rep.product,
                     "verdict": ("no certified bound on Q" if rep.holds is None else
                                 "fails" if not rep.holds else "holds (estimated, small a_Q)"),
                     "gamma_q_max": (1.0 / g) if g > 0 else None, "gamma_q_floor": rep.gamma_q_floor,
                     "fails_for_any_certificate": bool(rep.fails_for_any_certificate)}
    return {"mismatches": out, "_settings": {"model": model, "references": names, "seconds": seconds,
                                            "a_scale_m_s2": a_scale, "power_iters": power_iters, "iters": iters,
                                            "gain": "a_Q [m/s²] to Q's input (the scaled surprise), incremental ℓ2",
                                            "statement": "gamma_delta_estimate is a lower bound: 'fails' is conclusive, "
                                                         "'holds' is evidence"}}


def _gain_floor(model: str, iterations: int) -> Optional[dict]:
    """Q's certified γ and the lower end no certificate of its LMI form beats (None without a γ certificate)."""
    from contraction.limits import certificate_limits
    from verify.loading import load_model
    loaded = load_model(model)
    cert = loaded.ren_model.certificate() if loaded.ren_model is not None else None
    if cert is None or cert.gamma is None:
        return None
    lim = certificate_limits(loaded.matrices, iterations=iterations)
    return None if lim.gain_lower is None else {"gain_lower": lim.gain_lower, "certified_gamma": float(cert.gamma)}


def _small_gain_markdown(res: dict) -> str:
    st = res["_settings"]
    lines = [f"Small-gain condition γ_Q · γ_Δ < 1 for {st['model']} under each mismatch: γ̂_Δ the incremental gain of "
             f"a_Q ↦ Q's input (the scaled surprise) through the true plant, estimated from below along "
             f"{len(st['references'])} feasible Lissajous references ({st['seconds']} s, a_Q of size "
             f"{st['a_scale_m_s2']} m/s²). \"fails\" is conclusive; \"holds\" is evidence for small a_Q only. "
             "γ_Q,max = 1/γ̂_Δ: no Q with a larger bound is covered. γ_Q,floor: no certificate of this Q's LMI form "
             "proves a smaller γ_Q (`contraction.certificate_limits`); where it exceeds γ_Q,max, a better certificate "
             "of the same Q would fail too.", "",
             "| mismatch | γ_Q | γ̂_Δ | γ_Q · γ̂_Δ | verdict | γ_Q,max | γ_Q,floor |", "|---|---|---|---|---|---|---|"]
    for name, v in res["mismatches"].items():
        gmax = "∞" if v["gamma_q_max"] is None else f"{v['gamma_q_max']:.3g}"
        gq, prod = (("none", "–") if v["gamma_q"] is None else (f"{v['gamma_q']:.3g}", f"{v['product']:.3g}"))
        fl = v.get("gamma_q_floor")
        verdict = v["verdict"] + (" (for any certificate of Q's form)" if v.get("fails_for_any_certificate") else "")
        lines.append(f"| {name} | {gq} | {v['gamma_delta_estimate']:.4g} | {prod} | {verdict} | {gmax} | "
                     f"{'–' if fl is None else f'{fl:.3g}'} |")
    return "\n".join(lines) + "\n"


def _write_results(out: Path, res: dict, markdown) -> int:
    """Write ``res`` as JSON to ``out`` and ``markdown(res)`` beside it (.md), print the markdown; exit code 0."""
    out.write_text(json.dumps(res, indent=2))
    md = markdown(res)
    out.with_suffix(".md").write_text(md)
    print(md, end="")
    return 0


def main(argv=None) -> int:
    """The command ``python -m quad.experiments SUBCOMMAND``; returns its exit status (0 done, 2 unusable input)."""
    ap = ArgumentParser(prog="python -m quad.experiments")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("contraction", help="closed-loop twin-trajectory contraction, DFBC vs NGTC")
    c.add_argument("--controllers", default="dfbc,ngtc")
    c.add_argument("--pairs", type=int, default=40)
    c.add_argument("--mismatch", default="none", help="a Table III row: the plant's, not the controllers'")
    c.add_argument("--out", required=True)
    pr = sub.add_parser("prior", help="learning with a prior on stability: NGTC vs an end-to-end policy")
    pr.add_argument("--iterations", type=int, default=PRIOR_ITERATIONS)
    pr.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes for the flights afterwards")
    pr.add_argument("--out", required=True, help="results JSON; the trained learners are written beside it")
    ic = sub.add_parser("inner-copy", help="DFBC on shrunk copies of the infeasible references (a feed-forward yardstick)")
    ic.add_argument("--out", required=True)
    fb = sub.add_parser("feedforward-bound", help="the best feed-forward in NGTC's channel per infeasible trajectory")
    fb.add_argument("--iterations", type=int, default=FEEDFORWARD_ITERATIONS)
    fb.add_argument("--out", required=True)
    nb = sub.add_parser("neighbours", help="the infeasible trajectories' neighbours (sizes × speeds) per controller")
    nb.add_argument("--controllers", default="dfbc,ngtc", help="names, or ngtc:<checkpoint>, comma-separated")
    nb.add_argument("--out", required=True)
    se = sub.add_parser("sensitivity", help="how far small random a_Q signals move DFBC's RMSE per Table II trajectory")
    se.add_argument("--draws", type=int, default=32)
    se.add_argument("--out", required=True)
    ei = sub.add_parser("eights", help="yaw- vs thrust-limited figure-eights, and who flies the thrust-limited ones")
    ei.add_argument("--count", type=int, default=24)
    ei.add_argument("--controllers", default="dfbc,ngtc", help="names, or ngtc:<checkpoint>, comma-separated")
    ei.add_argument("--out", required=True)
    mi = sub.add_parser("mirror", help="Table II trajectories and their mirror images: is a controller symmetric")
    mi.add_argument("--controllers", default="dfbc,ngtc", help="names, or ngtc:<checkpoint>, comma-separated")
    mi.add_argument("--out", required=True)
    ch = sub.add_parser("channels", help="what Q's two inputs (reference window, surprise) each contribute")
    ch.add_argument("--model", default="models/ngtc.pt", help="the Q checkpoint (default models/ngtc.pt)")
    ch.add_argument("--out", required=True)
    sf = sub.add_parser("surprise-filter", help="Q flown with its surprise input low-passed (certified as Q is)")
    sf.add_argument("--model", default="models/ngtc.pt", help="the Q checkpoint (default models/ngtc.pt)")
    sf.add_argument("--out", required=True)
    ob = sub.add_parser("output-bound", help="Q flown with a_Q projected onto a ball of radius r (certified as Q is)")
    ob.add_argument("--model", default="models/ngtc.pt", help="the Q checkpoint (default models/ngtc.pt)")
    ob.add_argument("--out", required=True)
    pd = sub.add_parser("push-direction", help="is an infeasible trajectory lost by the direction of Q's push or its size")
    pd.add_argument("--model", default="models/ngtc.pt", help="the Q checkpoint (default models/ngtc.pt)")
    pd.add_argument("--iterations", type=int, default=FEEDFORWARD_ITERATIONS)
    pd.add_argument("--out", required=True)
    nl = sub.add_parser("nmpc-labels", help="the NMPC's label as a feed-forward, and how close a Q is to it")
    nl.add_argument("--model", default="models/ngtc.pt", help="the Q checkpoint (default models/ngtc.pt)")
    nl.add_argument("--out", required=True)
    nf = sub.add_parser("nmpc-fit", help="a Q fitted to the NMPC's labels on the infeasible training loops alone")
    nf.add_argument("--model", default="models/ngtc.pt", help="the Q to start from (default models/ngtc.pt)")
    nf.add_argument("--config", default="models/ngtc_config.json", help="the distillation config whose draw to use")
    nf.add_argument("--iterations", type=int, default=400)
    nf.add_argument("--out", required=True)
    nf.add_argument("--save-dir", default=None, help="write the Q of every flown checkpoint here as it<N>.pt")
    sp = sub.add_parser("specialist-pair", help="Q_A within the rotor limit, Q_B beyond it, Q_B chosen on a third draw")
    sp.add_argument("--q-a", default="models/ngtc.pt", help="the Q within the rotor limit (default models/ngtc.pt)")
    sp.add_argument("--candidates", required=True, help="candidates for Q_B: Q checkpoints (or zero, mirror:PATH, PATH@surprise_tau=T), "
                                                        "comma-separated")
    sp.add_argument("--fresh-draw", default=None, metavar="COUNT,OFFSET",
                    help="judge also on COUNT references drawn from seed OFFSET (e.g. 192,110000); both must pass")
    sp.add_argument("--out", required=True)
    sg = sub.add_parser("small-gain", help="does the small-gain condition cover NGTC under Table III's mismatches")
    sg.add_argument("--model", default="models/ngtc.pt")
    sg.add_argument("--references", type=int, default=4)
    sg.add_argument("--out", required=True)
    tf = sub.add_parser("training-fit", help="does a student carry its teacher's infeasible training loops (fit) "
                                             "and Table II's (generalisation)?")
    tf.add_argument("--config", default="models/ngtc_config.json", help="the distillation config whose draw to use")
    tf.add_argument("--teacher", default="nmpc", help="a Q checkpoint, or nmpc (default)")
    tf.add_argument("--models", default="models/ngtc.pt", help="Q checkpoints (or zero, mirror:PATH), comma-separated")
    tf.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if (args.cmd == "prior" and not 10 <= args.iterations <= 100_000) or (args.cmd == "contraction" and args.pairs < 2):
        print("error: --iterations must be in [10, 100000] and --pairs ≥ 2", file=sys.stderr)
        return 2
    if args.cmd == "prior" and args.workers < 1:
        print(f"error: --workers must be ≥ 1, got {args.workers}", file=sys.stderr)
        return 2
    if args.cmd in ("mirror", "neighbours") and not [c for c in args.controllers.split(",") if c]:
        print("error: --controllers must name at least one controller", file=sys.stderr)
        return 2
    if args.cmd == "eights" and (not 1 <= args.count <= 1000 or not [c for c in args.controllers.split(",") if c]):
        print("error: --count must be in [1, 1000] and --controllers must name at least one controller", file=sys.stderr)
        return 2
    if args.cmd == "sensitivity" and not 1 <= args.draws <= 1000:   # all draws fly in one float64 batch
        print("error: --draws must be in [1, 1000]", file=sys.stderr)
        return 2
    if args.cmd in ("feedforward-bound", "nmpc-fit", "push-direction") and not 0 <= args.iterations <= 10_000:
        print("error: --iterations must be in [0, 10000]", file=sys.stderr)
        return 2
    try:  # before the work: a long run must not end in an unwritable path
        out = check_writable(args.out)
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if getattr(args, "save_dir", None) is not None:
        try:
            Path(args.save_dir).mkdir(parents=True, exist_ok=True)
            probe = Path(args.save_dir) / ".write-probe"
            probe.touch()
            probe.unlink()
        except OSError as exc:
            print(f"error: cannot write --save-dir {args.save_dir}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    if args.cmd == "inner-copy":
        res = inner_copy()
        return _write_results(out, res, _inner_copy_markdown)
    if args.cmd in ("mirror", "eights", "neighbours"):   # experiments over named controllers
        specs = tuple(c for c in args.controllers.split(",") if c)
        run, markdown = {"mirror": (lambda: mirror_symmetry(specs), _mirror_markdown),
                         "eights": (lambda: thrust_limited_eights(args.count, specs), _eights_markdown),
                         "neighbours": (lambda: neighbours(specs), _neighbours_markdown)}[args.cmd]
        try:
            res = run()
        except (ValueError, RENError) as exc:   # unknown controller, unusable checkpoint
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return _write_results(out, res, markdown)
    if args.cmd in ("channels", "surprise-filter", "output-bound"):
        run, markdown = {"channels": (q_channels, _channels_markdown),
                         "surprise-filter": (surprise_filter, _surprise_filter_markdown),
                         "output-bound": (output_bound, _output_bound_markdown)}[args.cmd]
        try:
            res = run(args.model)
        except (ValueError, RENError) as exc:   # unusable checkpoint
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return _write_results(out, res, markdown)
    if args.cmd == "push-direction":
        try:
            res, signals = push_direction(args.model, iterations=args.iterations,
                                          log=lambda m: print(m, file=sys.stderr, flush=True))
        except (ValueError, RENError) as exc:   # unusable checkpoint
            print(f"error: {exc}", file=sys.stderr)
            return 2
        np.savez(out.with_suffix(".npz"), **signals)   # named after --out, as the .md and .png
        plot_push_direction(signals, out.with_suffix(".png"))
        return _write_results(out, res, _push_direction_markdown)
    if args.cmd in ("nmpc-labels", "nmpc-fit"):
        try:
            res = (nmpc_label_margin(args.model) if args.cmd == "nmpc-labels" else
                   nmpc_fit(args.model, args.config, args.iterations, log=lambda m: print(m, file=sys.stderr, flush=True),
                            save_dir=args.save_dir))
        except (ValueError, RENError, OSError) as exc:   # unusable checkpoint or config
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return _write_results(out, res, (_nmpc_labels_markdown if args.cmd == "nmpc-labels" else _nmpc_fit_markdown))
    if args.cmd == "specialist-pair":
        try:
            from .selection import parse_draw
            fresh = parse_draw(args.fresh_draw) if args.fresh_draw is not None else None
            res = specialist_pair(args.q_a, [c for c in args.candidates.split(",") if c], fresh_draw=fresh,
                                  log=lambda m: print(m, file=sys.stderr, flush=True))
        except (ValueError, RENError, OSError) as exc:   # unusable checkpoint, no candidate
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return _write_results(out, res, _specialist_pair_markdown)
    if args.cmd == "small-gain":
        try:
            res = small_gain(args.model, references=args.references)
        except (ValueError, RENError, OSError) as exc:   # unusable checkpoint, bad settings
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return _write_results(out, res, _small_gain_markdown)
    if args.cmd == "training-fit":
        try:
            res = training_fit(args.config, args.teacher, [m for m in args.models.split(",") if m])
        except (ValueError, RENError, OSError) as exc:   # unusable checkpoint or config, no model
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return _write_results(out, res, _training_fit_markdown)
    if args.cmd == "sensitivity":
        return _write_results(out, feedforward_sensitivity(draws=args.draws), _sensitivity_markdown)
    if args.cmd == "feedforward-bound":
        res = feedforward_bound(iterations=args.iterations, log=lambda m: print(m, file=sys.stderr, flush=True))
        return _write_results(out, res, _feedforward_markdown)
    if args.cmd == "prior":
        res = learning_with_prior(args.iterations, save_dir=out.parent, flights=PRIOR_FLIGHTS, workers=args.workers)
        _plot_prior(res, out.with_suffix(".png"))
        return _write_results(out, res, _prior_markdown)
    try:
        res = closed_loop_contraction(tuple(a for a in args.controllers.split(",") if a), pairs=args.pairs,
                                      mismatch=args.mismatch)
    except (ValueError, FileNotFoundError, RENError) as exc:   # unknown controller, unusable checkpoint
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out.write_text(json.dumps(res, indent=2))
    for k, v in res.items():
        print(f"{k}: α = {v['alpha_per_step']:.5f} per step ({v['alpha_per_second']:.3g} per s) for β = {v['beta']:.3g}; "
              f"max final ratio {v['final_ratio_max']:.3g} over {v['pairs']} pairs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
