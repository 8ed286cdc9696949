"""Did ``make reproduce`` reproduce? Regenerated results against the committed ones, number by number.

``python -m quad.compare_results [--against REV] [--old DIR] [--new results] [--tolerance 1e-6]`` reads every JSON
file under ``--new`` (default ``results/``) and the same file at git revision ``REV`` (default ``HEAD``: what was
committed) or under ``--old DIR``, walks both trees, and compares each leaf: numbers by their relative difference
|a − b| / max(|a|, |b|), everything else by equality. Measurements of the machine are left out: keys ending in
``_us``, ``_ms`` or ``_s`` (times; except the settings :data:`SETTINGS_IN_SECONDS`) and the library versions
:data:`ENVIRONMENT_KEYS`. Markdown and plots are derived from the JSON and are not read; against git, files the
repository ignores (``results/demo/``, ``results/tmp/``: scratch output) are not either.

Prints one line per file (numbers compared, how many differ, the largest relative difference) and the leaves
beyond ``--tolerance``, each named by its path with the run it belongs to (controller, trajectory, mismatch).
Exit 0: every file within the tolerance; 1: some leaf beyond it, or a file or key only on one side; 2 with one
line: unusable input (no such directory or revision, a file that is not JSON). Loading reads JSON only.

Why a command and not ``git diff``: a regenerated result differs from the committed one in every timing and, on
another host, in the last bits of most numbers (README, *Benchmarks*: on 2026-12-23 the tables agreed to 2·10⁻⁷
relative, four long chains beyond); what a user needs is which numbers moved, and by how much.

Examples
--------
>>> old = {"runs": [{"controller": "dfbc", "trajectory": "hor_loop", "rmse": 0.2, "wall_s": 3.1}]}
>>> new = {"runs": [{"controller": "dfbc", "trajectory": "hor_loop", "rmse": 0.2000001, "wall_s": 2.0}]}
>>> report = compare_trees(old, new)
>>> report.compared, [(d.path, round(d.relative, 7)) for d in report.differences]
(1, [('runs[0]{dfbc, hor_loop}.rmse', 5e-07)])
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from verify._cli import ArgumentParser

__all__ = ["Difference", "FileReport", "compare_trees", "compare_directories", "is_machine_measurement",
           "ComparisonInputError", "main", "SETTINGS_IN_SECONDS", "ENVIRONMENT_KEYS"]

#: keys ending in ``_s`` that are settings of an experiment (compared), not measured times (left out)
SETTINGS_IN_SECONDS = frozenset({"knot_dt_s", "window_s"})
#: library versions recorded beside a certificate: facts of the environment, not results
ENVIRONMENT_KEYS = frozenset({"torch", "numpy", "scipy", "cvxpy"})
#: string-valued keys that name the run a list item is, for the reported path
_RUN_LABELS = ("controller", "trajectory", "mismatch", "name", "model")
_ONLY_ON_ONE_SIDE = math.inf


class ComparisonInputError(ValueError):
    """Unusable input: a missing directory or revision, a file that is not JSON."""


@dataclass(frozen=True)
class Difference:
    """One leaf that differs: ``relative`` is |a − b| / max(|a|, |b|) for numbers, inf for anything else
    (another string, another type, a key or file on one side only)."""
    path: str
    old: object
    new: object
    relative: float


@dataclass
class FileReport:
    """What one file's comparison found: ``compared`` numeric leaves, ``ignored`` machine measurements."""
    compared: int = 0
    ignored: int = 0
    differences: list = field(default_factory=list)

    def beyond(self, tolerance: float) -> list:
        return [d for d in self.differences if d.relative > tolerance]

    @property
    def largest(self) -> float:
        return max((d.relative for d in self.differences), default=0.0)


def is_machine_measurement(key: str) -> bool:
    """A time (``*_us``, ``*_ms``, ``*_s`` but the settings in :data:`SETTINGS_IN_SECONDS`) or a library version."""
    return key in ENVIRONMENT_KEYS or key.endswith(("_us", "_ms")) or (key.endswith("_s")
                                                                       and key not in SETTINGS_IN_SECONDS)


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _relative(a: float, b: float) -> float:
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    if math.isinf(a) or math.isinf(b) or math.isnan(a) or math.isnan(b):
        return math.inf
    return abs(a - b) / max(abs(a), abs(b))


def _label(item) -> str:
    if not isinstance(item, dict):
        return ""
    names = [str(item[k]) for k in _RUN_LABELS if isinstance(item.get(k), str)]
    return "{" + ", ".join(names) + "}" if names else ""


def compare_trees(old, new, report: FileReport | None = None, path: str = "") -> FileReport:
    """Compare two JSON trees leaf by leaf (see the module docstring); returns the :class:`FileReport`."""
    report = FileReport() if report is None else report
    if isinstance(old, dict) and isinstance(new, dict):
        for key in list(old) + [k for k in new if k not in old]:
            sub = f"{path}.{key}" if path else str(key)
            if is_machine_measurement(str(key)) and not isinstance(old.get(key, new.get(key)), (dict, list)):
                report.ignored += 1
            elif key not in new or key not in old:
                report.differences.append(Difference(sub, old.get(key, "(absent)"), new.get(key, "(absent)"),
                                                     _ONLY_ON_ONE_SIDE))
            else:
                compare_trees(old[key], new[key], report, sub)
    elif isinstance(old, list) and isinstance(new, list):
        if len(old) != len(new):
            report.differences.append(Difference(f"{path} (length)", len(old), len(new), _ONLY_ON_ONE_SIDE))
        for i, (a, b) in enumerate(zip(old, new)):
            compare_trees(a, b, report, f"{path}[{i}]{_label(a)}")
    elif _is_number(old) and _is_number(new):
        report.compared += 1
        rel = _relative(float(old), float(new))
        if rel > 0:
            report.differences.append(Difference(path, old, new, rel))
    elif type(old) is not type(new) or old != new:   # 0 == False in Python; a result that became a bool moved
        report.differences.append(Difference(path, old, new, _ONLY_ON_ONE_SIDE))
    return report


def _read_json(text: str, where: str):
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise ComparisonInputError(f"{where}: not JSON ({exc.__class__.__name__})") from None


def _git(repo, *args, **kw):
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, **kw)


def _committed_results(new_dir: Path, revision: str):
    """``(names, read)`` for the JSON files at git ``revision`` under the folder ``new_dir`` is in the repository:
    names relative to ``new_dir`` (files the repository's ignore rules exclude left out, as the new side's are)."""
    top = _git(new_dir, "rev-parse", "--show-toplevel")
    if top.returncode != 0:
        raise ComparisonInputError(f"{new_dir}: not inside a git repository (give --old DIR)")
    repo = Path(top.stdout.strip())
    if _git(repo, "rev-parse", "--verify", "--quiet", f"{revision}^{{commit}}").returncode != 0:
        raise ComparisonInputError(f"{revision}: no such git revision in {repo}")
    try:
        prefix = new_dir.resolve().relative_to(repo.resolve()).as_posix()
    except ValueError:
        raise ComparisonInputError(f"{new_dir}: not inside the repository {repo}") from None
    listing = _git(repo, "ls-tree", "-r", "--name-only", revision, "--", "." if prefix == "." else prefix)
    names = {Path(n).relative_to(prefix).as_posix() if prefix != "." else n
             for n in listing.stdout.splitlines() if n.endswith(".json")}

    def read(name):
        shown = _git(repo, "show", f"{revision}:{Path(prefix, name).as_posix()}")
        return _read_json(shown.stdout, f"{revision}:{Path(prefix, name).as_posix()}")

    def ignored(new_names):   # scratch output (results/demo/, results/tmp/) is never committed
        paths = [Path(prefix, n).as_posix() for n in new_names]
        proc = _git(repo, "check-ignore", "--stdin", input="\n".join(paths) + "\n") if paths else None
        hits = set(proc.stdout.splitlines()) if proc is not None and proc.returncode in (0, 1) else set()
        return {n for n, p in zip(new_names, paths) if p in hits}

    return names, read, ignored


def _directory_results(old_dir: Path):
    """``(names, read, ignored)`` for the JSON files under ``old_dir``, as :func:`_committed_results`."""
    if not old_dir.is_dir():
        raise ComparisonInputError(_not_a_directory(old_dir))
    names = {p.relative_to(old_dir).as_posix() for p in old_dir.rglob("*.json")}
    return names, (lambda name: _read_file(old_dir / name)), (lambda new_names: set())


def _not_a_directory(path: Path) -> str:
    return f"{path}: {'not a directory' if path.exists() else 'no such directory'}"


def _read_file(path: Path):
    return _read_json(path.read_text(encoding="utf-8", errors="replace"), str(path))


def compare_directories(new_dir, old_dir=None, revision: str = "HEAD") -> dict:
    """``{file: FileReport}`` for every ``*.json`` under ``new_dir`` or on the other side: the same file under
    ``old_dir`` or, without it, at git ``revision`` of the repository holding ``new_dir`` (files git ignores, such
    as ``results/demo/``, left out). A file on one side only is one difference of relative size inf."""
    new_dir = Path(new_dir)
    if not new_dir.is_dir():
        raise ComparisonInputError(_not_a_directory(new_dir))
    old_names, read_old, ignored = (_directory_results(Path(old_dir)) if old_dir is not None
                                    else _committed_results(new_dir, revision))
    new_names = {p.relative_to(new_dir).as_posix() for p in new_dir.rglob("*.json")}
    new_names -= ignored(sorted(new_names))
    reports = {}
    for name in sorted(old_names | new_names):
        report = FileReport()
        if name not in old_names or name not in new_names:
            sides = ("(absent)", "(present)") if name in new_names else ("(present)", "(absent)")
            report.differences.append(Difference("(file)", *sides, _ONLY_ON_ONE_SIDE))
        else:
            compare_trees(read_old(name), _read_file(new_dir / name), report)
        reports[str(new_dir / name)] = report
    return reports


def _short(x) -> str:
    return f"{x:.6g}" if _is_number(x) else repr(x)[:40]


def main(argv=None) -> int:
    """The command ``python -m quad.compare_results``; returns its exit status (0 within, 1 beyond, 2 input)."""
    ap = ArgumentParser(prog="python -m quad.compare_results", description=__doc__.splitlines()[0])
    ap.add_argument("--new", default="results", help="the regenerated results (default results/)")
    ap.add_argument("--old", default=None, help="a directory of results to compare against, instead of git")
    ap.add_argument("--against", default="HEAD", help="the git revision to compare against (default HEAD)")
    ap.add_argument("--tolerance", type=float, default=1e-6, help="relative difference accepted (default 1e-6)")
    ap.add_argument("--show", type=int, default=5, help="leaves beyond the tolerance shown per file (default 5)")
    args = ap.parse_args(argv)
    try:
        if not (0 <= args.tolerance < math.inf) or args.show < 0:
            raise ComparisonInputError("need 0 ≤ --tolerance < inf and --show ≥ 0")
        reports = compare_directories(args.new, args.old, args.against)
    except (ComparisonInputError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not reports:
        print(f"error: {args.new}: no JSON results to compare", file=sys.stderr)
        return 2
    beyond_files, ignored = [], 0
    for name, rep in reports.items():
        ignored += rep.ignored
        beyond = sorted(rep.beyond(args.tolerance), key=lambda d: -d.relative)
        line = f"{name}: {rep.compared} numbers, {len(rep.differences)} differ"
        line += f", largest relative difference {rep.largest:.2g}" if rep.differences else ""
        print(line + (f"; {len(beyond)} beyond {args.tolerance:g}" if beyond else ""))
        for d in beyond[:args.show]:
            rel = "" if math.isinf(d.relative) else f" (relative {d.relative:.2g})"
            print(f"    {d.path}: {_short(d.new)}, was {_short(d.old)}{rel}")
        if len(beyond) > args.show:
            print(f"    … and {len(beyond) - args.show} more")
        if beyond:
            beyond_files.append(name)
    against = args.old or f"git {args.against}"
    print(f"{len(reports)} files against {against}: {len(reports) - len(beyond_files)} within {args.tolerance:g} "
          f"relative, {len(beyond_files)} beyond; {ignored} times and versions left out")
    return 1 if beyond_files else 0


if __name__ == "__main__":
    sys.exit(main())
