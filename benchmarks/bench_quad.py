"""Compute time per control step of DFBC, NMPC and NGTC on one core (single instance), tracking the
horizontal loop for 300 closed-loop steps, plus the plant step for reference.

DFBC and NGTC are timed twice in the same run: their numpy path and the deployed path (DFBC and
nominal model as generated C, reference tabulated per trajectory); ``speedup`` is the ratio. NGTC is also timed
with a low-pass on its surprise input (``surprise_time_constant`` 0.05 s) and with a bound on its output
(``a_q_radius`` 5 m/s²), each with its ``ratio_to_ngtc``. Each
controller flies five loops (``loop_medians_us``: their medians, the run-to-run spread).
The time is that of ``control(x, t, trajectory)``: reference lookup and controller together.

Run: ``python benchmarks/bench_quad.py``; writes benchmarks/results/bench_quad.json.
"""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import no_options, write  # noqa: E402
from quad import DFBC, TRAJECTORIES, QuadDynamics, QuadParams  # noqa: E402
from quad.controllers import make_controller  # noqa: E402
from quad.nmpc import NMPC  # noqa: E402


def closed_loop(control, steps=300, repeats=5):
    """``repeats`` closed loops of ``steps`` steps: the median over all steps, and each loop's median (this
    shared machine's noise moves a single loop's median by up to ±25 %: the spread says how much it did)."""
    P = QuadParams()
    dyn = QuadDynamics(P)
    traj = TRAJECTORIES["hor_loop"]
    times, medians = [], []
    for _ in range(repeats):
        if hasattr(control, "__self__") and hasattr(control.__self__, "reset"):
            control.__self__.reset()
        x = traj.initial_state(P)
        loop = []
        for k in range(steps):
            t0 = time.perf_counter()
            u = control(x, k * P.dt, traj)
            loop.append(time.perf_counter() - t0)
            x = dyn.step_numpy(x, u)
        times += loop
        medians.append(float(np.median(loop) * 1e6))
    t = np.array(times) * 1e6
    return {"median_us": float(np.median(t)), "p90_us": float(np.percentile(t, 90)), "max_us": float(t.max()),
            "loop_medians_us": medians, "steps": steps, "loops": repeats}


def main():
    no_options(__doc__)
    P = QuadParams()
    dfbc = DFBC(P)
    res = {"dfbc_numpy": closed_loop(lambda x, t, tr: dfbc.control(x, tr.reference(np.array(t))))}
    deployed = make_controller("dfbc", P)
    res["dfbc"] = closed_loop(deployed.control)
    res["dfbc"]["speedup_vs_numpy"] = res["dfbc_numpy"]["median_us"] / res["dfbc"]["median_us"]
    nmpc = NMPC(P)
    res["nmpc_rti_hpipm"] = closed_loop(nmpc.control)
    res["nmpc_rti_hpipm"]["target_median_us"] = 2000.0
    model = Path(__file__).resolve().parents[1] / "models" / "ngtc.pt"
    if model.exists():
        from quad.ngtc import load_ngtc, reference_features
        slow = load_ngtc(str(model), P, compiled=False)
        slow.reset()
        slow._reference = lambda tr, t: np.concatenate([tr.reference(np.array(t)), reference_features(tr, np.array(t))])
        res["ngtc_numpy"] = closed_loop(slow.control)
        ngtc = load_ngtc(str(model), P)
        ngtc.reset()
        res["ngtc"] = closed_loop(ngtc.control)
        res["ngtc"]["target_median_us"] = 100.0
        res["ngtc"]["speedup_vs_numpy"] = res["ngtc_numpy"]["median_us"] / res["ngtc"]["median_us"]
        # the same Q behind a low-pass on its surprise input (surprise_time_constant): the filter runs in the core
        from quad.ngtc import DeployedNGTC, checkpoint_wiring, load_q
        q, meta = load_q(str(model))
        scale, attenuate, symmetric, _ = checkpoint_wiring(meta)
        filtered = DeployedNGTC(q.to(torch.float64), P, scale, True, attenuate, symmetric, surprise_time_constant=0.05)
        res["ngtc_surprise_low_pass"] = closed_loop(filtered.control)
        res["ngtc_surprise_low_pass"]["ratio_to_ngtc"] = res["ngtc_surprise_low_pass"]["median_us"] / res["ngtc"]["median_us"]
        # the same Q with a bound on the augmentation (a_q_radius): the projection runs in the generated-C command
        bounded = load_ngtc(str(model), P, a_q_radius=5.0)
        bounded.reset()
        res["ngtc_output_bound"] = closed_loop(bounded.control)
        res["ngtc_output_bound"]["ratio_to_ngtc"] = res["ngtc_output_bound"]["median_us"] / res["ngtc"]["median_us"]
    dyn = QuadDynamics(P)
    x, u = TRAJECTORIES["hor_loop"].initial_state(P), np.full(4, 2.0)
    t0 = time.perf_counter()
    for _ in range(2000):
        dyn.step_numpy(x, u)
    res["plant_step_numpy_us"] = (time.perf_counter() - t0) / 2000 * 1e6
    fast = dyn.compiled()
    t0 = time.perf_counter()
    for _ in range(2000):
        fast.step(x, u)
    res["plant_step_generated_c_us"] = (time.perf_counter() - t0) / 2000 * 1e6
    write("bench_quad", res)


if __name__ == "__main__":
    main()
