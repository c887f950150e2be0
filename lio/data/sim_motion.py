"""Pedestrian motion of the simulator: a walk plan and the exact, smooth device trajectory.

How the truth is built (and why the IMU is exactly consistent with it)
---------------------------------------------------------------------
1. A **plan** (:func:`plan_walk`) cuts the sequence into segments — ``stand``, ``walk`` at a
   target speed (0.8–1.8 m/s, cadence ``f = f0 + 0.6 (v - 0.8)`` steps/s, i.e. about
   1.6–2.2 steps/s, ``f0`` per person), ``stairs`` (riser/tread, up or down) — with a grade
   (slopes up to 8 %) and a path curvature each; it adds turns (gentle 15–60°, sharp ~90°,
   U-turns ~180°, also on the spot while standing) and changes of device placement
   (handheld, pocket, bag) while standing. Speed, cadence, grade and curvature change
   between segments through C2 quintic smooth steps (1–3 s).
2. The walk is sampled on an internal grid (``GRID_HZ`` = 500 Hz, padded by 2 s on both
   sides): gait phase ``phi = 2 pi int f dt``; heading ``psi = int (turn rate) dt``; forward
   speed with a per-step surge; centre of mass (COM) with a per-step vertical bounce (amplitude
   1–2.5 cm, i.e. 2–5 cm peak to peak, plus a 2nd harmonic), a lateral sway at half the cadence and the terrain height
   ``int grade * v dt``. The device sits at a placement-specific lever arm in the walking frame
   ``Rz(psi)`` (x forward, y left, z up), swinging about a pivot (the hip for a pocket: thigh
   swing ±15–25° at half the cadence; shoulder/elbow for bag and hand: a few degrees of
   step-induced wobble), plus a slow random drift of its attitude relative to the walking
   direction. All of these are smooth (C2 or better) functions of time.
3. The device position ``p(t)``, the heading ``psi(t)`` and the walking-frame rotation vector
   ``phi_w(t)`` are then interpolated by one **quintic B-spline** (``make_interp_spline``,
   k = 5) through the grid samples. *The splines are the ground truth*: everything else is
   their analytic derivative, so there is no numerical differentiation anywhere:

   * orientation ``R_wb(t) = Rz(psi) Exp(phi_w) M0 Exp(s_1(t) rho_1) ... Exp(s_K(t) rho_K)``, with
     ``M0`` the initial mounting rotation and one factor per placement change (``rho_k =
     Log(M_{k-1}^T M_k)``, ``s_k`` a quintic smooth step from 0 to 1);
   * velocity ``v = p'``, acceleration ``a = p''``;
   * body angular rate ``omega_b = (R^T dR/dt)^vee = sum_j Q_j^T Jr(phi_j) dphi_j/dt +
     Q_0^T [0, 0, psi']`` where ``Q_j`` is the product of the factors right of factor ``j``
     (``Jr`` = :func:`lio.geometry.right_jacobian`);
   * specific force ``f_b = R^T (a - g_w)`` with ``g_w = [0, 0, -9.81]``.

   The IMU samples are these instantaneous values at the IMU timestamps, so a strapdown
   integration of the noise-free IMU reproduces the trajectory up to its own integration
   error (see ``tests/test_simulator.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.interpolate import CubicSpline, make_interp_spline
from scipy.spatial.transform import Rotation

from lio import GRAVITY_M_S2
from lio.geometry import gravity_w, right_jacobian

__all__ = [
    "GRID_HZ",
    "PAD_S",
    "PLACEMENTS",
    "Segment",
    "Turn",
    "PlacementChange",
    "WalkPlan",
    "MotionTruth",
    "plan_walk",
    "build_motion",
    "cadence_for_speed",
]

GRID_HZ = 500.0
"""Rate of the internal grid the quintic splines interpolate [Hz]."""
PAD_S = 2.0
"""The grid extends this far before 0 and after the end, so the splines have no edge effects."""
PLACEMENTS = ("handheld", "pocket", "bag")
_PLACEMENT_P = (0.45, 0.30, 0.25)
_DEG = np.pi / 180.0

#: Cadence model: f = intercept + slope (v - 0.8), clipped to the band below [steps/s].
CADENCE_SLOPE = 0.6
CADENCE_BAND_HZ = (1.55, 2.25)
WALK_SPEED_BAND_M_S = (0.8, 1.8)


def cadence_for_speed(speed_m_s: float | np.ndarray, intercept_hz: float = 1.6) -> np.ndarray | float:
    """Step frequency [steps/s] of a person walking at ``speed_m_s`` (about 1.6–2.2 for 0.8–1.8 m/s)."""
    return np.clip(intercept_hz + CADENCE_SLOPE * (np.asarray(speed_m_s) - 0.8), *CADENCE_BAND_HZ)


@dataclass(frozen=True)
class Segment:
    """One stretch of the plan; levels are reached after a smooth transition at its start."""

    kind: str  # "stand" | "walk" | "stairs"
    t0_s: float
    t1_s: float
    speed_m_s: float
    cadence_hz: float
    grade: float  # dz / ds (slope; +-riser/tread on stairs)
    curvature_rad_m: float  # heading change per metre walked

    def as_list(self) -> list:
        return [
            self.kind,
            round(self.t0_s, 3),
            round(self.t1_s, 3),
            round(self.speed_m_s, 4),
            round(self.cadence_hz, 4),
            round(self.grade, 4),
            round(self.curvature_rad_m, 5),
        ]


@dataclass(frozen=True)
class Turn:
    """A heading change of ``angle_rad`` over ``duration_s`` (rate ~ sin^4 bump)."""

    t0_s: float
    duration_s: float
    angle_rad: float


@dataclass(frozen=True)
class PlacementChange:
    """The device moves from one placement to another (e.g. pocket -> hand) while standing."""

    t0_s: float
    duration_s: float
    from_placement: str
    to_placement: str


@dataclass(frozen=True)
class WalkPlan:
    duration_s: float
    segments: list[Segment]
    turns: list[Turn]
    changes: list[PlacementChange]
    initial_placement: str
    rest_s: float  # the device is perfectly still on [0, rest_s]
    person: dict[str, float] = field(default_factory=dict)

    @property
    def placements(self) -> list[str]:
        return [self.initial_placement] + [c.to_placement for c in self.changes]


def _s5(x: np.ndarray) -> np.ndarray:
    """C2 quintic smooth step 0 -> 1 on [0, 1] (clamped)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def _s5_dot(x: np.ndarray) -> np.ndarray:
    """Derivative of :func:`_s5` with respect to ``x`` (0 outside [0, 1])."""
    inside = (x > 0.0) & (x < 1.0)
    x = np.clip(x, 0.0, 1.0)
    return np.where(inside, 30.0 * x * x * (1.0 - x) ** 2, 0.0)


def plan_walk(rng: np.random.Generator, duration_s: float) -> WalkPlan:
    """Draw a random walk plan covering ``[-PAD_S, duration_s + PAD_S]``."""
    end = duration_s + PAD_S
    person = {
        "cadence_intercept_hz": float(np.clip(1.6 + rng.normal(0.0, 0.03), 1.53, 1.67)),
        "preferred_speed_m_s": float(rng.uniform(1.1, 1.5)),
        "bounce_m": float(rng.uniform(0.012, 0.025)),
        "sway_m": float(rng.uniform(0.015, 0.035)),
        "surge_m_s": float(rng.uniform(0.05, 0.12)),
    }
    has_stairs = rng.random() < 0.5
    p_stand, p_stairs = 0.22, (0.12 if has_stairs else 0.0)
    rest = float(rng.uniform(2.0, 4.0))
    ci = person["cadence_intercept_hz"]
    segments = [Segment("stand", -PAD_S, rest, 0.0, float(cadence_for_speed(1.0, ci)), 0.0, 0.0)]
    t = rest
    while t < end:
        prev = segments[-1]
        u = rng.random()
        if prev.kind == "stand":
            kind = "stairs" if u < p_stairs else "walk"
        elif prev.kind == "stairs":
            kind = "stand" if u < 0.3 else "walk"
        else:
            kind = "stand" if u < p_stand else ("stairs" if u < p_stand + p_stairs else "walk")
        if kind == "walk":
            dur = rng.uniform(8.0, 40.0)
            v = float(np.clip(person["preferred_speed_m_s"] + rng.normal(0.0, 0.25), *WALK_SPEED_BAND_M_S))
            grade = float(rng.uniform(-0.08, 0.08)) if rng.random() < 0.3 else 0.0
            curv = float(rng.normal(0.0, 0.03)) if rng.random() < 0.3 else 0.0
            seg = Segment("walk", t, t + dur, v, float(cadence_for_speed(v, ci)), grade, curv)
        elif kind == "stairs":
            dur = rng.uniform(5.0, 12.0)
            cad = float(rng.uniform(1.5, 1.9))
            riser, tread = rng.uniform(0.15, 0.18), rng.uniform(0.27, 0.31)
            sign = 1.0 if rng.random() < 0.5 else -1.0
            seg = Segment("stairs", t, t + dur, float(tread * cad), cad, float(sign * riser / tread), 0.0)
        else:
            dur = rng.uniform(2.5, 8.0)
            seg = Segment("stand", t, t + dur, 0.0, prev.cadence_hz, prev.grade, 0.0)
        segments.append(seg)
        t += dur
    segments[-1] = replace(segments[-1], t1_s=end)

    turns: list[Turn] = []
    changes: list[PlacementChange] = []
    placement = PLACEMENTS[int(rng.choice(3, p=_PLACEMENT_P))]
    initial = placement
    for seg in segments[1:]:
        dur = seg.t1_s - seg.t0_s
        if seg.kind == "walk":
            n_turns = rng.poisson(dur / 18.0)
            for _ in range(n_turns):
                u = rng.random()
                if u < 0.6:
                    ang, T = rng.uniform(15, 60) * _DEG, rng.uniform(2.5, 5.0)
                elif u < 0.9:
                    ang, T = rng.uniform(80, 100) * _DEG, rng.uniform(1.4, 2.4)
                else:
                    ang, T = rng.uniform(160, 180) * _DEG, rng.uniform(2.2, 3.5)
                lo, hi = seg.t0_s + 2.0, seg.t1_s - 2.0 - T
                if hi > lo:
                    turns.append(Turn(float(rng.uniform(lo, hi)), float(T), float(ang * rng.choice([-1.0, 1.0]))))
        elif seg.kind == "stand" and dur >= 3.0:
            if len(changes) < 2 and rng.random() < 0.25:
                new = [p for p in PLACEMENTS if p != placement][int(rng.integers(2))]
                T = float(rng.uniform(1.5, min(2.5, dur - 1.0)))
                changes.append(PlacementChange(float(seg.t0_s + rng.uniform(0.3, dur - T - 0.3)), T, placement, new))
                placement = new
            elif rng.random() < 0.35:
                T = float(rng.uniform(2.0, min(3.5, dur - 0.8)))
                ang = rng.uniform(90, 180) * _DEG * rng.choice([-1.0, 1.0])
                turns.append(Turn(float(seg.t0_s + rng.uniform(0.3, dur - T - 0.3)), T, float(ang)))
    return WalkPlan(float(duration_s), segments, turns, changes, initial, rest, person)


def _ramped(t: np.ndarray, segments: list[Segment], attr: str) -> np.ndarray:
    """Piecewise-constant per-segment levels joined by quintic smooth steps.

    A ramp into a stand ends at the stand's start, one out of a stand starts at its end (the
    device is still while standing); other ramps are centred on the boundary.
    """
    levels = [getattr(s, attr) for s in segments]
    y = np.full(t.shape, float(levels[0]))
    for k in range(1, len(segments)):
        d = levels[k] - levels[k - 1]
        if d == 0.0:
            continue
        dv = abs(segments[k].speed_m_s - segments[k - 1].speed_m_s)
        w = float(np.clip(dv / 0.6, 1.0, 3.0))
        tb = segments[k].t0_s
        alpha = 1.0 if segments[k].kind == "stand" else (0.0 if segments[k - 1].kind == "stand" else 0.5)
        t0 = tb - alpha * w
        i0, i1 = np.searchsorted(t, [t0, t0 + w])
        y[i0:i1] += d * _s5((t[i0:i1] - t0) / w)
        y[i1:] += d
    return y


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, corr_s: float, std, dims: int) -> np.ndarray:
    """Zero-mean smooth (C2) random signal: a cubic spline through N(0, std^2) knots every ``corr_s``."""
    knots = np.arange(t[0] - 2 * corr_s, t[-1] + 3 * corr_s, corr_s)
    vals = rng.standard_normal((knots.size, dims)) * np.asarray(std, dtype=float)
    return CubicSpline(knots, vals)(t)


def _placement_params(rng: np.random.Generator, kind: str) -> dict:
    """Per-sequence parameters of one device placement (walking frame x fwd, y left, z up)."""
    side = float(rng.choice([-1.0, 1.0]))
    jitter = Rotation.from_rotvec(rng.normal(0.0, 1.0, 3) * np.array([5, 5, 8]) * _DEG)
    if kind == "handheld":
        # Texting pose: device y (top) forward, z (screen) up, tilted towards the face.
        mount = (
            Rotation.from_euler("z", -90 + rng.normal(0, 8), degrees=True)
            * Rotation.from_euler("x", rng.uniform(20, 50), degrees=True)
            * Rotation.from_euler("y", rng.normal(0, 5), degrees=True)
        )
        pivot = np.array([rng.uniform(0.2, 0.35), side * rng.uniform(0.05, 0.2), rng.uniform(0.25, 0.4)])
        arm = np.array([0.08, 0.0, 0.0])
        amp = np.array([rng.uniform(0.7, 2), rng.uniform(0.7, 2), rng.uniform(1, 2.5)]) * _DEG
        harm = (0.5, 1.0, 0.5)  # roll at stride, pitch at step, yaw at stride frequency
        slow_std, slow_corr = np.array([3.0, 6.0, 8.0]) * _DEG, 12.0
    elif kind == "pocket":
        # Front trouser pocket: device upright or upside down, any facing; the thigh swings.
        mount = (
            Rotation.from_euler("z", rng.uniform(0, 360), degrees=True)
            * Rotation.from_euler("x", 90, degrees=True)
            * Rotation.from_euler("z", 180.0 * float(rng.random() < 0.5), degrees=True)
            * jitter
        )
        pivot = np.array([0.0, side * 0.1, -0.05])
        arm = np.array([rng.uniform(0.0, 0.05), 0.0, -rng.uniform(0.22, 0.32)])
        amp = np.array([rng.uniform(2, 4), rng.uniform(15, 25), rng.uniform(3, 6)]) * _DEG
        harm = (0.5, 0.5, 0.5)  # the leg moves at the stride frequency (half the cadence)
        slow_std, slow_corr = np.array([1.5, 1.5, 2.0]) * _DEG, 20.0
    else:
        # Backpack / shoulder bag: arbitrary orientation, hangs behind/below the shoulder.
        mount = Rotation.from_quat(rng.standard_normal(4))  # uniform on SO(3)
        pivot = np.array([-0.05, side * 0.18, 0.45])
        arm = np.array([-0.12, 0.0, -rng.uniform(0.15, 0.4)])
        amp = np.array([rng.uniform(2, 5), rng.uniform(1, 2.5), rng.uniform(2, 4)]) * _DEG
        harm = (0.5, 1.0, 0.5)
        slow_std, slow_corr = np.array([2.0, 2.0, 3.0]) * _DEG, 25.0
    return {
        "kind": kind,
        "mount": mount.as_matrix(),
        "pivot": pivot,
        "arm": arm,
        "amp_rad": amp,
        "harmonic": np.array(harm),
        "phase": rng.uniform(0, 2 * np.pi, 3),
        "second": rng.uniform(0.1, 0.2),  # relative 2nd-harmonic content of the swing
        "slow_std_rad": slow_std,
        "slow_corr_s": slow_corr,
    }


class MotionTruth:
    """The exact device trajectory: quintic splines plus the mounting chain.

    :meth:`evaluate` returns position, velocity, acceleration, ``R_wb``, body angular rate
    and specific force at any times inside the padded span (see module docstring).
    """

    def __init__(
        self,
        t_grid: np.ndarray,
        y_grid: np.ndarray,
        mount0: np.ndarray,
        switches: list[tuple[float, float, np.ndarray]],
        g_m_s2: float,
        plan: WalkPlan,
    ):
        self.spline = make_interp_spline(t_grid, y_grid, k=5)
        self.d1 = self.spline.derivative(1)
        self.d2 = self.spline.derivative(2)
        self.mount0 = np.asarray(mount0, dtype=float)
        self.switches = switches  # (t0, duration, rho)
        self.g_m_s2 = float(g_m_s2)
        self.plan = plan

    def evaluate(self, t_s: np.ndarray) -> dict[str, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        y0, y1, y2 = self.spline(t), self.d1(t), self.d2(t)
        n = t.shape[0]
        Q = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        omega = np.zeros((n, 3))
        for t0, dur, rho in reversed(self.switches):
            x = (t - t0) / dur
            s, sd = _s5(x), _s5_dot(x) / dur
            # Exp(s rho): d/dt -> Jr(s rho) rho s' = rho s' (rho is Jr's own axis).
            omega += np.einsum("nji,nj->ni", Q, sd[:, None] * rho)
            Q = Rotation.from_rotvec(s[:, None] * rho).as_matrix() @ Q
        Q = self.mount0 @ Q
        phi, phi_dot = y0[:, 4:7], y1[:, 4:7]
        omega += np.einsum("nji,nj->ni", Q, np.einsum("nij,nj->ni", right_jacobian(phi), phi_dot))
        Q = Rotation.from_rotvec(phi).as_matrix() @ Q
        psi, psi_dot = y0[:, 3], y1[:, 3]
        omega += Q[:, 2, :] * psi_dot[:, None]  # Q^T [0, 0, psi']
        c, s_ = np.cos(psi), np.sin(psi)
        Rz = np.zeros((n, 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s_, s_, c, 1.0
        R = Rz @ Q
        acc_w = y2[:, :3]
        f_b = np.einsum("nji,nj->ni", R, acc_w - gravity_w(self.g_m_s2))
        return {"p": y0[:, :3], "v": y1[:, :3], "a": acc_w, "R": R, "omega_b": omega, "f_b": f_b, "heading": psi}


def build_motion(
    plan: WalkPlan, rng: np.random.Generator, g_m_s2: float = GRAVITY_M_S2, grid_hz: float = GRID_HZ
) -> tuple[MotionTruth, dict[str, np.ndarray]]:
    """Sample the plan on the internal grid and fit the truth splines.

    Returns the :class:`MotionTruth` and a few grid signals (``t``, ``speed``, ``cadence``,
    ``gait``, ``weights`` of each placement) for diagnostics and tests.
    """
    n_pad = int(round(PAD_S * grid_hz))
    n = int(round(plan.duration_s * grid_hz)) + 2 * n_pad + 1
    t = (np.arange(n) - n_pad) / grid_hz
    segs = plan.segments
    person = plan.person

    speed = _ramped(t, segs, "speed_m_s")
    cadence = _ramped(t, segs, "cadence_hz") * (1.0 + 0.015 * _smooth_noise(rng, t, 4.0, 1.0, 1)[:, 0])
    grade = _ramped(t, segs, "grade")
    curv = _ramped(t, segs, "curvature_rad_m")
    gait = _s5(speed / 0.4)  # gait amplitude envelope: 0 standing, 1 walking
    alive = _s5((t - plan.rest_s) / 2.0)  # 0 during the initial rest: device perfectly still
    phase = rng.uniform(0, 2 * np.pi) + 2 * np.pi * cumulative_trapezoid(cadence, t, initial=0.0)

    rate = gait * _smooth_noise(rng, t, 3.0, 0.06, 1)[:, 0] + curv * speed
    for tr in plan.turns:
        i0, i1 = np.searchsorted(t, [tr.t0_s, tr.t0_s + tr.duration_s])
        x = (t[i0:i1] - tr.t0_s) / tr.duration_s
        rate[i0:i1] += tr.angle_rad / tr.duration_s * (8.0 / 3.0) * np.sin(np.pi * x) ** 4
    heading = rng.uniform(-np.pi, np.pi) + cumulative_trapezoid(rate, t, initial=0.0)
    c, s = np.cos(heading), np.sin(heading)

    th = rng.uniform(0, 2 * np.pi, 3)
    v_fwd = speed + person["surge_m_s"] * gait * np.sin(phase + th[0])
    bounce = person["bounce_m"] * gait * (0.4 + 0.6 * speed / 1.4)
    sway = person["sway_m"] * gait * np.sin(0.5 * phase + th[1])
    com = np.empty((n, 3))
    com[:, 0] = cumulative_trapezoid(v_fwd * c, t, initial=0.0) - sway * s
    com[:, 1] = cumulative_trapezoid(v_fwd * s, t, initial=0.0) + sway * c
    com[:, 2] = cumulative_trapezoid(grade * speed, t, initial=0.0) + bounce * (
        np.cos(phase) + 0.1 * np.cos(2 * phase + th[2])
    )

    # Device placements: walking-frame lever arm r(t) and rotation vector phi_w(t), blended
    # across placement changes with the same smooth steps that drive the mounting chain.
    kinds = plan.placements
    params = [_placement_params(rng, k) for k in kinds]
    weights = np.zeros((len(kinds), n))
    weights[0] = 1.0
    for k, ch in enumerate(plan.changes):
        sk = _s5((t - ch.t0_s) / ch.duration_s)
        weights[k] -= sk
        weights[k + 1] += sk
    r_dev = np.zeros((n, 3))
    phi_w = np.zeros((n, 3))
    for w, prm in zip(weights, params, strict=True):
        harm, ph, amp = prm["harmonic"], prm["phase"], prm["amp_rad"]
        swing = (
            gait[:, None]
            * amp
            * (np.sin(harm * phase[:, None] + ph) + prm["second"] * np.sin(2 * harm * phase[:, None] + 2 * ph))
        )
        slow = alive[:, None] * _smooth_noise(rng, t, prm["slow_corr_s"], prm["slow_std_rad"], 3)
        arm = Rotation.from_rotvec(swing).apply(prm["arm"])
        r_dev += w[:, None] * (prm["pivot"] + arm)
        phi_w += w[:, None] * (swing + slow)

    p = com.copy()
    p[:, 0] += c * r_dev[:, 0] - s * r_dev[:, 1]
    p[:, 1] += s * r_dev[:, 0] + c * r_dev[:, 1]
    p[:, 2] += r_dev[:, 2]
    p -= p[n_pad]  # the device starts at the origin (t = 0 is a grid node)

    switches = []
    for k, ch in enumerate(plan.changes):
        rel = Rotation.from_matrix(params[k]["mount"].T @ params[k + 1]["mount"])
        switches.append((ch.t0_s, ch.duration_s, rel.as_rotvec()))
    y = np.concatenate([p, heading[:, None], phi_w], axis=1)
    truth = MotionTruth(t, y, params[0]["mount"], switches, g_m_s2, plan)
    grid = {"t": t, "speed": speed, "cadence": cadence, "gait": gait, "weights": weights, "grade": grade}
    return truth, grid
