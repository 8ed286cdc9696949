"""A Youla operator Q whose robustness to a known model error is certified before it is trained.

Plant: a damped mass (x = [position m, velocity m/s], force input N, dt = 0.05 s) whose true mass is 25 % above
the nominal model's; base controller: the nominal model's LQR (``--base lqi``: its LQR with integral action on the
position, a base controller with a state of its own; ``--base lqg``: the LQR on the estimate of a Kalman observer
that measures the position alone, :class:`youla.OutputFeedback`, where Q's surprise is the observer's innovation).
Disturbance: a constant force per episode, U(−1, 1) N, plus white noise (0.1 N), entering as the command does. LQR leaves a constant force as a steady
offset; Q, fed with the surprise x_t − Ĝ(x_{t−1}, u_{t−1}) divided by dt, can learn to cancel it.

The order is the point. First the mismatch channel a ↦ x̃ of the *true* plant under LQR is certified
(:func:`youla.mismatch_gain_bound`: a bounded-real certificate, re-checked), which fixes the largest Lipschitz
bound γ_Q a Q may have for the small-gain condition γ_Q · γ_Δ < 1 to be *proven*. Q is then built as a Lipschitz
REN with γ at 80 % of that, so every Q the training can reach keeps the certificate. Training runs on the nominal
model (a simulator); the evaluation flies the true plant. Printed: the certified γ_Δ, the base and augmented costs
on the true plant, the certified small-gain verdict, twin trajectories of the augmented loop on the true plant
(a (β, α) fit; evidence, not a proof), and the ``python -m verify.certify`` verdict of the trained Q. The loop is
written as ``loop.npz`` beside Q's ``q.pt``, so ``python -m verify.small_gain loop.npz --q q.pt --feature-gain 20``
checks the same verdict from the files.

Run: ``python -m examples.youla_linear [--iterations 200] [--base lqr|lqi|lqg] [--out results/youla_linear]``
(``--base lqi`` writes to ``results/youla_linear_lqi``, ``--base lqg`` to ``results/youla_linear_lqg``, unless told
otherwise).
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

import ren
import youla
from contraction.empirical import alpha_for_beta, log_growth_envelope
from youla.plants import LinearPlant
from verify._cli import ArgumentParser

ROOT = Path(__file__).resolve().parents[1]
DT = 0.05
HORIZON = 120
NOMINAL_MASS, TRUE_MASS, DAMPING = 1.0, 1.25, 0.2    # kg, kg, N·s/m
GAMMA_SHARE = 0.8      # Q's γ as a share of the largest the certificate allows


def mass_plant(mass: float) -> LinearPlant:
    return LinearPlant([[0.0, 1.0], [0.0, -DAMPING / mass]], [[0.0], [1.0 / mass]], dt=DT)


BASES = ("lqr", "lqi", "lqg")


def make_base(nominal: LinearPlant, kind: str = "lqr"):
    """The nominal model's LQR, or (``"lqi"``) its LQR with integral action on the position (``"lqg"``: the LQR, to be
    flown on an observer's estimate, :func:`make_observer`)."""
    if kind == "lqi":
        return nominal.lqi(np.diag([10.0, 1.0]), np.array([[0.1]]), [[1.0, 0.0]], [[20.0]])
    if kind not in BASES:
        raise ValueError(f"base must be one of {', '.join(BASES)}, not {kind!r}")
    return nominal.lqr(np.diag([10.0, 1.0]), np.array([[0.1]]))


def make_observer(nominal: LinearPlant) -> youla.LinearObserver:
    """The nominal model's steady-state Kalman observer of the position alone [m] (process noise 10⁻³ per state,
    measurement noise 10⁻⁴ m²)."""
    return nominal.kalman([[1.0, 0.0]], 1e-3 * np.eye(2), [[1e-4]])


def with_operator(controller, operator):
    """The same loop (base, nominal model, features and observer, if any) with another operator."""
    inner, observer = youla.observer.split_observer(controller)
    c = youla.YoulaController(inner.base, inner.nominal, operator, features=inner.features)
    return c if observer is None else youla.OutputFeedback(c, observer)


def make_task(seed: int = 0, base_kind: str = "lqr"):
    """(true plant, nominal model, controller, operator, certified γ_Δ bound [m, m/s per N], γ of Q's REN)."""
    true, nominal = mass_plant(TRUE_MASS), mass_plant(NOMINAL_MASS)
    base = make_base(nominal, base_kind)
    observer = make_observer(nominal) if base_kind == "lqg" else None
    probe = youla.YoulaController(base, nominal, youla.ZeroOperator(2, 1))
    if observer is not None:
        probe = youla.OutputFeedback(probe, observer)
    bound = youla.mismatch_gain_bound(true, probe)
    if bound.bound is None:
        raise RuntimeError(f"the mismatch channel could not be certified (base loop stable: {bound.stable})")
    gamma = GAMMA_SHARE * DT / bound.bound   # the features are x̃ / dt: γ_Q = γ / dt
    q_ren = ren.LipschitzREN(2, 8, 32, 1, gamma=gamma, bias=False, zero_output_init=True, seed=seed,
                             dtype=torch.float64)
    operator = youla.RENOperator(q_ren)
    controller = youla.YoulaController(base, nominal, operator, features=lambda s, r: s / DT)
    if observer is not None:
        controller = youla.OutputFeedback(controller, observer)
    return true, nominal, controller, operator, bound.bound, gamma


def sample_episode(plant: LinearPlant, batch: int, gen: torch.Generator):
    """Initial states (B, 2) and the force disturbance as a state disturbance d = B f (B, T, 2)."""
    x0 = (2 * torch.rand(batch, 2, generator=gen, dtype=torch.float64) - 1) * 0.5
    force = youla.constant_plus_noise(batch, HORIZON, 1, 1.0, 0.1, generator=gen)
    return x0, force @ torch.as_tensor(plant.B.T)


def cost(rollout) -> torch.Tensor:
    p, v = rollout.x[:, 1:, 0], rollout.x[:, 1:, 1]
    return (p ** 2 + 0.1 * v ** 2).sum(1).mean() + 1e-2 * (rollout.u ** 2).sum((1, 2)).mean()


def offset(rollout) -> float:
    """The mean |position| [m] over the episodes' last second: the steady offset a constant force leaves."""
    return float(rollout.x[:, -int(round(1.0 / DT)):, 0].abs().mean())


def evaluate(plant, controller, batch: int = 256, seed: int = 12345):
    """{"base_cost", "augmented_cost", "base_offset_m", "augmented_offset_m"} on ``plant``, the same episodes."""
    x0, d = sample_episode(plant, batch, torch.Generator().manual_seed(seed))
    with torch.no_grad():
        aug = youla.closed_loop_rollout(plant, controller, x0, HORIZON, disturbances=d)
        zero = with_operator(controller, youla.ZeroOperator(2, 1))
        base = youla.closed_loop_rollout(plant, zero, x0, HORIZON, disturbances=d)
    return {"base_cost": float(cost(base)), "augmented_cost": float(cost(aug)), "base_offset_m": offset(base),
            "augmented_offset_m": offset(aug)}


def twin_trajectories(plant, controller, pairs: int = 32, seed: int = 7) -> dict:
    """Pairs of augmented closed loops on ``plant`` with the same disturbance from different initial states:
    the largest final/initial distance ratio and a fitted α per step for β = 10 (evidence, not a proof)."""
    gen = torch.Generator().manual_seed(seed)
    x0, d = sample_episode(plant, pairs, gen)
    x1 = x0 + (2 * torch.rand(x0.shape, generator=gen, dtype=torch.float64) - 1) * 0.5
    with torch.no_grad():
        a = youla.closed_loop_rollout(plant, controller, x0, HORIZON, disturbances=d).x
        b = youla.closed_loop_rollout(plant, controller, x1, HORIZON, disturbances=d).x
    dist = torch.linalg.norm(a - b, dim=2).numpy()
    M = log_growth_envelope(dist)
    return {"pairs": pairs, "final_ratio_max": float((dist[:, -1] / dist[:, 0]).max()),
            "alpha_per_step_for_beta_10": float(alpha_for_beta(M, 10.0))}


def train(iterations: int = 200, batch: int = 64, lr: float = 1e-2, seed: int = 0, checkpoint_dir=None,
          progress: bool = True, base_kind: str = "lqr"):
    torch.manual_seed(seed)
    true, nominal, controller, operator, bound, gamma = make_task(seed, base_kind)

    def loss_fn(it, gen):   # trained on the nominal model: the true plant is what it is deployed on
        x0, d = sample_episode(nominal, batch, gen)
        return cost(youla.closed_loop_rollout(nominal, controller, x0, HORIZON, disturbances=d))

    cfg = youla.TrainConfig(iterations=iterations, lr=lr, grad_clip=10.0, log_every=10, checkpoint_every=100,
                            checkpoint_dir=checkpoint_dir, seed=seed, progress=progress, lr_decay=0.995)
    # the base is part of the run's config; a checkpoint from before it was recorded is an LQR run
    youla.Trainer(operator, loss_fn, cfg, metadata={"task": "youla_linear", "config": {"base": base_kind}},
                  config_defaults={"base": "lqr"}).train()
    return true, nominal, controller, operator, bound, gamma


def main(argv=None) -> int:
    ap = ArgumentParser(description="Certify a mismatch, then train a Youla operator that keeps the proof")
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--base", choices=BASES, default="lqr",
                    help="the base controller: the nominal model's LQR, its LQR with integral action, or its LQR on "
                         "a Kalman observer's estimate from the position alone")
    ap.add_argument("--out", default=None, help="default results/youla_linear (results/youla_linear_lqi or "
                                                "results/youla_linear_lqg for the other bases)")
    args = ap.parse_args(argv)
    if args.iterations < 1:
        print("error: --iterations must be ≥ 1", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    out = Path(args.out or ROOT / "results" / ("youla_linear" if args.base == "lqr" else f"youla_linear_{args.base}"))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        true, nominal, controller, operator, bound, gamma = train(args.iterations, base_kind=args.base,
                                                                  checkpoint_dir=str(out / "checkpoints"))
    except youla.CheckpointError as exc:   # e.g. checkpoints of a REN built for another certified bound
        print(f"error: {exc}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0
    on_nominal, on_true = evaluate(nominal, controller), evaluate(true, controller)
    base, aug = on_true["base_cost"], on_true["augmented_cost"]
    sg = youla.small_gain_check(true, controller, feature_gain=1 / DT)
    twins = twin_trajectories(true, controller)
    ren.save(operator.ren, out / "q.pt")
    # the loop as a file too, for `python -m verify.small_gain loop.npz --q q.pt --feature-gain 20`
    b = controller.base
    gains = {"K": b.K} if args.base != "lqi" else dict(zip(("A_k", "B_k", "C_k", "D_k"), b.matrices()))
    if args.base == "lqg":
        gains.update(C=controller.observer.C, L=controller.observer.L)
    np.savez(out / "loop.npz", A=true.A, B=true.B, A_nominal=nominal.A, B_nominal=nominal.B, **gains)
    print(f"certified mismatch gain γ_Δ ≤ {bound:.5g}; Q's REN built with γ = {gamma:.4g} (γ_Q = {gamma / DT:.4g})")
    print(f"trained {args.iterations} iterations in {wall:.1f} s on the nominal model")
    for name, e in (("true plant", on_true), ("nominal model", on_nominal)):
        print(f"{name}: base controller cost {e['base_cost']:.4f}, Q-augmented {e['augmented_cost']:.4f} "
              f"({100 * (1 - e['augmented_cost'] / e['base_cost']):.1f} % lower); offset over the last second "
              f"{e['base_offset_m'] * 1e3:.1f} → {e['augmented_offset_m'] * 1e3:.1f} mm")
    print(sg)
    print(f"twin trajectories on the true plant: largest final/initial distance {twins['final_ratio_max']:.3g} "
          f"over {twins['pairs']} pairs, α ≈ {twins['alpha_per_step_for_beta_10']:.4f} per step for β = 10")
    cmd = [sys.executable, "-m", "verify.certify", str(out / "q.pt"), "--quiet", "--json", str(out / "certificate.json")]
    code = subprocess.call(cmd, cwd=ROOT)
    summary = {"iterations": args.iterations, "base": args.base, "train_wall_s": wall, "gamma_delta_bound": bound,
               "ren_gamma": gamma,
               "true_plant": {**on_true, "reduction": 1 - aug / base}, "nominal_model": on_nominal,
               "small_gain": sg.as_dict(), "twin_trajectories": twins, "certify_exit": code}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0 if (code == 0 and sg.holds) else 1


if __name__ == "__main__":
    sys.exit(main())
