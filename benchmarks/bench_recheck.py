"""The independent re-check of feed-forward signals (``quad.feedforward.fly_feedforward``: DFBC plus a tabulated
a(t) on the numpy float64 evaluation plant), which ``push-direction``, ``feedforward-bound`` and ``nmpc-labels``
fly for every signal they report: k signals flown one at a time against one batch of k (``step_numpy`` on rows),
on ``lemniscate_inf`` (beyond the rotor limit, so the allocator's active sets are in play) for 300 steps,
interleaved, and whether the two give the same bits. k = 1, 8, 25 (push-direction's batch per trajectory).
One CPU thread.

Run: ``python benchmarks/bench_recheck.py [--quick]``; writes benchmarks/results/bench_recheck.json.
"""
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import quick_run, write  # noqa: E402
from quad.feedforward import fly_feedforward  # noqa: E402
from quad.trajectories import TRAJECTORIES  # noqa: E402

STEPS = 300


def main():
    quick = quick_run(__doc__)
    traj = replace(TRAJECTORIES["lemniscate_inf"], duration=STEPS * 0.01)
    rng = np.random.default_rng(0)
    out = {}
    for k in (1, 8, 25):
        signals = np.cumsum(rng.normal(0.0, 0.3, (k, STEPS, 3)), axis=1)   # smooth pushes of a few m/s²
        times = {"alone": [], "batch": []}
        flights = {}
        for _ in range(1 if quick else 3):
            for variant in times:   # interleaved: this machine is shared and noisy
                t0 = time.perf_counter()
                flights[variant] = ([fly_feedforward(traj, s) for s in signals] if variant == "alone"
                                    else fly_feedforward(traj, signals))
                times[variant].append(time.perf_counter() - t0)
        med = {v: statistics.median(t) for v, t in times.items()}
        same = all(a["rmse"] == b["rmse"] and np.array_equal(a["p"], b["p"])
                   for a, b in zip(flights["alone"], flights["batch"]))
        out[f"k{k}"] = {**{f"{v}_ms_per_flight": 1e3 * t / k for v, t in med.items()},
                        "ratio": med["batch"] / med["alone"], "bit_identical": same}
    write("bench_recheck", {"trajectory": "lemniscate_inf", "steps": STEPS, "signals": out})


if __name__ == "__main__":
    main()
