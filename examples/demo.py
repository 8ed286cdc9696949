"""Main job (``make demo``): build the paper-size REN operator, save it, and certify the file.

Until the quadrotor controller lands, the demo exercises the path a user takes with a trained
model: a Lipschitz REN of the NGTC operator's size (input 96, state 32, hidden 256, output 3,
γ = 1) is saved with :func:`ren.save` and handed to ``python -m verify.certify`` in a fresh
process, with the empirical twin-trajectory test; the report is printed and kept as JSON.
"""
import subprocess
import sys
from pathlib import Path

import torch

import ren

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    torch.manual_seed(0)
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
