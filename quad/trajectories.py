"""Reference trajectories as data: flat outputs p, v, a, j, s (and heading) as analytic functions
of time, with a smooth start from hover, plus their actuator-feasibility ratio.

Every trajectory is a sum of terms c·sin(k θ(t) + φ) per axis with a common phase θ(t) whose rate
ramps from 0 to ω_max: θ̇ = ω (1 − e^{−(t/τ)²}) (velocity and acceleration start at zero). Derivatives up to snap follow from Faà di Bruno's
formula, so references are exact, not finite-differenced. Heading ψ_ref points along the horizontal
reference velocity (fixed at 0 for the vertical loop, whose horizontal velocity changes sign).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Tuple

import numpy as np
from scipy.special import erf as _erf

from .params import QuadParams

__all__ = ["Trajectory", "TRAJECTORIES", "make_trajectory", "lissajous", "random_loop", "feasibility_ratio",
           "scaled_copy", "neighbour", "feasible_copy", "mirrored", "is_figure_eight",
           "required_thrusts", "GridReference", "flat_state"]


@dataclass(frozen=True)
class Trajectory:
    """``terms[axis]`` is a list of (amplitude c, multiplier k, phase φ) meaning c·sin(k θ + φ);
    ``center`` offsets the position; θ̇ ramps to ``omega`` rad/s with time constant ``ramp`` s."""

    name: str
    terms: Tuple[tuple, tuple, tuple]
    omega: float
    ramp: float = 1.0
    duration: float = 10.0
    center: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    description: str = ""
    heading: str = "velocity"  # "velocity": ψ along the horizontal reference velocity; "fixed": ψ ≡ 0

    def _phase(self, t):
        """θ and its first four derivatives; θ̇ = ω (1 − e^{−(t/τ)²}), so v(0) = a(0) = 0 (hover)."""
        t = np.asarray(t, dtype=np.float64)
        w, tau = self.omega, self.ramp
        E = np.exp(-(t / tau) ** 2)
        erf = _erf(t / tau)
        th0 = w * (t - tau * math.sqrt(math.pi) / 2 * erf)
        th1 = w * (1 - E)
        th2 = w * (2 * t / tau ** 2) * E
        th3 = w * (2 / tau ** 2) * E * (1 - 2 * t ** 2 / tau ** 2)
        th4 = w * (4 * t / tau ** 4) * E * (2 * t ** 2 / tau ** 2 - 3)
        return [th0, th1, th2, th3, th4]

    def sample(self, t, derivatives: int = 4) -> dict:
        """Flat outputs at times ``t`` [s] (scalar or array of any shape (…)): p, v, a, j, s (…, 3), yaw,
        yaw_rate (…).

        ``derivatives`` = 2 computes p, v and a only (no "j" and "s" keys), as :func:`required_thrusts` needs.
        The value at a time does not depend on the shape it is asked in, to the last bit: a 0-d time is
        evaluated as a one-element array, because numpy's scalar and vector (SIMD) routines for sin, cos and
        powers round differently, and a step-by-step loop must see the references a batched one sees."""
        t = np.asarray(t, dtype=np.float64)
        if t.ndim == 0:
            return {key: value[0] for key, value in self.sample(t[None], derivatives).items()}
        th = self._phase(t)
        out = [np.zeros(np.shape(t) + (3,)) for _ in range(derivatives + 1)]
        t1, t2, t3, t4 = th[1], th[2], th[3], th[4]
        for axis, terms in enumerate(self.terms):
            for c, k, phi in terms:
                arg = k * th[0] + phi
                sin, cos = np.sin(arg), np.cos(arg)
                g = [c * sin, c * k * cos, -c * k ** 2 * sin, -c * k ** 3 * cos, c * k ** 4 * sin]  # d^n/dθ^n
                out[0][..., axis] += g[0]
                out[1][..., axis] += g[1] * t1
                out[2][..., axis] += g[2] * t1 ** 2 + g[1] * t2
                if derivatives > 2:
                    out[3][..., axis] += g[3] * t1 ** 3 + 3 * g[2] * t1 * t2 + g[1] * t3
                    out[4][..., axis] += g[4] * t1 ** 4 + 6 * g[3] * t1 ** 2 * t2 + g[2] * (3 * t2 ** 2 + 4 * t1 * t3) + g[1] * t4
        out[0] = out[0] + np.asarray(self.center)
        yaw, yaw_rate = self._heading(th)
        flat = dict(zip(("p", "v", "a", "j", "s"), out))
        return {**flat, "yaw": yaw, "yaw_rate": yaw_rate}

    def _heading(self, th):
        """ψ = atan2(y', x') with ' = d/dθ (θ̇ ≥ 0, so this is the velocity direction and it is
        defined at the start from hover); ψ̇ = θ̇ (x'y'' − y'x'')/(x'² + y'²)."""
        if self.heading == "fixed":
            zero = np.zeros(np.shape(th[0]))
            return zero, zero
        d1, d2 = [], []
        for axis in (0, 1):
            a1 = np.zeros(np.shape(th[0]))
            a2 = np.zeros(np.shape(th[0]))
            for c, k, phi in self.terms[axis]:
                a1 = a1 + c * k * np.cos(k * th[0] + phi)
                a2 = a2 - c * k * k * np.sin(k * th[0] + phi)
            d1.append(a1)
            d2.append(a2)
        yaw = np.arctan2(d1[1], d1[0])
        rate = th[1] * (d1[0] * d2[1] - d1[1] * d2[0]) / (d1[0] ** 2 + d1[1] ** 2 + 1e-9)
        return yaw, rate

    def reference(self, t) -> np.ndarray:
        """The DFBC reference vector(s) r = [p, v, a, j, ψ, ψ̇] (…, 14)."""
        s = self.sample(t)
        return np.concatenate([s["p"], s["v"], s["a"], s["j"], s["yaw"][..., None], s["yaw_rate"][..., None]], axis=-1)

    def initial_state(self, params: QuadParams) -> np.ndarray:
        from .dynamics import hover_state
        return hover_state(params, tuple(self.sample(np.array(0.0))["p"]))


def _circle(name, radius, speed, plane="xy", duration=10.0, ramp=1.0, desc=""):
    w = speed / radius
    # start at the circle's point nearest the origin is irrelevant: centre it so p(0) = 0
    if plane == "xy":
        terms = (((radius, 1.0, math.pi / 2),), ((radius, 1.0, 0.0),), ())
        center = (-radius, 0.0, 2.0)
    else:  # vertical loop in x-z
        terms = (((radius, 1.0, 0.0),), (), ((radius, 1.0, -math.pi / 2),))
        center = (0.0, 0.0, radius + 2.0)
    return Trajectory(name, terms, w, ramp, duration, center, desc, "velocity" if plane == "xy" else "fixed")


def _lemniscate(name, radius, speed, duration=10.0, ramp=1.0, desc=""):
    """Heading fixed: along-velocity heading needs yaw accelerations at the crossing beyond the
    weak yaw authority (κ·2·u_max = 0.27 N·m), which would make every lemniscate "infeasible"."""
    # Gerono: x = R cos θ, y = R sin θ cos θ = (R/2) sin 2θ; mean speed ≈ speed
    w = speed / (1.2 * radius)
    terms = (((radius, 1.0, math.pi / 2),), ((radius / 2, 2.0, 0.0),), ())
    return Trajectory(name, terms, w, ramp, duration, (0.0, 0.0, 2.0), desc, "fixed")


TRAJECTORIES = {
    "hor_loop": _circle("hor_loop", 5.0, 12.0, "xy", desc="horizontal circle R 5 m, 12 m/s"),
    "ver_loop": _circle("ver_loop", 4.0, 7.0, "xz", desc="vertical circle R 4 m, 7 m/s"),
    "lemniscate": _lemniscate("lemniscate", 5.0, 10.0, desc="Gerono lemniscate R 5 m, ~10 m/s"),
    "hor_loop_inf": _circle("hor_loop_inf", 5.0, 17.5, "xy", desc="horizontal circle R 5 m, 17.5 m/s"),
    "ver_loop_inf": _circle("ver_loop_inf", 4.0, 14.0, "xz", desc="vertical circle R 4 m, 14 m/s"),
    "lemniscate_inf": _lemniscate("lemniscate_inf", 5.0, 13.0, desc="Gerono lemniscate R 5 m, ~13 m/s"),
    "circle_fig2": _circle("circle_fig2", 15.0 ** 2 / 45.0, 15.0, "xy", desc="Fig. 2: 15 m/s, 45 m/s² (R 5 m)"),
    "circle_fig3": _circle("circle_fig3", 15.0 ** 2 / 40.0, 15.0, "xy", desc="Fig. 3: 15 m/s, 40 m/s² (R 5.6 m)"),
}


def lissajous(seed: int, params: QuadParams = QuadParams(), max_ratio: float = 1.1, duration: float = 10.0) -> Trajectory:
    """A random Lissajous trajectory with the paper's ranges, kept only if its peak required
    rotor thrust is ≤ ``max_ratio``·u_max (drawing again otherwise)."""
    g = np.random.default_rng(seed)

    def candidates():
        for _ in range(1000):
            Ax, Ay = g.uniform(0, 20, 2)
            Az = g.uniform(0, 3)
            wx, wy, wz = g.uniform(0, 5, 3)
            px, py, pz = g.uniform(0, 2 * math.pi, 3)
            terms = (((Ax, wx, px),), ((Ay, wy, py),), ((Az, wz, pz),))
            # subtract the start so p(0) is (0, 0, 2)
            p0 = (Ax * math.sin(px), Ay * math.sin(py), Az * math.sin(pz))
            yield Trajectory(f"lissajous_{seed}", terms, 1.0, 1.0, duration, (-p0[0], -p0[1], 2.0 - p0[2]),
                             f"Lissajous A=({Ax:.1f},{Ay:.1f},{Az:.1f}) ω=({wx:.2f},{wy:.2f},{wz:.2f})")

    traj = _first_within(candidates(), params, -math.inf, max_ratio)
    if traj is not None:
        return traj
    raise RuntimeError("no feasible Lissajous trajectory found")  # pragma: no cover


EIGHT_HEADINGS = ("velocity", "fixed")  # random_loop's eight_heading


def random_loop(seed: int, params: QuadParams = QuadParams(), max_ratio: float = 1.1, duration: float = 10.0,
                min_ratio: float = 0.0, eight_heading: str = "velocity", max_speed: float = 18.0) -> Trajectory:
    """A random closed loop — a circle or a Gerono figure-eight — in a random plane (horizontal,
    vertical or tilted: ¼, ½, ¼), radius 2–8 m, speed 3–``max_speed`` m/s, kept only if its peak required
    rotor thrust is ≤ ``max_ratio``·u_max (and ≥ ``min_ratio``·u_max: with ``min_ratio`` > 1 the
    loop is infeasible, like the starred trajectories of Table II).

    Not in the paper's training set: with A_z ≤ 3 m the paper's Lissajous ranges almost never ask
    for inverted flight (measured: none of 256 draws at ratio ≤ 0.85 has a_z < −g), which the
    vertical loop does. Heading along the velocity when the plane is within 25° of horizontal,
    else fixed (the horizontal velocity of a steep loop changes sign).

    ``eight_heading="fixed"`` keeps ψ ≡ 0 on every figure-eight, as Table II's lemniscates do. Why:
    along the velocity, a near-horizontal eight turns the heading by 180° at its crossing, and the yaw
    torque that takes (weak yaw authority) is what makes most "infeasible" eights infeasible — on 24 such
    draws at ratio 1.11–1.29 the same paths at fixed heading need 0.53–0.73·u_max
    (``python -m quad.experiments eights``) — so an infeasible eight drawn along the velocity asks for
    yaw torque, which a_Q (a position-loop term) cannot help with, not for the thrust-limited lobes of
    ``lemniscate_inf``. The default keeps the draws every earlier run used.

    ``max_speed`` [m/s] > 18 widens the speed range (same random stream, so 18 gives the earlier draws). Why:
    a horizontal circle of radius R passes the rotor limit only above about 17.5 m/s at R = 5 m, so with
    18 m/s at most the infeasible horizontal circles are small (radii 2.4 / 3.8 / 4.8 m at 10 / 50 / 90 %,
    5.3 m at most, 79 of 400 draws) and Table II's ``hor_loop_inf`` (R 5 m) sits at the edge of the draw.
    """
    if not 3.0 < max_speed < math.inf:
        raise ValueError(f"max_speed must be a speed above 3 m/s, not {max_speed!r}")
    if eight_heading not in EIGHT_HEADINGS:
        raise ValueError(f"eight_heading must be 'velocity' or 'fixed', not {eight_heading!r}")
    g = np.random.default_rng(10_000_019 + seed)

    def candidates():
        for _ in range(1000):
            tilt = [0.0, math.pi / 2, math.pi / 2, g.uniform(0.0, math.pi / 2)][int(g.integers(4))]
            az = g.uniform(0.0, 2 * math.pi)
            n = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
            u = np.array([-math.sin(az), math.cos(az), 0.0])      # horizontal, in the plane
            w = np.cross(n, u) * (1 if g.uniform() < 0.5 else -1)  # direction of travel
            radius, speed = g.uniform(2.0, 8.0), g.uniform(3.0, max_speed)
            eight = g.uniform() < 0.5
            terms = []
            for i in range(3):
                if eight:  # R cos θ along u, (R/2) sin 2θ along w
                    terms.append(((radius * u[i], 1.0, math.pi / 2), (radius / 2 * w[i], 2.0, 0.0)))
                else:      # R (cos θ u + sin θ w)
                    terms.append(((radius * math.hypot(u[i], w[i]), 1.0, math.atan2(u[i], w[i])),))
            p0 = [sum(c * math.sin(ph) for c, _, ph in tt) for tt in terms]
            omega = speed / (1.2 * radius if eight else radius)
            kind = "figure-eight" if eight else "circle"
            yield Trajectory(f"loop_{seed}", tuple(terms), omega, 1.0, duration, (-p0[0], -p0[1], 2.0 - p0[2]),
                             f"{kind} R {radius:.1f} m, {speed:.1f} m/s, plane tilt {math.degrees(tilt):.0f}°",
                             "velocity" if tilt < math.radians(25) and not (eight and eight_heading == "fixed") else "fixed")

    traj = _first_within(candidates(), params, min_ratio, max_ratio)
    if traj is not None:
        return traj
    raise RuntimeError(f"no loop with a thrust ratio in [{min_ratio}, {max_ratio}] found")  # pragma: no cover


def make_trajectory(name: str, params: QuadParams = QuadParams()) -> Trajectory:
    """Look up a named trajectory; ``lissajous_<seed>`` / ``loop_<seed>`` draw the random Lissajous /
    loop of that seed."""
    if name in TRAJECTORIES:
        return TRAJECTORIES[name]
    for prefix, draw in (("lissajous_", lissajous), ("loop_", random_loop)):
        if name.startswith(prefix):
            try:
                return draw(int(name.split("_", 1)[1]), params)
            except ValueError:
                pass
    raise ValueError(f"unknown trajectory {name!r}; expected one of {', '.join(TRAJECTORIES)} or lissajous_<seed> or loop_<seed>")


RATIO_DT = 0.005  # s: the grid on which feasibility_ratio (and the samplers' screen) evaluates the thrusts


def required_thrusts(traj: Trajectory, params: QuadParams = QuadParams(), dt: float = RATIO_DT, drag: bool = True) -> np.ndarray:
    """Rotor thrusts (N, 4) the trajectory needs, by differential flatness with drag and the
    (unconstrained) allocation: thrust direction from a fixed point on m(a + g e_z) − R f_aero,
    attitude from z_B and ψ_ref, body rates and angular accelerations by differentiating R.

    Rows are the time grid ``0, dt, …, duration`` without its first and last three points, where
    the central differences of R and of Ω would reach past the grid."""
    n = len(_time_grid(traj, dt))
    return _thrusts_at_rows([traj], params, dt, drag, np.arange(3, n - 3))[0]


def _time_grid(traj: Trajectory, dt: float) -> np.ndarray:
    return np.arange(0.0, traj.duration + dt / 2, dt)


def _thrusts_at_rows(trajs, params: QuadParams, dt: float, drag: bool, rows: np.ndarray) -> np.ndarray:
    """:func:`required_thrusts` of each of ``trajs`` (one duration) at grid rows ``rows`` (each in
    3 … N − 4): (len(trajs), len(rows), 4).

    A row needs the flat outputs at itself and at two grid points either side (Ω from a central
    difference of R, Ω̇ from one of Ω), and only those points are evaluated, so a sparse set of rows
    costs a fraction of the grid. Every step is row by row or one such difference, so the values do
    not depend on which other rows or trajectories are evaluated with them, up to rounding: the last
    product, by the inverse allocation, is a BLAS call whose kernel depends on the number of rows
    (measured: a lone row differs from the whole grid's in its last bit, 10⁻¹⁶)."""
    rows = np.asarray(rows)
    grid = _time_grid(trajs[0], dt)
    evaluated = np.zeros(len(grid), dtype=bool)
    evaluated[(rows[:, None] + np.arange(-2, 3)).ravel()] = True
    used = np.flatnonzero(evaluated)
    at = (np.arange(len(trajs))[:, None] * len(used) + np.searchsorted(used, rows)).ravel()
    grid = grid[used]
    samples = [tr.sample(grid, derivatives=2) for tr in trajs]
    # vectors as triples of 1-D arrays, with np.cross's, np.linalg.norm's and np.einsum's formulas term
    # by term in their order — so the values, and every draw made so far, are unchanged to the bit —
    # at a third of their cost on (N, 3) arrays
    acc, vel = (tuple(np.concatenate([sample[key][:, i] for sample in samples]) for i in range(3)) for key in ("a", "v"))
    yaw = np.concatenate([sample["yaw"] for sample in samples])
    m, g = params.mass, params.gravity
    F = (m * (acc[0] + 0.0), m * (acc[1] + 0.0), m * (acc[2] + g))
    z = _unit(F)
    y_c = (-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw))
    for _ in range(6 if drag else 1):
        x = _unit(_cross(y_c, z))
        y = _cross(z, x)
        columns = (x, y, z)   # of R
        if not drag:
            break
        vb = [_dot(c, vel) for c in columns]
        kx, ky, kz = params.drag
        fb = (-kx * vb[0], -ky * vb[1], -kz * vb[2] + params.drag_h * (vb[0] ** 2 + vb[1] ** 2))
        Fw = tuple(F[i] - _dot_einsum((x[i], y[i], z[i]), fb) for i in range(3))
        z = _unit(Fw)
    x, y, z = columns
    Fw = F if not drag else Fw
    T = _dot(Fw, z)
    if drag:
        T = T - fb[2]  # the body-z drag component is carried by the thrust
    # central differences (np.gradient's interior formula) over the evaluated points; next to a gap
    # between stencils, or between trajectories, they are meaningless and never read
    rate = [tuple(_central(c, dt) for c in col) for col in columns]
    om = np.stack([_dot(z, rate[1]), _dot(x, rate[2]), _dot(y, rate[0])], 1)  # Rᵀ Ṙ = [Ω]×
    dom = (om[at + 1] - om[at - 1]) / (2.0 * dt)
    om = om[at]
    J = np.array(params.inertia)
    tau = J * dom + np.cross(om, J * om)
    nu = np.concatenate([T[at, None], tau], 1)
    return (nu @ np.linalg.inv(params.allocation).T).reshape(len(trajs), len(rows), 4)


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _dot_einsum(a, b):
    """What np.einsum gives for a dot product over a contiguous axis of length 3: it adds the
    terms in the order (0 + 2) + 1."""
    return (a[0] * b[0] + a[2] * b[2]) + a[1] * b[1]


def _unit(a):
    norm = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    return (a[0] / norm, a[1] / norm, a[2] / norm)


def _central(f, dt):
    out = np.zeros_like(f)
    out[1:-1] = (f[2:] - f[:-2]) / (2.0 * dt)
    return out


def feasibility_ratio(traj: Trajectory, params: QuadParams = QuadParams()) -> float:
    """Peak required rotor thrust / u_max (feasible ≤ 0.85, infeasible ≥ 1.1)."""
    return float(required_thrusts(traj, params).max() / params.u_max)


SCREEN_STRIDE = 40  # grid rows (0.2 s) between the rows on which candidate draws are screened
SCREEN_BATCH = 16   # candidates screened together


def _first_within(candidates, params: QuadParams, low: float, high: float):
    """The first trajectory of the iterable ``candidates`` with ``low ≤ feasibility_ratio ≤ high``,
    or None.

    Why not test each in turn: the rejection samplers reject most draws by far (half of the paper's
    Lissajous draws need more than 100·u_max). The peak over a subset of rows is a lower bound on the
    peak over all of them, so the candidates are first screened, ``SCREEN_BATCH`` at a time, on every
    ``SCREEN_STRIDE``-th row, and only one that passes is evaluated on the whole grid. The screen's
    margin of 10⁻⁹ keeps every decision the whole grid's although a row's last bits may differ between
    the two evaluations, so the same candidate is accepted as by testing each in turn (tested)."""
    candidates = iter(candidates)
    while True:
        batch = list(itertools.islice(candidates, SCREEN_BATCH))
        if not batch:
            return None
        n = len(_time_grid(batch[0], RATIO_DT))   # the grid and drag of feasibility_ratio, fewer rows
        screen = _thrusts_at_rows(batch, params, RATIO_DT, True, np.arange(3, n - 3, SCREEN_STRIDE))
        for traj, peak in zip(batch, screen.max(axis=(1, 2)) / params.u_max):
            if peak <= high * (1 + 1e-9) and low <= feasibility_ratio(traj, params) <= high:
                return traj


def scaled_copy(traj: Trajectory, scale: float) -> Trajectory:
    """``traj`` with every oscillating term's amplitude × ``scale``: the same path shrunk about its
    centre (the mean position), flown with the same phase θ(t)."""
    terms = tuple(tuple((c * scale, k, phi) for c, k, phi in axis) for axis in traj.terms)
    return replace(traj, terms=terms, name=f"{traj.name}_x{scale:.3f}",
                   description=f"{traj.description} scaled ×{scale:.3f}".strip())


def neighbour(traj: Trajectory, radius_scale: float, speed_scale: float) -> Trajectory:
    """``traj`` grown about its centre by ``radius_scale`` (:func:`scaled_copy`) and flown ``speed_scale`` × as fast
    (its phase rate × speed / radius), named after both."""
    return replace(scaled_copy(traj, radius_scale), omega=traj.omega * speed_scale / radius_scale,
                   name=f"{traj.name}_r{radius_scale:g}_v{speed_scale:g}")


def is_figure_eight(traj: Trajectory) -> bool:
    """Whether ``traj`` is a figure-eight: a :func:`random_loop` drawn as one, or a Gerono lemniscate (Table II's),
    read from its description (a mirror image keeps it).

    Examples
    --------
    >>> is_figure_eight(TRAJECTORIES["lemniscate_inf"]), is_figure_eight(TRAJECTORIES["hor_loop_inf"])
    (True, False)
    """
    return "figure-eight" in traj.description or "lemniscate" in traj.description


def mirrored(traj: Trajectory) -> Trajectory:
    """``traj`` reflected in the x–z plane (y → −y): the same path with the other sense of rotation about
    the vertical. Its heading is ψ → −ψ (along the reflected velocity, or still ψ ≡ 0 when fixed). The
    vehicle and DFBC are symmetric under this reflection (DFBC flies both to the same RMSE, tested),
    a learnt Q need not be: Q's window features are world-frame, so a reference and its mirror image are
    different inputs (the student F flies ``hor_loop_inf`` at 4.6 m and its mirror image at 1.05)."""
    terms = (traj.terms[0], tuple((-c, k, phi) for c, k, phi in traj.terms[1]), traj.terms[2])
    cx, cy, cz = traj.center
    return replace(traj, terms=terms, center=(cx, -cy, cz), name=f"{traj.name}_mirror",
                   description=f"{traj.description} mirrored (y → −y)".strip())


def feasible_copy(traj: Trajectory, ratio: float = 1.0, params: QuadParams = QuadParams()) -> Trajectory:
    """The largest :func:`scaled_copy` of ``traj`` whose peak required rotor thrust is ≤ ``ratio``·u_max
    (``traj`` itself when it already is). Bisection on the scale (the thrust ratio grows with it)."""
    if feasibility_ratio(traj, params) <= ratio:
        return traj
    lo, hi = 0.0, 1.0
    for _ in range(20):  # scale to within 1e-6
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if feasibility_ratio(scaled_copy(traj, mid), params) <= ratio else (lo, mid)
    return scaled_copy(traj, lo)


def flat_state(traj: Trajectory, t: float, params: QuadParams = QuadParams()) -> np.ndarray:
    """The 17-state on the reference at time t (no drag): p, v, attitude from the thrust direction
    and heading, zero rates, rotor thrusts sharing the collective thrust."""
    from .dfbc import quat_from_rotation
    s = traj.sample(np.array([t]))
    F = params.mass * (s["a"][0] + np.array([0.0, 0.0, params.gravity]))
    z = F / np.linalg.norm(F)
    yc = np.array([-np.sin(s["yaw"][0]), np.cos(s["yaw"][0]), 0.0])
    x = np.cross(yc, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    q = quat_from_rotation(x[None], y[None], z[None])[0]
    state = np.zeros(17)
    state[0:3], state[3:6], state[6:10] = s["p"][0], s["v"][0], q
    state[13:17] = np.clip(np.linalg.norm(F) / 4.0, 0.0, params.u_max)
    return state


class GridReference:
    """Reference rows of a trajectory on the control grid t_k = k·dt, computed once per trajectory.

    A planner hands a controller its reference in advance; sampling the analytic trajectory anew
    at every step costs ~40 µs of Python per call, more than a compiled controller step. The table
    covers [0, duration]; times off the grid or outside it are sampled directly.

    ``rows(traj, t (n,)) -> (n, d)`` makes the rows, e.g. ``lambda tr, t: tr.reference(t)``.
    """

    def __init__(self, rows, dt: float):
        self.rows, self.dt = rows, float(dt)
        self._traj, self._table = None, None

    def __call__(self, traj: Trajectory, t: float) -> np.ndarray:
        if traj is not self._traj:
            n = int(round(traj.duration / self.dt)) + 1
            self._table = np.ascontiguousarray(self.rows(traj, np.arange(n) * self.dt))
            self._traj = traj
        k = int(round(t / self.dt))
        if 0 <= k < len(self._table) and abs(t - k * self.dt) <= 1e-9:
            return self._table[k]
        return self.rows(traj, np.array([float(t)]))[0]
