"""The shipped model's whole lineage, from a fresh REN, as one resumable command.

    python -m quad.chain [--out runs/chain] [--workers 2] [--dry-run]

``models/ngtc.pt`` is the last of fifteen ``python -m quad.train`` runs (:data:`STEPS`): the paper's two APG
stages, two specialists trained from the APG model, and eleven distillations whose teachers and starting points
are earlier products. Each step's config is the shipped one in ``configs/`` with every ``models/NAME`` it reads
(``init_from``, ``teachers`` and the entries naming one of them, ``mirror:`` teachers included) rewritten to the chain's own
product ``OUT/models/NAME`` — so the chain never reads a shipped checkpoint, and a config that names a file no
earlier step makes is refused before anything runs. The order comes from those reads: a step starts when the
files it reads exist, up to ``--workers`` steps at a time (the two specialists and the distillations F and H are
independent of each other; the rest is one line).

Resuming: each step trains in ``OUT/runs/STEP`` and ``quad.train`` resumes there from ``latest.pt``; a step whose
product ``OUT/models/NAME`` exists is done. Re-running the command after an interruption therefore continues where
it stopped. ``OUT/chain.json`` records, per step, the wall time of each attempt, the iteration of the checkpoint
taken and a digest of the config that made it; ``OUT/logs/STEP.log`` is the step's own output. A product that the
record says another step made, or whose step's config has changed since, is refused before anything runs
(:func:`stale_products`), so a chain resumed after :data:`STEPS` changed never takes an old file as a new step's.
(A step still in progress resumes from its ``latest.pt`` as ``quad.train`` does, which refuses a checkpoint made
with another config: :func:`youla.check_resume`.) The products
keep the shipped file names (the configs name them), even where the chain's best iteration differs from the one
in the name.

Compare the result with the shipped model on the held-out draws with ``python -m quad.selection
OUT/models/ngtc.pt`` (the selection rule, the shipped model as incumbent) and on Table II with ``python -m
quad.evaluate --controllers dfbc,ngtc,ngtc:OUT/models/ngtc.pt ...``; a chain from scratch is not expected to reproduce the shipped weights
bit for bit (the steps are long chaotic closed-loop optimisations, and the shipped ones ran over several code
versions), only the recipe.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from verify._cli import ArgumentParser

__all__ = ["Step", "STEPS", "chain_configs", "stale_products", "run_chain", "main", "ChainError"]


@dataclass(frozen=True)
class Step:
    """One link of the chain.

    Attributes
    ----------
    name : str
        Short name; the step trains in ``OUT/runs/<name>`` and logs to ``OUT/logs/<name>.log``.
    config : str
        The shipped config (``configs/…``) it runs.
    product : str
        The file name under ``models/`` that later configs read and this step writes.
    take : str
        ``"best"`` (the held-out / validation best, ``best.pt``) or ``"latest"`` (the snapshot at ``iterations``).
    iterations : int or None
        ``--iterations`` for ``quad.train`` (a snapshot part-way through the config's budget), or None.
    """

    name: str
    config: str
    product: str
    take: str = "best"
    iterations: Optional[int] = None


STEPS: Sequence[Step] = (
    Step("stage1", "configs/ngtc_drag_lr1.json", "ngtc_stage1.pt"),
    Step("apg", "configs/ngtc.json", "ngtc_apg.pt"),
    # the two specialists are snapshots, not validation bests: their validation is on the trainer's feasible-heavy
    # draw, and what they were kept for is the loops beyond the rotor limit (docs/ngtc_experiments.md)
    Step("L1", "configs/ngtc_long_L1.json", "ngtc_long_L1_it80.pt", take="latest", iterations=80),
    Step("W2", "configs/ngtc_gamma_W2.json", "ngtc_gamma_W2_it150.pt", take="latest", iterations=150),
    Step("F", "configs/ngtc_distill_F.json", "ngtc_distill_F_it1800.pt"),
    Step("H", "configs/ngtc_distill_H.json", "ngtc_distill_H_it1500.pt"),
    Step("J", "configs/ngtc_distill_J.json", "ngtc_distill_J_it1400.pt"),
    Step("R", "configs/ngtc_distill_R.json", "ngtc_distill_R_it500.pt"),
    Step("V", "configs/ngtc_distill_V.json", "ngtc_distill_V_it200.pt"),
    # the copy teacher's line (a shrunk copy of each loop beyond the rotor limit as teacher): A is the snapshot at
    # 200 of 400, O the one at 100 (its budget); the shipped model starts from V and splits the references
    # between V and O
    Step("copy_A", "configs/ngtc_distill_copy_A.json", "ngtc_distill_copy_A_it200.pt", take="latest", iterations=200),
    Step("copy_F", "configs/ngtc_distill_copy_F.json", "ngtc_distill_copy_F_it300.pt"),
    Step("copy_O", "configs/ngtc_distill_copy_O.json", "ngtc_distill_copy_O_it100.pt", take="latest", iterations=100),
    # split_OV10 repeats the split from split_OV2, split_OV2 itself the teacher within the limit, with a lighter
    # weight beyond it and half the step size; the shipped model repeats it from split_OV10 on 768 references
    Step("split_OV2", "configs/ngtc_distill_split_OV2.json", "ngtc_distill_split_OV2_it200.pt"),
    Step("split_OV10", "configs/ngtc_distill_split_OV10.json", "ngtc_distill_split_OV10_it100.pt"),
    Step("split_OV18", "configs/ngtc_distill_split_OV18.json", "ngtc.pt"),
)

# every config entry that may name a checkpoint; the teacher-valued ones must be rewritten as ``teachers`` is, or a
# config naming one of them would no longer find it among its teachers
_PATH_KEYS = ("init_from", "teachers", "infeasible_teacher", "infeasible_fallback", "eight_teacher")
_REPOSITORY = Path(__file__).resolve().parent.parent
_MODELS = "models/"


class ChainError(ValueError):
    """The chain cannot run as configured (a config reads a file no earlier step makes, or a step failed)."""


def _split(entry: str):
    """(prefix, file) of a config entry that names a checkpoint, by quad.distill's teacher grammar, else None:
    ``"mirror:PATH"`` → ("mirror:", PATH); the named teachers (``zero``, ``nmpc``, ``copy``), ``eight_teacher``'s
    ``choice`` and "" are no files."""
    from .distill import COPY_TEACHER, EIGHT_CHOICE, MIRROR_PREFIX, NMPC_TEACHER, ZERO_TEACHER
    if not isinstance(entry, str) or entry in ("", ZERO_TEACHER, NMPC_TEACHER, COPY_TEACHER, EIGHT_CHOICE):
        return None
    prefix = MIRROR_PREFIX if entry.startswith(MIRROR_PREFIX) else ""
    return prefix, entry[len(prefix):]


def _entries(raw: dict, key: str) -> list:
    value = raw.get(key)
    return value if isinstance(value, list) else [value]


def _reads(raw: dict) -> List[str]:
    """The checkpoint files a config reads (the entries of :data:`_PATH_KEYS`)."""
    return [split[1] for key in _PATH_KEYS for entry in _entries(raw, key) if (split := _split(entry))]


def _rewrite(entry, products: Dict[str, Path]):
    split = _split(entry)
    return split[0] + str(products[split[1]]) if split and split[1] in products else entry


def chain_configs(out: Path, steps: Sequence[Step] = STEPS, root: Optional[Path] = None) -> Dict[str, dict]:
    """Each step's config with its reads rewritten to the chain's products and its checkpoints under ``out``.

    ``root``: the folder the steps' ``config`` paths are relative to (default: this repository).

    Raises :class:`ChainError` when a config reads a file that no *earlier* step produces — the chain would
    otherwise quietly start from a shipped checkpoint.

    Examples
    --------
    >>> from pathlib import Path
    >>> cfgs = chain_configs(Path("runs/chain"))
    >>> cfgs["apg"]["init_from"]
    'runs/chain/models/ngtc_stage1.pt'
    >>> cfgs["V"]["teachers"][6]
    'mirror:runs/chain/models/ngtc_apg.pt'
    """
    root = _REPOSITORY if root is None else Path(root)
    products: Dict[str, Path] = {}
    configs = {}
    for step in steps:
        raw = json.loads((root / step.config).read_text())
        foreign = [p for p in _reads(raw) if p not in products]
        if foreign:
            raise ChainError(f"step {step.name} ({step.config}) reads {', '.join(foreign)}, which no earlier step "
                             f"of the chain produces")
        for key in _PATH_KEYS:
            if isinstance(raw.get(key), list):
                raw[key] = [_rewrite(entry, products) for entry in raw[key]]
            elif key in raw:
                raw[key] = _rewrite(raw[key], products)
        raw["checkpoint_dir"] = str(out / "runs" / step.name)
        raw.pop("teacher_cache", None)   # nothing from outside the chain, cached flights included
        configs[step.name] = raw
        products[_MODELS + step.product] = out / "models" / step.product
    return configs


def _record(out: Path) -> dict:
    """The chain's record, or an empty one where there is none yet. A record that exists but cannot be read is
    refused (:class:`ChainError`): without it the stale-product check could not tell whose products are there."""
    path = out / "chain.json"
    if not path.exists():
        return {"steps": {}}
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ChainError(f"{path}: unreadable record ({type(exc).__name__}); restore it, or move {out} aside to start "
                         "the chain afresh") from None
    if not (isinstance(record, dict) and isinstance(record.get("steps", {}), dict)
            and all(isinstance(e, dict) for e in record.get("steps", {}).values())):
        raise ChainError(f"{path}: not a chain record (expected {{\"steps\": {{STEP: {{...}}}}}}); restore it, or "
                         f"move {out} aside to start the chain afresh")
    record.setdefault("steps", {})
    return record


def _save_record(out: Path, record: dict):
    tmp = out / "chain.json.tmp"
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, out / "chain.json")


def _checkpoint_summary(path: Path, take: str) -> dict:
    """The product's iteration and, for a best checkpoint, its validation score [m] (for the record; a snapshot
    carries the best score of its run so far, not its own, so it gets none)."""
    import torch
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        out = {"iteration": int(ckpt["iteration"])}
        score = ckpt.get("best_validation")
        if take == "best" and score is not None and math.isfinite(float(score)):
            out["validation"] = float(score)
        return out
    except Exception:   # the record is informative only; the product itself was written by quad.train
        return {"iteration": None}


def _config_digest(config: dict) -> str:
    """SHA-256 of a step's rewritten config, without the checkpoint folder (which only says where ``--out`` is)."""
    kept = {k: v for k, v in config.items() if k != "checkpoint_dir"}
    return hashlib.sha256(json.dumps(kept, sort_keys=True).encode()).hexdigest()


def stale_products(out: Path, steps: Sequence[Step], configs: Dict[str, dict], record: dict) -> List[str]:
    """The existing products under ``out/models`` that the chain must not take as done, each with the reason.

    A product is stale when the record says another step made it (a file name moved from one step to another
    between versions of :data:`STEPS`: the old step's product would pass for the new step's), or when its step's
    config is not the one that made it (recorded as a digest since 2026-12-18; older records are not checked).
    """
    made_by = {Path(e["product"]).name: name for name, e in record.get("steps", {}).items() if e.get("product")}
    problems = []
    for step in steps:
        path = out / "models" / step.product
        if not path.exists():
            continue
        maker = made_by.get(step.product)
        if maker is not None and maker != step.name:
            problems.append(f"{path} was made by step {maker}, and step {step.name} now names that file as its "
                            "product")
            continue
        digest = record.get("steps", {}).get(step.name, {}).get("config_sha256")
        if digest is not None and digest != _config_digest(configs[step.name]):
            problems.append(f"step {step.name}'s config ({step.config}) changed since {path} was made")
    return problems


def run_chain(out: Path, workers: int = 2, steps: Sequence[Step] = STEPS, python: str = sys.executable,
              say=print, root: Optional[Path] = None) -> dict:
    """Run (or resume) the chain into ``out``; returns the record written to ``out/chain.json``.

    Each step is ``python -u -m quad.train --config OUT/configs/STEP.json [--iterations N]`` in its own process
    (one thread), at most ``workers`` at a time. Raises :class:`ChainError` when a step exits non-zero (the
    other running steps are stopped; they and it resume on the next call)."""
    configs = chain_configs(out, steps, root)
    for sub in ("configs", "models", "runs", "logs"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for step in steps:
        (out / "configs" / f"{step.name}.json").write_text(json.dumps(configs[step.name], indent=1))
    record = _record(out)
    stale = stale_products(out, steps, configs, record)
    if stale:
        raise ChainError("; ".join(stale) + " — move those products aside (and the steps' runs/ folders) to re-run "
                         "them, or use another --out")
    product = {s.name: out / "models" / s.product for s in steps}
    needs = {s.name: list(dict.fromkeys(_reads(configs[s.name]))) for s in steps}
    pending = [s for s in steps if not product[s.name].exists()]
    for s in steps:
        if product[s.name].exists():
            say(f"{s.name}: done ({product[s.name]})")
    running: Dict[str, tuple] = {}
    while pending or running:
        for s in list(pending):
            if len(running) >= workers:
                break
            if all(Path(p).exists() for p in needs[s.name]):
                cmd = [python, "-u", "-m", "quad.train", "--config", str(out / "configs" / f"{s.name}.json")]
                if s.iterations is not None:
                    cmd += ["--iterations", str(s.iterations)]
                log = open(out / "logs" / f"{s.name}.log", "a")
                env = dict(os.environ, OMP_NUM_THREADS="1")
                running[s.name] = (s, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env),
                                   time.time(), log)
                pending.remove(s)
                say(f"{s.name}: started ({s.config}{'' if s.iterations is None else f', to iteration {s.iterations}'})")
        if not running:
            raise ChainError("no step can start: " + ", ".join(s.name for s in pending))
        time.sleep(0.2)   # a finished step is seen within 0.2 s (at 2 s, a test's sixteen short steps waited ~30 s)
        for name, (s, proc, t0, log) in list(running.items()):
            if proc.poll() is None:
                continue
            log.close()
            del running[name]
            wall = time.time() - t0
            entry = record["steps"].setdefault(name, {"attempts_s": []})
            entry["attempts_s"].append(round(wall, 1))
            if proc.returncode != 0:
                _save_record(out, record)
                for _, other, _, olog in running.values():   # the rest resume on the next call
                    other.terminate()
                    other.wait()
                    olog.close()
                raise ChainError(f"step {name} failed (exit {proc.returncode}); see {out / 'logs' / (name + '.log')}")
            source = Path(configs[name]["checkpoint_dir"]) / ("best.pt" if s.take == "best" else "latest.pt")
            tmp = product[name].with_suffix(".tmp")
            shutil.copyfile(source, tmp)
            os.replace(tmp, product[name])
            entry.update(product=str(product[name]), taken=str(source), wall_s=round(sum(entry["attempts_s"]), 1),
                         config_sha256=_config_digest(configs[name]),
                         **_checkpoint_summary(product[name], s.take))
            _save_record(out, record)
            say(f"{name}: done in {wall / 60:.1f} min → {product[name]} (iteration {entry['iteration']})")
    record["total_step_s"] = round(sum(e.get("wall_s", 0.0) for e in record["steps"].values()), 1)
    _save_record(out, record)
    return record


def main(argv=None) -> int:
    """The command ``python -m quad.chain``; returns its exit status (0 done; 2 unusable input, a refused product
    or a failed step)."""
    ap = ArgumentParser(prog="python -m quad.chain", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/chain", help="folder for configs, runs, logs and products (default runs/chain)")
    ap.add_argument("--workers", type=int, default=2, help="steps run at once, one core each (default 2)")
    ap.add_argument("--dry-run", action="store_true",
                    help="list each step's rewritten reads and product; run and write nothing")
    args = ap.parse_args(argv)
    if args.workers < 1:
        print("error: --workers must be ≥ 1", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        if args.dry_run:
            configs = chain_configs(out)
            for step in STEPS:
                cfg = configs[step.name]
                reads = ", ".join(dict.fromkeys(_reads(cfg))) or "a fresh REN"
                snap = "" if step.iterations is None else f" at iteration {step.iterations}"
                print(f"{step.name:7s} {step.config:34s} reads {reads}; takes {step.take}{snap} → "
                      f"{out / 'models' / step.product}")
            return 0
        t0 = time.time()
        record = run_chain(out, args.workers)
    except (ChainError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"chain done: {out / 'models' / STEPS[-1].product}; step wall time {record['total_step_s'] / 3600:.2f} h "
          f"in all, this call {(time.time() - t0) / 3600:.2f} h")
    return 0


if __name__ == "__main__":
    sys.exit(main())
