"""A generic trainer for losses over closed-loop rollouts: Adam, gradient clipping, progress bar,
checkpoints that ``verify.certify`` can read, resume, and torch.distributed data parallelism."""
from __future__ import annotations

import json
import math
import os
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Optional

import torch
from torch import nn

__all__ = ["TrainConfig", "Trainer", "CheckpointError", "ResumeMismatch", "UnreadableCheckpoint", "TrainingDiverged",
           "RUN_CONTROL_FIELDS",
           "config_changes", "check_resume", "process_rank_world", "sum_over_processes", "batch_share"]

# Config fields a resumed run may change: they say how long, how verbosely, where and on how many threads it runs,
# not what it trains.
RUN_CONTROL_FIELDS = frozenset({"iterations", "progress", "checkpoint_dir", "checkpoint_every", "log_every",
                                "threads", "teacher_cache"})


class CheckpointError(ValueError):
    """The checkpoint a run would resume cannot be resumed (one line: why)."""


class ResumeMismatch(CheckpointError):
    """A checkpoint was made with another config than the run that would resume it (one line, the fields)."""


class UnreadableCheckpoint(CheckpointError):
    """The file a run would resume is not a trainer checkpoint: truncated, corrupt, foreign, or refused because its
    pickle references code (nothing from it is executed)."""


class TrainingDiverged(FloatingPointError):
    """A training step gave a non-finite loss or gradient; nothing of that step was applied or written, and the
    checkpoints written before it are kept. ``iteration``: the step that failed."""

    def __init__(self, iteration: int):
        super().__init__(f"non-finite loss or gradient at iteration {iteration}")
        self.iteration = iteration


_CHECKPOINT_KEYS = ("model", "optimizer", "scheduler", "history", "iteration", "rng")


def _read_checkpoint(path: Path) -> dict:
    # ren.io's reader: weights_only, and one line for every way a file can fail to be plain data
    from ren.errors import RENFileError
    from ren.io import load_payload
    try:
        ck = load_payload(path)
    except RENFileError as exc:
        raise UnreadableCheckpoint(f"{exc}; delete it or train into a fresh checkpoint_dir") from None
    missing = [k for k in _CHECKPOINT_KEYS if k not in ck]
    if missing:
        raise UnreadableCheckpoint(f"{path}: not a trainer checkpoint (no {', '.join(missing)}); delete it or train "
                                   "into a fresh checkpoint_dir")
    return ck


def _plain(value):
    # tuples and lists, ints and floats as JSON sees them: a config read back from a checkpoint is equal to itself
    return json.loads(json.dumps(value, default=str))


def config_changes(recorded: dict, current: dict, defaults: Optional[dict] = None,
                   ignore=RUN_CONTROL_FIELDS) -> list:
    """``"field recorded → current"`` for every field outside ``ignore`` whose value differs.

    A field the record lacks (added to the config class after the checkpoint was written) counts only where its
    current value differs from its entry in ``defaults`` (the class default: what the older code did), or, with no
    ``defaults``, always. A field only the record has (since removed) is not compared: nothing runs it now.

    Examples
    --------
    >>> config_changes({"lr": 1e-3, "iterations": 10}, {"lr": 5e-4, "iterations": 20, "new": 0}, {"new": 0})
    ['lr 0.001 → 0.0005']
    """
    changes = []
    for name in sorted(set(current) - set(ignore)):
        now = _plain(current[name])
        if name in recorded:
            was = _plain(recorded[name])
        elif defaults is not None and name in defaults:
            was = _plain(defaults[name])
            if was == now:
                continue
            was = f"(absent; default {was})"
        else:
            was = "(absent)"
        if was != now:
            changes.append(f"{name} {was} → {now}")
    return changes


def check_resume(checkpoint: Path, train_config: dict, metadata_config: Optional[dict] = None,
                 metadata_defaults: Optional[dict] = None) -> bool:
    """Whether ``checkpoint`` exists to be resumed; :class:`ResumeMismatch` if it was made with another config,
    :class:`UnreadableCheckpoint` if it is not a trainer checkpoint.

    ``train_config`` is the :class:`TrainConfig` as a dict, ``metadata_config`` the caller's own config (the
    ``"config"`` entry of the trainer's metadata, e.g. a quad.train or quad.distill config) with its class defaults.
    Only :data:`RUN_CONTROL_FIELDS` may differ: a run resumed under another step size, dataset or teacher would
    continue one optimisation with another's state and be reported as the new config's result.
    """
    return _checked_checkpoint(checkpoint, train_config, metadata_config, metadata_defaults) is not None


def _checked_checkpoint(checkpoint, train_config, metadata_config=None, metadata_defaults=None) -> Optional[dict]:
    # check_resume's work, returning what it read: the trainer loads the checkpoint it checked, once
    checkpoint = Path(checkpoint)
    if not checkpoint.exists():
        return None
    ck = _read_checkpoint(checkpoint)
    changes = config_changes(ck.get("config", {}), train_config, asdict(TrainConfig()))
    if metadata_config is not None:
        changes += config_changes(ck.get("metadata", {}).get("config", {}), metadata_config, metadata_defaults)
    changes = list(dict.fromkeys(changes))   # a field both configs carry (lr, seed) is named once
    if changes:
        raise ResumeMismatch(f"{checkpoint} was made with another config ({'; '.join(changes)}); resume it with its "
                             "own config or train into a fresh checkpoint_dir")
    return ck


@dataclass
class TrainConfig:
    """Plain data; every field can come from a JSON/TOML config."""

    iterations: int = 200
    lr: float = 1e-3
    grad_clip: float = 1.0
    log_every: int = 10
    checkpoint_every: int = 50
    checkpoint_dir: Optional[str] = None
    seed: int = 0
    progress: bool = True
    lr_decay: float = 1.0  # multiplicative per iteration (1.0: constant)
    validate_every: int = 0  # 0: never; else run ``validate`` every that many iterations
    # exponential moving average of the parameters (0: off; e.g. 0.98 averages over ~50 iterations): when on, the
    # average is what is validated, kept as best.pt and saved as the model; the optimiser steps the raw iterate
    weight_average: float = 0.0
    weight_average_start: int = 0  # the iteration (of this config's count) at which the average starts


def process_rank_world() -> tuple:
    """``(rank, world size)`` of this process in the torch.distributed group (``torchrun``); ``(0, 1)`` outside one.

    Examples
    --------
    >>> process_rank_world()   # a plain process
    (0, 1)
    """
    d = torch.distributed
    if d.is_available() and d.is_initialized():
        return d.get_rank(), d.get_world_size()
    return 0, 1


def sum_over_processes(t: torch.Tensor) -> torch.Tensor:
    """``t`` summed element-wise over the processes of the torch.distributed group (a new tensor; a copy of ``t``
    outside a group). Every process of the group must call it, with tensors of one shape and dtype.

    Examples
    --------
    >>> sum_over_processes(torch.tensor([1.0, 2.0]))   # one process: the tensor itself
    tensor([1., 2.])
    """
    out = t.clone()
    if process_rank_world()[1] > 1:
        torch.distributed.all_reduce(out, op=torch.distributed.ReduceOp.SUM)
    return out


def batch_share(batch: int) -> tuple:
    """``(size, weight)``: this process's part of a batch of ``batch`` samples split over the torch.distributed group
    (sizes differing by one at most), and the factor that its mean loss is multiplied by so that the gradient the
    :class:`Trainer` averages over the processes is the gradient of the mean over the whole batch. ``(batch, 1.0)``
    in one process; ValueError if there are fewer samples than processes.

    Examples
    --------
    >>> batch_share(32)   # a plain process
    (32, 1.0)
    """
    rank, world = process_rank_world()
    if batch < world:
        raise ValueError(f"a batch of {batch} cannot be split over {world} processes")
    size = batch // world + (1 if rank < batch % world else 0)
    return size, world * size / batch


class Trainer:
    """Minimise ``loss_fn(iteration, generator) -> scalar`` over ``module``'s parameters.

    Checkpoints (``<dir>/latest.pt``) hold the iteration, model and optimiser state, the loss log,
    the RNG state and, for every REN inside ``module``, its ``ren.save`` payload under ``ren``, so
    ``python -m verify.certify <dir>/latest.pt`` certifies the operator being trained. If a
    checkpoint exists, training resumes from it. Under torch.distributed (``torchrun``), gradients
    are averaged across processes and only rank 0 logs and writes; ``latest.pt`` keeps every process's batch
    generator, so that a run resumed on as many processes gives each its own stream back.

    ``validate() -> float`` (lower is better), called every ``config.validate_every`` iterations
    and at the end, scores the module on held-out data; the score goes into the log and the
    best-scoring module is kept as ``<dir>/best.pt`` (same format as ``latest.pt``), so the
    model can be chosen on data the gradient never saw rather than on the last iterate.

    A checkpoint made with another config is not resumed (:class:`ResumeMismatch`); only the fields of
    :data:`RUN_CONTROL_FIELDS` (``iterations``, ``progress``, ...) may change between the runs.

    With ``config.weight_average`` = d > 0, the trainer keeps w̄ ← d·w̄ + (1 − d)·w over the parameters from
    iteration ``weight_average_start`` on (w̄ = w there), and the module is the average whenever it is validated or
    written: ``best.pt`` and the final model are averages (their ``ren`` payloads too, so ``verify.certify`` checks
    the average; a REN's direct parameters are free, so any average of them is certified by construction), while
    ``latest.pt`` also carries the raw iterate (``"raw_model"``) so that a resumed run continues the same
    optimisation. After :meth:`train` the module holds the average.
    """

    def __init__(self, module: nn.Module, loss_fn: Callable, config: TrainConfig, metadata: Optional[dict] = None,
                 validate: Optional[Callable[[], float]] = None, config_defaults: Optional[dict] = None):
        self.module, self.loss_fn, self.cfg = module, loss_fn, config
        self.metadata = metadata or {}
        self.config_defaults = config_defaults   # the class defaults of metadata["config"] (check_resume)
        self.validate = validate
        self.best_validation = math.inf
        self.best_iteration = None
        self.opt = torch.optim.Adam(module.parameters(), lr=config.lr)
        self.sched = torch.optim.lr_scheduler.ExponentialLR(self.opt, gamma=config.lr_decay)
        self.history: list = []
        self.iteration = 0
        self.gen = torch.Generator().manual_seed(config.seed + 7919 * self.rank)
        if not 0.0 <= config.weight_average < 1.0:
            raise ValueError(f"weight_average must lie in [0, 1), got {config.weight_average}")
        self.average: Optional[dict] = None   # name → averaged float parameter, once the average has started

    @property
    def rank(self) -> int:
        return process_rank_world()[0]

    @property
    def world(self) -> int:
        return process_rank_world()[1]

    def _path(self) -> Optional[Path]:
        return Path(self.cfg.checkpoint_dir) / "latest.pt" if self.cfg.checkpoint_dir else None

    def _generator_states(self) -> list:
        """Every process's batch generator state, in rank order (a collective under torchrun: all processes call it)."""
        mine = self.gen.get_state()
        if self.world == 1:
            return [mine]
        states = [torch.empty_like(mine) for _ in range(self.world)]
        torch.distributed.all_gather(states, mine)
        return states

    def state(self, generators: Optional[list] = None) -> dict:
        """The checkpoint's content; ``generators``: every process's generator state (:meth:`_generator_states`),
        kept so that a resumed run under torchrun gives each process its own stream back."""
        from ren import REN
        from ren.io import payload
        def weights():
            return {k: v.detach().cpu().clone() for k, v in self.module.state_dict().items()}

        raw = weights() if self.average is not None else None   # the iterate the optimiser continues from
        with self._averaged():
            rens = {name or "root": payload(m) for name, m in self.module.named_modules() if isinstance(m, REN)}
            model = weights()
        out = {"kind": "ngtc-training-checkpoint", "iteration": self.iteration, "model": model,
               "optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(),
               "history": self.history, "rng": self.gen.get_state(), "config": asdict(self.cfg),
               "metadata": self.metadata, "ren": rens,
               "best_validation": self.best_validation, "best_iteration": self.best_iteration}
        if self.average is not None:
            out["raw_model"] = raw
            out["weight_average"] = {k: v.detach().cpu().clone() for k, v in self.average.items()}
        if generators is not None and len(generators) > 1:
            out["rng_per_process"] = generators
        return out

    def _update_average(self):
        if not self.cfg.weight_average or self.iteration < self.cfg.weight_average_start:
            return
        with torch.no_grad():
            if self.average is None:
                self.average = {n: p.detach().clone() for n, p in self.module.named_parameters()}
                return
            d = self.cfg.weight_average
            for n, p in self.module.named_parameters():
                self.average[n].mul_(d).add_(p.detach(), alpha=1.0 - d)

    def _load_parameters(self, values: dict):
        with torch.no_grad():
            for n, p in self.module.named_parameters():
                p.copy_(values[n])

    @contextmanager
    def _averaged(self):
        """Context in which the module holds the weight average (a no-op while there is none)."""
        if self.average is None:
            yield
            return
        saved = {n: p.detach().clone() for n, p in self.module.named_parameters()}
        self._load_parameters(self.average)
        try:
            yield
        finally:
            self._load_parameters(saved)

    def save(self, path: Optional[Path] = None, write_history: bool = True,
             generators: Optional[list] = None) -> Optional[Path]:
        path = path or self._path()
        if path is None or self.rank != 0:
            return None
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        torch.save(self.state(generators), tmp)
        os.replace(tmp, path)  # never leave a half-written checkpoint
        if write_history:
            (path.parent / "history.json").write_text(json.dumps(self.history))
        return path

    def resume(self) -> bool:
        """Load ``latest.pt`` if there is one, checked as :func:`check_resume` checks it (:class:`ResumeMismatch` if
        it was made with another config than this trainer's, outside :data:`RUN_CONTROL_FIELDS`;
        :class:`UnreadableCheckpoint` if it is not a trainer checkpoint) and read once."""
        path = self._path()
        ck = None if path is None else _checked_checkpoint(path, asdict(self.cfg), self.metadata.get("config"),
                                                           self.config_defaults)
        if ck is None:
            return False
        self._check_ren_configs(path, ck.get("ren", {}))
        self.module.load_state_dict(ck.get("raw_model", ck["model"]))
        self.average = ({k: v.clone() for k, v in ck["weight_average"].items()} if "weight_average" in ck else None)
        self.opt.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        self.history = list(ck["history"])
        self.iteration = int(ck["iteration"])
        per_process = ck.get("rng_per_process")
        if per_process is not None and len(per_process) == self.world:
            self.gen.set_state(per_process[self.rank])
        elif self.rank == 0:
            self.gen.set_state(ck["rng"])
        else:   # a checkpoint of another process count: a stream of this process's own, never rank 0's again
            self.gen.manual_seed(self.cfg.seed + 7919 * self.rank + 1_000_003 * self.iteration)
        self.best_validation = float(ck.get("best_validation", math.inf))
        self.best_iteration = ck.get("best_iteration")
        return True

    def _check_ren_configs(self, path, recorded: dict):
        """:class:`ResumeMismatch` where a REN of the module is configured otherwise than the checkpoint's (another
        γ, rate, activation): its direct parameters would load, and mean another model under this configuration.
        A field the checkpoint's REN lacks (added to the class since) is not compared."""
        from ren import REN
        changes = []
        for name, m in self.module.named_modules():
            was = recorded.get(name or "root", {}).get("config") if isinstance(m, REN) else None
            if was is not None:
                now = m.config()
                changes += [f"{name or 'root'}: {c}" for c in config_changes(was, now, now, ignore=())]
        if changes:
            raise ResumeMismatch(f"{path} holds a REN configured otherwise ({'; '.join(changes)}); resume it with "
                                 "its own configuration or train into a fresh checkpoint_dir")

    def _run_validation(self):
        """Score the module; log it; keep ``best.pt`` when it improves (rank 0 writes)."""
        was_training = self.module.training
        self.module.eval()
        with torch.no_grad(), self._averaged():
            score = float(self.validate())
        self.module.train(was_training)
        if self.history and self.history[-1]["iteration"] == self.iteration:
            self.history[-1]["validation"] = score
        else:
            self.history.append({"iteration": self.iteration, "validation": score})
        if math.isfinite(score) and score < self.best_validation:
            self.best_validation, self.best_iteration = score, self.iteration
            path = self._path()
            if path is not None:
                self.save(path.parent / "best.pt", write_history=False)
        return score

    def _average_gradients(self):
        if self.world == 1:
            return
        for p in self.module.parameters():
            if p.grad is not None:
                torch.distributed.all_reduce(p.grad, op=torch.distributed.ReduceOp.SUM)
                p.grad /= self.world

    def train(self) -> list:
        """Run until ``config.iterations``; returns the log (one dict per logged iteration)."""
        self.resume()
        if self.average is None:   # a start at the current iteration (0 for a fresh run) averages from here
            self._update_average()
        bar = None
        if self.cfg.progress and self.rank == 0:
            try:
                from tqdm import tqdm
                bar = tqdm(total=self.cfg.iterations, initial=self.iteration, desc="train", leave=False)
            except ImportError:  # pragma: no cover
                bar = None
        t_start = time.perf_counter()
        while self.iteration < self.cfg.iterations:
            self.opt.zero_grad(set_to_none=True)
            loss = self.loss_fn(self.iteration, self.gen)
            loss.backward()
            self._average_gradients()
            gnorm = float(nn.utils.clip_grad_norm_(self.module.parameters(), self.cfg.grad_clip))
            # the mean over the processes' batches: the log is the whole step's, and a non-finite loss stops all
            loss_value = float(sum_over_processes(loss.detach().double().reshape(1))[0]) / self.world
            if not math.isfinite(loss_value) or not math.isfinite(gnorm):
                raise TrainingDiverged(self.iteration)
            self.opt.step()
            self.sched.step()
            self.iteration += 1
            self._update_average()
            validating = (self.validate is not None and self.cfg.validate_every
                          and self.iteration % self.cfg.validate_every == 0)
            if self.iteration % self.cfg.log_every == 0 or self.iteration == self.cfg.iterations or validating:
                self.history.append({"iteration": self.iteration, "loss": loss_value, "grad_norm": gnorm,
                                     "wall_s": time.perf_counter() - t_start})
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss_value:.4g}")
            if validating:
                score = self._run_validation()
                if bar is not None:
                    bar.set_postfix(loss=f"{loss_value:.4g}", val=f"{score:.4g}")
            if self.cfg.checkpoint_every and self.iteration % self.cfg.checkpoint_every == 0:
                self.save(generators=self._generator_states())
        if bar is not None:
            bar.close()
        if self.validate is not None and not any(h["iteration"] == self.iteration and "validation" in h
                                                 for h in self.history):
            self._run_validation()
        self.save(generators=self._generator_states())
        if self.average is not None:   # the trained module a caller goes on with is the average, as saved
            self._load_parameters(self.average)
        return self.history
