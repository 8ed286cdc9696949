"""Checks a command runs on its output path before the work, so a long run never ends in a traceback there."""
from __future__ import annotations

from pathlib import Path

__all__ = ["check_writable"]


def check_writable(path, option: str = "--out") -> Path:
    """Create ``path``'s folder and probe that ``path`` can be written; ``OSError`` whose text is the command's one
    error line (``cannot write --out PATH: reason``, ``option`` naming the flag) if not.

    The probe opens the file for appending (and removes it again if it did not exist): ``os.access`` says yes to root
    on read-only or virtual file systems such as ``/proc``.

    Examples
    --------
    >>> import tempfile, os
    >>> d = tempfile.mkdtemp()
    >>> check_writable(os.path.join(d, "sub", "x.json")).name
    'x.json'
    >>> check_writable(d)          # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    OSError: cannot write --out ...: not a writable file path
    """
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.is_dir():
            raise OSError("not a writable file path")
        existed = out.exists()
        with out.open("a"):
            pass
        if not existed:
            out.unlink()
    except OSError as exc:
        raise OSError(f"cannot write {option} {path}: {exc.strerror or exc}") from None
    return out
