"""Saving, loading and exporting RENs without executing code from files.

A REN file (``.pt``) is a torch archive holding only plain data::

    {"format": "ngtc-ren", "format_version": 1, "package_version": str,
     "config": {type, sizes, bounds, options}, "direct": {name: tensor}}

:func:`load` reads it with ``torch.load(weights_only=True)``, which refuses any pickle that
references code; the config is validated and the model rebuilt from its type name.
"""
from __future__ import annotations

import copy
import io
import math
import os
import pickle
import re
import threading
import warnings
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Union

import numpy as np
import torch

from .errors import RENConstructionError, RENFileError
from .direct import REN, _allocating_only

__all__ = ["save", "load", "load_payload", "export_explicit", "model_from_config", "REN_TYPES", "FORMAT", "payload",
           "from_payload"]

FORMAT = "ngtc-ren"
FORMAT_VERSION = 1


def _types():
    from .contracting import ContractingREN
    from .general import GeneralREN, PassiveREN
    from .lipschitz import LipschitzREN
    return {"contracting": ContractingREN, "lipschitz": LipschitzREN, "general": GeneralREN, "passive": PassiveREN}


REN_TYPES = ("contracting", "lipschitz", "general", "passive")

_COMMON = ("input_dim", "state_dim", "hidden_dim", "output_dim", "alpha_bar", "activation", "bias",
           "init", "polar", "zero_output_init", "eps")
_SPECIFIC = {"contracting": ("d22_zero",), "lipschitz": ("gamma", "d22_zero", "feedthrough_margin"),
             "general": ("Q", "S", "R", "d22_zero", "feedthrough_margin"),
             "passive": ("rho", "nu", "d22_zero", "feedthrough_margin")}


def _package_version() -> str:
    try:
        from importlib.metadata import version
        return version("ngtc")
    except Exception:  # not installed as a distribution (e.g. run from a checkout)
        return "0+unknown"


def payload(model: REN) -> dict:
    """The plain-data dictionary :func:`save` writes (config and direct tensors)."""
    if not isinstance(model, REN):
        raise TypeError(f"expected a REN, got {type(model).__name__}")
    direct = {name: p.detach().cpu().clone() for name, p in model.named_parameters(recurse=False)}
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "package_version": _package_version(),
            "config": model.config(), "direct": direct}


def save(model: REN, path: Union[str, os.PathLike]) -> None:
    """Write ``model`` to ``path`` (a ``.pt`` torch archive of plain data).

    Examples
    --------
    >>> import ren, tempfile, os
    >>> m = ren.ContractingREN(2, 3, 4, 1, seed=0)
    >>> f = os.path.join(tempfile.mkdtemp(), "m.pt")
    >>> ren.save(m, f)
    >>> ren.load(f).config() == m.config()
    True
    """
    torch.save(payload(model), path)


# Payloads already read, keyed by the file's bytes themselves (most recent last): the restricted unpickler takes 14 ms
# per 2 MB checkpoint, and validating the shipped configs reads the same seventeen files 850 times. A lookup is a
# dictionary's: the bytes' hash (0.8 ms for 2 MB here, against 4.3 ms for blake2b), then a full comparison — so only
# the very same bytes are ever answered from the record, whatever the file's name, size or time stamp (a tampered
# copy, a new checkpoint within one timestamp tick are read afresh). Callers get a deep copy and never share tensors.
# At most _PAYLOADS_BYTES of files are kept (the oldest go first; a larger file is not kept).
_PAYLOADS: "OrderedDict[bytes, object]" = OrderedDict()
_PAYLOADS_BYTES = 64 * 2 ** 20
_PAYLOADS_LOCK = threading.Lock()   # loads from several threads share the one record
_MISSING = object()


def _safe_torch_load(path) -> object:
    path = Path(path)
    if not path.exists():
        raise RENFileError(f"{path}: no such file")
    if path.is_dir():
        raise RENFileError(f"{path}: is a directory, not a file")
    if not path.is_file():   # a pipe or device would block the read or never end
        raise RENFileError(f"{path}: not a regular file")
    if not _looks_like_torch_file(path):   # before reading the whole of what may be a large foreign file
        raise RENFileError(f"{path}: not a torch file (neither a zip archive nor a pickle)")
    try:
        data = path.read_bytes()
    except (OSError, MemoryError) as exc:
        raise RENFileError(f"{path}: not a readable file: {_short(exc)}") from None
    with _PAYLOADS_LOCK:
        kept = _PAYLOADS.get(data, _MISSING)
        if kept is not _MISSING:
            _PAYLOADS.move_to_end(data)
    if kept is not _MISSING:
        return copy.deepcopy(kept)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch warns about pickle protocols on foreign files
            obj = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        text = str(exc)
        found = re.search(r"GLOBAL ([\w.]+)", text)
        if found:
            raise RENFileError(f"{path}: refused: the file's pickle references code ({found.group(1)}); "
                               "nothing from it was executed") from None
        if "Unsupported operand" in text or "weights_only" in text:
            raise RENFileError(f"{path}: refused: not a torch archive of plain data (a raw or foreign pickle, "
                               "or garbage); nothing from it was executed") from None
        raise RENFileError(f"{path}: not a readable torch file ({_short(exc)})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError, AttributeError,
            TypeError, KeyError, IndexError, MemoryError, UnicodeDecodeError) as exc:
        raise RENFileError(f"{path}: not a readable torch file (truncated or corrupt?): {_short(exc)}") from None
    if len(data) > _PAYLOADS_BYTES:
        return obj   # not kept, so nobody else holds it: no copy needed
    with _PAYLOADS_LOCK:
        _PAYLOADS[data] = obj
        while sum(len(kept) for kept in _PAYLOADS) > _PAYLOADS_BYTES:
            _PAYLOADS.popitem(last=False)
    return copy.deepcopy(obj)


def _looks_like_torch_file(path: Path) -> bool:
    """torch.save writes a zip archive (``PK``); its legacy format, a pickle (protocol ≥ 2 starts with 0x80).
    Anything else would reach the unpickler's first opcode and fail with a bare key such as ``KeyError: 101``."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(2)
    except OSError:
        return True  # the read that follows reports the I/O error in its own words
    return head == b"" or head[:2] == b"PK" or head[:1] == b"\x80"


def _short(exc) -> str:
    text = " ".join(str(exc).split())
    return text[:200]


def load_payload(path: Union[str, os.PathLike]) -> dict:
    """Read a file with ``torch.load(weights_only=True)`` and return the top-level dict.

    Raises :class:`RENFileError` for anything but a dict of plain data.
    """
    obj = _safe_torch_load(path)
    if not isinstance(obj, dict):
        raise RENFileError(f"{path}: expected a dictionary at the top level, got {type(obj).__name__}")
    return obj


def _finite(v) -> bool:
    """Whether a number read from a file is a finite float64 (a Python int may be too large for either)."""
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _check_config(cfg) -> dict:
    if not isinstance(cfg, dict):
        raise RENFileError("config is not a dictionary")
    kind = cfg.get("type")
    if not isinstance(kind, str) or kind not in _SPECIFIC:
        raise RENFileError(f"unknown model type {kind!r}; expected one of {', '.join(REN_TYPES)}")
    missing = [k for k in _COMMON + _SPECIFIC[kind] if k not in cfg]
    if missing:
        raise RENFileError(f"config lacks {', '.join(missing)}")
    # a field this reader does not know may be one that changes the model's function: refused, not ignored, so a
    # file is never certified as a model other than the one it describes
    unknown = sorted(str(k) for k in cfg if k not in ("type",) + _COMMON + _SPECIFIC[kind])
    if unknown:
        raise RENFileError(f"config has fields a {kind} REN does not have: {', '.join(unknown)}")
    for k in ("input_dim", "state_dim", "hidden_dim", "output_dim"):
        v = cfg[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < 0 or v > 1_000_000:
            raise RENFileError(f"config {k} must be a non-negative integer, got {v!r}")
    for k in ("alpha_bar", "eps") + tuple(k for k in ("gamma", "rho", "nu", "feedthrough_margin") if k in _SPECIFIC[kind]):
        v = cfg[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v):
            raise RENFileError(f"config {k} must be a finite number, got {v!r}")
    for k in ("bias", "polar", "zero_output_init", "d22_zero"):
        if not isinstance(cfg.get(k), bool):
            raise RENFileError(f"config {k} must be true or false, got {cfg.get(k)!r}")
    if not isinstance(cfg["activation"], str) or not isinstance(cfg["init"], str):
        raise RENFileError("config activation and init must be strings")
    return cfg


def model_from_config(cfg: dict, direct: dict, dtype=None) -> REN:
    """Rebuild a REN from a validated config and its direct tensors (shapes are checked)."""
    cfg = _check_config(cfg)
    if not isinstance(direct, dict) or not all(isinstance(v, torch.Tensor) for v in direct.values()):
        raise RENFileError("direct parameters must be a dictionary of tensors")
    kind = cfg["type"]
    kwargs = {k: cfg[k] for k in ("alpha_bar", "activation", "bias", "init", "polar", "zero_output_init", "eps")}
    for k in _SPECIFIC[kind]:
        kwargs[k] = cfg[k]
    first = next(iter(direct.values()), None)
    kwargs["dtype"] = dtype or (first.dtype if first is not None and first.is_floating_point() else torch.float32)
    if kwargs["dtype"] not in (torch.float32, torch.float64):
        raise RENFileError(f"direct parameters must be float32 or float64, got {kwargs['dtype']}")
    try:
        with _allocating_only():   # every parameter is overwritten below: nothing drawn, nothing discarded
            model = _types()[kind](cfg["input_dim"], cfg["state_dim"], cfg["hidden_dim"], cfg["output_dim"], **kwargs)
    except RENConstructionError as exc:
        raise RENFileError(f"config describes no valid REN: {exc}") from None
    expected = dict(model.named_parameters(recurse=False))
    if set(direct) != set(expected):
        extra, lacking = sorted(set(direct) - set(expected)), sorted(set(expected) - set(direct))
        raise RENFileError(f"direct parameters do not match a {kind} REN (unexpected: {extra}, missing: {lacking})")
    with torch.no_grad():
        for name, prm in expected.items():
            t = direct[name]
            if tuple(t.shape) != tuple(prm.shape):
                raise RENFileError(f"parameter {name} has shape {tuple(t.shape)}, expected {tuple(prm.shape)}")
            if not t.is_floating_point():
                raise RENFileError(f"parameter {name} is not floating point")
            if not torch.isfinite(t).all():
                raise RENFileError(f"parameter {name} contains NaN or Inf")
            cast = t.to(prm.dtype)
            # a float64 tensor in a float32 model would be rounded (or overflow to Inf): the model loaded, and
            # certified, would not be the one the file holds
            if cast.to(t.dtype).ne(t).any():
                raise RENFileError(f"parameter {name} ({str(t.dtype).removeprefix('torch.')}) does not fit the "
                                   f"model's {str(prm.dtype).removeprefix('torch.')} exactly (the dtype of its "
                                   f"first parameter); save every parameter in one dtype")
            prm.copy_(cast)
    return model


def from_payload(obj: dict, source: str = "file") -> REN:
    """Rebuild a REN from a dict read by :func:`load_payload`."""
    if obj.get("format") != FORMAT:
        raise RENFileError(f"{source}: not a REN file (format {obj.get('format')!r}, expected {FORMAT!r})")
    if obj.get("format_version") != FORMAT_VERSION:
        raise RENFileError(f"{source}: unsupported REN file version {obj.get('format_version')!r}")
    try:
        return model_from_config(obj.get("config"), obj.get("direct"))
    except RENFileError as exc:
        raise RENFileError(f"{source}: {exc}") from None      # the reader should know which file it was


def load(path: Union[str, os.PathLike]) -> REN:
    """Load a REN saved by :func:`save`. Never executes code from the file.

    Raises
    ------
    RENFileError
        Missing, truncated or corrupt file, an unsafe pickle, an unknown type, wrong shapes,
        NaN or Inf.
    """
    return from_payload(load_payload(path), str(path))


def export_explicit(model: REN, path: Union[str, os.PathLike]) -> None:
    """Write the explicit matrices (float64) to an ``.npz`` with the field names of
    :class:`ren.explicit.Explicit` and an ``activation`` entry; readable with ``allow_pickle=False``."""
    with torch.no_grad():
        mats = model.explicit(torch.float64).numpy()
    np.savez(path, **mats, activation=np.array(model.activation))
