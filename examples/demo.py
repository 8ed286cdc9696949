"""Main job (``make demo``): certify the shipped NGTC checkpoint and compare it with DFBC on an
infeasible loop (when ``models/ngtc.pt`` exists); then build a paper-size REN, save it, certify it.

Both certificates run ``python -m verify.certify`` in a fresh process, as a user would: the shipped Q's
report (verdict, sharpest certified rate, decay bound, Lipschitz γ, margins) is kept as
``results/demo/ngtc_certificate.json``; the fresh REN (Q's size: input 96, state 32, hidden 256, output 3,
γ = 1), saved with :func:`ren.save`, is certified with the empirical twin-trajectory test as well, its
report in ``results/demo/certificate.json``. The comparison flies DFBC and NGTC once each on
``ver_loop_inf`` and plots both (``results/demo/``), then says whether the small-gain condition carries Q's
certificate over to a 30 % heavier vehicle (it does not: the estimate is a lower bound and already exceeds 1).
"""
import subprocess
import sys
from pathlib import Path

import torch

import ren

ROOT = Path(__file__).resolve().parents[1]
DEMO_TRAJECTORY = "ver_loop_inf"


def ngtc_demo(out: Path) -> int:
    """Certify the shipped NGTC checkpoint and compare DFBC with NGTC on an infeasible loop."""
    from quad.evaluate import plots, run_one
    model = ROOT / "models" / "ngtc.pt"
    cmd = [sys.executable, "-m", "verify.certify", str(model), "--json", str(out / "ngtc_certificate.json")]
    print("$ python -m verify.certify models/ngtc.pt", flush=True)
    code = subprocess.call(cmd, cwd=ROOT)
    # one loop beyond the rotor limit; the README's Table II has all six trajectories. A crashed run's RMSE
    # under the 5 m rule covers only the flight until the crash, so the comparison is on the whole 10 s
    # (the cutoff raised to 30 m, as Table II's "no cutoff" column), the crash flag from the 5 m rule
    runs = [run_one(c, DEMO_TRAJECTORY, "none", keep_trace=True, crash_error=30.0) for c in ("dfbc", "ngtc")]
    for r in runs:
        crashed = run_one(r["controller"], DEMO_TRAJECTORY, "none")["crashed"]
        state = "lost the track (error > 5 m)" if crashed else "flew (error < 5 m throughout)"
        print(f"  {r['controller']:5s} on {DEMO_TRAJECTORY}: {state}; RMSE over the whole 10 s {r['rmse']:.3f} m, "
              f"{r['step_time_median_us']:.0f} µs per step")
    figs = plots(runs, out)
    print(f"  plot: {Path(figs[0]).relative_to(ROOT)}")
    # what the certificate does not cover: under a model mismatch the loop through Q closes (README, *Results*)
    from quad.experiments import small_gain
    sg = small_gain(str(model), ("mass_x1.3",), references=1)["mismatches"]["mass_x1.3"]
    print(f"  small-gain under a 30 % heavier vehicle: γ_Q = {sg['gamma_q']:.3g} × γ̂_Δ = "
          f"{sg['gamma_delta_estimate']:.3g} → {sg['product']:.3g}: {sg['verdict']} "
          f"({'conclusive: Q' if sg['verdict'] == 'fails' else 'evidence only: Q'}'s certificate "
          f"{'does not carry over; the robustness in Table III is measured' if sg['verdict'] == 'fails' else 'may carry over'})")
    return code


def main() -> int:
    torch.manual_seed(0)
    if (ROOT / "models" / "ngtc.pt").exists():
        out = ROOT / "results" / "demo"
        out.mkdir(parents=True, exist_ok=True)
        code = ngtc_demo(out)
        print()
        if code != 0:
            return code
    out = ROOT / "results" / "demo"
    out.mkdir(parents=True, exist_ok=True)
    model = ren.LipschitzREN(input_dim=96, state_dim=32, hidden_dim=256, output_dim=3, gamma=1.0,
                             bias=False, zero_output_init=False, seed=0)
    path = out / "q_operator.pt"
    ren.save(model, path)
    print(f"saved {model.__class__.__name__}(m=96, n=32, q=256, p=3, γ=1) to {path.relative_to(ROOT)}\n")
    cmd = [sys.executable, "-m", "verify.certify", str(path), "--empirical", "--pairs", "500",
           "--json", str(out / "certificate.json")]
    print("$ python -m verify.certify", " ".join(str(c) for c in cmd[3:]), flush=True)
    code = subprocess.call(cmd, cwd=ROOT)
    print(f"\nexit status {code} (0 certified, 1 not certified, 2 unusable input); JSON in "
          f"{(out / 'certificate.json').relative_to(ROOT)}")
    return code


if __name__ == "__main__":
    sys.exit(main())
