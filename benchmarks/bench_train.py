"""One analytic-policy-gradient training iteration of NGTC (``quad.train``'s loss and its backward, float32, one
CPU thread): the plant and DFBC in torch, or through generated C with their reverse-mode products
(``QuadDynamics.use_generated_c``, ``DFBC.use_generated_c``; the plant alone in C as a third variant), interleaved
in one run, with the ratios.

Shapes: the APG model's recipe (``configs/ngtc.json``: batch 32, 1.5 s windows, drag randomised, truncate rule), the
same with batch 128, and a long-horizon iteration (``configs/ngtc_long_L1.json``'s shape: batch 8, the whole 10 s
from hover, 998 steps; one timed repeat, as its torch variant takes half a minute). The same random windows, disturbances and plant for every variant (one seed per repeat),
so the losses and gradients differ only by arithmetic: float64 in the generated C, rounded once, against float32
torch; their largest differences are reported. The first call builds (or loads from the cache) the C.

Run: ``python benchmarks/bench_train.py [--quick]``; writes benchmarks/results/bench_train.json.
"""
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import quick_run, write  # noqa: E402
from quad.dfbc import DFBC  # noqa: E402
from quad.dynamics import QuadDynamics  # noqa: E402
from quad.ngtc import NGTCController, make_q  # noqa: E402
from quad.params import QuadParams  # noqa: E402
from quad.train import NGTCTrainConfig, build_dataset, cost_targets, make_loss  # noqa: E402


def _iteration(loss_fn, q, seed: int):
    """Loss and flat gradient of one iteration with the windows of ``seed``."""
    q.zero_grad()
    loss = loss_fn(0, torch.Generator().manual_seed(seed))
    loss.backward()
    return float(loss), torch.cat([p.grad.reshape(-1) for p in q.parameters() if p.grad is not None])


def main():
    quick = quick_run(__doc__)
    params = QuadParams()
    out = {}
    for batch, horizon, repeats in ((32, 150, 1 if quick else 3), (128, 150, 1 if quick else 3), (8, 998, 1)):
        cfg = NGTCTrainConfig(batch=batch, horizon=horizon, dataset=64, validation=0, loop_fraction=0.5,
                              drag_scale_max=1.5, lost_rule="truncate")
        q = make_q(0, 1.0, torch.float32)
        ctrl = NGTCController(q, params, cfg.output_scale, cfg.attenuate)
        trajs, refs = build_dataset(cfg, params)
        loss_fn = make_loss(cfg, ctrl, trajs, refs, params, cost_targets(cfg, trajs, refs, params))
        variants = {"generated_c": (True, True), "plant_c_only": (True, False), "torch": (False, False)}
        times = {v: [] for v in variants}
        diff = {"loss": 0.0, "gradient_relative": 0.0}
        for rep in range(1 + repeats):   # repeat 0 is the warm-up
            res = {}
            for name, (plant_c, dfbc_c) in variants.items():
                QuadDynamics.use_generated_c, DFBC.use_generated_c = plant_c, dfbc_c
                t0 = time.perf_counter()
                res[name] = _iteration(loss_fn, q, seed=rep)
                if rep:
                    times[name].append(time.perf_counter() - t0)
            (lc, gc), (lt, gt) = res["generated_c"], res["torch"]
            diff["loss"] = max(diff["loss"], abs(lc - lt))
            diff["gradient_relative"] = max(diff["gradient_relative"], float((gc - gt).norm() / gt.norm()))
        QuadDynamics.use_generated_c = DFBC.use_generated_c = True
        med = {v: statistics.median(t) for v, t in times.items()}
        out[f"b{batch}_t{cfg.horizon}"] = {**{f"{v}_s": t for v, t in med.items()},
                                           "ratio": med["generated_c"] / med["torch"],
                                           "ratio_plant_c_only": med["plant_c_only"] / med["torch"],
                                           "max_loss_difference": diff["loss"],
                                           "max_gradient_relative_difference": diff["gradient_relative"]}
    write("bench_train", {"iteration": "loss + backward, float32, quad.train.make_loss", "shapes": out})


if __name__ == "__main__":
    main()
