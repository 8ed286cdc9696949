"""A generic trainer for losses over closed-loop rollouts: Adam, gradient clipping, progress bar,
checkpoints that ``verify.certify`` can read, resume, and torch.distributed data parallelism."""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional

import torch
from torch import nn

__all__ = ["TrainConfig", "Trainer"]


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


class Trainer:
    """Minimise ``loss_fn(iteration, generator) -> scalar`` over ``module``'s parameters.

    Checkpoints (``<dir>/latest.pt``) hold the iteration, model and optimiser state, the loss log,
    the RNG state and, for every REN inside ``module``, its ``ren.save`` payload under ``ren``, so
    ``python -m verify.certify <dir>/latest.pt`` certifies the operator being trained. If a
    checkpoint exists, training resumes from it. Under torch.distributed (``torchrun``), gradients
    are averaged across processes and only rank 0 logs and writes.
    """

    def __init__(self, module: nn.Module, loss_fn: Callable, config: TrainConfig, metadata: Optional[dict] = None):
        self.module, self.loss_fn, self.cfg = module, loss_fn, config
        self.metadata = metadata or {}
        self.opt = torch.optim.Adam(module.parameters(), lr=config.lr)
        self.sched = torch.optim.lr_scheduler.ExponentialLR(self.opt, gamma=config.lr_decay)
        self.history: list = []
        self.iteration = 0
        self.gen = torch.Generator().manual_seed(config.seed + 7919 * self.rank)

    @property
    def rank(self) -> int:
        d = torch.distributed
        return d.get_rank() if d.is_available() and d.is_initialized() else 0

    @property
    def world(self) -> int:
        d = torch.distributed
        return d.get_world_size() if d.is_available() and d.is_initialized() else 1

    def _path(self) -> Optional[Path]:
        return Path(self.cfg.checkpoint_dir) / "latest.pt" if self.cfg.checkpoint_dir else None

    def state(self) -> dict:
        from ren import REN
        from ren.io import payload
        rens = {name or "root": payload(m) for name, m in self.module.named_modules() if isinstance(m, REN)}
        return {"kind": "ngtc-training-checkpoint", "iteration": self.iteration,
                "model": {k: v.detach().cpu() for k, v in self.module.state_dict().items()},
                "optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(),
                "history": self.history, "rng": self.gen.get_state(), "config": asdict(self.cfg),
                "metadata": self.metadata, "ren": rens}

    def save(self, path: Optional[Path] = None) -> Optional[Path]:
        path = path or self._path()
        if path is None or self.rank != 0:
            return None
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        torch.save(self.state(), tmp)
        os.replace(tmp, path)  # never leave a half-written checkpoint
        (path.parent / "history.json").write_text(json.dumps(self.history))
        return path

    def resume(self) -> bool:
        path = self._path()
        if path is None or not path.exists():
            return False
        ck = torch.load(path, map_location="cpu", weights_only=True)
        self.module.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        self.history = list(ck["history"])
        self.iteration = int(ck["iteration"])
        self.gen.set_state(ck["rng"])
        return True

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
            loss_value = float(loss.detach())
            if not math.isfinite(loss_value) or not math.isfinite(gnorm):
                raise FloatingPointError(f"non-finite loss or gradient at iteration {self.iteration}")
            self.opt.step()
            self.sched.step()
            self.iteration += 1
            if self.iteration % self.cfg.log_every == 0 or self.iteration == self.cfg.iterations:
                self.history.append({"iteration": self.iteration, "loss": loss_value, "grad_norm": gnorm,
                                     "wall_s": time.perf_counter() - t_start})
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss_value:.4g}")
            if self.cfg.checkpoint_every and self.iteration % self.cfg.checkpoint_every == 0:
                self.save()
        if bar is not None:
            bar.close()
        self.save()
        return self.history
