"""Batched closed-loop flights without gradient (``quad.distill.fly``: teacher flights, DAgger rounds, held-out
scores), float64, one CPU thread: the shipped NGTC on B references for 100 steps, with the plant and DFBC through
generated C (``QuadDynamics.use_generated_c``, ``DFBC.use_generated_c``), the plant alone in C, or both in torch,
interleaved in one run, with the ratios to torch.

B = 2 (the test suite's distillations), 64, 192 (a distillation's training draw; the symmetric wiring's REN sees
twice as many rows). The first call of each builds (or loads from the cache) the generated C and is not timed.

Run: ``python benchmarks/bench_flight.py [--quick]``; writes benchmarks/results/bench_flight.json.
"""
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import quick_run, write  # noqa: E402
from quad.dfbc import DFBC  # noqa: E402
from quad.distill import _controller, fly  # noqa: E402
from quad.dynamics import QuadDynamics  # noqa: E402
from quad.params import QuadParams  # noqa: E402
from quad.train import NGTCTrainConfig, _draw_references, _reference_tensor  # noqa: E402

STEPS = 100


def main():
    quick = quick_run(__doc__)
    params = QuadParams()
    ctrl = _controller("models/ngtc.pt", params)
    plant = QuadDynamics(params, drag=True, motor_lag=True)
    cfg = NGTCTrainConfig(infeasible_fraction=0.25, loop_fraction=0.5, max_ratio=1.1, infeasible_max_ratio=1.3,
                          duration=STEPS * params.dt)
    out = {}
    for batch in (2, 64, 192):
        trajs = _draw_references(cfg, params, batch, offset=0)
        refs = _reference_tensor(trajs, params).to(torch.float64)
        x0 = torch.as_tensor(np.stack([t.initial_state(params) for t in trajs]))
        variants = {"plant_and_dfbc_c": (True, True), "plant_c": (True, False), "torch": (False, False)}
        times = {v: [] for v in variants}
        rmse = {}
        for name, (plant_c, dfbc_c) in variants.items():   # warm-up: builds or loads the generated C
            plant.use_generated_c, DFBC.use_generated_c = plant_c, dfbc_c
            rmse[name] = fly(ctrl, refs, x0, plant)[2]
        for _ in range(1 if quick else 3):
            for name, (plant_c, dfbc_c) in variants.items():
                plant.use_generated_c, DFBC.use_generated_c = plant_c, dfbc_c
                t0 = time.perf_counter()
                fly(ctrl, refs, x0, plant)
                times[name].append(time.perf_counter() - t0)
        med = {v: statistics.median(t) for v, t in times.items()}
        out[f"b{batch}"] = {**{f"{v}_ms_per_step": 1e3 * t / STEPS for v, t in med.items()},
                            "ratio": med["plant_and_dfbc_c"] / med["torch"], "ratio_plant_c": med["plant_c"] / med["torch"],
                            "max_rmse_difference_m": max(float((rmse[v] - rmse["torch"]).abs().max()) for v in variants)}
    DFBC.use_generated_c = True
    plant.use_generated_c = True
    write("bench_flight", {"steps": STEPS, "model": "models/ngtc.pt", "flights": out})


if __name__ == "__main__":
    main()
