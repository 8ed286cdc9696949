"""Compute time per control step of DFBC and NMPC on one core (single instance, numpy/CasADi),
tracking the horizontal loop for 300 closed-loop steps, plus the plant step for reference.

Run: ``python benchmarks/bench_quad.py``; writes benchmarks/results/bench_quad.json.
"""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import write  # noqa: E402
from quad import DFBC, TRAJECTORIES, QuadDynamics, QuadParams  # noqa: E402
from quad.nmpc import NMPC  # noqa: E402


def closed_loop(control, steps=300):
    P = QuadParams()
    dyn = QuadDynamics(P)
    traj = TRAJECTORIES["hor_loop"]
    x = traj.initial_state(P)
    times = []
    for k in range(steps):
        t0 = time.perf_counter()
        u = control(x, k * P.dt, traj)
        times.append(time.perf_counter() - t0)
        x = dyn.step_numpy(x, u)
    t = np.array(times) * 1e6
    return {"median_us": float(np.median(t)), "p90_us": float(np.percentile(t, 90)), "max_us": float(t.max()), "steps": steps}


def main():
    torch.set_num_threads(1)
    P = QuadParams()
    dfbc = DFBC(P)
    res = {"dfbc": closed_loop(lambda x, t, tr: dfbc.control(x, tr.reference(np.array(t))))}
    nmpc = NMPC(P)
    res["nmpc_rti_hpipm"] = closed_loop(nmpc.control)
    res["nmpc_rti_hpipm"]["target_median_us"] = 2000.0
    model = Path(__file__).resolve().parents[1] / "models" / "ngtc.pt"
    if model.exists():
        from quad.ngtc import load_ngtc
        ngtc = load_ngtc(str(model), P)
        ngtc.reset()
        res["ngtc_numpy"] = closed_loop(ngtc.control)
        res["ngtc_numpy"]["target_median_us"] = 100.0
    dyn = QuadDynamics(P)
    x, u = TRAJECTORIES["hor_loop"].initial_state(P), np.full(4, 2.0)
    t0 = time.perf_counter()
    for _ in range(2000):
        dyn.step_numpy(x, u)
    res["plant_step_numpy_us"] = (time.perf_counter() - t0) / 2000 * 1e6
    write("bench_quad", res)


if __name__ == "__main__":
    main()
