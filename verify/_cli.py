"""What the two commands share: unusable input or a failed check is one line on stderr and exit 2, never a
traceback and never a verdict from a half-run check; the report goes to ``--json`` when asked."""
from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path
from typing import Callable, NoReturn, Optional

__all__ = ["ArgumentParser", "run_check", "write_json"]


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are one line on stderr and exit 2.

    argparse prints the whole usage block before its error; for a user who mistyped a flag that block buries the
    line that says what was wrong, and a script reading stderr gets several lines for one fault. ``--help`` still
    prints the usage. Every command of the package (``verify``, ``quad``, the examples, the benchmarks) uses this
    class; subcommands inherit it.
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (--help lists the options)\n")


def run_check(work: Callable[[], dict], label: str, debug: bool = False) -> Optional[dict]:
    """``work()``'s report, or None after one line on stderr (``label``: what could not be checked).

    Floating-point warnings (overflow in a model near float64's limits) are not printed: every check treats a
    non-finite number as failed, and the report shows it, so they would only be lines of noise on stderr."""
    import numpy as np
    from .certify import _Unusable
    from .loading import InputError
    try:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return work()
    except (InputError, _Unusable) as exc:
        print(f"error: {exc}", file=sys.stderr)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
    except Exception as exc:
        if debug:
            raise
        print(f"error: could not check {label}: {type(exc).__name__}: {' '.join(str(exc).split())[:200]}",
              file=sys.stderr)
    return None


def _strict(obj):
    """``obj`` with every non-finite float replaced by None: strict JSON has no NaN or Infinity (Python writes
    them, and most other readers refuse the file)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


def write_json(path: Optional[str], report: dict, default=None) -> bool:
    """Write ``report`` to ``path`` (nothing when None) as strict JSON, non-finite numbers as null; False after
    one line on stderr if it cannot be written."""
    if path is None:
        return True
    try:
        plain = json.loads(json.dumps(report, default=default))     # numpy values to Python ones first
        Path(path).write_text(json.dumps(_strict(plain), indent=2, allow_nan=False))
    except OSError as exc:
        print(f"error: cannot write {path}: {exc.strerror}", file=sys.stderr)
        return False
    return True
