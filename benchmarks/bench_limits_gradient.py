"""The gain's ascent in ``contraction.certificate_limits``: its gradient through the peak frequency only, or the grid.

The lower end of γ maximises the H∞ norm of the lifted slope-switching model over the slopes by gradient ascent; the
norm is the largest σ̄ of the frequency response on a grid of 65 points. Until 2026-12-25 the gradient was taken
through every grid point (``switching_gain(..., gradient_through="grid")``, kept for this); now the grid is
evaluated without a graph and only the response at the maximising point is differentiated — the same gradient, as
the max routes it to that point alone.
Measured on the shipped Q and the 16 random RENs of ``bench_limits.py``: ``certificate_limits`` both ways, the order
alternated by model (torch's threads as ``verify.certify`` has them; the machine is shared: compare ratios), the
floors found and their largest relative difference.

Run: ``python benchmarks/bench_limits_gradient.py``; writes benchmarks/results/limits_gradient.json.
"""
import functools
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks._common import write  # noqa: E402
from benchmarks.bench_limits import SHIPPED, random_models  # noqa: E402
from contraction import limits  # noqa: E402


def _run(M, previous: bool):
    shipped = limits._Slopes.switching_gain
    if previous:
        limits._Slopes.switching_gain = functools.partialmethod(shipped, gradient_through="grid")
    try:
        t0 = time.perf_counter()
        res = limits.certificate_limits(M)
        return time.perf_counter() - t0, res
    finally:
        limits._Slopes.switching_gain = shipped


def _relative(a, b):
    if a is None or b is None:
        return None if a is b else float("inf")
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def main():
    from verify._cli import ArgumentParser
    from verify.loading import load_model
    ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    models = [("shipped Q", load_model(SHIPPED).matrices)] + [(name, M) for name, _, _, M in random_models()]
    rows = []
    for i, (name, M) in enumerate(models):
        out = {}
        for previous in ((False, True) if i % 2 == 0 else (True, False)):
            out["previous" if previous else "shipped"] = _run(M, previous)
        (t_new, new), (t_old, old) = out["shipped"], out["previous"]
        row = {"model": name, "shipped_s": round(t_new, 3), "previous_s": round(t_old, 3), "ratio": t_new / t_old,
               "gain_lower": [new.gain_lower, old.gain_lower], "rate_lower": [new.rate_lower, old.rate_lower],
               "gain_relative_difference": _relative(new.gain_lower, old.gain_lower),
               "rate_relative_difference": _relative(new.rate_lower, old.rate_lower)}
        rows.append(row)
        print(row, flush=True)
    random_ratios = [r["ratio"] for r in rows[1:]]
    summary = {"shipped_ratio": rows[0]["ratio"], "random_median_ratio": statistics.median(random_ratios),
               "random_ratio_range": [min(random_ratios), max(random_ratios)],
               "largest_gain_relative_difference": max(r["gain_relative_difference"] for r in rows),
               "largest_rate_relative_difference": max(r["rate_relative_difference"] for r in rows)}
    print(summary, flush=True)
    write("limits_gradient", {"models": rows, "summary": summary})


if __name__ == "__main__":
    main()
