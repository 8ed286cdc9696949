"""Distil several trained Qs into one: per-reference teacher choice, regression on recorded closed loops, DAgger.

Why: every analytic-gradient recipe (``quad.train``) trades the feasible references' precision for the infeasible
ones' feed-forward — the shipped Q tracks the feasible loops, long-horizon snapshots fly the loops beyond the rotor
limit, none does both. Q's inputs are the reference window (exogenous) and the surprise, so a teacher Q's output
along a closed loop is a function of an input sequence that barely depends on which Q flies: matching a teacher's
a_Q on those inputs is close to matching its closed loop, and a teacher (a REN) can label any input sequence,
including the ones the student's own flights produce (DAgger relabelling, no search needed).

Recipe (:func:`distill`):

1. Fly every teacher from hover on each training reference (evaluation plant: drag, motor lag, no force) and
   keep, per reference, the teacher with the lowest position RMSE — teacher 0 unless another beats it by
   ``margin`` (a consistent labelling: similar references keep the same teacher).
2. Record the chosen teacher's Q input features and a_Q along its clean flight and along a disturbed one
   (drag × U(0, 1.5), random force and torque, as in training).
3. Minimise the mean squared a_Q error [m²/s⁴] of the student over whole sequences (``duration``, 10 s by default; Adam, clipping).
4. Every ``dagger_every`` iterations fly the student (clean and disturbed), label its features with the
   chosen teacher run open loop on them, and add them to the data.
5. Keep the best student on held-out references (other seeds) by the geometric mean of their RMSE, so a
   50 % change counts the same on a feasible (cm) and an infeasible (m) reference.

The student is a :class:`ren.LipschitzREN` of NGTC's sizes in the class ``gamma``: certified by construction like
every Q, and ``python -m verify.certify`` reads its checkpoints. Run it with ``python -m quad.train --config C``
where C has ``"method": "distill"`` (see :class:`DistillConfig`).

Options beyond the recipe (:class:`DistillConfig`): ``row_weighting`` / ``label_scale_floor`` (how each sequence's
error counts, :func:`sequence_loss`), ``infeasible_weight`` (extra weight on the references beyond the rotor limit),
``shortfall_weight`` (extra weight, on those references, on the part of the error that falls short of the label
along its direction: a closed loop at the rotor limit forgives an a_Q too large, not one too small),
``apg_weight`` / ``apg`` / ``apg_references`` (``quad.train``'s closed-loop loss added on the same student: analytic
policy gradient beside the regression), ``dagger_cutoff_m`` (a relabelled flight carries no labels from the first
step its position error exceeds this: a lost student's labels only cancel DFBC's PD term), ``mirror`` (every training reference's mirror image y → −y added: the
vehicle and DFBC are symmetric under it, Q's world-frame features are not), and ``symmetric`` (the student flies
as ½ (Q + its mirror image), :func:`quad.ngtc.symmetrised`, and its checkpoint says so: exactly symmetric).
``teacher_cache`` (a folder): step 1–2's flights and labels are saved there under a key of everything they depend on
and read back by a later run with the same key — a sweep over the student's settings flies the teachers once
(8–13 min of a 19–42 min run here).

A teacher may be ``"mirror:PATH"``: the mirror image of PATH's Q (:func:`quad.ngtc.mirror_operator`), which flies
every reference as PATH flies its mirror image. Why: the learnt Qs are not symmetric — F flies ``hor_loop_inf``
(counter-clockwise) at 4.6 m and its mirror image at 1.05 — so "F mirrored" is the better label for that loop,
and the per-reference choice finds it.

A teacher may be ``"nmpc"``: the NMPC baseline (:class:`quad.nmpc.NMPC`), which flies Table II's infeasible loops
at 0.99 / 0.45 / 0.25 m where every learnt Q loses the horizontal one. Its label is the a_Q that makes DFBC ask for
the NMPC's own thrust: a_Q = a_T(x, u_NMPC) − a_PD(x, r), with a_T the thrust acceleration of one step of the
drag-free model (:func:`nmpc_labels`). Replayed as a feed-forward on the NMPC's flight, DFBC then flies the three
loops at 1.25 / 0.56 / 0.26 m (with drag in a_T: 1.44 / 0.71 / 0.38). It labels clean flights only, its own and,
in DAgger, the student's (the NMPC queried along the student's states); a disturbed flight of a reference it
labels gets the best Q teacher's labels (the NMPC has no disturbance estimate: Table III's worst under forces).
It may not be teacher 0, the margin's reference.
With ``nmpc_dagger: false`` the NMPC labels its own flights only. Why: along a student's flight of a reference Q's
features differ from those on the NMPC's flight only in the surprise (the reference window is state-independent),
by 0.01–0.1 in the first 2 s on ``hor_loop_inf``, while the NMPC's labels along the two flights differ by
1.3–16 m/s²: telling them apart needs an a_Q gain of 130–220 per unit of feature, where a γ = 3 student has 30
(docs/ngtc_experiments.md, *what Q can see*). A Q teacher's relabelling has no such conflict: its labels are a function of the
features.

A teacher may be ``"copy"``: the feed-forward that turns DFBC into a tracker of the best shrunk copy of each
reference (:func:`copy_teacher`; :func:`quad.trajectories.scaled_copy`, scales ``copy_scales``), plus teacher 0's
response to the surprise. Why: on the 48 training references of V's draw beyond the rotor limit the eleven Q
teachers fly 0.56–2.14 m mean RMSE, the copy 0.41 m (it labels 14 of them), and DFBC flying a shrunk copy of
``hor_loop_inf`` / ``ver_loop_inf`` scores 1.11 / 0.44 m (×0.85 / ×0.95; DFBC 5.96 / 2.82). Its label is a function of Q's
features: the copy's part a_ff(t) = K_x (p′ − p) + K_v (v′ − v) + (a′ − a) depends on the reference only (the state
cancels in DFBC's position loop), the rest is teacher 0's a_Q on the same features minus teacher 0's a_Q along the
copy's own clean flight, so the student is told to shrink the path and still reject what the surprise shows; it
relabels any flight, the student's included. It may not be teacher 0. With ``copy_refine`` > 0 the copy's
feed-forward is searched further per reference (:func:`quad.feedforward.optimal_feedforward`, from the chosen copy
and from the reference itself) and the searched signal labels where it flies closer (scale "0" in the run's teacher
report). Why: no shrunk copy of ``lemniscate_inf`` flies below 0.54 m (target 0.43), the search reaches 0.36.

A teacher may be ``"zero"``: a_Q ≡ 0, the base controller alone. Why: on thrust-limited figure-eights
(``eight_heading="fixed"``, ratio 1.1–1.3; ``python -m quad.experiments eights``: 24 draws) DFBC flies 0.27 m
mean RMSE and every trained Q worse (shipped 0.57, five of 24 above 1 m) — the failure of ``lemniscate_inf``
(DFBC 0.71, shipped 2.23) — so "leave DFBC alone" is a label worth teaching where no trained Q beats it.

Under ``torchrun`` (``python -m torch.distributed.run --nproc_per_node W -m quad.train --config C``) each of the W
processes takes every W-th training and validation reference: it flies the teachers and the DAgger rounds on its
shard only (with the disturbances the one-process run draws for those references, so the shards together hold the
one-process data), trains on its part of each batch of ``batch`` sequences (drawn from its shard; the parts weighted
so that the averaged gradient is the whole batch's), and the gradients are averaged; the validation score and the
teacher report are taken over all shards, and process 0 alone writes. The teacher flights, DAgger rounds and
batches are all split W ways.
"""
from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

import youla

from .dynamics import QuadDynamics
from .ngtc import NGTCController, checkpoint_wiring, load_q, make_q, split_low_pass
from .params import QuadParams
from .train import DrawTooSmall
from .trajectories import is_figure_eight, mirrored

__all__ = ["DistillConfig", "load_distill_config", "fly", "fly_nmpc", "fly_feedforward", "copy_feedforward",
           "copy_teacher", "copy_labels", "nmpc_labels", "choose_teachers", "sequence_loss", "distill", "main"]

VALIDATION_SEED_OFFSET = 50_000   # the trainer's validation seeds: never the training references'
NMPC_ROWS = ("best", "infeasible")
ROW_WEIGHTINGS = ("none", "label_scale", "label_scale_clean", "label_scale_reference")
ZERO_TEACHER = "zero"             # a teacher entry meaning a_Q ≡ 0, i.e. DFBC alone
MIRROR_PREFIX = "mirror:"         # "mirror:PATH": the mirror image of PATH's Q (quad.ngtc.mirror_operator)
NMPC_TEACHER = "nmpc"             # the NMPC baseline as a teacher of clean flights (labels from its thrust)
COPY_TEACHER = "copy"             # DFBC tracking the best shrunk copy of each reference, + teacher 0's surprise response
EIGHT_CHOICE = "choice"           # eight_teacher: the eights beyond the limit keep the per-reference choice
# quad.train.NGTCTrainConfig fields the APG term may set; the draw, bound, scale, seed and dtype are the student's
APG_KEYS = ("batch", "horizon", "loss_scale", "infeasible_loss_scale", "lost_rule", "lost_error",
            "feasible_target_ratio", "on_policy_fraction", "on_policy_refresh", "on_policy_pool",
            "low_thrust_fraction", "low_thrust_level", "force_max", "torque_max", "variation")
APG_REFERENCES = ("infeasible", "all")
RMSE_CAP_M = 30.0                 # per-step error cap in the RMSE (Table II's "no cutoff" runs use the same)


@dataclass
class DistillConfig:
    """Plain data; every field can come from the JSON config (``"method": "distill"`` selects this class)."""

    method: str = "distill"
    teachers: list = field(default_factory=list)   # checkpoint / ren.save paths, "zero", "mirror:PATH", "nmpc" or
    #                                                 "copy"; teachers[0] is the default
    copy_scales: list = field(default_factory=lambda: [0.95, 0.9, 0.85, 0.8, 0.75, 0.7])  # the "copy" teacher's
    #                                shrink factors, tried on every reference beyond the rotor limit (1: DFBC alone)
    copy_refine: int = 0           # Adam iterations of quad.feedforward's search refining the "copy" teacher's
    #                                feed-forward on those references, from the chosen copy and from the reference
    copy_refine_knot_dt: float = 0.1  # s: the search's spline knot spacing (wider: a smoother signal to imitate)
    init_from: str = ""            # the student's start ("" = teachers[1], or teachers[0] if alone)
    margin: float = 0.8            # another teacher labels a reference only if its RMSE < margin × teacher 0's
    references: int = 192          # training references (quad.train's draw, seeds from 0)
    mirror: bool = False           # also every training reference's mirror image (quad.trajectories.mirrored)
    symmetric: bool = False        # the student flies as ½ (Q + its mirror image) (quad.ngtc.symmetrised); in its
                                   # checkpoint, so every loader wires it so (quad.ngtc.checkpoint_wiring)
    surprise_time_constant: float = 0.0   # s; > 0: the student sees the surprise through a low-pass of this time
                                          # constant (quad.ngtc.NGTCController); in its checkpoint, as symmetric
    validation: int = 64           # held-out references (seeds from VALIDATION_SEED_OFFSET)
    infeasible_fraction: float = 0.25
    loop_fraction: float = 0.5
    eight_heading: str = "velocity"  # heading on the random figure-eights (quad.trajectories.random_loop)
    infeasible_max_speed: float = 18.0  # m/s: top speed of the infeasible loops' draw (quad.train's, same name)
    duration: float = 10.0         # s: every reference's length, training and validation (quad.train's, same name)
    max_ratio: float = 1.1
    infeasible_max_ratio: float = 1.3
    drag_scale_max: float = 1.5    # disturbed flights: drag × U(0, drag_scale_max), force and torque as in training
    iterations: int = 1500
    batch: int = 32
    lr: float = 1e-3
    lr_decay: float = 1.0
    grad_clip: float = 10.0
    dagger_every: int = 300        # iterations between student flights relabelled by the teachers (0: never)
    dagger_cutoff_m: float = 0.0   # a relabelled flight's steps from the first one with position error above this
    #                                [m] carry no label (the loss skips them); 0: every step is labelled
    nmpc_rows: str = "best"        # the references the NMPC labels: "best" (where the teacher choice picks it) or
    #                                "infeasible" (every one beyond the rotor limit, one consistent teacher there)
    infeasible_teacher: str = ""   # one of ``teachers`` that labels every training reference beyond the rotor limit,
    #                                clean and disturbed flights, whatever the choice ("": the choice decides); for
    #                                "nmpc" it is ``nmpc_rows: "infeasible"`` (the NMPC labels clean flights only)
    infeasible_fallback: str = ""  # one of ``teachers`` (e.g. "zero": DFBC alone) that labels a reference beyond the
    #                                rotor limit instead of ``infeasible_teacher`` where its clean RMSE is below
    #                                margin × that teacher's; it labels no other reference ("": none)
    eight_teacher: str = ""        # one of ``teachers`` that labels the figure-eights beyond the rotor limit instead of
    #                                ``infeasible_teacher`` (clean flights; a Q teacher the disturbed ones too), so the
    #                                circles and the eights beyond the limit may each keep the teacher that flies them;
    #                                "choice": those eights keep the per-reference choice (``margin``) instead ("": none)
    nmpc_dagger: bool = True       # false: the NMPC does not relabel the student's clean flights (those rows carry no
    #                                label); its labels depend on the state, Q sees only features (module docstring)
    validate_every: int = 100
    weight_average: float = 0.0    # youla.TrainConfig's: EMA decay of the student's parameters (0: off); the average
    weight_average_start: int = 0  # is what is validated and kept, from this iteration on
    checkpoint_every: int = 100
    log_every: int = 10
    gamma: float = 3.0
    output_scale: float = 10.0
    seed: int = 0
    dtype: str = "float32"         # the student's training precision (flights and labels are float64)
    row_weighting: str = "none"    # "label_scale": each sequence's error / (its mean squared label + floor);
                                   # "label_scale_clean": the same on clean flights, disturbed ones / floor alone;
                                   # "label_scale_reference": every flight / (its reference's clean label energy + floor)
    label_scale_floor: float = 1.0  # the floor above [m²/s⁴]: large → close to "none", small → labels weigh alone
    infeasible_weight: float = 1.0  # extra factor on the sequences of references beyond the rotor limit (1: none)
    shortfall_weight: float = 1.0   # on those sequences, the error's shortfall along the label counts × this (1: none;
    #                                 sequence_loss). Why: NMPC's label on hor_loop_inf replayed × 1.5 flies 1.73 m,
    #                                 × 0.7 4.47 m (DFBC 5.96): too much a_Q is forgiven there, too little is not
    apg_weight: float = 0.0        # > 0: add this × quad.train's closed-loop loss (analytic policy gradient)
    apg_references: str = "infeasible"  # the training references that term flies: "infeasible" or "all"
    apg: dict = field(default_factory=dict)  # that term's quad.train settings (APG_KEYS), e.g. horizon, lost_rule
    threads: int = 1
    checkpoint_dir: str = "runs/ngtc_distill"
    teacher_cache: str = ""        # a folder: the teachers' flights and labels are kept there under a key of everything
    #                                they depend on, and a later run with the same key reads them ("": fly every time)

    @property
    def forced_teacher(self) -> str:
        """The one teacher of every reference beyond the rotor limit, instead of the per-reference choice ("": none):
        ``infeasible_teacher``, or the NMPC under ``nmpc_rows: "infeasible"``."""
        return self.infeasible_teacher or (NMPC_TEACHER if self.nmpc_rows == "infeasible" else "")

    @property
    def start(self) -> str:
        """The checkpoint the student starts from: ``init_from``, else teachers[1] (teachers[0] when alone)."""
        return self.init_from or self.teachers[min(1, len(self.teachers) - 1)]

    def train_config(self, apg: bool = False):
        """The :class:`quad.train.NGTCTrainConfig` whose reference draw and disturbances this run uses; with
        ``apg``, the APG term's, its settings ``apg`` included (they touch neither the draw nor the data set)."""
        from .train import NGTCTrainConfig
        return NGTCTrainConfig(seed=self.seed, infeasible_fraction=self.infeasible_fraction,
                               loop_fraction=self.loop_fraction, max_ratio=self.max_ratio,
                               infeasible_max_ratio=self.infeasible_max_ratio, drag_scale_max=self.drag_scale_max,
                               eight_heading=self.eight_heading,
                               infeasible_max_speed=self.infeasible_max_speed, duration=self.duration, gamma=self.gamma, output_scale=self.output_scale,
                               dtype=self.dtype, **(self.apg if apg else {}))


def load_distill_config(raw: dict, source: str = "config") -> DistillConfig:
    """A checked :class:`DistillConfig` from a parsed JSON object; ValueError with one line otherwise."""
    from .train import INFEASIBLE_RATIO, duration_problem, typed_config, warm_start
    from .trajectories import EIGHT_HEADINGS
    cfg = typed_config(raw, DistillConfig)
    bad = [k for k in ("references", "validation", "iterations", "batch", "lr", "grad_clip", "validate_every",
                       "checkpoint_every", "log_every", "threads") if not getattr(cfg, k) > 0]
    bad += [k for k in ("gamma", "output_scale", "label_scale_floor", "infeasible_weight") if not 0 < getattr(cfg, k) < math.inf]
    if not 1 <= cfg.shortfall_weight < math.inf:
        bad.append("shortfall_weight (≥ 1)")
    if not 0 < cfg.margin <= 1:
        bad.append("margin")
    if cfg.dagger_every < 0:
        bad.append("dagger_every")
    if not 0 <= cfg.dagger_cutoff_m < math.inf:
        bad.append("dagger_cutoff_m")
    if not 0 <= cfg.surprise_time_constant <= 10.0:
        bad.append("surprise_time_constant (s, 0–10; 0: no filter)")
    if not 0 <= cfg.infeasible_fraction <= 1 or not 0 <= cfg.loop_fraction <= 1 or cfg.max_ratio <= 0:
        bad.append("infeasible_fraction/loop_fraction/max_ratio")
    if cfg.infeasible_fraction > 0 and cfg.infeasible_max_ratio < INFEASIBLE_RATIO + 0.05:
        bad.append("infeasible_max_ratio")
    if cfg.drag_scale_max < 0:
        bad.append("drag_scale_max")
    if cfg.dtype not in ("float32", "float64"):
        bad.append("dtype")
    if cfg.eight_heading not in EIGHT_HEADINGS:
        bad.append(f"eight_heading (one of {', '.join(EIGHT_HEADINGS)})")
    if not 3.0 < cfg.infeasible_max_speed < math.inf:
        bad.append("infeasible_max_speed (m/s, above 3)")
    bad += duration_problem(cfg.duration)
    if not 0 <= cfg.apg_weight < math.inf:
        bad.append("apg_weight")
    if cfg.apg_references not in APG_REFERENCES:
        bad.append(f"apg_references (one of {', '.join(APG_REFERENCES)})")
    if set(cfg.apg) - set(APG_KEYS):
        bad.append(f"apg ({', '.join(sorted(set(cfg.apg) - set(APG_KEYS)))} not among {', '.join(APG_KEYS)})")
    else:
        from .train import load_config
        try:   # the term's settings, checked as quad.train checks its own configs (the rest: valid defaults)
            load_config(source, dict(cfg.apg))
        except ValueError as exc:
            bad.append(f"apg ({exc})")
    if cfg.apg_weight > 0 and cfg.apg_references == "infeasible" and round(cfg.infeasible_fraction * cfg.references) < 1:
        bad.append("apg_references ('infeasible', but the draw has no reference beyond the rotor limit)")
    if cfg.nmpc_rows not in NMPC_ROWS:
        bad.append(f"nmpc_rows (one of {', '.join(NMPC_ROWS)})")
    elif cfg.nmpc_rows != "best" and NMPC_TEACHER not in cfg.teachers:
        bad.append(f"nmpc_rows ({cfg.nmpc_rows!r} needs {NMPC_TEACHER!r} among the teachers)")
    if cfg.infeasible_teacher and cfg.infeasible_teacher not in cfg.teachers:
        bad.append(f"infeasible_teacher ({cfg.infeasible_teacher!r} is not among the teachers)")
    if cfg.infeasible_fallback and (not cfg.infeasible_teacher or cfg.infeasible_fallback not in cfg.teachers
                                    or cfg.infeasible_fallback in (cfg.infeasible_teacher, NMPC_TEACHER, COPY_TEACHER)):
        bad.append("infeasible_fallback (a Q teacher or 'zero' among the teachers, other than infeasible_teacher, "
                   "which it needs)")
    if cfg.eight_teacher and (cfg.eight_teacher not in cfg.teachers + [EIGHT_CHOICE] or cfg.eight_teacher == COPY_TEACHER
                              or cfg.infeasible_fallback or (cfg.eight_teacher == EIGHT_CHOICE and not cfg.forced_teacher)):
        bad.append(f"eight_teacher (one of the teachers other than 'copy', or {EIGHT_CHOICE!r} beside a forced teacher "
                   "beyond the limit; not with infeasible_fallback)")
    if cfg.row_weighting not in ROW_WEIGHTINGS:
        bad.append(f"row_weighting (one of {', '.join(ROW_WEIGHTINGS)})")
    if (not isinstance(cfg.copy_scales, list) or not cfg.copy_scales
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and 0 < c <= 1 for c in cfg.copy_scales)):
        bad.append("copy_scales (a non-empty list of shrink factors in (0, 1])")
    if not isinstance(cfg.copy_refine, int) or isinstance(cfg.copy_refine, bool) or cfg.copy_refine < 0:
        bad.append("copy_refine (a whole number of search iterations, ≥ 0)")
    if not isinstance(cfg.copy_refine_knot_dt, (int, float)) or isinstance(cfg.copy_refine_knot_dt, bool) \
            or not 0.01 <= cfg.copy_refine_knot_dt <= 2.0:
        bad.append("copy_refine_knot_dt (the search's knot spacing, 0.01–2 s)")
    if not cfg.teachers or not all(isinstance(t, str) for t in cfg.teachers):
        bad.append("teachers (a non-empty list of checkpoint paths)")
    if not isinstance(cfg.weight_average, (int, float)) or isinstance(cfg.weight_average, bool) \
            or not 0 <= cfg.weight_average < 1:
        bad.append("weight_average (an EMA decay in [0, 1); 0: off)")
    if not isinstance(cfg.weight_average_start, int) or isinstance(cfg.weight_average_start, bool) \
            or cfg.weight_average_start < 0:
        bad.append("weight_average_start (an iteration, ≥ 0)")
    if bad:
        raise ValueError(f"config values out of range: {', '.join(bad)}")
    from ren.errors import RENFileError
    for special in (NMPC_TEACHER, COPY_TEACHER):
        if cfg.teachers[0] == special or cfg.teachers.count(special) > 1:
            raise ValueError(f"{source}: unusable teachers: {special!r} may appear once and not first (teacher 0 is "
                             "the margin's reference and labels the disturbed flights)")
    for path in cfg.teachers:
        if path in (ZERO_TEACHER, NMPC_TEACHER, COPY_TEACHER):
            continue
        try:
            load_q(path.removeprefix(MIRROR_PREFIX))
        except (RENFileError, ValueError) as exc:
            raise ValueError(f"{source}: unusable teacher: {exc}") from None
    if cfg.start in (ZERO_TEACHER, NMPC_TEACHER, COPY_TEACHER) or cfg.start.startswith(MIRROR_PREFIX):
        raise ValueError(f"{source}: unusable init_from: {cfg.start!r} is a teacher, not a checkpoint to start a "
                         "student from; name one in init_from")
    try:  # the student's start must load and fit the class gamma (RENConstructionError is a ValueError)
        warm_start(replace(cfg, init_from=cfg.start))
    except (RENFileError, ValueError) as exc:
        raise ValueError(f"{source}: unusable init_from: {exc}") from None
    return cfg


def _controller(path: str, params: QuadParams) -> NGTCController:
    if path == ZERO_TEACHER:   # a_Q ≡ 0: the base controller alone
        return NGTCController(make_q(0, 1.0, torch.float64), params, 0.0)
    path, tau = split_low_pass(path)
    q, meta = load_q(path.removeprefix(MIRROR_PREFIX))
    output_scale, attenuate, symmetric, recorded_tau = checkpoint_wiring(meta)
    return NGTCController(q.to(torch.float64), params, output_scale, attenuate, symmetric,
                          recorded_tau if tau is None else tau, mirror=path.startswith(MIRROR_PREFIX))


def fly(ctrl: NGTCController, refs: torch.Tensor, x0: torch.Tensor, plant: QuadDynamics, force=None, torque=None,
        states: bool = False):
    """Closed loop from ``x0`` (B, 17) along ``refs`` (B, T + 1, 93), float64, no gradient.

    Returns Q's input features (B, T, 96) and output a_Q (B, T, 3) [m/s²] as float32 — the distillation data —
    and the position RMSE (B,) [m] with each step's error capped at ``RMSE_CAP_M`` (a tumbling run scores high,
    not NaN). ``force`` / ``torque``: (B, T, 3) external disturbances [N], [N·m], or None. With ``states`` also the
    plant states the controller saw (B, T, 17), float64 (what the NMPC teacher relabels).
    """
    step = ctrl.youla.step_fn(torch.float64, with_io=True)
    state = ctrl.youla.initial_state(refs.shape[0], torch.float64)
    x0 = x0.to(torch.float64)
    x, feats, acts, seen = x0, [], [], []
    sq = torch.zeros(refs.shape[0], dtype=torch.float64)
    steps = refs.shape[1] - 1
    with torch.no_grad():
        for t in range(steps):
            if states:
                seen.append(x)
            state, u, (v, a) = step(state, x, refs[:, t])
            feats.append(v.float())
            acts.append(a.float())
            if force is None:
                x = plant.step(x, u)
            else:
                x = plant.step(x, u, f_ext=force[:, t], tau_ext=torque[:, t])
            e = torch.linalg.norm(x[:, :3] - refs[:, t + 1, :3], dim=1)
            sq += torch.nan_to_num(e, nan=RMSE_CAP_M).clamp(max=RMSE_CAP_M) ** 2
            # rows do not interact; a tumbled row is kept finite so its features stay finite
            x = torch.where(torch.isfinite(x).all(1, keepdim=True), x, x0)
    out = torch.stack(feats, 1), torch.stack(acts, 1), torch.sqrt(sq / steps)
    return out + (torch.stack(seen, 1),) if states else out


def nmpc_labels(X: torch.Tensor, refs: torch.Tensor, params: QuadParams, trajs=None, U=None) -> torch.Tensor:
    """The NMPC teacher's a_Q labels (B, T, 3) [m/s²], float32, at the plant states ``X`` (B, T, 17).

    a_Q = a_T(x, u) − a_PD(x, r): DFBC's position loop a_PD = k_x (p_r − p) + k_v (v_r − v) + a_r (NGTC's DFBC,
    :meth:`quad.dfbc.DFBC.pd_acceleration`) plus this a_Q
    asks for the specific force the NMPC's command u produces — a_T, the velocity change over one step of the
    drag-free nominal model (motor lag included) from x under u, gravity included. ``U`` (B, T, 4): the NMPC's
    commands if known (its own flight); else an NMPC (reset per row) is queried along each row of ``X``, whose
    trajectories ``trajs`` (B) it needs — the DAgger relabelling of a student's flight.
    """
    from .dfbc import DFBC
    from .nmpc import NMPC
    B, T = X.shape[:2]
    X = X.to(torch.float64)
    if U is None:
        U = torch.empty(B, T, 4, dtype=torch.float64)
        nmpc = NMPC(params)
        for b in range(B):
            nmpc.reset()
            xb = X[b].numpy()
            for t in range(T):
                U[b, t] = torch.from_numpy(np.asarray(nmpc.control(xb[t], t * params.dt, trajs[b]), dtype=np.float64))
    model = QuadDynamics(params, drag=False, motor_lag=True)
    x, u = X.reshape(B * T, -1), U.to(torch.float64).reshape(B * T, -1)
    with torch.no_grad():
        a_thrust = (model.step(x, u)[:, 3:6] - x[:, 3:6]) / params.dt
    a_pd = DFBC(params).pd_acceleration(x, refs[:, :T].to(torch.float64).reshape(B * T, -1))
    return torch.nan_to_num(a_thrust - a_pd).reshape(B, T, 3).float()


def fly_nmpc(trajs, refs: torch.Tensor, x0: torch.Tensor, plant: QuadDynamics, ctrl: NGTCController, params: QuadParams):
    """The NMPC teacher's clean flights (no disturbance) from ``x0`` (B, 17) along ``trajs``: what :func:`fly`
    returns for a Q — the features an NGTC of ``ctrl``'s wiring would see on this closed loop (its nominal model
    driven by the applied NMPC commands), the labels of :func:`nmpc_labels` and the capped position RMSE (B,)."""
    from .nmpc import NMPC
    B, steps = refs.shape[0], refs.shape[1] - 1
    X = torch.empty(B, steps + 1, x0.shape[1], dtype=torch.float64)
    U = torch.empty(B, steps, 4, dtype=torch.float64)
    nmpc = NMPC(params)
    for b in range(B):
        nmpc.reset()
        x = x0[b].to(torch.float64).numpy()
        X[b, 0] = torch.from_numpy(x)
        for t in range(steps):
            u = np.asarray(nmpc.control(x, t * params.dt, trajs[b]), dtype=np.float64)
            x_next = plant.step_numpy(x, u)
            x = x_next if np.all(np.isfinite(x_next)) else x0[b].numpy()   # a tumbled row restarts, as in fly
            U[b, t], X[b, t + 1] = torch.from_numpy(u), torch.from_numpy(x)
    e = torch.linalg.norm(X[:, 1:, :3] - refs[:, 1:, :3].to(torch.float64), dim=2)
    rmse = torch.sqrt((e.clamp(max=RMSE_CAP_M) ** 2).mean(1))
    return _features_along(ctrl, X, U, refs), nmpc_labels(X[:, :steps], refs, params, U=U), rmse


def _features_along(ctrl: NGTCController, X: torch.Tensor, U: torch.Tensor, refs: torch.Tensor) -> torch.Tensor:
    """Q's input features (B, T, 96), float32, that an NGTC of ``ctrl``'s wiring sees along plant states ``X``
    (B, ≥ T, 17) under commands ``U`` (B, T, 4) it did not choose: its nominal model driven by the applied commands."""
    B, steps = U.shape[:2]
    with torch.no_grad():
        surprise = torch.zeros_like(X[:, :steps])
        flat = ctrl.nominal.step(X[:, :steps - 1].reshape(-1, X.shape[2]), U[:, :steps - 1].reshape(-1, 4))
        surprise[:, 1:] = X[:, 1:steps] - flat.reshape(B, steps - 1, -1)
        v = ctrl.youla.features(surprise.reshape(B * steps, -1), refs[:, :steps].to(torch.float64).reshape(B * steps, -1))
    return v.reshape(B, steps, -1).float()


def copy_feedforward(refs: torch.Tensor, copy_refs: torch.Tensor, params: QuadParams) -> torch.Tensor:
    """The a_Q (…, 3) [m/s²] under which DFBC flying ``refs`` (…, ≥ 9) commands what it would flying ``copy_refs``:
    a_PD(x, r′) − a_PD(x, r) = K_x (p′ − p) + K_v (v′ − v) + (a′ − a), the same for every state x (only the
    position loop sees it: the rate feed-forward and the heading still follow ``refs``).

    >>> r = torch.zeros(1, 9); r2 = r.clone(); r2[0, 6] = 1.0
    >>> copy_feedforward(r, r2, QuadParams()).tolist()
    [[1.0, 0.0, 0.0]]
    """
    from .dfbc import DFBC
    pd = DFBC(params).pd_acceleration   # affine in the state with the same slope for both: any state will do
    refs, copy_refs = refs.to(torch.float64), copy_refs.to(torch.float64)
    x = torch.zeros(refs.shape[:-1] + (6,), dtype=torch.float64)
    return pd(x, copy_refs) - pd(x, refs)


def copy_labels(a_ff: torch.Tensor, base: torch.Tensor, a_teacher0: torch.Tensor) -> torch.Tensor:
    """The ``"copy"`` teacher's a_Q labels (…, T, 3) [m/s²] on some flight: the copy's feed-forward ``a_ff`` plus
    teacher 0's a_Q on that flight's features ``a_teacher0`` minus teacher 0's a_Q along the copy's own clean flight
    ``base`` — teacher 0's response to the surprise, without its own feed-forward. On the copy's clean flight: a_ff."""
    return a_ff + a_teacher0 - base


def fly_feedforward(ctrl: NGTCController, refs: torch.Tensor, a_ff: torch.Tensor, x0: torch.Tensor,
                    plant: QuadDynamics):
    """DFBC (``ctrl``'s base controller) with the a_Q signal ``a_ff`` (B, ≥ T, 3) [m/s²] from ``x0`` (B, 17) along
    ``refs`` (B, T + 1, 93), float64, no gradient, no disturbance: what :func:`fly` returns — the features an NGTC of
    ``ctrl``'s wiring sees on this closed loop, the signal as its a_Q (float32) and the capped position RMSE (B,)."""
    B, steps = refs.shape[0], refs.shape[1] - 1
    refs, a_ff = refs.to(torch.float64), a_ff.to(torch.float64)
    X = torch.empty(B, steps + 1, x0.shape[1], dtype=torch.float64)
    U = torch.empty(B, steps, ctrl.nominal.input_dim, dtype=torch.float64)
    x = X[:, 0] = x0.to(torch.float64)
    sq = torch.zeros(B, dtype=torch.float64)
    with torch.no_grad():
        for t in range(steps):
            U[:, t] = ctrl.youla.base(x, refs[:, t], a_ff[:, t])
            x_next = plant.step(x, U[:, t])
            e = torch.linalg.norm(x_next[:, :3] - refs[:, t + 1, :3], dim=1)
            sq += torch.nan_to_num(e, nan=RMSE_CAP_M).clamp(max=RMSE_CAP_M) ** 2
            x = X[:, t + 1] = torch.where(torch.isfinite(x_next).all(1, keepdim=True), x_next, X[:, 0])
    return _features_along(ctrl, X, U, refs), a_ff[:, :steps].float(), torch.sqrt(sq / steps)


def copy_teacher(trajs, refs: torch.Tensor, x0: torch.Tensor, plant: QuadDynamics, ctrl: NGTCController,
                 params: QuadParams, scales, rows: torch.Tensor, refine: int = 0, knot_dt: float = 0.1, log=None):
    """The ``"copy"`` teacher's clean flights: for each reference flagged in ``rows`` (N,) bool, DFBC with the
    :func:`copy_feedforward` of its shrunk copy (:func:`quad.trajectories.scaled_copy`) at each of ``scales``,
    keeping the scale with the lowest RMSE to the *original* (scale 1, DFBC alone, included); the other references
    are flown at scale 1. Returns :func:`fly`'s features, labels (the feed-forward, float32) and RMSE, and the
    chosen scale per reference (N,).

    ``refine`` > 0: each flagged reference's feed-forward is then searched further with
    :func:`quad.feedforward.optimal_feedforward` (that many Adam iterations on the evaluation plant, which must be
    ``plant``), from its chosen copy and from the reference itself (the search's best on ``lemniscate_inf`` came from
    the latter); the search's best signal is re-flown here and replaces the copy's only where that flight is closer.
    Its scale is then reported as 0 ("searched"). The label stays a state-independent signal of the reference."""
    from .train import _reference_tensor
    from .trajectories import scaled_copy
    N, T = refs.shape[0], refs.shape[1] - 1
    idx = torch.nonzero(rows).flatten().tolist()
    scales = [float(s) for s in scales if float(s) != 1.0]
    v, a, rmse = fly_feedforward(ctrl, refs, torch.zeros(N, T, 3, dtype=torch.float64), x0, plant)
    chosen = torch.ones(N, dtype=torch.float64)
    if idx and scales:
        copies = [scaled_copy(trajs[i], s) for s in scales for i in idx]
        base = refs[idx].repeat(len(scales), 1, 1)
        ff = copy_feedforward(base, _reference_tensor(copies, params), params)
        cv, ca, cr = fly_feedforward(ctrl, base, ff, x0[idx].repeat(len(scales), 1), plant)
        cr = cr.reshape(len(scales), len(idx))
        best = cr.argmin(0)
        for j, i in enumerate(idx):
            if cr[best[j], j] < rmse[i]:
                k = int(best[j]) * len(idx) + j
                v[i], a[i], rmse[i], chosen[i] = cv[k], ca[k], cr[best[j], j], scales[int(best[j])]
    if idx and refine > 0:
        from .feedforward import optimal_feedforward
        starts = [(i, float(chosen[i])) for i in idx] + [(i, 1.0) for i in idx if float(chosen[i]) != 1.0]
        t0 = time.perf_counter()
        found = optimal_feedforward([trajs[i] for i, _ in starts], [s for _, s in starts], iterations=refine,
                                    knot_dt=knot_dt, params=params)
        if log is not None:
            log(f"copy teacher's search: {len(starts)} starts, mean RMSE {np.mean(found['history'][0]):.3f} → "
                f"{np.mean(found['rmse']):.3f} m in {refine} iterations ({time.perf_counter() - t0:.0f} s)")
        rows_of = [i for i, _ in starts]
        sv, sa, sr = fly_feedforward(ctrl, refs[rows_of], torch.as_tensor(found["a"]), x0[rows_of], plant)
        for k, i in enumerate(rows_of):   # the re-flight decides, not the search's own score
            if sr[k] < rmse[i]:
                v[i], a[i], rmse[i], chosen[i] = sv[k], sa[k], sr[k], 0.0
    return v, a, rmse, chosen


# DistillConfig fields the teachers' flights depend on (with the draw's NGTCTrainConfig, the teachers' files,
# the vehicle parameters and the code); the student's fields (lr, weighting, iterations, ...) are not among them
_FLIGHT_FIELDS = ("teachers", "references", "mirror", "margin", "nmpc_rows", "infeasible_teacher",
                  "infeasible_fallback", "eight_teacher", "copy_scales", "copy_refine", "copy_refine_knot_dt")
_CODE_DIRS = ("quad", "youla", "ren")


def _teacher_cache_file(cfg: DistillConfig, params: QuadParams, shard=(0, 1)):
    """``<teacher_cache>/teachers-<key>.pt``: the key is a SHA-256 of the draw and disturbance settings, the
    teacher fields, the bytes of every teacher file, the vehicle parameters, the torch version, the source of
    quad/, youla/ and ren/ and the process's ``shard`` (rank, world size) — a change to any of them makes another
    file, never a stale hit."""
    import hashlib
    import json
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    settings = {"train": asdict(cfg.train_config()), "distill": {k: getattr(cfg, k) for k in _FLIGHT_FIELDS},
                "params": asdict(params), "torch": torch.__version__, "shard": list(shard)}
    digest.update(json.dumps(settings, sort_keys=True, default=str).encode())
    for path in cfg.teachers:
        if path not in (ZERO_TEACHER, NMPC_TEACHER, COPY_TEACHER):
            digest.update(hashlib.sha256(Path(path.removeprefix(MIRROR_PREFIX)).read_bytes()).digest())
    for folder in _CODE_DIRS:
        for src in sorted((root / folder).rglob("*")):
            if src.suffix in (".py", ".cpp", ".h") and src.is_file():
                digest.update(str(src.relative_to(root)).encode() + hashlib.sha256(src.read_bytes()).digest())
    return Path(cfg.teacher_cache) / f"teachers-{digest.hexdigest()[:24]}.pt"


_CACHE_KEYS = {"choice", "choice_disturbed", "rmse", "clean_v", "clean_a", "disturbed_v", "disturbed_a", "copy_ff",
               "copy_base", "copy_scale", "generator"}


def _read_teacher_cache(path, say):
    """The cached flights in ``path``, or None when there are none or they are unreadable (tensors and plain data
    only: ``torch.load(weights_only=True)`` runs no code from the file)."""
    if not path.exists():
        return None
    try:
        flown = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(flown, dict) or set(flown) != _CACHE_KEYS:
            raise ValueError("not a teacher-flight cache")
    except Exception as exc:   # a torn or foreign file: fly again and overwrite it
        say(f"teacher cache {path} unusable ({type(exc).__name__}); flying the teachers")
        return None
    return flown


def _write_teacher_cache(cache: Path, flown: dict, say):
    """Write ``flown`` under ``cache``: saved aside and renamed, so an interrupted save never leaves a torn file
    under the key, and aside under a name of this process's own, so that two runs writing one key at once (the
    chain runs steps side by side; two configs may differ in the student only) do not rename each other's file."""
    tmp = None
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=cache.parent, prefix=cache.stem + ".", suffix=".tmp")
        os.close(fd)
        torch.save(flown, tmp)
        os.replace(tmp, cache)
    except OSError as exc:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        say(f"teacher cache {cache} not written ({exc}); the run goes on without it")


def _means_over_processes(values: torch.Tensor, *masks: torch.Tensor) -> list:
    """The mean of ``values`` (N,) over each mask's rows (N,) bool, taken over the shards of every process (NaN for
    a mask that holds no row anywhere)."""
    sums = torch.stack([torch.stack([torch.where(m, values, 0.0).sum(), m.sum().to(values.dtype)]) for m in masks])
    sums = youla.sum_over_processes(sums.to(torch.float64))
    return [float(s / n) if n > 0 else math.nan for s, n in sums]


def _teacher_report(teachers: list, rmse: torch.Tensor, choice: torch.Tensor, hard: torch.Tensor, copy_index=None,
                    copy_scale=None, copy_scales=()) -> list:
    """Per teacher, its mean clean RMSE within and beyond the rotor limit and how many references it labels there,
    over every process's shard (``rmse`` (K, N); ``choice``, ``hard`` (N,)). For the copy teacher also, per shrink
    factor the flights chose (``copy_scale`` (N,) among ``copy_scales``, 1 = the reference, 0 = searched), how many
    of its labels came from it."""
    K = len(teachers)
    picked = choice[None] == torch.arange(K)[:, None]   # (K, N)
    stats = torch.stack([torch.where(m, rmse, 0.0).sum(1) for m in (~hard, hard)]
                        + [(picked & m).sum(1).to(rmse.dtype) for m in (~hard, hard)], 1).double()
    counts = youla.sum_over_processes(torch.stack([(~hard).sum(), hard.sum()]).double())
    stats = youla.sum_over_processes(stats)
    report = [{"teacher": p, "rmse_feasible": float(stats[k, 0] / counts[0]) if counts[0] > 0 else None,
               "rmse_infeasible": float(stats[k, 1] / counts[1]) if counts[1] > 0 else None,
               "labels_feasible": int(stats[k, 2]), "labels_infeasible": int(stats[k, 3])} for k, p in enumerate(teachers)]
    if copy_index is not None:
        scales = sorted({0.0, 1.0} | {float(c) for c in copy_scales})
        taken = youla.sum_over_processes(torch.tensor(
            [[float((copy_scale == c).sum()), float(((copy_scale == c) & picked[copy_index]).sum())] for c in scales],
            dtype=torch.float64))
        report[copy_index]["scales"] = {f"{c:g}": int(n) for c, (seen, n) in zip(scales, taken) if seen > 0}
    return report


def choose_teachers(rmse: torch.Tensor, margin: float) -> torch.Tensor:
    """(N,) index of the teacher labelling each reference from the teachers' RMSE (K, N): the best one if it
    beats teacher 0 by ``margin`` (its RMSE < margin × teacher 0's), else teacher 0.

    >>> choose_teachers(torch.tensor([[1.0, 1.0, 1.0], [0.5, 0.9, 2.0]]), 0.8).tolist()
    [1, 0, 0]
    """
    best = rmse.argmin(0)
    return torch.where(rmse.min(0).values < margin * rmse[0], best, torch.zeros_like(best))


def sequence_loss(pred: torch.Tensor, label: torch.Tensor, weighting: str = "none", floor: float = 1.0,
                  disturbed: torch.Tensor | None = None, reference_energy: torch.Tensor | None = None,
                  row_weight: torch.Tensor | None = None, shortfall_weight: float = 1.0,
                  shortfall_rows: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared a_Q error [m²/s⁴] of (B, T, 3) predictions against labels.

    ``"label_scale"`` divides each sequence's error by its mean squared label + ``floor`` [m²/s⁴]; a larger floor
    moves the weighting towards the plain mean (a floor far above every label energy is the plain mean over the
    floor). Why: the loops beyond
    the rotor limit carry labels of 5–10 m/s², so their errors dominate the plain mean, and the students fit the
    thrust-limited eights (labels small or zero) worst — 0.35–0.44 m against labels flying 0.12 on the training set.
    ``"label_scale_clean"`` weighs the rows flagged in ``disturbed`` (B,) by ``1 / floor`` alone: a disturbed
    flight's labels are large because they compensate the force, and that size is what the student must match
    (label_scale cost students H–J their force rejection, 0.07 → 0.29–0.49 m at 10 N in Table III).
    ``"label_scale_reference"`` divides by ``reference_energy`` (B,) + ``floor`` instead: the mean squared clean
    label of each row's reference, so a reference's disturbed flights weigh as its clean flight does.
    ``row_weight`` (B,), if given, multiplies each sequence's term after the weighting (the mean stays over B).
    ``shortfall_weight`` k ≥ 1 on the rows flagged in ``shortfall_rows`` (B,): the error's component along the
    label, where the prediction falls short of it (e·â < 0, â = label / ‖label‖), counts k times instead of once,
    so a prediction δ short of a label costs k δ² and one δ beyond it δ² (a zero label has no direction: symmetric).
    A NaN label marks a step without a label (``dagger_cutoff_m``): it adds nothing, to the error or to the energy.

    >>> p, a = torch.ones(1, 2, 3), torch.zeros(1, 2, 3)
    >>> float(sequence_loss(p, a)), float(sequence_loss(p, a, "label_scale"))
    (3.0, 3.0)
    """
    labelled = torch.isfinite(label).all(-1)                      # (B, T)
    label = torch.where(labelled[..., None], label, torch.zeros_like(label))
    diff = pred - label
    sq = (diff ** 2).sum(-1)
    if shortfall_weight != 1.0:
        if shortfall_rows is None:
            raise ValueError("shortfall_weight needs the rows it applies to (shortfall_rows)")
        norm = torch.linalg.norm(label, dim=-1)
        along = (diff * label).sum(-1) / norm.clamp(min=1e-12)   # the error along the label [m/s²]
        short = torch.where((norm > 0) & shortfall_rows.reshape(-1, 1), along.clamp(max=0.0), torch.zeros_like(along))
        sq = sq + (shortfall_weight - 1.0) * short ** 2
    err = torch.where(labelled, sq, torch.zeros_like(labelled, dtype=pred.dtype))
    if weighting == "label_scale_reference":
        if reference_energy is None:
            raise ValueError("label_scale_reference needs the clean label energy of each row's reference")
        err = err / (reference_energy.reshape(-1, 1).to(err.dtype) + floor)
    elif weighting in ("label_scale", "label_scale_clean"):
        energy = (label ** 2).sum(-1).sum(-1, keepdim=True) / labelled.sum(-1, keepdim=True).clamp(min=1)
        if weighting == "label_scale_clean":
            if disturbed is None:
                raise ValueError("label_scale_clean needs the disturbed flags of the rows")
            energy = torch.where(disturbed.reshape(-1, 1), torch.zeros_like(energy), energy)
        err = err / (energy + floor)
    if row_weight is not None:
        err = err * row_weight.reshape(-1, 1).to(err.dtype)
    return err.mean()


class _Data:
    """The growing distillation set: features (N, T, 96), labels (N, T, 3) [m/s²], both float32.

    Rows come in blocks of one flight per training reference, in reference order, clean and disturbed blocks
    alternating (the teachers' two flights, then each DAgger round's two); row i is reference ``i % n`` and
    disturbed when its block index is odd. ``add`` checks that layout, so nothing else needs storing.
    """

    def __init__(self, references: int):
        self.n = references
        self.v = self.a = None

    def add(self, v, a, disturbed: bool):
        assert v.shape[0] == self.n and disturbed == (len(self) // self.n % 2 == 1), \
            "distillation rows must come in clean / disturbed blocks of every reference"
        self.v = v if self.v is None else torch.cat([self.v, v])
        self.a = a if self.a is None else torch.cat([self.a, a])

    def reference(self, idx):
        return idx % self.n

    def disturbed(self, idx):
        return idx // self.n % 2 == 1

    def __len__(self):
        return 0 if self.v is None else self.v.shape[0]


def distill(cfg: DistillConfig, params: QuadParams = QuadParams(), progress: bool = True, say=print):
    """Run the recipe of the module docstring; returns the :class:`youla.Trainer` (best student in
    ``<checkpoint_dir>/best.pt``) and its history."""
    from .train import (_disturbance, _draw_references, _reference_tensor, _training_plant, beyond_rotor_limit,
                        cost_targets, make_loss, processes_sharing, warm_start)
    torch.set_num_threads(cfg.threads)
    trainer_config = youla.TrainConfig(
        iterations=cfg.iterations, lr=cfg.lr, grad_clip=cfg.grad_clip, log_every=cfg.log_every,
        checkpoint_every=cfg.checkpoint_every, checkpoint_dir=cfg.checkpoint_dir, seed=cfg.seed, progress=progress,
        lr_decay=cfg.lr_decay, validate_every=cfg.validate_every, weight_average=cfg.weight_average,
        weight_average_start=cfg.weight_average_start)
    # before the teachers fly (minutes): a checkpoint of another config is refused, not continued
    youla.check_resume(Path(cfg.checkpoint_dir) / "latest.pt", asdict(trainer_config), asdict(cfg),
                       asdict(DistillConfig()))
    tcfg = cfg.train_config()
    t0 = time.perf_counter()
    rank, world = youla.process_rank_world()
    train_all = _draw_references(tcfg, params, cfg.references, offset=0)
    if cfg.mirror:   # the vehicle and DFBC are symmetric under y → −y, the teachers' world-frame features are not
        train_all = train_all + [mirrored(t) for t in train_all]
    processes_sharing(len(train_all), "training references")
    processes_sharing(cfg.validation, "validation references")
    processes_sharing(cfg.batch, "sequences in a batch")
    if cfg.apg_weight > 0:
        processes_sharing(cfg.train_config(apg=True).batch, "sequences in the APG term's batch")
    hard_all = torch.tensor(beyond_rotor_limit(train_all, params), dtype=torch.bool)
    if cfg.apg_weight > 0 and cfg.apg_references == "infeasible":
        if any(not hard_all[r::world].any() for r in range(world)):
            raise DrawTooSmall("apg_references 'infeasible', but the draw has no reference beyond the rotor limit"
                               + (f" for each of the {world} processes" if world > 1 else ""))
    # under torchrun each process flies, labels and trains on every world-th reference (its shard); the draws of
    # the disturbed flights are made for the whole set and sliced, so the shards together hold the one-process data
    mine = torch.arange(rank, len(train_all), world)
    train_trajs = [train_all[i] for i in mine.tolist()]
    val_trajs = _draw_references(tcfg, params, cfg.validation, offset=VALIDATION_SEED_OFFSET, shard=(rank, world))
    refs, vrefs = (_reference_tensor(t, params).to(torch.float64) for t in (train_trajs, val_trajs))
    x0 = torch.as_tensor(np.stack([t.initial_state(params) for t in train_trajs]))
    vx0 = torch.as_tensor(np.stack([t.initial_state(params) for t in val_trajs]))
    clean = QuadDynamics(params, drag=True, motor_lag=True)
    teachers = [None if p in (NMPC_TEACHER, COPY_TEACHER) else _controller(p, params) for p in cfg.teachers]
    nmpc_index = cfg.teachers.index(NMPC_TEACHER) if NMPC_TEACHER in cfg.teachers else None
    copy_index = cfg.teachers.index(COPY_TEACHER) if COPY_TEACHER in cfg.teachers else None
    fallback_index = cfg.teachers.index(cfg.infeasible_fallback) if cfg.infeasible_fallback else None
    gen = torch.Generator().manual_seed(cfg.seed)

    def disturbed():   # the training plant and disturbances of quad.train, one draw per flight of the whole set
        plant = _training_plant(tcfg, gen, params)
        f, tau = _disturbance(tcfg, gen, len(train_all), refs.shape[1] - 1, torch.float64)
        return plant, f[mine], tau[mine]

    hard = hard_all[mine]
    eight = torch.tensor([is_figure_eight(t) for t in train_trajs], dtype=torch.bool)
    operators = [None if c is None else c.operator for c in teachers]

    def fly_teachers():   # the teachers' clean and disturbed flights, the choice, the labels of both
        flights, copy_scale = [], None
        for k, c in enumerate(teachers):
            if k == copy_index:
                *flight, copy_scale = copy_teacher(train_trajs, refs, x0, clean, teachers[0], params, cfg.copy_scales, hard,
                                                   refine=cfg.copy_refine, knot_dt=cfg.copy_refine_knot_dt, log=say)
                flights.append(tuple(flight))
            elif c is None:
                flights.append(fly_nmpc(train_trajs, refs, x0, clean, teachers[0], params))
            else:
                flights.append(fly(c, refs, x0, clean))
        rmse = torch.stack([fl[2] for fl in flights])
        # the fallback takes part only beyond the rotor limit, against the forced teacher (below)
        choosable = rmse if fallback_index is None else torch.where(
            torch.arange(len(teachers))[:, None] == fallback_index, math.inf, rmse)
        choice = choose_teachers(choosable, cfg.margin)
        copy_ff = copy_base = None
        if copy_index is not None:   # the copy's part of its labels, and teacher 0's a_Q along the copy's clean flight
            copy_ff = flights[copy_index][1]
            with torch.no_grad():
                copy_base = operators[0].rollout(flights[copy_index][0].double()).float()
        forced = cfg.forced_teacher
        forced_index = cfg.teachers.index(forced) if forced else None
        forced_rows = hard & ~eight if cfg.eight_teacher == EIGHT_CHOICE else hard
        if forced:   # one consistent teacher beyond the rotor limit, instead of the per-reference choice
            choice = torch.where(forced_rows, forced_index, choice)
        # the disturbed flights' labels: the same choice among the Q teachers (the NMPC labels clean flights only)
        choice_disturbed = choice if nmpc_index is None else choose_teachers(
            torch.where(torch.arange(len(teachers))[:, None] == nmpc_index, math.inf, choosable), cfg.margin)
        if forced and forced_index != nmpc_index:   # a Q teacher forced there labels the disturbed flights too
            choice_disturbed = torch.where(forced_rows, forced_index, choice_disturbed)
        if cfg.eight_teacher not in ("", EIGHT_CHOICE):   # the eights beyond the limit: their own teacher (the NMPC:
            #                                               on clean flights only)
            eight_index = cfg.teachers.index(cfg.eight_teacher)
            choice = torch.where(hard & eight, eight_index, choice)
            if eight_index != nmpc_index:
                choice_disturbed = torch.where(hard & eight, eight_index, choice_disturbed)
        if fallback_index is not None:   # beyond the limit, where the fallback beats the forced teacher by the margin
            fallback = hard & (rmse[fallback_index] < cfg.margin * rmse[forced_index])
            choice = torch.where(fallback, fallback_index, choice)
            choice_disturbed = torch.where(fallback, fallback_index, choice_disturbed)
        rows = torch.arange(len(train_trajs))
        clean_v = torch.stack([fl[0] for fl in flights])[choice, rows]
        clean_a = torch.stack([fl[1] for fl in flights])[choice, rows]
        del flights
        plant, f, tau = disturbed()
        flown = {k: fly(c, refs, x0, plant, f, tau) for k, c in enumerate(teachers) if c is not None}
        flights = [flown.get(k, flown[0]) for k in range(len(teachers))]   # the NMPC's slot (never chosen): teacher 0's
        if copy_index is not None:   # the copy labels teacher 0's disturbed flight: its feed-forward + the surprise response
            v0, a0 = flown[0][:2]
            flights[copy_index] = (v0, copy_labels(copy_ff, copy_base, a0))
        disturbed_v = torch.stack([fl[0] for fl in flights])[choice_disturbed, rows]
        disturbed_a = torch.stack([fl[1] for fl in flights])[choice_disturbed, rows]
        del flights, flown
        return {"choice": choice, "choice_disturbed": choice_disturbed, "rmse": rmse, "clean_v": clean_v,
                "clean_a": clean_a, "disturbed_v": disturbed_v, "disturbed_a": disturbed_a, "copy_ff": copy_ff,
                "copy_base": copy_base, "copy_scale": copy_scale, "generator": gen.get_state()}

    cache = _teacher_cache_file(cfg, params, (rank, world)) if cfg.teacher_cache else None
    flown = _read_teacher_cache(cache, say) if cache is not None else None
    if flown is None:
        flown = fly_teachers()
        if cache is not None:
            _write_teacher_cache(cache, flown, say)
    else:
        gen.set_state(flown["generator"])   # the DAgger rounds draw their disturbances as after a flight
        say(f"teacher flights read from {cache}")
    choice, choice_disturbed, rmse = flown["choice"], flown["choice_disturbed"], flown["rmse"]
    copy_ff, copy_base = flown["copy_ff"], flown["copy_base"]
    teacher_report = _teacher_report(cfg.teachers, rmse, choice, hard, copy_index, flown["copy_scale"], cfg.copy_scales)
    data = _Data(len(train_trajs))
    data.add(flown["clean_v"], flown["clean_a"], disturbed=False)
    data.add(flown["disturbed_v"], flown["disturbed_a"], disturbed=True)
    clean_energy = (flown["clean_a"] ** 2).sum(-1).mean(-1)   # (N,) [m²/s⁴]: each reference's clean label energy
    del flown
    row_weight = torch.where(hard, cfg.infeasible_weight, 1.0)   # (N,) per training reference
    best_feasible, best_infeasible = _means_over_processes(rmse.gather(0, choice[None])[0], ~hard, hard)
    say(f"teachers flown and chosen in {time.perf_counter() - t0:.0f} s; labelled RMSE feasible "
        f"{best_feasible:.3f} m, infeasible {best_infeasible:.3f} m")

    student = warm_start(replace(cfg, init_from=cfg.start))   # same a_Q as its start, in the class gamma
    ctrl = NGTCController(student, params, cfg.output_scale, symmetric=cfg.symmetric,
                          surprise_time_constant=cfg.surprise_time_constant)
    student_dtype = getattr(torch, cfg.dtype)
    seen = set()   # iterations this process has run (a resumed run has seen none)

    def relabel(v, teacher, X=None):   # X: the flight's states, for the NMPC's rows (clean flights)
        a = torch.empty(v.shape[:2] + (3,))
        with torch.no_grad():
            for k, op in enumerate(operators):
                m = teacher == k
                if not m.any():
                    continue
                if k == copy_index:   # v holds every training reference, in order (student_round)
                    a[m] = copy_labels(copy_ff[m], copy_base[m], operators[0].rollout(v[m].double()).float())
                elif op is None:
                    idx = torch.nonzero(m).flatten()
                    a[m] = nmpc_labels(X[m], refs[m], params, [train_trajs[i] for i in idx.tolist()])
                else:
                    a[m] = op.rollout(v[m].double()).float()
        return a

    def student64():   # the current student for float64 flights
        q = make_q(cfg.seed, cfg.gamma, torch.float64)
        q.load_state_dict({k: v.double() for k, v in student.state_dict().items()})
        return NGTCController(q, params, cfg.output_scale, symmetric=cfg.symmetric,
                              surprise_time_constant=cfg.surprise_time_constant)

    def cut(a, X):   # no labels from the first step the student is dagger_cutoff_m off on
        if cfg.dagger_cutoff_m > 0:
            lost = torch.linalg.norm(X[:, :, :3] - refs[:, :X.shape[1], :3], dim=2) > cfg.dagger_cutoff_m
            a[torch.cumsum(lost, 1) > 0] = math.nan
        return a

    def student_round():
        s64 = student64()
        v, _, r, X = fly(s64, refs, x0, clean, states=True)
        if cfg.nmpc_dagger or nmpc_index is None:
            a = relabel(v, choice, X)
        else:   # the NMPC's rows: no label (relabel would query it); the Q teachers' rows as usual
            q_rows = choice != nmpc_index
            a = relabel(v, torch.where(q_rows, choice, -1))   # -1: no teacher; those rows are set to NaN here
            a[~q_rows] = math.nan
        data.add(v, cut(a, X), disturbed=False)
        plant, f, tau = disturbed()
        v, _, _, X = fly(s64, refs, x0, plant, f, tau, states=True)
        data.add(v, cut(relabel(v, choice_disturbed), X), disturbed=True)
        labelled = torch.isfinite(data.a[-2 * len(train_trajs):]).all(-1)
        kept, steps, sequences = youla.sum_over_processes(
            torch.tensor([float(labelled.sum()), float(labelled.numel()), float(len(data))], dtype=torch.float64))
        return r, float(kept / steps), int(sequences)

    apg_loss = None
    if cfg.apg_weight > 0:   # quad.train's loss on the same references, through the same student
        acfg = cfg.train_config(apg=True)
        rows_apg = torch.nonzero(hard).flatten() if cfg.apg_references == "infeasible" else torch.arange(len(hard))
        apg_trajs = [train_trajs[i] for i in rows_apg.tolist()]
        apg_refs = refs[rows_apg]
        apg_share, apg_part = youla.batch_share(acfg.batch)
        apg_loss = make_loss(replace(acfg, batch=apg_share), ctrl, apg_trajs, apg_refs, params,
                             cost_targets(acfg, apg_trajs, apg_refs, params))
    share, part = youla.batch_share(cfg.batch)   # under torchrun each process draws its part of the batch

    def loss(iteration, g):
        resumed = iteration > 0 and not seen   # the aggregate is not in the checkpoint: rebuild it from the student
        if cfg.dagger_every and iteration > 0 and iteration not in seen and (iteration % cfg.dagger_every == 0 or resumed):
            r, kept, sequences = student_round()
            r_feasible, r_infeasible = _means_over_processes(r, ~hard, hard)
            say(f"DAgger at iteration {iteration}: student RMSE feasible {r_feasible:.3f} m, "
                f"infeasible {r_infeasible:.3f} m; {sequences} sequences"
                + (f" ({100 * kept:.0f} % of the new steps labelled)" if cfg.dagger_cutoff_m > 0 or not cfg.nmpc_dagger else ""))
        seen.add(iteration)
        idx = torch.randint(len(data), (share,), generator=g)
        v, a = data.v[idx], data.a[idx]
        regression = sequence_loss(ctrl.operator.rollout(v.to(student_dtype)), a.to(student_dtype), cfg.row_weighting,
                                   cfg.label_scale_floor, data.disturbed(idx), clean_energy[data.reference(idx)],
                                   row_weight[data.reference(idx)], cfg.shortfall_weight, hard[data.reference(idx)])
        regression = part * regression   # × 1 in one process: the same bits
        return regression if apg_loss is None else regression + cfg.apg_weight * apg_part * apg_loss(iteration, g)

    def validate():   # the geometric mean over every process's shard of the validation references
        r = fly(student64(), vrefs, vx0, clean)[2]
        total, count = youla.sum_over_processes(
            torch.stack([torch.log(r.clamp(min=1e-6)).sum(), torch.tensor(float(len(r)), dtype=r.dtype)]))
        return float(torch.exp(total / count))

    trainer = youla.Trainer(ctrl.q_operator, loss, trainer_config,
                            metadata={"config": asdict(cfg), "output_scale": cfg.output_scale,
                                      "teachers": teacher_report},
                            validate=validate, config_defaults=asdict(DistillConfig()))
    history = trainer.train()
    return trainer, history


def main(raw: dict, source: str, iterations=None) -> int:
    """``python -m quad.train --config C`` with ``"method": "distill"`` in C."""
    try:
        cfg = load_distill_config(raw, source)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if iterations is not None:
        cfg.iterations = iterations
    t0 = time.perf_counter()
    first = youla.process_rank_world()[0] == 0   # under torchrun one process speaks for all
    try:
        trainer, _ = distill(cfg, progress=first, say=lambda s: first and print(s, file=sys.stderr, flush=True))
    except (youla.CheckpointError, DrawTooSmall) as exc:   # another config's checkpoint; a draw too small to split
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except youla.TrainingDiverged as exc:   # one line, as for bad input; the run's earlier checkpoints stay
        print(f"error: training stopped: {exc}; the checkpoints written before it are kept in {cfg.checkpoint_dir} "
              f"(a smaller lr or grad_clip is another config: give it another checkpoint_dir)", file=sys.stderr)
        return 1
    if first:
        print(f"distilled to iteration {trainer.iteration} in {time.perf_counter() - t0:.1f} s; best validation "
              f"(geometric mean RMSE) {trainer.best_validation:.4g} m at iteration {trainer.best_iteration} "
              f"({cfg.checkpoint_dir}/best.pt)")
    return 0
