"""REN speed at paper size (input 96, state 32, hidden 256, output 3), one CPU thread.

1. Single-sample step (the controller case): the compiled float64 stepper, and torch eager
   ``model.step`` with the explicit model cached; two instances in one batched kernel call (what
   NGTC's symmetric wiring steps), with its cost relative to one instance measured in the same run, and the
   same pair with float32 weights (not deployed: its time and its departure from float64 over 200 steps).
2. Training rollout, batch 256, 100 steps, forward + backward: compiled equilibrium with the
   implicit backward vs autograd through the unrolled sequential loop, measured in one run.
3. Batched equilibrium forward (the torch path's flights: a teacher flight of 192 references steps 384 rows with
   the symmetric wiring), float64 and float32, B = 1, 64, 384: the two-neuron kernel and the former row-wise one,
   interleaved in one run, with their ratio and their largest difference.

Run: ``python benchmarks/bench_ren.py [--quick]``; writes benchmarks/results/bench_ren.json.
"""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import ren  # noqa: E402
from ren.explicit import equilibrium_unrolled, explicit_rollout  # noqa: E402
from benchmarks._common import time_calls, write  # noqa: E402
from verify._cli import ArgumentParser  # noqa: E402

M, N, Q, P = 96, 32, 256, 3


def bench_step(model):
    E64 = model.explicit(torch.float64).detach()
    stepper = E64.stepper()
    x, u = np.zeros(N), np.random.default_rng(0).standard_normal(M)
    compiled = time_calls(lambda: stepper.step(x, u), repeat=5000)
    X, U = np.zeros((2, N)), np.random.default_rng(1).standard_normal((2, M))
    pair = time_calls(lambda: stepper.step_batch(X, U), repeat=5000)
    pair["relative_to_one_instance"] = pair["median_us"] / compiled["median_us"]
    # float32 weights (not deployed): what a step reads halves (616 -> 308 KiB at this size); the time, and how
    # far a 200-step rollout of two instances departs from the float64 stepper's
    s32 = E64.stepper(weights="float32")
    pair32 = time_calls(lambda: s32.step_batch(X, U), repeat=5000)
    pair32["relative_to_float64_pair"] = pair32["median_us"] / pair["median_us"]
    rng = np.random.default_rng(2)
    xa = xb = np.zeros((2, N))
    dev = size = 0.0
    for _ in range(200):
        uu = rng.standard_normal((2, M))
        xa, ya = stepper.step_batch(xa, uu)
        xb, yb = s32.step_batch(xb, uu)
        dev, size = max(dev, float(np.abs(yb - ya).max())), max(size, float(np.abs(ya).max()))
    pair32["rollout_max_output_deviation"] = dev
    pair32["rollout_max_output"] = size
    model.reset()
    ut = torch.randn(M)
    with torch.no_grad():
        eager = time_calls(lambda: model.step(ut), repeat=2000)
    return {"compiled_numpy_stepper": compiled, "compiled_numpy_stepper_two_instances": pair,
            "compiled_numpy_stepper_two_instances_float32_weights": pair32, "torch_eager_step": eager, "target_us": 50.0,
            "kernel": ren.kernel_available()}


def bench_training(model, batch, steps, repeats):
    u = torch.randn(batch, steps, M)
    target = torch.randn(batch, steps, P)

    def run(solver):
        model.zero_grad(set_to_none=True)
        E = model.explicit(torch.float32)
        y, _ = explicit_rollout(E, None, u, solver=solver)
        loss = ((y - target) ** 2).mean()
        loss.backward()
        return loss.item()

    out = {}
    for name, solver in (("compiled_implicit_backward", None), ("autograd_unrolled_loop", equilibrium_unrolled)):
        run(solver)  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            run(solver)
            times.append(time.perf_counter() - t0)
        out[name] = {"median_s": float(np.median(times)), "runs": repeats}
    out["speedup"] = out["autograd_unrolled_loop"]["median_s"] / out["compiled_implicit_backward"]["median_s"]
    out["target_speedup"] = 10.0
    return out


def bench_equilibrium(repeat):
    from ren._kernel import load_kernel
    from ren.explicit import _eq_forward, _ptr
    lib = load_kernel()
    if lib is None:
        return {"kernel": False}
    out = {}
    for dtype, suffix in ((torch.float64, "f64"), (torch.float32, "f32")):
        rowwise_fn = getattr(lib, "ren_eq_forward_rowwise_" + suffix)
        for batch in (1, 64, 384):
            g = torch.Generator().manual_seed(batch)
            D = (0.1 * torch.tril(torch.randn(Q, Q, generator=g, dtype=dtype), -1)).contiguous()
            b = torch.randn(batch, Q, generator=g, dtype=dtype)
            w_row = torch.empty_like(b)

            def rowwise():
                rowwise_fn(batch, Q, _ptr(D), _ptr(b), _ptr(w_row), 0)

            def two_neuron():
                return _eq_forward(b, D, "tanh")
            t_two, t_row = [], []
            for _ in range(5):   # interleaved, so both see the same load
                t_two.append(time_calls(two_neuron, repeat=repeat)["median_us"])
                t_row.append(time_calls(rowwise, repeat=repeat)["median_us"])
            rowwise()
            out[f"{suffix}_b{batch}"] = {"two_neuron_us": float(np.median(t_two)), "rowwise_us": float(np.median(t_row)),
                                         "ratio": float(np.median(t_two) / np.median(t_row)),
                                         "max_abs_difference": float((two_neuron() - w_row).abs().max())}
    return out


def main():
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = ren.LipschitzREN(M, N, Q, P, gamma=1.0, seed=0)
    step = bench_step(model)
    train = bench_training(model, batch=256, steps=100, repeats=1 if args.quick else 3)
    eq = bench_equilibrium(repeat=20 if args.quick else 100)
    write("bench_ren", {"sizes": {"input": M, "state": N, "hidden": Q, "output": P},
                        "single_step": step, "training_rollout_b256_t100": train, "equilibrium_forward_q256": eq})


if __name__ == "__main__":
    main()
