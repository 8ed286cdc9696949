"""NGTC: DFBC with a Youla REN operator in the position loop (a_Q), built from ``youla`` and ``ren``.

u_t = DFBC(x_t, r_t, a_Q,t),  a_Q,t = s_out · Q(features(x_t − Ĝ(x_{t−1}, u_{t−1}), r_t))

- Ĝ: :class:`quad.dynamics.QuadDynamics` with the nominal parameters, no drag, with the motor lag
  (the controller's own model; the simulator exposes the rotor thrusts, so the full 17-state is
  used as the measurement).
- Q: :class:`ren.LipschitzREN` with input 96, state 32, hidden 256, output 3, no biases (zero
  surprise and zero reference features ⇒ a_Q = 0).
- Features (96, bounded): the surprise scaled per component to O(1) [17], and a window of the
  future reference in a frame relative to the current reference — 13 samples 0.1 s apart of
  (p_ref(t+τ) − p_ref(t))/5 m and v_ref(t+τ)/10 m/s [78], plus ψ̇_ref/5 [1]. The reference is
  state-independent and bounded, so Q's input stays bounded and the contraction argument holds.
- The certified Lipschitz bound of a_Q with respect to the scaled features is s_out · γ.
- Optional mirror symmetry (``symmetric=True``, recorded in the checkpoint): a_Q = ½ (Q(v) + M_a Q(M_v v)) with
  the reflection y → −y of the features (M_v) and of a_Q (M_a) — one REN run on two states. NGTC then flies every
  reference's mirror image as the reflection of the original, like DFBC and the vehicle; Q's certificate and
  the bound s_out · γ are unchanged (orthogonal maps, a convex combination).
- Optional thrust-aware attenuation (``attenuate=True``): a_Q enters DFBC as
  min(1, ‖a_ref + g e_z‖/g) · a_Q. DFBC turns a_Q into an attitude change of about ‖a_Q‖/‖F/m‖,
  so near the top of a fast vertical loop (‖a_ref + g e_z‖ ≈ 2.5 m/s²) an unattenuated a_Q tilts
  the thrust four times more than at hover (measured: the torque saturates and the vehicle
  tumbles). The factor depends on the reference only and is ≤ 1: Q's certificate and the
  Lipschitz bound s_out · γ (per fixed reference) are unchanged.
- Optional low-pass on the surprise (``surprise_time_constant`` τ [s], recorded in the checkpoint; 0: none): Q sees
  the 17 scaled surprise components through f_t = ρ f_{t−1} + (1 − ρ) s_t, ρ = τ / (τ + dt)
  (:class:`youla.LowPassInputOperator`), the reference window unfiltered. The filter contracts and passes every
  signal with gain ≤ 1, so the cascade contracts and the bound s_out · γ holds. Why: beyond the rotor limit the
  surprise's fast content is what Q answers with its largest pushes (``docs/ngtc_experiments.md``).
- Optional bound on the augmentation (``a_q_radius`` r [m/s²]; None: none): a_Q enters DFBC projected onto the ball
  ‖a_Q‖ ≤ r, a_Q · min(1, r/‖a_Q‖). The projection is a static map with gain ≤ 1 and is nonexpansive, so Q's
  certificate and the bound s_out · γ hold, and for any weights the acceleration DFBC is asked for is at most r
  m/s² from its own, a_ref + a_PD, in the same state (the base loop's own margin has to cover r, not Q). A deployment option, not
  recorded in checkpoints; ``python -m quad.experiments output-bound`` measures it on the shipped Q, and
  ``python -m quad.evaluate --a-q-radius R`` flies any NGTC with it.
- Ablation of Q's inputs (``q_inputs``, :data:`Q_INPUTS`): ``"reference"`` zeroes the surprise (Q becomes a
  feed-forward of the reference window alone), ``"surprise"`` zeroes the window (Q a feedback of the surprise
  alone). A coordinate projection has norm ≤ 1, so Q's certificate and the bound s_out · γ hold for either; it is
  a measurement (``python -m quad.experiments channels``), not a controller anyone trained.
"""
from __future__ import annotations

import math
import numbers
from pathlib import Path

import numpy as np
import torch

import ren
import youla

from . import _xp as xp
from .dfbc import DFBC, REF_DIM
from .dynamics import STATE_DIM, QuadDynamics, mirror_state_matrix
from .params import QuadParams

__all__ = ["Q_INPUTS", "reference_features", "FEATURE_DIM", "WINDOW", "WINDOW_DT", "NGTCController", "DeployedNGTC",
           "check_a_q_radius", "mirror_feature_matrix", "mirror_operator", "symmetrised", "load_q", "load_ngtc",
           "checkpoint_wiring", "check_checkpoint", "split_low_pass", "LOW_PASS_SUFFIX", "make_q", "ngtc_reference"]

WINDOW, WINDOW_DT = 13, 0.1
FEATURE_DIM = 17 + 6 * WINDOW + 1  # 96
# per-component scale of the surprise (one 10 ms step): position, velocity, attitude, rates, rotor thrusts
SURPRISE_SCALE = np.array([1e-2] * 3 + [0.05] * 3 + [1e-2] * 4 + [0.5] * 3 + [0.2] * 4)
_INVERSE_SURPRISE_SCALE = 1.0 / SURPRISE_SCALE
# which of Q's two inputs it sees: both, the reference window alone (surprise zeroed), the surprise alone
# (window zeroed)
Q_INPUTS = ("all", "reference", "surprise")


def make_q(seed: int = 0, gamma: float = 1.0, dtype=torch.float32) -> ren.LipschitzREN:
    return ren.LipschitzREN(FEATURE_DIM, 32, 256, 3, gamma=gamma, bias=False, zero_output_init=True,
                            init="long_memory", seed=seed, dtype=dtype)


def reference_features(traj, t: np.ndarray) -> np.ndarray:
    """(…, 79) window features of ``traj`` at times ``t`` (numpy)."""
    t = np.asarray(t, dtype=np.float64)
    now = traj.sample(t)
    taus = WINDOW_DT * np.arange(1, WINDOW + 1)
    fut = traj.sample(t[..., None] + taus)
    dp = (fut["p"] - now["p"][..., None, :]) / 5.0
    v = fut["v"] / 10.0
    f = np.concatenate([dp, v], axis=-1).reshape(t.shape + (6 * WINDOW,))
    return np.concatenate([f, now["yaw_rate"][..., None] / 5.0], axis=-1)


def mirror_feature_matrix() -> np.ndarray:
    """(96, 96) signed permutation: Q's features reflected in the x–z plane (y → −y) — the surprise by
    :func:`quad.dynamics.mirror_state_matrix` (the nominal model is symmetric, so the surprise reflects as the
    state does), each window sample's Δp and v with y negated, ψ̇_ref negated."""
    window = np.tile([1.0, -1.0, 1.0, 1.0, -1.0, 1.0], WINDOW)
    M = np.zeros((FEATURE_DIM, FEATURE_DIM))
    M[:17, :17] = mirror_state_matrix()
    M[17:, 17:] = np.diag(np.concatenate([window, [-1.0]]))
    return M


def _mirror_maps():
    """(features (96, 96), a_Q (3, 3)): the reflection y → −y on Q's input and on its output."""
    return mirror_feature_matrix(), np.diag([1.0, -1.0, 1.0])


def mirror_operator(operator):
    """Q's mirror image, a_Q'(v) = M_out · Q(M_feat · v) (M_out = diag(1, −1, 1)): flies the mirror image of
    every reference (:func:`quad.trajectories.mirrored`) as Q flies the original, reflected — certified as Q is
    (:class:`youla.FramedOperator`). Why: learnt Qs are not symmetric (the student F flies ``hor_loop_inf`` at
    4.6 m and its mirror image at 1.05), so a Q and its image are two teachers with different strengths."""
    return youla.FramedOperator(operator, *_mirror_maps())


def symmetrised(operator):
    """½ (Q + mirror_operator(Q)): one REN, two states — exactly mirror-equivariant (the closed loop on a
    reference's mirror image is the reflection of the original's), contracting as Q is (the two states do not
    interact) and Lipschitz with Q's bound (½ γ + ½ γ). Why: trained world-frame Qs fly a loop and its mirror image
    to different errors (F: 4.6 m vs 1.05 m on ``hor_loop_inf``); the symmetrised student R, untrained, already
    scored 0.0443 m on the held-out draw against R's 0.0492. Costs a second REN step per control step."""
    return youla.GroupAverageOperator(operator, [(np.eye(FEATURE_DIM), np.eye(3)), _mirror_maps()])


def check_a_q_radius(a_q_radius):
    """The bound on the augmentation as a float [m/s²], or None for none; ValueError (one line) unless it is a
    finite radius > 0. Shared by :class:`NGTCController` and the commands that take it, which check before flying.

    Examples
    --------
    >>> check_a_q_radius("5"), check_a_q_radius(None)
    (5.0, None)
    """
    if a_q_radius is None:
        return None
    try:
        radius = float(a_q_radius)
    except (TypeError, ValueError):
        radius = float("nan")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"a_q_radius must be a finite radius > 0 m/s² (or None), got {a_q_radius!r}")
    return radius


class NGTCController:
    """The NGTC wiring: :class:`youla.YoulaController` with the DFBC, the nominal model and a REN.

    The reference handed to the controller is r = [DFBC reference (14), window features (79)].
    ``symmetric``: a_Q = ½ (Q + its mirror image) (:func:`symmetrised`); ``mirror``: the operator replaced by
    its mirror image (:func:`mirror_operator`). ``q_operator`` is Q itself (what training updates),
    ``operator`` what the loop runs. ``q_inputs`` (:data:`Q_INPUTS`): what Q is shown, for ablations (module
    docstring); ``"all"`` is NGTC.
    """

    def __init__(self, q_model: ren.LipschitzREN, params: QuadParams = QuadParams(), output_scale: float = 10.0,
                 attenuate: bool = False, symmetric: bool = False, surprise_time_constant: float = 0.0, *,
                 mirror: bool = False, q_inputs: str = "all", a_q_radius: float = None):
        if q_inputs not in Q_INPUTS:
            raise ValueError(f"q_inputs must be one of {', '.join(Q_INPUTS)}, got {q_inputs!r}")
        self.a_q_radius = check_a_q_radius(a_q_radius)
        self.params, self.attenuate, self.symmetric, self.q_inputs = params, attenuate, symmetric, q_inputs
        self.dfbc = DFBC(params)
        self.nominal = QuadDynamics(params, drag=False, motor_lag=True)
        self.q_operator = youla.RENOperator(q_model, output_scale=output_scale)   # the trained module
        self.operator = symmetrised(self.q_operator) if symmetric else self.q_operator
        if mirror:   # Q's mirror image (mirror_operator)
            self.operator = mirror_operator(self.operator)
        if surprise_time_constant < 0 or not np.isfinite(surprise_time_constant):
            raise ValueError(f"surprise_time_constant must be ≥ 0 s, got {surprise_time_constant}")
        self.surprise_time_constant = float(surprise_time_constant)
        if surprise_time_constant > 0:   # outside the mirror frames: one pole on all 17 commutes with their maps
            self.operator = youla.LowPassInputOperator(
                self.operator, STATE_DIM, surprise_time_constant / (surprise_time_constant + params.dt))
        base = _SplitReference(self.dfbc, params.gravity if attenuate else None, self.a_q_radius)

        show_surprise, show_window = q_inputs != "reference", q_inputs != "surprise"

        def features(surprise, r):
            scaled = surprise * xp.const(_INVERSE_SURPRISE_SCALE, surprise)
            window = r[..., REF_DIM:]
            return xp.cat([scaled if show_surprise else scaled * 0.0, window if show_window else window * 0.0], axis=-1)

        self.youla = youla.YoulaController(base, self.nominal, self.operator, features=features)

    @property
    def lipschitz_bound(self):
        return self.operator.lipschitz_bound

    def deploy(self, compiled: bool = True):
        """One instance, numpy in and out (:meth:`youla.YoulaController.deploy`). With ``compiled`` the
        deployment is staged (:class:`youla.StagedDeployedController`): Q's input (nominal model, surprise,
        features, the mirror frames) and the command (the frames' average, DFBC and its allocation) are each
        one function of generated C traced from the same code (:func:`quad.codegen.compile_stage`), and Q's
        REN runs in its compiled stepper between them — three calls per step, none of the numpy path's
        dozens of small operations."""
        if not compiled:
            return self.youla.deploy()
        from .codegen import compile_stage
        return self.youla.deploy(stage_compiler=compile_stage, sizes=(STATE_DIM, REF_DIM + FEATURE_DIM - STATE_DIM,
                                                                       self.nominal.input_dim))


class _SplitReference:
    """DFBC fed with the first 14 entries of the extended reference; with ``attenuation_g`` set,
    a_Q is scaled by min(1, ‖a_ref + g e_z‖/g), with ``a_q_radius`` r then projected onto ‖a_Q‖ ≤ r (see the
    module docstring)."""

    accepts_augmentation = True
    supports_numpy = True

    def __init__(self, dfbc, attenuation_g=None, a_q_radius=None):
        self.dfbc, self.attenuation_g, self.a_q_radius = dfbc, attenuation_g, a_q_radius

    def __call__(self, x, r, a=None):
        if a is not None and self.attenuation_g is not None:
            g = self.attenuation_g
            thrust = xp.norm(r[..., 6:9] + xp.const([0.0, 0.0, g], r)) / g
            a = a * xp.where(thrust < 1.0, thrust, thrust * 0 + 1.0)[..., None]
        if a is not None and self.a_q_radius is not None:
            square = xp.dot(a, a)
            one = square * 0 + 1.0
            outside = square > self.a_q_radius ** 2
            # no square root of ‖a‖² where the projection does not act: at a = 0 its derivative is infinite, and
            # a Q initialised to output zero would train on NaN gradients
            a = a * xp.where(outside, self.a_q_radius / xp.sqrt(xp.where(outside, square, one)), one)[..., None]
        return self.dfbc(x, r[..., :REF_DIM], a)


def ngtc_reference(traj, t: np.ndarray) -> np.ndarray:
    """NGTC's extended reference rows (…, 14 + 79): the DFBC reference and the window features."""
    return np.concatenate([traj.reference(t), reference_features(traj, t)], axis=-1)


class DeployedNGTC:
    """Single-instance NGTC for the evaluation harness: ``control(x17, t, traj)``.

    ``compiled``: DFBC and nominal model as generated C (default); the reference rows are
    tabulated once per trajectory on the control grid (:class:`quad.trajectories.GridReference`).
    """

    def __init__(self, q_model, params: QuadParams = QuadParams(), output_scale: float = 10.0, compiled: bool = True,
                 attenuate: bool = False, symmetric: bool = False, surprise_time_constant: float = 0.0,
                 a_q_radius: float = None):
        from .trajectories import GridReference
        self.ctrl = NGTCController(q_model, params, output_scale, attenuate, symmetric, surprise_time_constant,
                                   a_q_radius=a_q_radius)
        self.params = params
        self._deployed = self.ctrl.deploy(compiled)
        self._reference = GridReference(ngtc_reference, params.dt)

    def reset(self):
        self._deployed.reset()

    def control(self, x, t, traj):
        return self._deployed(x, self._reference(traj, t))


def load_q(path: str):
    """(Q, training metadata) from a training checkpoint or a ``ren.save`` file (metadata ``{}``).
    Raises :class:`ren.errors.RENFileError` for unusable files, ValueError for a REN of other sizes."""
    from ren.errors import RENFileError
    from ren.io import from_payload, load_payload
    obj = load_payload(path)
    is_checkpoint = obj.get("kind") == "ngtc-training-checkpoint"
    payload = obj
    if is_checkpoint:
        inner = obj.get("ren")
        payload = inner.get("ren") if isinstance(inner, dict) else None
        if not isinstance(payload, dict):
            raise RENFileError(f"{path}: an NGTC training checkpoint without its Q (no REN payload at 'ren.ren')")
    q = from_payload(payload, path)
    sizes = (q.input_dim, q.state_dim, q.hidden_dim, q.output_dim)
    if not isinstance(q, ren.LipschitzREN) or sizes != (FEATURE_DIM, 32, 256, 3):
        raise ValueError(f"{path}: NGTC's Q must be a LipschitzREN of sizes ({FEATURE_DIM}, 32, 256, 3), "
                         f"got {type(q).__name__} {sizes}")
    meta = obj.get("metadata", {}) if is_checkpoint else {}
    checkpoint_wiring(meta, path)        # a wiring no controller can fly is refused here, before anything flies
    return q, meta


LOW_PASS_SUFFIX = "@surprise_tau="  # "PATH@surprise_tau=T": PATH's Q with its surprise low-passed at T s (not as trained)


def split_low_pass(name: str) -> tuple[str, float | None]:
    """``"PATH@surprise_tau=T"`` → (PATH, T [s]); any other name → (name, None). The suffix flies PATH's Q with its
    surprise input low-passed at T instead of the time constant its checkpoint records (the cascade keeps Q's
    certificate and bound: :class:`youla.LowPassInputOperator`). ValueError for a T that is not a number in 0–10 s.

    Examples
    --------
    >>> split_low_pass("models/ngtc.pt@surprise_tau=0.05"), split_low_pass("models/ngtc.pt")
    (('models/ngtc.pt', 0.05), ('models/ngtc.pt', None))
    """
    path, sep, tau = name.partition(LOW_PASS_SUFFIX)
    if not sep:
        return name, None
    try:
        value = float(tau)
    except ValueError:
        value = float("nan")
    if not 0 <= value <= 10.0:   # also refuses nan
        raise ValueError(f"{name}: the surprise time constant after {LOW_PASS_SUFFIX!r} must be a number in 0–10 s")
    return path, value


def check_checkpoint(name: str) -> str:
    """Check an NGTC checkpoint name before anything flies, and return its file's path.

    ``name`` is a checkpoint path, optionally ending in ``@surprise_tau=T`` (:func:`split_low_pass`). Raises
    ValueError for a bad T, a missing file or a REN of other sizes, and :class:`ren.errors.RENFileError` for an
    unusable file — each a one-line message a command line can print, rather than a failure inside a worker.

    Examples
    --------
    >>> check_checkpoint("no/such/file.pt@surprise_tau=0.05")
    Traceback (most recent call last):
    ...
    ValueError: no/such/file.pt: no such NGTC checkpoint
    """
    path = split_low_pass(name)[0]
    if not Path(path).is_file():
        raise ValueError(f"{path}: {'not a file' if Path(path).exists() else 'no such NGTC checkpoint'}")
    load_q(path)
    return path


def load_ngtc(path: str = "models/ngtc.pt", params: QuadParams = QuadParams(), compiled: bool = True,
              a_q_radius: float = None) -> DeployedNGTC:
    """Load the shipped checkpoint (a training checkpoint or a ``ren.save`` file); ``a_q_radius`` [m/s²] bounds
    the augmentation (:class:`NGTCController`). ``path`` may end in ``@surprise_tau=T`` (:func:`split_low_pass`)."""
    path, override = split_low_pass(path)
    q, meta = load_q(path)
    scale, attenuate, symmetric, tau = checkpoint_wiring(meta)
    tau = tau if override is None else override
    return DeployedNGTC(q.to(torch.float64), params, scale, compiled, attenuate, symmetric, tau, a_q_radius)


def checkpoint_wiring(meta: dict, source: str = "checkpoint"):
    """(output_scale [m/s² per unit of Q's output], attenuate, symmetric, surprise_time_constant [s]) a checkpoint's Q
    was trained with, from its metadata (:func:`load_q`) — :class:`NGTCController`'s arguments after ``params``; a
    bare ``ren.save`` file (no metadata) gets the defaults (10, False, False, 0).

    Raises :class:`ren.errors.RENFileError` (one line, naming ``source``) for a wiring no controller can fly: a scale
    that is not a positive finite number (it multiplies Q's bound), a flag that is not true or false (``bool("false")``
    is True), a time constant outside 0–10 s."""
    from ren.errors import RENFileError
    config = meta.get("config", {}) if isinstance(meta, dict) else None
    if not isinstance(config, dict):
        raise RENFileError(f"{source}: the checkpoint's metadata is not a dictionary with a config dictionary")
    scale = meta.get("output_scale", 10.0)
    flags = {k: config.get(k, False) for k in ("attenuate", "symmetric")}
    tau = config.get("surprise_time_constant", 0.0)

    def number(v):
        return not isinstance(v, (bool, np.bool_)) and isinstance(v, numbers.Real) and math.isfinite(v)
    if not (number(scale) and scale > 0):
        raise RENFileError(f"{source}: output_scale must be a positive finite number [m/s²], got {scale!r}")
    for k, v in flags.items():
        if not isinstance(v, (bool, np.bool_)):
            raise RENFileError(f"{source}: config {k} must be true or false, got {v!r}")
        flags[k] = bool(v)
    if not (number(tau) and 0 <= tau <= 10.0):
        raise RENFileError(f"{source}: config surprise_time_constant must be a number in 0–10 s, got {tau!r}")
    return float(scale), flags["attenuate"], flags["symmetric"], float(tau)
