"""Train NGTC's operator Q by analytic policy gradient: ``python -m quad.train --config CONFIG``.

Batched differentiable closed-loop rollouts (torch) of the nominal quadrotor (no drag, or drag scaled
by U(0, ``drag_scale_max``)) under NGTC on Lissajous references drawn with the paper's ranges and
feasibility filter — plus a ``loop_fraction`` of random loops — with a random constant
external force (|f| < 20 N) and torque (|μ| < 0.1 N·m) per rollout, varied by 20 % Gaussian noise
per step. Loss: the NMPC stage cost on position, velocity, body rates and rotor thrusts (weights of
:class:`quad.nmpc.NMPCWeights`, divided by 1000). Checkpoints, resume and the loss log come from
:class:`youla.Trainer`; under ``torchrun`` (gloo: the rollouts and gradients are CPU tensors, on a GPU
machine too) each process draws and holds every W-th reference, flies its part of each batch of ``batch``
rollouts (:func:`youla.batch_share`), and the gradients are averaged. The checkpoint holds the REN
payload, so ``python -m verify.certify`` certifies it.
With ``validation`` > 0 the module is scored on held-out references every ``validate_every``
iterations and the best is kept as ``best.pt`` (:func:`make_validation`); ``init_from`` fine-tunes
a given checkpoint; ``low_thrust_fraction`` oversamples near-free-fall windows (:func:`window_sampler`);
``lost_rule`` says what rollouts that lose control teach (:func:`closed_loop_costs`);
``infeasible_fraction`` adds loops beyond the rotor limit to the data; ``on_policy_fraction`` starts
rollouts from states the current Q reaches when flying references from hover (:class:`OnPolicyStarts`).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Optional

import numpy as np
import torch

import ren
import youla

from verify._cli import ArgumentParser
from .ngtc import NGTCController, load_q, make_q, reference_features
from .params import QuadParams
from .trajectories import EIGHT_HEADINGS, flat_state, lissajous, random_loop

__all__ = ["NGTCTrainConfig", "DrawTooSmall", "processes_sharing", "build_dataset", "window_sampler", "rollout",
           "closed_loop_costs", "rollout_loss", "OnPolicyStarts", "cost_targets", "TARGET_DIM", "make_loss",
           "make_validation", "train", "main", "beyond_rotor_limit", "loss_scales", "warm_start", "duration_problem",
           "typed_config", "read_config", "load_config"]


LOSS_SCALE = 0.05     # mean stage cost at which log(1 + c/scale) turns from linear to logarithmic
LOST_ERROR_M = 2.0    # m: position error at which a training rollout counts as out of control
LOST_RATE = 20.0      # rad/s: body-rate norm at which it counts as tumbling
LOST_COST = 1.0       # stage cost charged per step after control is lost (≈ 2 m of error; no gradient)
LOST_RULES = ("drop", "truncate")
MIN_DURATION_S, MAX_DURATION_S = 1.0, 60.0  # s: the references' length (config duration)
INFEASIBLE_RATIO = 1.1  # lower bound of the thrust ratio of the infeasible training loops (Table II's stars ≥ 1.1)


class DrawTooSmall(ValueError):
    """The config's draw cannot serve the run: fewer training or validation references, or sequences in a batch,
    than processes, or (with the distillation's APG term on the references beyond the rotor limit) a process whose
    shard holds none of them."""


def processes_sharing(count: int, what: str, shard=None) -> tuple:
    """``(rank, world)`` of this process (``(0, 1)`` outside ``torchrun``; ``shard`` if given) for ``count`` items of
    ``what`` (e.g. ``"training references"``) to be dealt out among the processes; :class:`DrawTooSmall` if some
    process would get none."""
    rank, world = youla.process_rank_world() if shard is None else shard
    if count < world:
        raise DrawTooSmall(f"{world} processes need at least {world} {what} (the config gives {count})")
    return rank, world


def duration_problem(duration: float) -> list:
    """``[]`` for a usable config ``duration`` [s], else the one entry a config's out-of-range list reports
    (quad.train's and the distillation's configs share the field)."""
    if MIN_DURATION_S <= duration <= MAX_DURATION_S:   # NaN fails both
        return []
    return [f"duration (s, {MIN_DURATION_S:g}–{MAX_DURATION_S:g})"]


@dataclass
class NGTCTrainConfig:
    iterations: int = 2000
    batch: int = 32
    horizon: int = 150            # control steps per rollout (1.5 s)
    dataset: int = 256            # Lissajous trajectories (the paper: 100 000)
    lr: float = 2e-3
    lr_decay: float = 0.9995
    grad_clip: float = 10.0
    seed: int = 0
    gamma: float = 1.0
    output_scale: float = 10.0    # m/s² of a_Q per unit of REN output
    force_max: float = 20.0       # N
    torque_max: float = 0.1       # N·m
    variation: float = 0.2
    checkpoint_dir: str = "runs/ngtc"
    checkpoint_every: int = 25
    log_every: int = 5
    dtype: str = "float32"
    threads: int = 1
    max_ratio: float = 0.85       # feasibility filter of the training references
    drag_scale_max: float = 0.0   # 0: no drag in training (the paper); > 0: drag × U(0, max) per iteration
    loop_fraction: float = 0.0    # share of the dataset drawn by quad.trajectories.random_loop (paper: 0)
    validation: int = 0           # held-out references for model selection (0: none)
    validate_every: int = 25      # iterations between validations
    attenuate: bool = False       # thrust-aware attenuation of a_Q (quad.ngtc; paper: no)
    low_thrust_fraction: float = 0.0  # share of each batch whose window reaches ‖a_ref + g‖ < low_thrust_level
    low_thrust_level: float = 4.0     # m/s²: near free fall, the rotors sit at their lower bound
    init_from: str = ""           # start Q from this checkpoint's REN (fine-tuning); "" = fresh init;
                                  # a different gamma / output_scale keeps its a_Q (LipschitzREN.rescaled)
    infeasible_fraction: float = 0.0  # share of the dataset drawn as infeasible loops (quad.train._draw_references)
    infeasible_max_ratio: float = 1.4 # their thrust ratio lies in [INFEASIBLE_RATIO, infeasible_max_ratio]
    lost_error: float = LOST_ERROR_M  # m: position error at which "truncate" counts a rollout as lost
    lost_rule: str = "drop"       # rollouts that lose control: "drop" their gradient or "truncate" at the loss (rollout)
    feasible_target_ratio: float = 0.0  # > 0: the infeasible loops' cost tracks their feasible_copy at this ratio (cost_targets)
    loss_scale: float = LOSS_SCALE   # rollout_loss: a rollout's gradient weight is 1/(loss_scale + its mean cost)
    infeasible_loss_scale: float = 0.0  # > 0: the loss_scale of rollouts on references beyond the rotor limit
    on_policy_fraction: float = 0.0  # share of each batch started from states the current Q reaches (OnPolicyStarts)
    on_policy_refresh: int = 10   # iterations between re-flying the on-policy start pool
    on_policy_pool: int = 64      # references flown from hover per refresh
    eight_heading: str = "velocity"  # heading on the random figure-eights: "velocity" or "fixed" (random_loop)
    infeasible_max_speed: float = 18.0  # m/s: top speed of the infeasible loops' draw (random_loop's max_speed)
    duration: float = 10.0        # s: length of every drawn reference, training and validation (Table II/III fly 10 s;
                                  # shorter: quick experiments and tests, the feasibility filter looks at that span)


def build_dataset(cfg: NGTCTrainConfig, params: QuadParams, shard=None):
    """Reference tensors (N, T_total, 14 + 79) on the 100 Hz grid of each trajectory and the
    trajectories themselves (for initial states). ``shard`` = (rank, world): only every world-th reference of the
    draw, from the rank-th on; default this process's under ``torchrun`` (the whole draw in one process), so that
    W processes hold and draw the dataset once between them — the paper's 100 000 references of 10 s are 75 GB of
    float64 in all. :class:`DrawTooSmall` if the draw has fewer references than processes."""
    rank, world = processes_sharing(cfg.dataset, "training references", shard)
    trajs = _draw_references(cfg, params, cfg.dataset, offset=0, shard=(rank, world))
    return trajs, _reference_tensor(trajs, params)


def _draw_references(cfg: NGTCTrainConfig, params: QuadParams, count: int, offset: int, shard=(0, 1)):
    """``count`` references: round(infeasible_fraction·count) infeasible loops (thrust ratio in
    [INFEASIBLE_RATIO, infeasible_max_ratio]) last, before them round(loop_fraction·rest) feasible
    loops, Lissajous first; ``offset`` shifts the seeds (the validation set uses seeds the training
    set never draws). ``shard`` = (rank, world): only the references at positions rank, rank + world, ...
    of that list are drawn (each is a function of its seed alone)."""
    hard = int(round(cfg.infeasible_fraction * count))
    loops = int(round(cfg.loop_fraction * (count - hard)))
    base = cfg.seed * 100_003 + offset
    span = cfg.duration

    def reference(k: int):
        if k < count - hard - loops:
            return lissajous(base + k, params, max_ratio=cfg.max_ratio, duration=span)
        if k < count - hard:
            i = k - (count - hard - loops)
            return random_loop(base + i, params, max_ratio=cfg.max_ratio, eight_heading=cfg.eight_heading, duration=span)
        i = k - (count - hard)
        return random_loop(base + 1_000_000 + i, params, max_ratio=cfg.infeasible_max_ratio, min_ratio=INFEASIBLE_RATIO,
                           eight_heading=cfg.eight_heading, max_speed=cfg.infeasible_max_speed, duration=span)

    rank, world = shard
    return [reference(k) for k in range(rank, count, world)]


def _reference_tensor(trajs, params: QuadParams) -> torch.Tensor:
    t = np.arange(int(round(trajs[0].duration / params.dt)) + 1) * params.dt
    refs = np.stack([np.concatenate([tr.reference(t), reference_features(tr, t)], axis=1) for tr in trajs])
    return torch.as_tensor(refs)


TARGET_DIM = 9  # p, v, a: what the stage cost reads from a reference row


def beyond_rotor_limit(trajs, params: QuadParams) -> list:
    """Which references are beyond the rotor limit as the training data counts it (thrust ratio
    ≥ INFEASIBLE_RATIO, the infeasible loops): the rows :func:`cost_targets` retargets and
    :func:`loss_scales` weights."""
    from .trajectories import feasibility_ratio
    return [feasibility_ratio(tr, params) > INFEASIBLE_RATIO - 1e-9 for tr in trajs]


def cost_targets(cfg: NGTCTrainConfig, trajs, refs: torch.Tensor, params: QuadParams) -> torch.Tensor:
    """(N, T, 9) positions, velocities and accelerations the training cost measures against.

    The references' own, except with ``feasible_target_ratio`` > 0: then each reference beyond the
    rotor limit (thrust ratio > INFEASIBLE_RATIO, the infeasible loops) is scored against its
    :func:`quad.trajectories.feasible_copy` — the same path shrunk about its centre until it needs
    ``feasible_target_ratio``·u_max, flown with the same phase — while Q and DFBC still see the
    original. Why: Q sees the reference and the surprise, not the tracking error, so what it can learn
    on such a reference is a reference-dependent feed-forward; the one that helps is to fly a feasible
    inner copy (DFBC flying the inner copy of ``hor_loop_inf`` at ratio 0.98: RMSE 1.22 m to the
    original, against 5.96 m for DFBC on the original, which lags half a lap behind), but a 1.5 s
    window from a state on the reference scores cutting inside as worse than chasing the reference.
    The copy's cost states the long-run trade-off within the window. Validation still scores the
    original references."""
    targets = refs[..., :TARGET_DIM].clone()
    if cfg.feasible_target_ratio > 0:
        from .trajectories import feasible_copy
        t = np.arange(refs.shape[1]) * params.dt
        for i, (tr, hard) in enumerate(zip(trajs, beyond_rotor_limit(trajs, params))):
            if hard:
                targets[i] = torch.as_tensor(feasible_copy(tr, cfg.feasible_target_ratio, params).reference(t)[:, :TARGET_DIM])
    return targets


VALIDATION_SEED_OFFSET = 50_000  # > any dataset size used: validation seeds never overlap training
VALIDATION_CRASH_M = 5.0


def make_validation(cfg: NGTCTrainConfig, ctrl: NGTCController, params: QuadParams):
    """A held-out score for model selection, or None when ``cfg.validation`` is 0.

    Full-length closed loops (``cfg.duration``, 10 s by default) from hover on ``cfg.validation`` references drawn like the
    training set but with other seeds, in the evaluation's conditions (drag and motor lag in the
    plant, no external force). Score: the mean over references of the position RMSE [m], a run
    whose error exceeds 5 m (the harness's crash rule) counting as 5 m. Under ``torchrun`` each process flies
    every world-th reference and the mean is taken over all of them (:class:`DrawTooSmall` if there are fewer
    references than processes).
    """
    if cfg.validation <= 0:
        return None
    from .dynamics import QuadDynamics
    rank, world = processes_sharing(cfg.validation, "validation references")
    trajs = _draw_references(cfg, params, cfg.validation, offset=VALIDATION_SEED_OFFSET, shard=(rank, world))
    refs = _reference_tensor(trajs, params).to(torch.float64)
    x0 = torch.as_tensor(np.stack([tr.initial_state(params) for tr in trajs]))
    plant = QuadDynamics(params, drag=True, motor_lag=True)

    def validate() -> float:
        step = ctrl.youla.step_fn(torch.float64)
        state = ctrl.youla.initial_state(len(trajs), torch.float64)
        x = x0
        sq = torch.zeros(len(trajs), dtype=torch.float64)
        crashed = torch.zeros(len(trajs), dtype=torch.bool)
        for t in range(refs.shape[1] - 1):
            state, u = step(state, x, refs[:, t])
            x = plant.step(x, u)
            e = torch.linalg.norm(x[:, :3] - refs[:, t + 1, :3], dim=1)
            crashed |= ~(e <= VALIDATION_CRASH_M)  # NaN counts as a crash
            sq = sq + torch.where(crashed, torch.zeros_like(e), e) ** 2
            # keep crashed rows finite (rows do not interact; this only avoids NaN warnings)
            x = torch.where(crashed[:, None], x0, x)
        rmse = torch.sqrt(sq / (refs.shape[1] - 1))
        scores = torch.where(crashed, torch.full_like(rmse, VALIDATION_CRASH_M), rmse)
        total, count = youla.sum_over_processes(torch.stack([scores.sum(), torch.tensor(float(len(scores)),
                                                                                        dtype=scores.dtype)]))
        return float(total / count)

    return validate


INPUT_WEIGHT = 0.1
DIVERGED = 1.0


def _stage_cost(x, u, r, params):
    """NMPC-style stage cost on position (200, 200, 500), velocity (1), body rates (1) and rotor
    thrusts about the flatness reference u_ref = m‖a_ref + g e_z‖/4, all divided by 1000.

    The input weight is 0.1, not the NMPC's 6: with 6, cancelling a 10 N force (2.5 N more per rotor)
    costs more than the position offset it removes, and a Q trained on that cost learns to leave
    disturbances alone (measured: the exact cancelling gain raised the loss from 0.30 to 0.40).
    """
    e_p = x[:, 0:3] - r[:, 0:3]
    e_v = x[:, 3:6] - r[:, 3:6]
    w = x[:, 10:13]
    g = torch.tensor([0.0, 0.0, params.gravity], dtype=x.dtype)
    u_ref = params.mass * torch.linalg.norm(r[:, 6:9] + g, dim=1, keepdim=True) / 4
    qp = torch.tensor([200.0, 200.0, 500.0], dtype=x.dtype)
    return ((qp * e_p ** 2).sum(1) + (e_v ** 2).sum(1) + (w ** 2).sum(1)
            + INPUT_WEIGHT * ((u - u_ref) ** 2).sum(1)) / 1000.0


def rollout(ctrl: NGTCController, plant, x0, refs, f_ext, tau_ext, params, dtype, lost_rule: str = "drop",
            per_rollout: bool = False, lost_error: float = LOST_ERROR_M, targets=None):
    """NGTC's closed loop over refs (B, T, 93) with per-step external force/torque (B, T, 3); returns
    the loss (or, with ``per_rollout``, the (B,) mean stage costs and the (B,) steps in control).
    See :func:`closed_loop_costs` and :func:`rollout_loss`."""
    mean_cost, in_control = closed_loop_costs(ctrl.youla.initial_state(x0.shape[0], dtype), ctrl.youla.step_fn(dtype),
                                              plant, x0, refs, f_ext, tau_ext, params, lost_rule, lost_error, targets)
    return (mean_cost, in_control) if per_rollout else rollout_loss(mean_cost, lost_rule)


def closed_loop_costs(state, step, plant, x0, refs, f_ext, tau_ext, params, lost_rule: str = "drop",
                      lost_error: float = LOST_ERROR_M, targets=None):
    """Any policy ``step(state, x, r) -> (state, u)`` in closed loop with ``plant``: the (B,) mean
    stage costs and the (B,) steps spent in control.

    With ``lost_rule="truncate"`` control counts as lost at the first step with a position error
    above ``lost_error`` or a body rate above ``LOST_RATE``; stage costs up to and including that
    step keep their gradient, every later step costs the constant ``LOST_COST`` (no gradient), and
    the lost row is held at its last in-control state, so its chaotic remainder never enters the
    gradient. The hard cases then still teach Q what led to the loss.

    ``targets`` (B, T, 9): the p, v, a the cost and the lost test measure against (default: the
    first 9 entries of ``refs``; see :func:`cost_targets`).
    """
    targets = refs if targets is None else targets
    x, total = x0, 0.0
    alive = torch.ones(x0.shape[0], dtype=torch.bool)
    in_control = torch.zeros(x0.shape[0], dtype=x0.dtype)
    for t in range(refs.shape[1] - 1):
        state, u = step(state, x, refs[:, t])
        x_next = plant.step(x, u, f_ext=f_ext[:, t], tau_ext=tau_ext[:, t])
        c = _stage_cost(x_next, u, targets[:, t + 1], params)
        if lost_rule == "truncate":
            total = total + torch.where(alive, c, torch.full_like(c, LOST_COST))
            in_control = in_control + alive.to(x0.dtype)
            with torch.no_grad():
                e = torch.linalg.norm(x_next[:, :3] - targets[:, t + 1, :3], dim=1)
                alive = alive & (e <= lost_error) & (torch.linalg.norm(x_next[:, 10:13], dim=1) <= LOST_RATE)
            x = torch.where(alive[:, None], x_next, x.detach())
        else:
            x = x_next
            total = total + c
            in_control = in_control + 1
    return total / (refs.shape[1] - 1), in_control


def rollout_loss(mean_cost: torch.Tensor, lost_rule: str = "drop", scale=LOSS_SCALE) -> torch.Tensor:
    """The training loss from the (B,) mean stage costs: mean of log(1 + c/scale) (``scale`` a float
    or one per rollout, (B,)).

    Each rollout's gradient is weighted by 1/(scale + c): with the default 0.05 a rollout of a
    reference beyond the rotor limit (c ≈ 1–3) counts 20–60× less than a well-tracked one
    (c ≈ 0.01–0.05); a larger ``scale`` moves the loss towards the plain mean cost.

    ``"drop"``: a rollout whose mean cost exceeds ``DIVERGED`` counts in the value but not in the
    gradient — a tumbling quadrotor is chaotic and its gradient is noise that swamps the batch
    (measured: with them, autograd and finite differences disagreed in sign; without, they agree).
    ``"truncate"``: every rollout keeps its gradient (the lost part was cut in :func:`closed_loop_costs`).
    """
    soft = torch.log1p(mean_cost / scale)
    if lost_rule == "truncate":
        return soft.mean()
    ok = (mean_cost.detach() < DIVERGED).to(mean_cost.dtype)
    return (ok * soft + (1 - ok) * soft.detach()).mean()


def window_sampler(cfg: NGTCTrainConfig, refs: torch.Tensor, params: QuadParams):
    """``sample(gen) -> (idx, start)``: which reference and which start step for each rollout.

    Uniform over references and start steps, except that the first round(low_thrust_fraction·batch)
    rollouts are drawn among windows whose reference reaches a specific thrust ‖a_ref + g e_z‖ below
    ``low_thrust_level`` (near free fall, where the rotors sit at their lower bound and NGTC was
    seen to crash).
    """
    n_refs, n_start = refs.shape[0], refs.shape[1] - cfg.horizon - 1
    g_vec = torch.tensor([0.0, 0.0, params.gravity], dtype=refs.dtype)
    low = torch.linalg.norm(refs[:, :, 6:9] + g_vec, dim=2) < cfg.low_thrust_level          # (N, T)
    csum = torch.cat([torch.zeros(n_refs, 1, dtype=torch.long), low.long().cumsum(1)], dim=1)
    # start s is hard when a step in [s, s + horizon] is low-thrust
    hard = ((csum[:, cfg.horizon + 1:cfg.horizon + 1 + n_start] - csum[:, :n_start]) > 0).nonzero()
    n_hard = int(round(cfg.low_thrust_fraction * cfg.batch)) if len(hard) else 0

    def sample(gen):
        idx = torch.randint(0, n_refs, (cfg.batch,), generator=gen)
        start = torch.randint(0, n_start, (cfg.batch,), generator=gen)
        if n_hard:
            pick = hard[torch.randint(0, len(hard), (n_hard,), generator=gen)]
            idx, start = idx.clone(), start.clone()
            idx[:n_hard], start[:n_hard] = pick[:, 0], pick[:, 1]
        return idx, start

    return sample


def _disturbance(cfg: NGTCTrainConfig, gen, batch: int, steps: int, dtype):
    """Per-step external force (B, steps, 3) [N] and torque (B, steps, 3) [N·m]: a random constant
    per rollout (|f| < force_max, |μ| < torque_max) times one shared 20 % Gaussian variation per step."""
    direction = torch.randn(batch, 1, 3, generator=gen, dtype=dtype)
    direction = direction / direction.norm(dim=2, keepdim=True)
    mag = torch.rand(batch, 1, 1, generator=gen, dtype=dtype)
    noise = 1 + cfg.variation * torch.randn(batch, steps, 1, generator=gen, dtype=dtype)
    f = direction * mag * cfg.force_max * noise
    tdir = torch.randn(batch, 1, 3, generator=gen, dtype=dtype)
    tdir = tdir / tdir.norm(dim=2, keepdim=True)
    return f, tdir * torch.rand(batch, 1, 1, generator=gen, dtype=dtype) * cfg.torque_max * noise


def _training_plant(cfg: NGTCTrainConfig, gen, params: QuadParams):
    """The training simulator: nominal, motor lag, drag × U(0, drag_scale_max) when that is > 0."""
    from .dynamics import QuadDynamics
    if cfg.drag_scale_max > 0:  # domain randomisation of the drag the controller does not model
        k = float(torch.rand((), generator=gen)) * cfg.drag_scale_max
        return QuadDynamics(replace(params, drag=tuple(k * d for d in params.drag), drag_h=k * params.drag_h),
                            drag=True, motor_lag=True)
    return QuadDynamics(params, drag=False, motor_lag=True)


class OnPolicyStarts:
    """Window starts drawn from closed loops of the current Q, flown from hover like the evaluation.

    Windows that start on the reference (the flat state, zero error, Q's memory empty) never show Q
    the states it reaches when a reference is beyond the rotor limit: seconds of accumulated error
    and a memory that has seen them. Every ``cfg.on_policy_refresh`` iterations :meth:`refresh`
    flies ``cfg.on_policy_pool`` dataset references from their hover start under the current Q
    (no gradient; the training plant and disturbances) and records every step's plant state and
    controller state. :meth:`sample` then starts rollouts at a uniformly drawn recorded step before
    the pool run lost control (position error > ``lost_error`` or body rate > ``LOST_RATE``), with
    the recorded controller state and the pool run's own disturbance sequence and plant. The starts
    lag the trained Q by at most ``on_policy_refresh`` iterations.
    """

    def __init__(self, cfg: NGTCTrainConfig, ctrl: NGTCController, trajs, refs: torch.Tensor, params: QuadParams,
                 targets: torch.Tensor = None):
        self.cfg, self.ctrl, self.params, self.refs = cfg, ctrl, params, refs
        self.targets = refs[..., :TARGET_DIM] if targets is None else targets
        self.dtype = getattr(torch, cfg.dtype)
        self.x0 = torch.as_tensor(np.stack([tr.initial_state(params) for tr in trajs])).to(self.dtype)
        self.pool = None

    @torch.no_grad()
    def refresh(self, gen):
        cfg, dtype = self.cfg, self.dtype
        n = min(cfg.on_policy_pool, self.refs.shape[0])
        idx = torch.randperm(self.refs.shape[0], generator=gen)[:n]
        steps = self.refs.shape[1] - cfg.horizon - 1      # the last step a window may start at
        r = self.refs[idx, :steps + 1].to(dtype)
        goal = self.targets[idx, :steps + 1].to(dtype)
        f, tau = _disturbance(cfg, gen, n, self.refs.shape[1] - 1, dtype)
        plant = _training_plant(cfg, gen, self.params)
        step = self.ctrl.youla.step_fn(dtype)
        state = self.ctrl.youla.initial_state(n, dtype)
        x = self.x0[idx]
        xs, us, qs = [x], [], [state.q_state]
        lost_at = torch.full((n,), steps + 1, dtype=torch.long)
        alive = torch.ones(n, dtype=torch.bool)
        for t in range(steps):
            state, u = step(state, x, r[:, t])
            x_next = plant.step(x, u, f_ext=f[:, t], tau_ext=tau[:, t])
            ok = (torch.isfinite(x_next).all(1)
                  & (torch.linalg.norm(x_next[:, :3] - goal[:, t + 1, :3], dim=1) <= cfg.lost_error)
                  & (torch.linalg.norm(x_next[:, 10:13], dim=1) <= LOST_RATE))
            lost_at = torch.where(alive & ~ok, torch.full_like(lost_at, t + 1), lost_at)
            alive = alive & ok
            x = torch.where(alive[:, None], x_next, x)    # lost rows hold (never sampled past the loss)
            xs.append(x), us.append(u), qs.append(state.q_state)
        self.pool = dict(idx=idx, x=torch.stack(xs, 1), u=torch.stack(us, 1), q=torch.stack(qs, 1),
                         last=torch.clamp(torch.minimum(lost_at - 1, torch.tensor(steps)), min=1),
                         f=f, tau=tau, plant=plant, lost=int((~alive).sum()))

    def sample(self, gen, batch: int):
        """``(state, x0, refs, targets, f, tau, plant, rows, steps)`` for ``batch`` rollouts of
        ``cfg.horizon`` steps: controller state, plant state (B, 17), references (B, horizon + 1, 93),
        cost targets (B, horizon + 1, 9), force and torque (B, horizon, 3), the pool run's plant, and
        which pool run and recorded step each starts at."""
        pool, cfg = self.pool, self.cfg
        j = torch.randint(0, len(pool["idx"]), (batch,), generator=gen)
        s = 1 + (torch.rand(batch, generator=gen, dtype=torch.float64) * pool["last"][j]).long()  # in [1, last]
        state = youla.ControllerState(pool["x"][j, s - 1], pool["u"][j, s - 1], pool["q"][j, s])
        window = torch.arange(cfg.horizon + 1)
        refs = self.refs[pool["idx"][j][:, None], s[:, None] + window].to(self.dtype)
        targets = self.targets[pool["idx"][j][:, None], s[:, None] + window].to(self.dtype)
        # the pool run's own disturbance sequence continues into the window
        f, tau = pool["f"][j[:, None], s[:, None] + window[:-1]], pool["tau"][j[:, None], s[:, None] + window[:-1]]
        return state, pool["x"][j, s], refs, targets, f, tau, pool["plant"], j, s


def loss_scales(cfg: NGTCTrainConfig, trajs, params: QuadParams) -> torch.Tensor:
    """(N,) float64: the :func:`rollout_loss` scale of each dataset reference — ``cfg.loss_scale``, or
    ``cfg.infeasible_loss_scale`` (when > 0) for references beyond the rotor limit. Why two: with one
    small scale the infeasible rollouts (c ≈ 1) count 20× less than the feasible ones; with one large
    scale the feasible ones lose the relative weighting that makes their tracking precise."""
    scale = torch.full((len(trajs),), float(cfg.loss_scale), dtype=torch.float64)
    if cfg.infeasible_loss_scale > 0:
        hard = torch.tensor(beyond_rotor_limit(trajs, params), dtype=torch.bool)
        scale[hard] = float(cfg.infeasible_loss_scale)
    return scale


def make_loss(cfg: NGTCTrainConfig, ctrl: NGTCController, trajs, refs, params, targets=None):
    """The training loss ``loss(iteration, generator) -> scalar`` for :class:`youla.Trainer`: a batch of ``cfg.batch``
    closed-loop rollouts of ``ctrl`` (windows of the references ``refs``, some started on-policy), random forces and
    torques, the NMPC's stage cost against ``targets`` (default the references), log(1 + c/0.05) per rollout, rows
    scaled per reference and rollouts that lose control handled by ``cfg.lost_rule``."""
    dtype = getattr(torch, cfg.dtype)
    targets = refs[..., :TARGET_DIM] if targets is None else targets
    sample_windows = window_sampler(cfg, refs, params)
    n_on = int(round(cfg.on_policy_fraction * cfg.batch))
    starts = OnPolicyStarts(cfg, ctrl, trajs, refs, params, targets) if n_on else None

    row_scale = loss_scales(cfg, trajs, params)

    def loss(it, gen):
        costs, scales = [], []
        if n_on:
            if starts.pool is None or it % cfg.on_policy_refresh == 0:
                starts.refresh(gen)
            state, x0, r, goal, f, tau, plant, rows, _ = starts.sample(gen, n_on)
            costs.append(closed_loop_costs(state, ctrl.youla.step_fn(dtype), plant, x0, r, f, tau, params,
                                           cfg.lost_rule, cfg.lost_error, goal)[0])
            scales.append(row_scale[starts.pool["idx"][rows]])
        if cfg.batch - n_on:
            idx, start = sample_windows(gen)
            idx, start = idx[n_on:], start[n_on:]
            r = torch.stack([refs[i, s:s + cfg.horizon + 1] for i, s in zip(idx.tolist(), start.tolist())]).to(dtype)
            goal = torch.stack([targets[i, s:s + cfg.horizon + 1] for i, s in zip(idx.tolist(), start.tolist())]).to(dtype)
            x0 = torch.as_tensor(np.stack([flat_state(trajs[i], s * params.dt, params)
                                           for i, s in zip(idx.tolist(), start.tolist())])).to(dtype)
            f, tau = _disturbance(cfg, gen, len(idx), cfg.horizon, dtype)
            costs.append(rollout(ctrl, _training_plant(cfg, gen, params), x0, r, f, tau, params, dtype,
                                 cfg.lost_rule, per_rollout=True, lost_error=cfg.lost_error, targets=goal)[0])
            scales.append(row_scale[idx])
        return rollout_loss(torch.cat(costs), cfg.lost_rule, torch.cat(scales).to(dtype))

    return loss


def warm_start(cfg) -> ren.LipschitzREN:
    """Q from ``cfg.init_from`` in the class of ``cfg`` (any config with ``init_from``, ``gamma``,
    ``output_scale``, ``seed``, ``dtype``: :class:`NGTCTrainConfig`, :class:`quad.distill.DistillConfig`) (γ = ``cfg.gamma``, a_Q scaled by ``cfg.output_scale``),
    computing the same a_Q as the checkpoint: re-parameterised exactly by
    :meth:`ren.LipschitzREN.rescaled` with factor s_old/s_new when the bound or scale differ.
    Raises :class:`ren.RENFileError` / ValueError for an unusable file, a symmetric-wiring checkpoint
    (:func:`quad.ngtc.symmetrised`) started by a plain-wired config or a checkpoint trained behind a low-pass on its
    surprise started by a config without one, :class:`ren.RENConstructionError`
    (a ValueError) when s_old·γ_old > s_new·γ_new (it would not fit)."""
    start, meta = load_q(cfg.init_from)
    if meta.get("config", {}).get("symmetric", False) and not getattr(cfg, "symmetric", False):
        # the plain wiring of a symmetric Q's weights flies differently (a_Q = Q(v), not ½ (Q + its mirror image))
        raise ValueError(f"{cfg.init_from} is a symmetric-wiring Q; a plain-wired run would not start from its "
                         "a_Q — continue it with method 'distill' and symmetric: true")
    if meta.get("config", {}).get("surprise_time_constant", 0.0) > 0 and not getattr(cfg, "surprise_time_constant", 0.0):
        # without its low-pass the same weights answer the raw surprise: another a_Q (a new τ is a choice, as is
        # adding symmetry; dropping the filter silently is not)
        raise ValueError(f"{cfg.init_from} is a Q trained behind a low-pass on its surprise; a run without one would "
                         "not start from its a_Q — continue it with method 'distill' and surprise_time_constant > 0")
    old_scale = float(meta.get("output_scale", 10.0))
    if start.gamma != cfg.gamma or old_scale != cfg.output_scale:
        start = start.rescaled(cfg.gamma, old_scale / cfg.output_scale)
    q = make_q(cfg.seed, cfg.gamma, getattr(torch, cfg.dtype))
    q.load_state_dict({k: v.to(getattr(torch, cfg.dtype)) for k, v in start.state_dict().items()})
    return q


def train(cfg: NGTCTrainConfig, progress: bool = True):
    """Train NGTC's Q by analytic policy gradient under ``cfg`` (resuming ``cfg.checkpoint_dir`` if it holds a
    checkpoint of the same config; :class:`youla.ResumeMismatch` otherwise). Returns ``(trainer, history)``."""
    torch.set_num_threads(cfg.threads)
    params = QuadParams()
    q = warm_start(cfg) if cfg.init_from else make_q(cfg.seed, cfg.gamma, getattr(torch, cfg.dtype))
    ctrl = NGTCController(q, params, cfg.output_scale, cfg.attenuate)
    tcfg = youla.TrainConfig(iterations=cfg.iterations, lr=cfg.lr, grad_clip=cfg.grad_clip, log_every=cfg.log_every,
                             checkpoint_every=cfg.checkpoint_every, checkpoint_dir=cfg.checkpoint_dir, seed=cfg.seed,
                             progress=progress, lr_decay=cfg.lr_decay,
                             validate_every=cfg.validate_every if cfg.validation > 0 else 0)
    # before the dataset is drawn: a checkpoint of another config is refused, not continued
    youla.check_resume(Path(cfg.checkpoint_dir) / "latest.pt", asdict(tcfg), asdict(cfg), asdict(NGTCTrainConfig()))
    t0 = time.perf_counter()
    trajs, refs = build_dataset(cfg, params)
    data_s = time.perf_counter() - t0
    targets = cost_targets(cfg, trajs, refs, params)
    processes_sharing(cfg.batch, "sequences in a batch")
    share, weight = youla.batch_share(cfg.batch)   # under torchrun each process flies its part of the batch
    batch_loss = make_loss(replace(cfg, batch=share), ctrl, trajs, refs, params, targets)
    trainer = youla.Trainer(ctrl.q_operator, lambda it, gen: weight * batch_loss(it, gen), tcfg,
                            metadata={"config": asdict(cfg), "output_scale": cfg.output_scale, "dataset_s": data_s},
                            validate=make_validation(cfg, ctrl, params), config_defaults=asdict(NGTCTrainConfig()))
    history = trainer.train()
    return trainer, history


def typed_config(raw: dict, cls):
    """``cls(**raw)`` for a plain-data config class, after refusing unknown keys and values whose JSON type
    differs from the field default's (an int is a float; a bool is only a bool) — ValueError, one line."""
    unknown = set(raw) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"unknown config keys: {', '.join(sorted(unknown))}")
    defaults = cls()
    for k, v in raw.items():
        want = type(getattr(defaults, k))
        ok = isinstance(v, want) or (want is float and isinstance(v, int))
        if not ok or isinstance(v, bool) != (want is bool):
            raise ValueError(f"config {k} must be {want.__name__}, got {v!r}")
    return cls(**raw)


def read_config(path: str) -> dict:
    """The JSON object in ``path``; ValueError with one line for a file that is missing, not JSON or not an object."""
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:   # missing, not JSON, not text (UnicodeDecodeError)
        raise ValueError(f"cannot read config {path}: {exc}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"config {path} must be a JSON object")
    # JSON's NaN, Infinity and overflowing literals (1e400) parse as floats; no field of any recipe means one
    bad = list(_non_finite_numbers(raw))
    if bad:
        raise ValueError(f"config {path}: not a finite number: {', '.join(bad)}")
    return raw


def _non_finite_numbers(value, where: str = ""):
    """The places (``field``, ``field[2]``) in a parsed JSON value that hold NaN or ±inf."""
    if isinstance(value, float) and not math.isfinite(value):
        yield where or "<top>"
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from _non_finite_numbers(v, f"{where}.{k}" if where else str(k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _non_finite_numbers(v, f"{where}[{i}]")


def load_config(path: str, raw: Optional[dict] = None) -> NGTCTrainConfig:
    """A checked :class:`NGTCTrainConfig` from ``path`` (or from its already parsed object ``raw``)."""
    cfg = typed_config(read_config(path) if raw is None else raw, NGTCTrainConfig)
    positive = ("iterations", "batch", "horizon", "dataset", "lr", "grad_clip", "log_every", "threads", "validate_every")
    bad = [k for k in positive if not getattr(cfg, k) > 0]  # `not > 0` also catches NaN
    bad += [k for k in ("gamma", "output_scale") if not 0 < getattr(cfg, k) < float("inf")]
    if cfg.dtype not in ("float32", "float64"):
        bad.append("dtype")
    if not 0 < cfg.max_ratio:
        bad.append("max_ratio")
    if cfg.drag_scale_max < 0:
        bad.append("drag_scale_max")
    # a range narrower than 0.05 makes random_loop's rejection sampling run out of draws
    if not 0 <= cfg.infeasible_fraction <= 1 or (cfg.infeasible_fraction > 0 and cfg.infeasible_max_ratio < INFEASIBLE_RATIO + 0.05):
        bad.append("infeasible_fraction/infeasible_max_ratio")
    if not 0 <= cfg.loop_fraction <= 1:
        bad.append("loop_fraction")
    if not 0 <= cfg.low_thrust_fraction <= 1 or cfg.low_thrust_level <= 0:
        bad.append("low_thrust_fraction/low_thrust_level")
    if not 0 <= cfg.on_policy_fraction <= 1 or cfg.on_policy_refresh < 1 or cfg.on_policy_pool < 1:
        bad.append("on_policy_fraction/on_policy_refresh/on_policy_pool")
    if cfg.feasible_target_ratio < 0 or cfg.feasible_target_ratio > INFEASIBLE_RATIO:
        bad.append("feasible_target_ratio")
    if cfg.loss_scale <= 0:
        bad.append("loss_scale")
    if cfg.infeasible_loss_scale < 0:
        bad.append("infeasible_loss_scale")
    if cfg.lost_error <= 0:
        bad.append("lost_error")
    if cfg.eight_heading not in EIGHT_HEADINGS:
        bad.append(f"eight_heading (one of {', '.join(EIGHT_HEADINGS)})")
    if not 3.0 < cfg.infeasible_max_speed < math.inf:
        bad.append("infeasible_max_speed (m/s, above 3)")
    if cfg.lost_rule not in LOST_RULES:
        bad.append(f"lost_rule (one of {', '.join(LOST_RULES)})")
    bad += duration_problem(cfg.duration)
    if cfg.init_from and not {"gamma", "output_scale"} & set(bad):
        from ren.errors import RENFileError
        try:  # the warm start itself: a file it cannot read, or a Q that does not fit this config's bound
            warm_start(cfg)
        except (RENFileError, ValueError) as exc:
            bad.append(f"init_from ({exc})")
    if cfg.validation < 0:
        bad.append("validation")
    if bad:
        raise ValueError(f"config values out of range: {', '.join(bad)}")
    steps = int(round(cfg.duration / QuadParams().dt))
    if cfg.horizon + 2 > steps:
        raise ValueError(f"config horizon must be shorter than the {cfg.duration:g} s references (≤ {steps - 2} steps)")
    return cfg


def main(argv=None) -> int:
    """The command ``python -m quad.train --config CONFIG``; returns its exit status (0 done, 1 the training
    diverged, 2 unusable input or a refused resume)."""
    ap = ArgumentParser(prog="python -m quad.train", description="Train NGTC's Youla REN")
    ap.add_argument("--config", required=True, help="JSON file with NGTCTrainConfig fields, or quad.distill.DistillConfig fields with \"method\": \"distill\"")
    ap.add_argument("--iterations", type=int, help="override the config's iteration budget")
    args = ap.parse_args(argv)
    if args.iterations is not None and args.iterations < 1:
        print("error: --iterations must be ≥ 1", file=sys.stderr)
        return 2
    try:
        raw = read_config(args.config)
        if raw.get("method") != "distill":  # "distill": quad.distill's recipe, one command for every recipe
            cfg = load_config(args.config, raw)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    dist = torch.distributed
    if "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1 and not dist.is_initialized():
        # gloo, on a GPU machine too: the rollouts are CPU code (generated C) and so are the gradients averaged
        # across processes, which nccl cannot reduce
        dist.init_process_group("gloo")
    try:
        if raw.get("method") == "distill":
            from .distill import main as distill_main
            status = distill_main(raw, args.config, args.iterations)
        else:
            status = _train_main(cfg, args)
        if dist.is_initialized():   # no process tears the group down while another is still in a collective
            dist.barrier()
        return status
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def _train_main(cfg: NGTCTrainConfig, args) -> int:
    if args.iterations is not None:
        cfg.iterations = args.iterations
    t0 = time.perf_counter()
    try:
        trainer, history = train(cfg, progress=True)
    except (youla.CheckpointError, DrawTooSmall) as exc:   # another config's checkpoint; a draw too small to split
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except youla.TrainingDiverged as exc:   # one line, as for bad input; the run's earlier checkpoints stay
        print(f"error: training stopped: {exc}; the checkpoints written before it are kept in {cfg.checkpoint_dir} "
              f"(a smaller lr or grad_clip is another config: give it another checkpoint_dir)", file=sys.stderr)
        return 1
    if trainer.rank == 0:
        last = [h["loss"] for h in history if "loss" in h]
        best = (f"; best validation {trainer.best_validation:.4g} m at iteration {trainer.best_iteration} "
                f"({cfg.checkpoint_dir}/best.pt)" if trainer.best_iteration is not None else "")
        print(f"trained to iteration {trainer.iteration} in {time.perf_counter() - t0:.1f} s; "
              f"last loss {last[-1] if last else float('nan'):.4g}; checkpoint {cfg.checkpoint_dir}/latest.pt{best}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
