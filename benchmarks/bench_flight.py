"""Batched closed-loop flights without gradient (``quad.distill.fly``: teacher flights, DAgger rounds, held-out
scores), float64, one CPU thread: the shipped NGTC on B references for 100 steps, with the plant and DFBC through
generated C (``QuadDynamics.use_generated_c``, ``DFBC.use_generated_c``), the same with the plant's batch map
unrolled (``QuadDynamics.unroll_batch_map``, the form used before 2026-12-24), the plant alone in C, or both in
torch, interleaved in one run, with the ratios to torch.

B = 2 (the test suite's distillations), 64, 192 (a distillation's training draw; the symmetric wiring's REN sees
twice as many rows). The first call of each builds (or loads from the cache) the generated C and is not timed.
Then the plant's 64-row step alone: its build into an empty cache and its call, as a loop and unrolled.

Run: ``python benchmarks/bench_flight.py [--quick]``; writes benchmarks/results/bench_flight.json.
"""
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import quick_run, time_calls, write  # noqa: E402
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
        variants = {"plant_and_dfbc_c": (True, True, False), "plant_unrolled_and_dfbc_c": (True, True, True),
                    "plant_c": (True, False, False), "torch": (False, False, False)}
        times = {v: [] for v in variants}
        rmse = {}
        for name, (plant_c, dfbc_c, unrolled) in variants.items():   # warm-up: builds or loads the generated C
            plant.use_generated_c, DFBC.use_generated_c, plant.unroll_batch_map = plant_c, dfbc_c, unrolled
            rmse[name] = fly(ctrl, refs, x0, plant)[2]
        for _ in range(1 if quick else 3):
            for name, (plant_c, dfbc_c, unrolled) in variants.items():
                plant.use_generated_c, DFBC.use_generated_c, plant.unroll_batch_map = plant_c, dfbc_c, unrolled
                t0 = time.perf_counter()
                fly(ctrl, refs, x0, plant)
                times[name].append(time.perf_counter() - t0)
        med = {v: statistics.median(t) for v, t in times.items()}
        out[f"b{batch}"] = {**{f"{v}_ms_per_step": 1e3 * t / STEPS for v, t in med.items()},
                            "ratio": med["plant_and_dfbc_c"] / med["torch"], "ratio_plant_c": med["plant_c"] / med["torch"],
                            "ratio_unrolled_to_loop": med["plant_unrolled_and_dfbc_c"] / med["plant_and_dfbc_c"],
                            "unrolled_rmse_equals_loop": bool(torch.equal(rmse["plant_unrolled_and_dfbc_c"],
                                                                          rmse["plant_and_dfbc_c"])),
                            "max_rmse_difference_m": max(float((rmse[v] - rmse["torch"]).abs().max()) for v in variants)}
    DFBC.use_generated_c = True
    plant.use_generated_c, plant.unroll_batch_map = True, False
    write("bench_flight", {"steps": STEPS, "model": "models/ngtc.pt", "flights": out,
                           "plant_map_64_rows": _plant_map(params, repeat=200 if quick else 2000)})


def _plant_map(params, repeat):
    """Building (into an empty cache) and calling the plant's 64-row generated-C step, as a loop over one step's
    code and unrolled, on random tumbling states; whether the two give the same bits."""
    import os
    import tempfile
    from unittest import mock
    rng = np.random.default_rng(0)
    x = rng.normal(size=(64, 17))
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    args = (x.ravel(), rng.uniform(0, 8, (64, 4)).ravel(), rng.normal(size=(64, 3)).ravel(),
            0.01 * rng.normal(size=(64, 3)).ravel())
    res, outputs = {}, {}
    with tempfile.TemporaryDirectory() as cache, mock.patch.dict(os.environ, {"NGTC_CACHE_DIR": cache}):
        for name, unrolled in (("loop", False), ("unrolled", True)):
            plant = QuadDynamics(params, drag=True, motor_lag=True)
            plant.unroll_batch_map = unrolled
            t0 = time.perf_counter()
            fn = plant._batched_fn(64)
            build = time.perf_counter() - t0
            outputs[name] = fn(*args)[0]
            res[name] = {"build_s": build, **time_calls(lambda: fn(*args), repeat)}
    res["build_ratio_unrolled_to_loop"] = res["unrolled"]["build_s"] / res["loop"]["build_s"]
    res["call_ratio_unrolled_to_loop"] = res["unrolled"]["median_us"] / res["loop"]["median_us"]
    res["bit_identical"] = bool(np.array_equal(outputs["loop"], outputs["unrolled"]))
    return res


if __name__ == "__main__":
    main()
