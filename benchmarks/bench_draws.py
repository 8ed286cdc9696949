"""Drawing the training references: the rejection samplers (``quad.trajectories.lissajous``, ``random_loop``) with
their screen — candidates evaluated 16 at a time on every 40th grid row, the whole grid only for one that passes —
against a plain scan that evaluates every candidate on the whole grid, interleaved in one run, with the ratio.

Workload: V's draw (``configs/ngtc_distill_V.json``, the shipped model's config when this was written: 192 training references — 72 Lissajous, 72
feasible loops, 48 loops beyond the rotor limit — and 64 validation references), as each ``quad.train`` start draws
it. Both variants must draw the same references (checked). Also: one ``required_thrusts`` call (the whole 10 s
grid) and one screen of 16 candidates, in microseconds.

Run: ``python benchmarks/bench_draws.py [--quick]``; writes benchmarks/results/bench_draws.json.
"""
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import quick_run, time_calls, write  # noqa: E402
import quad.trajectories as trajectories  # noqa: E402
from quad.distill import load_distill_config  # noqa: E402
from quad.params import QuadParams  # noqa: E402
from quad.train import VALIDATION_SEED_OFFSET, _draw_references, read_config  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "ngtc_distill_V.json"


def _plain_scan(candidates, params, low, high):
    return next((t for t in candidates if low <= trajectories.feasibility_ratio(t, params) <= high), None)


def _draw(cfg, params):
    tcfg = cfg.train_config()
    return (_draw_references(tcfg, params, cfg.references, offset=0)
            + _draw_references(tcfg, params, cfg.validation, offset=VALIDATION_SEED_OFFSET))


def main():
    quick = quick_run(__doc__)
    params = QuadParams()
    cfg = load_distill_config(read_config(str(CONFIG)), str(CONFIG))
    screened = trajectories._first_within
    variants = {"screened": screened, "plain_scan": _plain_scan}
    times = {v: [] for v in variants}
    draws = {}
    for _ in range(1 if quick else 2):
        for name, scan in variants.items():
            trajectories._first_within = scan
            try:
                t0 = time.perf_counter()
                draws[name] = _draw(cfg, params)
                times[name].append(time.perf_counter() - t0)
            finally:
                trajectories._first_within = screened
    same = draws["screened"] == draws["plain_scan"]
    med = {v: statistics.median(t) for v, t in times.items()}
    lemniscate = trajectories.TRAJECTORIES["lemniscate_inf"]
    batch = [trajectories.lissajous(i, params) for i in range(16)]
    rows = np.arange(3, 1998, trajectories.SCREEN_STRIDE)
    write("bench_draws", {
        "workload": f"{CONFIG.name}: {cfg.references} training + {cfg.validation} validation references",
        "screened_s": med["screened"], "plain_scan_s": med["plain_scan"], "ratio": med["screened"] / med["plain_scan"],
        "repeats": len(times["screened"]), "same_references": same,
        "required_thrusts_10s": time_calls(lambda: trajectories.required_thrusts(lemniscate, params), 50),
        "screen_16_candidates": time_calls(lambda: trajectories._thrusts_at_rows(batch, params, trajectories.RATIO_DT, True, rows), 50)})
    if not same:
        sys.exit("the two variants drew different references")


if __name__ == "__main__":
    main()
