"""Train a Youla operator Q for a pendulum under disturbances and certify it.

Plant: damped pendulum (RK4, 50 Hz) with a feedback-linearising PD base controller; disturbance:
a constant torque per episode, U(−3, 3) N·m, plus white noise (0.3 N·m), entering as a state
disturbance. Q: a Lipschitz REN (γ = 2, no biases, zero output at initialisation) fed with the
surprise x_t − Ĝ(x_{t−1}, u_{t−1}) scaled by 1/dt; loss: mean over the batch of
Σ_t θ² + 0.1 ω² + 10⁻³ u². Prints the base cost, the augmented cost, the small-gain check under a
+30 % mass mismatch, and the ``python -m verify.certify`` verdict of the trained Q.

Run: ``python -m examples.youla_pendulum [--iterations 300] [--out results/youla_pendulum]``.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import torch

import ren
import youla
from youla.plants.pendulum import Pendulum
from verify._cli import ArgumentParser

ROOT = Path(__file__).resolve().parents[1]
DT = 0.02
HORIZON = 150


def make_task(seed: int = 0, gamma: float = 2.0):
    plant = Pendulum(dt=DT)
    base = plant.base_controller(kp=9.0, kd=6.0)
    q_ren = ren.LipschitzREN(2, 8, 32, 1, gamma=gamma, bias=False, zero_output_init=True, seed=seed,
                             dtype=torch.float64)
    operator = youla.RENOperator(q_ren)
    controller = youla.YoulaController(base, plant, operator, features=lambda s, r: s / DT)
    return plant, controller, operator


def sample_episode(batch: int, gen: torch.Generator):
    x0 = (2 * torch.rand(batch, 2, generator=gen, dtype=torch.float64) - 1) * 0.3
    torque = youla.constant_plus_noise(batch, HORIZON, 1, 3.0, 0.3, generator=gen)
    d = torch.cat([torch.zeros_like(torque), torque * DT], dim=2)  # m l² = 1: Δω = dt·τ
    return x0, d


def cost(rollout) -> torch.Tensor:
    th, om = rollout.x[:, 1:, 0], rollout.x[:, 1:, 1]
    return (th ** 2 + 0.1 * om ** 2).sum(1).mean() + 1e-3 * (rollout.u ** 2).sum((1, 2)).mean()


def evaluate(plant, controller, batch=256, seed=12345):
    gen = torch.Generator().manual_seed(seed)
    x0, d = sample_episode(batch, gen)
    with torch.no_grad():
        aug = cost(youla.closed_loop_rollout(plant, controller, x0, HORIZON, disturbances=d))
        zero = youla.YoulaController(controller.base, controller.nominal, youla.ZeroOperator(2, 1))
        base = cost(youla.closed_loop_rollout(plant, zero, x0, HORIZON, disturbances=d))
    return float(base), float(aug)


def train(iterations: int = 300, batch: int = 64, lr: float = 1e-2, seed: int = 0, checkpoint_dir=None, progress=True):
    torch.manual_seed(seed)
    plant, controller, operator = make_task(seed)

    def loss_fn(it, gen):
        x0, d = sample_episode(batch, gen)
        return cost(youla.closed_loop_rollout(plant, controller, x0, HORIZON, disturbances=d))

    cfg = youla.TrainConfig(iterations=iterations, lr=lr, grad_clip=10.0, log_every=10,
                            checkpoint_every=100, checkpoint_dir=checkpoint_dir, seed=seed, progress=progress,
                            lr_decay=0.995)
    trainer = youla.Trainer(operator, loss_fn, cfg, metadata={"task": "youla_pendulum"})
    history = trainer.train()
    return plant, controller, operator, history


def main(argv=None) -> int:
    ap = ArgumentParser(description="Train and certify a Youla operator for a pendulum")
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--out", default=str(ROOT / "results" / "youla_pendulum"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    plant, controller, operator, history = train(args.iterations, checkpoint_dir=str(out / "checkpoints"))
    wall = time.perf_counter() - t0
    base, aug = evaluate(plant, controller)
    x0 = sample_episode(16, torch.Generator().manual_seed(1))[0]
    sg = youla.small_gain_check(Pendulum(dt=DT, mass=1.3), controller, x0, 60, feature_gain=1 / DT, iters=30)
    ren.save(operator.ren, out / "q.pt")
    print(f"trained {args.iterations} iterations in {wall:.1f} s")
    print(f"base controller cost      {base:.4f}")
    print(f"Q-augmented cost          {aug:.4f}  ({100 * (1 - aug / base):.1f} % lower)")
    print(sg)
    cmd = [sys.executable, "-m", "verify.certify", str(out / "q.pt"), "--quiet", "--json", str(out / "certificate.json")]
    code = subprocess.call(cmd, cwd=ROOT)
    summary = {"iterations": args.iterations, "train_wall_s": wall, "base_cost": base, "augmented_cost": aug,
               "reduction": 1 - aug / base, "small_gain": sg.as_dict(), "certify_exit": code}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0 if code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
