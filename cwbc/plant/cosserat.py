"""A static Cosserat-rod model of the robot: the simulated "real robot".

The kinematic model (:mod:`cwbc.model`) is exact only for an ideal, weightless robot.  This
plant adds the physics that make a real one differ, and is what the learned residual is
trained to reproduce.

Model (Rucker & Webster style static Cosserat rod, world-frame internal force ``n`` and
moment ``m``, reference arc length ``s`` over the commanded segment lengths
``l_i = l0_i + dL_i``):

    p' = R v,      R' = R [u]x,
    n' = -f,       m' = -p' x n,
    u  = u*(s) + K_bt^-1 R^T m,     v = v*(s) + K_se^-1 R^T n,

with ``K_bt = diag(EI, EI, GJ)``, ``K_se = diag(GA, GA, EA)`` from :class:`~cwbc.robot.PlantParams`,
distributed weight ``f = rho A g`` and boundary conditions ``p(0) = 0, R(0) = I`` at the base
and ``n(L) = F_tip, m(L) = M_tip`` at the tip.  Because ``f`` is constant, ``n`` is known in
closed form, ``n(s) = F_tip + f (L - s)``, and the boundary-value problem reduces to three
unknowns, the base moment ``m(0)``.  It is solved by shooting: CasADi's Newton
``rootfinder`` over a fixed-step RK4 integration of the rod ODE (exact Jacobians), warm-started
from the previous solution.

The actuation enters as the intrinsic strains ``u*``, ``v*``:

* own tendons: ``u*_i = (-c2_i / (l_i d_i), c1_i / (l_i d_i), 0)`` and ``v* = e3`` over the
  commanded length ``l_i`` -- exactly the kinematic model, so with zero weight, zero load
  and zero coupling the plant reproduces :func:`cwbc.backbone`;
* tendon coupling (coefficient ``gamma = tendon_coupling``): a tendon of a distal segment
  ``k`` carries the tension that holds its segment's bending moment ``EI_k u_k`` at offset
  ``d_k``; routed straight through a proximal segment ``i < k`` it applies the same moment
  there (extra intrinsic curvature ``EI_k / EI_i u_k``) and compresses it by its total tension
  ``|EI_k u_k| / d_k`` (axial strain ``-T / EA_i``).  Friction, routing and pretension make the
  real effect a fraction of that: ``u*_i += gamma sum_{k>i} (EI_k/EI_i) u_k``,
  ``v*_z,i = 1 - gamma sum_{k>i} |EI_k u_k| / (d_k EA_i)``.

Shapes: ``q (nq,)``; backbone ``(m, 3)`` with the points of DESIGN.md (``pps`` per segment at
``s = l j / pps``, base excluded, last point the tip).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ..model.kinematics import check_points_per_segment
from ..robot import RobotSpec

__all__ = [
    "CosseratPlant",
    "CosseratSolver",
    "build_solver",
    "RodTerms",
    "rod_terms",
    "rod_rhs",
    "rk4_step",
    "integrate_rod",
]


@dataclass(frozen=True)
class CosseratSolver:
    """The compiled shooting problem of one robot at one sampling.

    rootfinder : casadi.Function ``(m0 (3,), P) -> (m0* (3,), points (3m,), m_tip_residual (3,))``
        where ``P = [q (nq), gravity (3), tip_force (3), tip_moment (3)]``.
    shoot : casadi.Function ``(m0, P) -> (residual (3,), points (3m,))`` (no solve).
    """

    rootfinder: ca.Function
    shoot: ca.Function
    nq: int
    m: int
    steps_per_point: int


def _hat(u: Any) -> Any:
    return ca.vertcat(
        ca.horzcat(0, -u[2], u[1]),
        ca.horzcat(u[2], 0, -u[0]),
        ca.horzcat(-u[1], u[0], 0),
    )


@dataclass(frozen=True)
class RodTerms:
    """The rod's constitutive terms as CasADi expressions of the actuation ``q`` (SX or MX, the
    type of the ``q`` given to :func:`rod_terms`): segment lengths ``lengths[i] = l0_i + dL_i``,
    intrinsic curvatures ``u_star[i] (3, 1)`` and axial strains ``vz_star[i]`` (tendons and
    coupling, see the module docstring), the compliances ``Kbt_inv``, ``Kse_inv`` (3, 3), the
    bending stiffness ``EI`` (N m^2) and the mass per unit length ``rho_A`` (kg/m)."""

    lengths: list[Any]
    u_star: list[Any]
    vz_star: list[Any]
    Kbt_inv: ca.DM
    Kse_inv: ca.DM
    EI: float
    rho_A: float

    @property
    def total_length(self) -> Any:
        return sum(self.lengths)


def rod_terms(spec: RobotSpec, q: Any) -> RodTerms:
    """The constitutive terms of ``spec``'s rod at the symbolic actuation ``q (nq, 1)``."""
    pl = spec.plant
    E, G, r, rho = pl.youngs_modulus, pl.shear_modulus, pl.rod_radius, pl.density
    A = np.pi * r**2
    I = np.pi * r**4 / 4.0
    EI, GJ, EA, GA = E * I, G * 2.0 * I, E * A, G * A
    gamma = pl.tendon_coupling
    nseg = spec.n_segments
    lengths = [spec.segments[i].l0 + q[3 * i] for i in range(nseg)]
    u_kin = [
        ca.vertcat(
            -q[3 * i + 2] / (lengths[i] * spec.segments[i].d), q[3 * i + 1] / (lengths[i] * spec.segments[i].d), 0
        )
        for i in range(nseg)
    ]
    # tendon coupling: distal tendons bend and compress proximal segments (same EI for all segments)
    u_star, vz_star = [], []
    for i in range(nseg):
        extra_u: Any = 0 * u_kin[i]  # zeros of q's CasADi type
        compress: Any = 0  # a CasADi expression once a distal segment adds to it
        for k in range(i + 1, nseg):
            extra_u += u_kin[k]
            compress += EI * ca.sqrt(u_kin[k][0] ** 2 + u_kin[k][1] ** 2 + 1e-300) / spec.segments[k].d
        u_star.append(u_kin[i] + gamma * extra_u)
        vz_star.append(1 - gamma * compress / EA)
    return RodTerms(
        lengths=lengths,
        u_star=u_star,
        vz_star=vz_star,
        Kbt_inv=ca.DM(np.diag([1.0 / EI, 1.0 / EI, 1.0 / GJ])),
        Kse_inv=ca.DM(np.diag([1.0 / GA, 1.0 / GA, 1.0 / EA])),
        EI=EI,
        rho_A=rho * A,
    )


#: A distributed load per unit reference length (3, 1), as a function of the arc length from the
#: base and the backbone position there (both CasADi expressions), in the rod's base frame.
Load = Callable[[Any, Any], Any]


def rod_rhs(terms: RodTerms, i: int, R: Any, n: Any, m: Any, f: Any) -> tuple[Any, Any, Any, Any]:
    """The one rod ODE right-hand side of segment ``i``: ``(p', R', n', m')`` at the state
    ``R, n, m`` (base frame) under the distributed load ``f (3, 1)`` per unit length."""
    u = terms.u_star[i] + terms.Kbt_inv @ (R.T @ m)
    v = ca.vertcat(0, 0, terms.vz_star[i]) + terms.Kse_inv @ (R.T @ n)
    dp = R @ v
    dR = R @ _hat(u)
    dm = -ca.cross(dp, n)
    return dp, dR, -f, dm


#: One integration step of segment ``i``: ``(i, s, h, y) -> y`` after a step ``h`` from arc length
#: ``s``, ``y = (p, R, n, m)`` (e.g. :func:`rk4_step` of :func:`rod_rhs` compiled as one CasADi
#: Function, as :class:`~cwbc.plant.contact.ContactRod` does).
Step = Callable[[int, Any, Any, tuple[Any, Any, Any, Any]], tuple[Any, Any, Any, Any]]


def rk4_step(
    d: Callable[[Any, tuple[Any, ...]], tuple[Any, ...]], s: Any, h: Any, y: tuple[Any, ...]
) -> tuple[Any, ...]:
    """One classical RK4 step of ``y' = d(s, y)`` (``y`` a tuple of CasADi or NumPy arrays)."""
    k1 = d(s, y)
    k2 = d(s + h / 2, tuple(a + h / 2 * b for a, b in zip(y, k1)))
    k3 = d(s + h / 2, tuple(a + h / 2 * b for a, b in zip(y, k2)))
    k4 = d(s + h, tuple(a + h * b for a, b in zip(y, k3)))
    return tuple(a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4))


def integrate_rod(
    terms: RodTerms,
    pps: int,
    steps: int,
    state: tuple[Any, Any, Any, Any],
    load: Load | None,
    step: Step | None = None,
) -> tuple[list[Any], tuple[Any, Any, Any, Any]]:
    """Fixed-step RK4 of :func:`rod_rhs` from the base state ``(p, R, n, m)`` to the tip, ``steps``
    steps between consecutive backbone points (step ``l_i / (pps steps)``); returns the backbone
    points (``pps`` per segment, base excluded) and the tip state.  ``step``: the step to take
    instead of the inline :func:`rk4_step` of :func:`rod_rhs` under ``load`` (the same step,
    compiled once per segment: the graph then holds one call per step instead of its copies)."""
    if (load is None) == (step is None):
        raise ValueError("integrate_rod needs exactly one of load (the inline RK4 of rod_rhs) and step")
    p, R, n, m = state
    s: Any = 0  # arc length from the base: a CasADi expression of the segment lengths
    pts = []

    def inline(i: int, s: Any, h: Any, y: tuple[Any, Any, Any, Any]) -> tuple[Any, Any, Any, Any]:
        def d(s: Any, y: tuple[Any, ...]) -> tuple[Any, Any, Any, Any]:
            assert load is not None
            return rod_rhs(terms, i, y[1], y[2], y[3], load(s, y[0]))

        p, R, n, m = rk4_step(d, s, h, y)
        return p, R, n, m

    take = inline if step is None else step
    for i in range(len(terms.lengths)):
        h = terms.lengths[i] / (pps * steps)
        for _j in range(pps):
            for _k in range(steps):
                p, R, n, m = take(i, s, h, (p, R, n, m))
                s = s + h
            pts.append(p)
    return pts, (p, R, n, m)


@functools.lru_cache(maxsize=16)
def build_solver(spec: RobotSpec, points_per_segment: int = 10, steps_per_point: int = 2) -> CosseratSolver:
    """Build the CasADi shooting function and its Newton rootfinder (cached per robot/sampling).

    ``steps_per_point`` RK4 steps between consecutive backbone points (step ``l / (pps * steps)``).
    """
    pps = check_points_per_segment(points_per_segment)
    steps = check_points_per_segment(steps_per_point)
    q = ca.SX.sym("q", spec.nq)
    g = ca.SX.sym("g", 3)
    F_tip = ca.SX.sym("F_tip", 3)
    M_tip = ca.SX.sym("M_tip", 3)
    m0 = ca.SX.sym("m0", 3)
    P = ca.vertcat(q, g, F_tip, M_tip)
    terms = rod_terms(spec, q)
    f = terms.rho_A * g  # weight per unit reference length (base frame): constant
    # constant f: n(s) = F_tip + f (L - s) in closed form, so only m(0) is unknown (RK4 integrates
    # the linear n exactly)
    n0 = F_tip + f * terms.total_length
    pts, (_p, _R, _n, m) = integrate_rod(terms, pps, steps, (ca.SX.zeros(3, 1), ca.SX.eye(3), n0, m0), lambda s, p: f)
    points = ca.vertcat(*pts)  # point by point
    # residual scaled by 1/EI so that its magnitude is a curvature-like quantity (1/m)
    residual = (m - M_tip) / terms.EI
    shoot = ca.Function("cosserat_shoot", [m0, P], [residual, points], ["m0", "P"], ["residual", "points"])
    rf = ca.rootfinder(
        "cosserat_equilibrium",
        "fast_newton",
        shoot,
        {"abstol": 1e-12, "abstolStep": 1e-14, "max_iter": 30, "error_on_fail": False},
    )
    return CosseratSolver(rootfinder=rf, shoot=shoot, nq=spec.nq, m=spec.n_segments * pps, steps_per_point=steps)


def update_load(
    load: np.ndarray, gravity: ArrayLike | None, tip_force: ArrayLike | None, tip_moment: ArrayLike | None
) -> None:
    """Write the given loads into ``load (9,)`` (gravity m/s^2, tip force N, tip moment N m, in
    that order; None keeps an entry), each checked to be 3 finite numbers."""
    for k, v in enumerate((gravity, tip_force, tip_moment)):
        if v is None:
            continue
        arr = np.asarray(v, dtype=float)
        name = ("gravity", "tip_force", "tip_moment")[k]
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
        load[3 * k : 3 * k + 3] = arr


class CosseratPlant:
    """The Cosserat rod as a plant for the closed-loop runner (static: it settles at every step).

    Parameters
    ----------
    spec : RobotSpec
        Geometry, limits and ``spec.plant`` (material, gravity, load, coupling).
    points_per_segment : int
        Default backbone sampling.
    steps_per_point : int
        RK4 steps between backbone points.

    ``reset(q0)``, ``apply(q_cmd, dt) -> q_actual`` (the plant follows the command exactly;
    wrap it in :class:`~cwbc.plant.ActuatorLag` for actuator dynamics), ``backbone(pps=None)``.
    ``equilibrium(q)`` solves for any batch ``q (..., nq) -> (..., m, 3)``; ``set_load`` changes
    the tip load and gravity at run time.
    """

    def __init__(self, spec: RobotSpec, points_per_segment: int = 10, steps_per_point: int = 2) -> None:
        self.spec = spec
        self.points_per_segment = check_points_per_segment(points_per_segment)
        self.steps_per_point = check_points_per_segment(steps_per_point)
        self._load = np.concatenate([spec.plant.gravity, spec.plant.tip_force, spec.plant.tip_moment])
        self._m0: dict[int, np.ndarray] = {}
        self.q = spec.zero()
        self._points: dict[int, np.ndarray] = {}
        self.last_residual = 0.0

    # -------------------------------------------------------------- configuration
    def set_load(
        self, gravity: ArrayLike | None = None, tip_force: ArrayLike | None = None, tip_moment: ArrayLike | None = None
    ) -> None:
        """Change gravity (m/s^2), tip force (N) or tip moment (N m), world frame; None keeps."""
        update_load(self._load, gravity, tip_force, tip_moment)
        self._points.clear()

    def _solver(self, pps: int) -> CosseratSolver:
        return build_solver(self.spec, pps, self.steps_per_point)

    # -------------------------------------------------------------------- solving
    def _solve_one(self, q: np.ndarray, pps: int) -> np.ndarray:
        solver = self._solver(pps)
        P = np.concatenate([q, self._load])
        guess = self._m0.get(pps, np.zeros(3))
        m0, pts, res = self._run(solver, guess, P)
        if not self._ok(res):
            m0, pts, res = self._run(solver, np.zeros(3), P)  # cold start
        if not self._ok(res):
            # load continuation: ramp gravity and tip load up from zero, each step warm-started
            m0 = np.zeros(3)
            for frac in np.linspace(0.1, 1.0, 10):
                Pk = np.concatenate([q, frac * self._load])
                m0, pts, res = self._run(solver, m0, Pk)
                if not self._ok(res):
                    break
        err = float(np.abs(res).max())
        if not self._ok(res):
            raise RuntimeError(
                f"Cosserat equilibrium did not converge for q = {np.array2string(q, precision=5)} "
                f"(tip moment residual {err:.3g} 1/m) from a warm start, a cold start or load continuation; "
                "the rod is too soft for its load (check [plant] youngs_modulus, density, tip_force)"
            )
        self._m0[pps] = m0
        self.last_residual = err
        return pts.reshape(-1, 3)

    @staticmethod
    def _ok(res: np.ndarray) -> bool:
        return bool(np.all(np.isfinite(res)) and np.abs(res).max() <= 1e-8)

    @staticmethod
    def _run(solver: CosseratSolver, guess: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m0, pts = solver.rootfinder(guess, P)
        m0 = np.asarray(m0).ravel()
        res = np.asarray(solver.shoot(m0, P)[0]).ravel()
        return m0, np.asarray(pts).ravel(), res

    def equilibrium(self, q: ArrayLike, points_per_segment: int | None = None) -> np.ndarray:
        """Backbone at static equilibrium for ``q (..., nq)`` -> ``(..., m, 3)`` (warm-started
        sample to sample)."""
        pps = self.points_per_segment if points_per_segment is None else check_points_per_segment(points_per_segment)
        q = self.spec.validate_q(q)
        flat = q.reshape(-1, self.spec.nq)
        out = np.empty((flat.shape[0], self.spec.n_segments * pps, 3))
        for i, qi in enumerate(flat):
            out[i] = self._solve_one(qi, pps)
        return out.reshape(q.shape[:-1] + out.shape[1:])

    # ------------------------------------------------------------- plant protocol
    def reset(self, q0: ArrayLike) -> None:
        self.q = self.spec.check(q0, "q0").astype(float).copy()
        self._points.clear()

    def apply(self, q_cmd: ArrayLike, dt: float) -> np.ndarray:
        self.q = self.spec.check(q_cmd, "q_cmd").astype(float).copy()
        self._points.clear()
        return self.q.copy()

    def backbone(self, points_per_segment: int | None = None) -> np.ndarray:
        pps = self.points_per_segment if points_per_segment is None else check_points_per_segment(points_per_segment)
        if pps not in self._points:
            self._points[pps] = self._solve_one(self.q, pps)
        return self._points[pps].copy()
