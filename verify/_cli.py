"""What the two commands share: unusable input or a failed check is one line on stderr and exit 2, never a
traceback and never a verdict from a half-run check; the report goes to ``--json`` when asked."""
from __future__ import annotations

import argparse
import json
import sys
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
    """``work()``'s report, or None after one line on stderr (``label``: what could not be checked)."""
    from .certify import _Unusable
    from .loading import InputError
    try:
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


def write_json(path: Optional[str], report: dict, default=None) -> bool:
    """Write ``report`` to ``path`` (nothing when None); False after one line on stderr if it cannot be written."""
    if path is None:
        return True
    try:
        Path(path).write_text(json.dumps(report, indent=2, default=default))
    except OSError as exc:
        print(f"error: cannot write {path}: {exc.strerror}", file=sys.stderr)
        return False
    return True
