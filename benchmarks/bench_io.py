"""Reading checkpoints (``ren.io.load_payload``, the safe ``torch.load(weights_only=True)`` behind every loader):
the shipped NGTC checkpoint read for the first time (its bytes unpickled) against read again (the payload remembered
by its bytes, a deep copy handed out), and the whole validation of the shipped configs
(``configs/*.json``, which loads every teacher and start named there, ~850 reads of seventeen files) with the
remembered reads and with none. Then building the shipped Q from its read payload (``ren.io.from_payload``): with
nothing drawn (``ren.direct._allocating_only``, since 2026-12-24) against the former build, a random initialisation
(a Cholesky factor of 544 × 544 for the long-memory scheme) then overwritten, interleaved. One CPU thread.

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
    build = _model_build(repeat)
    write("bench_io", {"checkpoint": str(MODEL.relative_to(ROOT)), "checkpoint_bytes": MODEL.stat().st_size,
                       "first_read": first, "remembered_read": again,
                       "ratio_remembered_to_first": again["median_us"] / first["median_us"],
                       "validate_configs": {"configs": configs, **{f"{v}_s": t for v, t in med.items()},
                                            "ratio": med["remembered"] / med["none"]},
                       "model_build": build})


def _model_build(repeat: int) -> dict:
    """``from_payload`` of the shipped Q's payload with nothing drawn, and as before 2026-12-24 (its initialisation
    drawn, then overwritten), interleaved; whether both give the same parameters."""
    import contextlib
    from unittest import mock
    import torch
    obj = ren_io.load_payload(MODEL)["ren"]["ren"]
    samples, models = {"allocated": [], "drawn": []}, {}
    for _ in range(repeat):
        for variant in samples:
            with (mock.patch.object(ren_io, "_allocating_only", contextlib.nullcontext) if variant == "drawn"
                  else contextlib.nullcontext()):
                t0 = time.perf_counter()
                models[variant] = ren_io.from_payload(obj)
                samples[variant].append((time.perf_counter() - t0) * 1e6)
    same = all(torch.equal(a, b) for a, b in zip(models["allocated"].parameters(), models["drawn"].parameters()))
    med = {v: statistics.median(t) for v, t in samples.items()}
    return {**{f"{v}_median_us": t for v, t in med.items()}, "ratio": med["allocated"] / med["drawn"],
            "same_parameters": same, "calls": repeat}


if __name__ == "__main__":
    main()
