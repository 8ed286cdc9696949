"""CasADi functions as fast single-instance numpy callables: generated C compiled with the system
C compiler (cached outside the repository), called through CasADi's buffer interface.

The expressions come from the same Python code as the numpy and torch paths (``quad._xp.Sym``
traces :mod:`quad.dfbc`; :mod:`quad.dynamics` is written on components), so there is one
implementation of each idea and generated C is only a faster way to evaluate it. Without a
compiler (or with ``NGTC_NO_CODEGEN=1``) the same functions run in CasADi's SX virtual machine.

Cache: ``$NGTC_CACHE_DIR`` or ``~/.cache/ngtc``, one folder per hash of the generated source.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

__all__ = ["cache_dir", "compile_casadi", "FastFunction", "write_chunk", "compile_stage", "BatchedGradientFunction",
           "cached_gradient_function"]


def cache_dir(kind: str) -> Path:
    """Where compiled code of ``kind`` (e.g. ``"dfbc"``) is cached: ``$NGTC_CACHE_DIR/kind``, default
    ``~/.cache/ngtc/kind`` — outside the repository, so a clean clone builds once per machine."""
    root = os.environ.get("NGTC_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "ngtc")
    return Path(root) / kind


def compile_casadi(fun, kind: str = "codegen", flags: Sequence[str] = ("-O2",)):
    """``fun`` (casadi.Function) as an external function from generated, compiled C; ``(fun, False)``
    if no C compiler is found, code generation is disabled or compilation fails.

    Returns ``(function, compiled: bool)``.
    """
    import casadi as ca
    cc = shutil.which(os.environ.get("CC", "gcc"))
    if cc is None or os.environ.get("NGTC_NO_CODEGEN") == "1":
        return fun, False
    name = fun.name()
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            fun.generate(f"{name}.c", {"with_header": False})
            src_text = Path(f"{name}.c").read_text()
        finally:
            os.chdir(cwd)
    key = hashlib.sha256((src_text + ca.__version__ + " ".join(flags)).encode()).hexdigest()[:16]
    target = cache_dir(kind) / key / f"{name}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        src = target.parent / f"{name}.c"
        src.write_text(src_text)
        tmp_so = target.parent / f".{name}.{os.getpid()}.so"
        proc = subprocess.run([cc, *flags, "-fPIC", "-shared", str(src), "-o", str(tmp_so)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            return fun, False
        os.replace(tmp_so, target)  # atomic: concurrent builders never see a partial library
    return ca.external(name, str(target)), True


class FastFunction:
    """A CasADi function with dense vector inputs and outputs as ``f(*arrays) -> tuple of arrays``.

    Calls go through ``Function.buffer`` (about 1 µs of overhead, against tens of µs for a call
    with DM conversion). Outputs are fresh copies. ``compiled`` says whether generated C runs.
    """

    def __init__(self, fun, kind: str = "codegen", compile: bool = True):
        import casadi as ca
        outs = [ca.densify(o) for o in fun.call(fun.sx_in())] if fun.is_a("SXFunction") else None
        if outs is not None:
            fun = ca.Function(fun.name(), fun.sx_in(), outs, fun.name_in(), fun.name_out())
        self.fun, self.compiled = compile_casadi(fun, kind) if compile else (fun, False)
        self._in = [np.zeros(self.fun.nnz_in(i)) for i in range(self.fun.n_in())]
        self._out = [np.zeros(self.fun.nnz_out(i)) for i in range(self.fun.n_out())]
        self._buf, self._trigger = self.fun.buffer()
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            self._buf.set_res(i, memoryview(a))

    def __call__(self, *args):
        for dst, src in zip(self._in, args):
            dst[:] = src   # (n,) or (1, n): assignment drops a leading unit axis
        self._trigger()
        return tuple(o.copy() for o in self._out)

    def input_array(self, i: int) -> np.ndarray:
        """The float64 array input ``i`` is read from (size ``nnz_in(i)``): write into it, then :meth:`trigger`."""
        return self._in[i]

    def output_array(self, i: int) -> np.ndarray:
        """The float64 array output ``i`` is written into by :meth:`trigger` (overwritten by the next one)."""
        return self._out[i]

    def trigger(self):
        """Evaluate on the bound input arrays into the bound output arrays (:meth:`bind_input`,
        :meth:`bind_output`), no copies."""
        self._trigger()

    def bind_input(self, i: int, array: np.ndarray):
        """Read input ``i`` from ``array`` (contiguous float64 of the input's size) from now on — e.g. another
        function's output or an array several functions share."""
        self._in[i] = self._bind(array, self.fun.nnz_in(i), f"input {i}")
        self._buf.set_arg(i, memoryview(self._in[i]))

    def bind_output(self, i: int, array: np.ndarray):
        """Write output ``i`` into ``array`` (contiguous float64 of the output's size) from now on."""
        self._out[i] = self._bind(array, self.fun.nnz_out(i), f"output {i}")
        self._buf.set_res(i, memoryview(self._out[i]))

    @staticmethod
    def _bind(array, size, what):
        if not (isinstance(array, np.ndarray) and array.dtype == np.float64 and array.flags.c_contiguous
                and array.size == size):
            raise ValueError(f"{what}: a contiguous float64 array of {size} values is needed")
        return array.reshape(-1)   # a view: the caller's memory


def write_chunk(fn: FastFunction, columns: Sequence[np.ndarray], start: int, count: int, chunk: int) -> None:
    """Rows ``start`` … ``start + count`` of each (n, size) float64 column — or its one (1, size) row, which every row
    shares — written straight into the inputs of ``fn``, a function mapped over ``chunk`` rows; a short chunk is
    padded with its first row. No concatenation and no copies: a small batch's step otherwise spends more time
    around the generated C than in it (``benchmarks/bench_flight.py``)."""
    n = columns[0].shape[0]
    for i, c in enumerate(columns):
        # CasADi is column-major: the (size × chunk) input, one column per row, is a C-ordered (chunk, size) block
        block = fn.input_array(i).reshape(chunk, c.shape[1])
        if c.shape[0] == n:
            block[:count] = c[start:start + count]
            block[count:] = c[start]
        elif c.shape[0] == 1:
            block[:] = c[0]
        else:
            raise ValueError(f"an input of {c.shape[0]} rows for {n}: {n} rows or one shared row")


def compile_stage(fn, sizes: Sequence[int], name: str) -> FastFunction:
    """``fn`` (array function of single-instance rows, written on :mod:`quad._xp` operations) traced with
    :class:`quad._xp.Sym` inputs of ``sizes`` and compiled: the stage compiler of
    :meth:`youla.YoulaController.deploy`. Returns a :class:`FastFunction` ``f(*rows) -> (output,)``."""
    import casadi as ca

    from ._xp import Sym
    inputs = [ca.SX.sym(f"in{i}", int(n)) for i, n in enumerate(sizes)]
    out = fn(*[Sym(v) for v in inputs])
    return FastFunction(ca.Function(name, inputs, [Sym._raw(out)]), "stage")


class BatchedGradientFunction:
    """A single-instance CasADi SX function y = f(in_1, …, in_k) evaluated on torch batches through generated C,
    with its exact vector-Jacobian product (reverse mode of the same expression, also generated C) as the
    backward: what a training rollout needs of the plant and the base controller, without torch's per-operation
    overhead (hundreds of small operations per step, forward and backward; ``benchmarks/bench_train.py``).

    ``wrt``: the inputs a gradient may flow to (the others are data: references, disturbances, parameters).
    Both functions are mapped over ``chunk`` rows (a loop in the C; a batch of any size is padded with its first
    row). Evaluation is in float64; a float32 batch is converted in and rounded once on the way out.
    ``compiled`` is False without a C compiler; callers then keep their torch path.

    >>> import casadi as ca
    >>> x, k = ca.SX.sym("x", 2), ca.SX.sym("k", 1)
    >>> f = BatchedGradientFunction(ca.Function("scaled_square", [x, k], [k * x * x]), wrt=(0,), kind="doctest")
    >>> xb = torch.tensor([[1.0, 2.0], [3.0, 4.0]], requires_grad=True)
    >>> y = f(xb, torch.tensor([[1.0], [0.5]])); y.sum().backward()
    >>> y.detach().tolist(), xb.grad.tolist()
    ([[1.0, 4.0], [4.5, 8.0]], [[2.0, 4.0], [3.0, 4.0]])
    """

    def __init__(self, fun, wrt: Sequence[int], kind: str, chunk: int = 16):
        import casadi as ca
        ins = fun.sx_in()
        y = fun.call(ins)[0]
        lam = ca.SX.sym("lam", y.numel())
        fwd = ca.Function(f"{fun.name()}_fwd", ins, [y])
        vjp = ca.Function(f"{fun.name()}_vjp", [*ins, lam], [ca.jtimes(y, ins[i], lam, True) for i in wrt])
        self.wrt, self.chunk = tuple(wrt), chunk
        self.in_sizes = [int(fun.nnz_in(i)) for i in range(fun.n_in())]
        self.out_size = int(y.numel())
        self.forward = FastFunction(fwd.map(chunk, "serial"), kind)
        self.compiled = self.forward.compiled
        self._vjp_map, self._kind, self._vjp = vjp.map(chunk, "serial"), kind, None

    @property
    def vjp(self) -> FastFunction:
        """The vector-Jacobian product, built on the first backward: a flight without gradient never pays for it
        (DFBC's is 1.2 MB of C, ~45 s of gcc, against ~9 s for its forward). Where it cannot be compiled it runs
        in CasADi's virtual machine — the same expression, slower — rather than fail a backward halfway."""
        if self._vjp is None:
            self._vjp = FastFunction(self._vjp_map, self._kind)
        return self._vjp

    def rows(self, fn: FastFunction, columns: Sequence[np.ndarray], out_sizes: Sequence[int]) -> list:
        """``fn`` on (n, size) float64 ``columns`` (a later one may be a (1, size) row that every row shares), chunk by
        chunk: (n, size) outputs."""
        n = columns[0].shape[0]
        outs = [np.empty((n, k)) for k in out_sizes]
        C = self.chunk
        for s0 in range(0, n, C):
            k = min(C, n - s0)
            write_chunk(fn, columns, s0, k, C)
            fn.trigger()
            for j, (o, size) in enumerate(zip(outs, out_sizes)):
                o[s0:s0 + k] = fn.output_array(j).reshape(C, size)[:k]
        return outs

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        """(B, size_i) tensors (one dtype; the first sets B; a later (1, size) or (size,) tensor is shared by every
        row) → (B, out)."""
        if torch.is_grad_enabled() and any(t.requires_grad for t in inputs):
            return _BatchedGradient.apply(self, *inputs)
        # no backward will read the inputs: views, not the copies the autograd function keeps
        cols = [t.detach().to(torch.float64).reshape(-1, size).numpy() for t, size in zip(inputs, self.in_sizes)]
        return torch.from_numpy(self.rows(self.forward, cols, (self.out_size,))[0]).to(inputs[0].dtype)


_GRADIENT_FUNCTIONS: dict = {}   # key → BatchedGradientFunction, or None where it cannot be built


def cached_gradient_function(key, build, wrt: Sequence[int], kind: str):
    """The :class:`BatchedGradientFunction` of ``build()`` (a casadi.Function), built once per hashable ``key``;
    None — remembered, so a rollout does not retry at every step — without CasADi or a C compiler, or if building
    fails: the caller then keeps its torch path."""
    if key not in _GRADIENT_FUNCTIONS:
        _GRADIENT_FUNCTIONS[key] = None
        try:
            fn = BatchedGradientFunction(build(), wrt=wrt, kind=kind)
            _GRADIENT_FUNCTIONS[key] = fn if fn.compiled else None
        except Exception:   # noqa: BLE001 -- any failure to build leaves the torch path
            pass
    return _GRADIENT_FUNCTIONS[key]


class _BatchedGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, spec, *inputs):
        n = inputs[0].reshape(-1, spec.in_sizes[0]).shape[0]   # the first input sets the batch (0 rows allowed)
        # copies, not views of the inputs' storage: the backward must see the values of this call even if a caller
        # later writes into those tensors (torch's version counter does not guard numpy views)
        cols = [np.array(np.broadcast_to(t.detach().to(torch.float64).reshape(-1, size).numpy(), (n, size)), copy=True)
                for t, size in zip(inputs, spec.in_sizes)]
        ctx.spec, ctx.columns = spec, cols
        ctx.dtypes, ctx.shapes = [t.dtype for t in inputs], [t.shape for t in inputs]
        return torch.from_numpy(spec.rows(spec.forward, cols, (spec.out_size,))[0]).to(inputs[0].dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        spec = ctx.spec
        lam = grad.to(torch.float64).contiguous().numpy()
        adjoints = spec.rows(spec.vjp, [*ctx.columns, lam], [spec.in_sizes[i] for i in spec.wrt])
        grads = [None] * len(ctx.columns)
        for i, adj in zip(spec.wrt, adjoints):
            if ctx.needs_input_grad[1 + i]:   # a shared row's gradient is the sum over the rows it served
                shape = ctx.shapes[i]
                adj = adj if adj.shape[0] == (shape[0] if len(shape) == 2 else 1) else adj.sum(axis=0, keepdims=True)
                grads[i] = torch.from_numpy(np.ascontiguousarray(adj)).reshape(shape).to(ctx.dtypes[i])
        return (None, *grads)
