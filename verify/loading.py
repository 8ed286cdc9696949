"""Identify and load what a user hands to ``verify.certify``, without executing code from it.

Accepted: a REN file from :func:`ren.save`; a controller checkpoint (a dict of plain data) that
holds such a payload somewhere inside it; or an ``.npz`` of explicit matrices A, B1, B2, C1, D11,
D12, C2, D21, D22 (biases bx, bv, by and an ``activation`` name optional).
"""
from __future__ import annotations

import hashlib
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

__all__ = ["InputError", "LoadedModel", "load_model", "sha256_of"]

_MATS = ("A", "B1", "B2", "C1", "D11", "D12", "C2", "D21", "D22")
_BIASES = ("bx", "bv", "by")
_MAX_DIM = 20_000


class InputError(Exception):
    """Unusable input: the message is one line for the user."""


@dataclass
class LoadedModel:
    source: str                # 'ren', 'checkpoint', 'npz'
    description: str
    matrices: dict             # float64 explicit matrices (and biases)
    activation: str
    ren_model: object = None   # the REN, when the file carries its own certificate
    location: Optional[str] = None  # where in a checkpoint the REN was found

    @property
    def sizes(self) -> dict:
        M = self.matrices
        return {"input_dim": int(M["B2"].shape[1]), "state_dim": int(M["A"].shape[0]),
                "hidden_dim": int(M["D11"].shape[0]), "output_dim": int(M["C2"].shape[0])}


def sha256_of(path: Path) -> str:
    """Hex SHA-256 of the file at ``path``, read in 1 MiB chunks (the report names the exact bytes certified)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _is_npz(path: Path) -> bool:
    if path.suffix.lower() == ".npz":
        return True
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
        return bool(names) and all(n.endswith(".npy") for n in names)
    except (zipfile.BadZipFile, OSError):
        return False


def _load_npz(path: Path) -> LoadedModel:
    try:
        data = np.load(path, allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise InputError(f"{path}: refused: the .npz holds pickled objects; nothing from it was executed") from None
        raise InputError(f"{path}: not a readable .npz ({' '.join(str(exc).split())[:150]})") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npz (truncated or corrupt?): {' '.join(str(exc).split())[:150]}") from None
    with data:
        try:
            names = set(data.files)
            missing = [k for k in _MATS if k not in names]
            if missing:
                raise InputError(f"{path}: .npz lacks explicit matrices {', '.join(missing)} "
                                 f"(expected {', '.join(_MATS)})")
            arrays = {}
            for k in _MATS + _BIASES:
                if k in names:
                    a = data[k]
                    if a.dtype.kind not in "fiu":
                        raise InputError(f"{path}: {k} is not a real numeric array (dtype {a.dtype})")
                    arrays[k] = _exactly_float64(path, k, a)
            act = "tanh"
            if "activation" in names:
                a = data["activation"]
                if a.dtype.kind != "U" or a.size != 1:
                    raise InputError(f"{path}: activation must be a single string")
                act = str(a.reshape(()))
        except ValueError as exc:  # e.g. a pickled entry inside an otherwise valid archive
            raise InputError(f"{path}: refused entry ({' '.join(str(exc).split())[:150]}); nothing was executed") from None
        except (OSError, zipfile.BadZipFile, EOFError) as exc:
            raise InputError(f"{path}: truncated or corrupt .npz entry: {' '.join(str(exc).split())[:150]}") from None
    if act not in ("tanh", "relu", "identity"):
        raise InputError(f"{path}: unknown activation {act!r} (certificates cover slope-[0, 1] nonlinearities: tanh, relu, identity)")
    _check_shapes(path, arrays)
    return LoadedModel("npz", f"explicit model from {path.name}", arrays, act)


def _exactly_float64(path, name: str, a: np.ndarray) -> np.ndarray:
    """``a`` as float64, refused where that rounds an entry (a long double, an integer beyond 2⁵³): the
    certificate is of the float64 matrices, so they must be the file's own."""
    if a.dtype.kind == "f":
        with np.errstate(over="ignore"):
            b = a.astype(np.float64)
        exact = bool(np.all((b == a) | (np.isnan(a) & np.isnan(b))))      # NaN is refused later, by name
    else:
        b = a.astype(np.float64)
        limit = a.dtype.type(2 ** 53) if a.dtype.itemsize > 4 else None      # every 32-bit integer fits
        exact = limit is None or bool(np.all(a <= limit) and (a.dtype.kind == "u" or np.all(a >= -limit)))
    if not exact:
        raise InputError(f"{path}: {name} ({a.dtype}) has entries that float64 cannot hold exactly; "
                         f"certification is in float64, so save the matrices as float64")
    return b


def _check_shapes(path, M: dict) -> None:
    for k, a in M.items():
        want = 1 if k in _BIASES else 2
        if a.ndim != want:
            raise InputError(f"{path}: {k} must be {want}-dimensional, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"{path}: {k} contains NaN or Inf")
    n, q, m, p = M["A"].shape[0], M["D11"].shape[0], M["B2"].shape[1], M["C2"].shape[0]
    if n == q == m == p == 0:
        raise InputError(f"{path}: every matrix is empty (n = q = m = p = 0): there is no model to certify")
    if max(n, q, m, p) > _MAX_DIM:
        raise InputError(f"{path}: dimensions too large for certification ({n}, {q}, {m}, {p})")
    expected = {"A": (n, n), "B1": (n, q), "B2": (n, m), "C1": (q, n), "D11": (q, q), "D12": (q, m),
                "C2": (p, n), "D21": (p, q), "D22": (p, m), "bx": (n,), "bv": (q,), "by": (p,)}
    for k, a in M.items():
        if a.shape != expected[k]:
            raise InputError(f"{path}: {k} has shape {a.shape}, expected {expected[k]} "
                             f"(from n={n}, q={q}, m={m}, p={p})")
    for k in _BIASES:
        M.setdefault(k, np.zeros(expected[k][0]))


def _find_ren(obj, depth=0, where="") -> Optional[tuple]:
    from ren.io import FORMAT
    if isinstance(obj, dict):
        if obj.get("format") == FORMAT:
            return obj, where or "<top>"
        if depth < 4:
            for k, v in obj.items():
                if isinstance(v, dict):
                    found = _find_ren(v, depth + 1, f"{where}.{k}" if where else str(k))
                    if found:
                        return found
    return None


def load_model(path_str: str) -> LoadedModel:
    """Load ``path_str`` as a REN file, a checkpoint containing one, or an explicit ``.npz``."""
    import torch
    from ren.errors import RENConstructionError, RENFileError
    from ren.io import from_payload, load_payload
    path = Path(path_str)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a model file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: empty file")
    if _is_npz(path):
        return _load_npz(path)
    try:
        obj = load_payload(path)
    except RENFileError as exc:
        raise InputError(str(exc)) from None
    found = _find_ren(obj)
    # "end-to-end-policy" is quad.baselines.POLICY_KIND (verify/ does not import quad; a test ties the two)
    if found is None and isinstance(obj, dict) and obj.get("kind") == "end-to-end-policy":
        raise InputError(f"{path}: an end-to-end policy (quad.baselines), a network with no stability structure: "
                         "there is no certificate to check")
    if found is None:
        raise InputError(f"{path}: not a REN file, nor a checkpoint containing one (no '{'ngtc-ren'}' payload found)")
    payload, where = found
    try:
        model = from_payload(payload, str(path))
    except RENFileError as exc:
        raise InputError(str(exc)) from None
    try:
        with torch.no_grad():
            mats = model.explicit(torch.float64).numpy()
    except RENConstructionError as exc:
        raise InputError(f"{path}: {exc}") from None
    source = "ren" if where == "<top>" else "checkpoint"
    desc = f"{type(model).__name__} ({model.kind})" + ("" if source == "ren" else f" found at '{where}' in a checkpoint")
    return LoadedModel(source, desc, mats, model.activation, model, None if source == "ren" else where)
