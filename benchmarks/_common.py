"""Shared helpers of the hand-run benchmarks: timing, machine description, JSON output."""
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

RESULTS = Path(__file__).parent / "results"


def machine() -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "torch": torch.__version__, "threads": torch.get_num_threads()}


def time_calls(fn, repeat: int, warmup: int = 5) -> dict:
    """Median / p10 / p90 of ``repeat`` calls in microseconds."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e6)
    samples.sort()
    return {"median_us": statistics.median(samples), "p10_us": samples[len(samples) // 10],
            "p90_us": samples[(9 * len(samples)) // 10], "calls": repeat}


def quick_run(doc: str) -> bool:
    """The command line of a benchmark whose only option is ``--quick`` (one repeat instead of three); also sets
    one torch thread, as every benchmark here measures."""
    from verify._cli import ArgumentParser
    ap = ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one repeat instead of three")
    quick = ap.parse_args().quick
    torch.set_num_threads(1)
    return quick


def no_options(doc: str) -> None:
    """The command line of a benchmark without options: ``--help`` describes it, and anything else given is refused
    in one line (a mistyped ``--quick`` must not start a full run that overwrites the committed JSON); also sets
    one torch thread."""
    from verify._cli import ArgumentParser
    ArgumentParser(description=doc.splitlines()[0]).parse_args()
    torch.set_num_threads(1)


def write(name: str, data: dict) -> Path:
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    data = {"machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M"), **data}
    path.write_text(json.dumps(data, indent=2))
    print(json.dumps(data, indent=2))
    return path
