"""Build and load the compiled equilibrium kernel (``csrc/equilibrium.cpp``).

The kernel is plain C++ loaded with :mod:`ctypes`: it builds with g++ in about a second,
needs no torch headers, and is cached outside the repository, keyed by the sources, the
compiler flags and the CPU, under ``$NGTC_CACHE_DIR`` (default ``~/.cache/ngtc``). Its tanh
(``csrc/vtanh.cpp``) is built apart, with glibc's vector tanh (libmvec) where the build finds it
and with the kernel's own flags (scalar tanh) where it does not.
If no compiler is available the package falls back to a pure-torch implementation of the
same algorithm (correct, slower); ``NGTC_NO_KERNEL=1`` forces that fallback.
"""
from __future__ import annotations

import ctypes
import fcntl
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

__all__ = ["load_kernel", "kernel_available", "ACTIVATION_CODES"]

ACTIVATION_CODES = {"tanh": 0, "relu": 1, "identity": 2}

_SOURCE = Path(__file__).parent / "csrc" / "equilibrium.cpp"
_TANH_SOURCE = Path(__file__).parent / "csrc" / "vtanh.cpp"   # the activations' tanh loop, built on its own
_FLAGS = ["-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno"]
_TANH_FLAGS = ["-O3", "-march=native", "-std=c++17", "-fPIC", "-ffast-math", "-fopenmp-simd"]   # + libmvec
_lib = None
_tried = False


def _cpu_key() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
        flags = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    except OSError:
        flags = ""
    return platform.machine() + flags


def _cache_dir() -> Path:
    root = os.environ.get("NGTC_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "ngtc")
    return Path(root) / "kernels"


def _build(target: Path) -> None:
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set CXX or install g++)")
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        out, tanh_obj = Path(tmp) / target.name, Path(tmp) / "vtanh.o"
        # the tanh loop with libmvec's vector tanh where glibc has it (2.35+), else with the kernel's flags
        vector = subprocess.run([cxx, *_TANH_FLAGS, "-c", str(_TANH_SOURCE), "-o", str(tanh_obj)],
                                capture_output=True, text=True).returncode == 0
        proc = None
        if vector:
            proc = subprocess.run([cxx, *_FLAGS, str(_SOURCE), str(tanh_obj), "-lmvec", "-o", str(out)],
                                  capture_output=True, text=True)
        if proc is None or proc.returncode != 0:
            proc = subprocess.run([cxx, *_FLAGS, str(_SOURCE), str(_TANH_SOURCE), "-o", str(out)],
                                  capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"kernel build failed: {proc.stderr.strip()[:500]}")
        os.replace(out, target)  # atomic: concurrent processes never see a half-written library


def _declare(lib) -> None:
    i64, c_int, vp = ctypes.c_int64, ctypes.c_int, ctypes.c_void_p
    for name in ("ren_eq_forward_f64", "ren_eq_forward_f32", "ren_eq_forward_rowwise_f64", "ren_eq_forward_rowwise_f32"):
        getattr(lib, name).argtypes = [i64, i64, vp, vp, vp, c_int]
        getattr(lib, name).restype = None
    for name in ("ren_eq_backward_f64", "ren_eq_backward_f32"):
        getattr(lib, name).argtypes = [i64, i64, vp, vp, vp, vp, c_int]
        getattr(lib, name).restype = None
    for suffix in ("f64", "f32"):
        getattr(lib, "ren_packed_d11_size_" + suffix).argtypes = [i64]
        getattr(lib, "ren_packed_d11_size_" + suffix).restype = i64
        getattr(lib, "ren_pack_d11_" + suffix).argtypes = [i64, vp, vp]
        getattr(lib, "ren_pack_d11_" + suffix).restype = None
        getattr(lib, "ren_step_work_size_" + suffix).argtypes = [i64, i64, i64]
        getattr(lib, "ren_step_work_size_" + suffix).restype = i64
        getattr(lib, "ren_step_batch_packed_" + suffix).argtypes = [vp]
        getattr(lib, "ren_step_batch_packed_" + suffix).restype = None


def load_kernel():
    """Return the loaded kernel library, building it on first use; ``None`` if unavailable."""
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("NGTC_NO_KERNEL"):
        return None
    key = hashlib.sha256(_SOURCE.read_bytes() + _TANH_SOURCE.read_bytes() + " ".join(_FLAGS + _TANH_FLAGS).encode()
                         + _cpu_key().encode()).hexdigest()[:16]
    target = _cache_dir() / key / "libren_equilibrium.so"
    try:
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            with open(target.parent / ".lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                if not target.exists():
                    _build(target)
        lib = ctypes.CDLL(str(target))
        if lib.ren_kernel_abi_version() != 5:
            raise RuntimeError("stale kernel ABI")
        _declare(lib)
        _lib = lib
    except (OSError, RuntimeError) as exc:  # fall back, loudly once
        warnings.warn(f"compiled REN kernel unavailable ({exc}); using the pure-torch fallback", RuntimeWarning)
        _lib = None
    return _lib


def kernel_available() -> bool:
    """True when the compiled kernel is loaded (builds it if needed)."""
    return load_kernel() is not None
