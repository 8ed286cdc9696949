"""The Lipschitz certificate of feed-forward networks (``contraction.feedforward_lipschitz``, LipSDP-Neuron re-checked
in float64): time and bound against the gradient-ascent lower bound and the product of norms, for tanh networks
19 → w → w → 4 (the end-to-end policy's shape; w = 8, 16, 32, 64), PyTorch's default initialisation, seed 0; Clarabel
and SCS on the same network where Clarabel fits, the default solver choice otherwise. One CPU thread.

Run: ``python benchmarks/bench_feedforward.py [--quick]``; writes benchmarks/results/bench_feedforward.json.
"""
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import quick_run, write  # noqa: E402
from contraction.feedforward import feedforward_lipschitz, feedforward_matrices  # noqa: E402
from contraction.sdp import choose_solver  # noqa: E402


def main():
    quick = quick_run(__doc__)
    rows = {}
    for width in (8, 16, 32, 64):
        torch.manual_seed(0)
        net = nn.Sequential(nn.Linear(19, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh(), nn.Linear(width, 4))
        M = feedforward_matrices(net)
        size = M.q + M.m + M.p                      # the LMI's size with no state
        default = choose_solver([size])
        row = {"lmi_size": size, "default_solver": default}
        for solver in dict.fromkeys(["CLARABEL", "SCS"] if default == "CLARABEL" else [default]):
            times, bound = [], None
            for _ in range(1 if quick else 3):
                t0 = time.perf_counter()
                bound = feedforward_lipschitz(net, solver=solver, starts=16, iters=30)
                times.append(time.perf_counter() - t0)
            row[solver] = {"verified": bound.verified, "gamma": bound.gamma, "median_s": statistics.median(times),
                           "sdp_s": bound.sdp.solve_time_s}
            row["lower"], row["product_bound"] = bound.lower, bound.product_bound
        certified = row[default]["gamma"]
        row["gamma_over_product"] = certified / row["product_bound"]
        row["gamma_over_lower"] = certified / row["lower"]
        rows[f"19-{width}-{width}-4"] = row
        print(width, row, flush=True)
    write("bench_feedforward", {"networks": rows})


if __name__ == "__main__":
    main()
