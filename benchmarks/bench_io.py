"""Reading checkpoints (``ren.io.load_payload``, the safe ``torch.load(weights_only=True)`` behind every loader):
the shipped NGTC checkpoint read for the first time (its bytes unpickled) against read again (the payload remembered
by its bytes, a deep copy handed out), and the whole validation of the shipped configs
(``configs/*.json``, which loads every teacher and start named there, ~850 reads of seventeen files) with the
remembered reads and with none. One CPU thread.

Run: ``python benchmarks/bench_io.py [--quick]``; writes benchmarks/results/bench_io.json.
"""
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import quick_run, time_calls, write  # noqa: E402
from ren import io as ren_io  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "ngtc.pt"


def _forget():
    with ren_io._PAYLOADS_LOCK:
        ren_io._PAYLOADS.clear()


def _validate_configs() -> int:
    from quad.distill import load_distill_config
    from quad.train import load_config
    count = 0
    for path in sorted((ROOT / "configs").glob("*.json")):
        raw = json.loads(path.read_text())
        if raw.get("method") == "distill":
            load_distill_config(raw, str(path))
        else:
            load_config(str(path))
        count += 1
    return count


def main():
    import os
    quick = quick_run(__doc__)
    os.chdir(ROOT)   # configs name their files relative to the repository root
    repeat = 20 if quick else 100

    def first_read():
        _forget()
        ren_io.load_payload(MODEL)

    first = time_calls(first_read, repeat)
    ren_io.load_payload(MODEL)
    again = time_calls(lambda: ren_io.load_payload(MODEL), repeat)
    budget = ren_io._PAYLOADS_BYTES
    times = {"remembered": [], "none": []}
    for _ in range(1 if quick else 3):
        for variant in times:   # interleaved: this machine is shared and noisy
            _forget()
            ren_io._PAYLOADS_BYTES = budget if variant == "remembered" else 0
            t0 = time.perf_counter()
            configs = _validate_configs()
            times[variant].append(time.perf_counter() - t0)
    ren_io._PAYLOADS_BYTES = budget
    med = {v: statistics.median(t) for v, t in times.items()}
    write("bench_io", {"checkpoint": str(MODEL.relative_to(ROOT)), "checkpoint_bytes": MODEL.stat().st_size,
                       "first_read": first, "remembered_read": again,
                       "ratio_remembered_to_first": again["median_us"] / first["median_us"],
                       "validate_configs": {"configs": configs, **{f"{v}_s": t for v, t in med.items()},
                                            "ratio": med["remembered"] / med["none"]}})


if __name__ == "__main__":
    main()
