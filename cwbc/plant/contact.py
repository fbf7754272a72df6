"""A static Cosserat rod in contact with a wall given by a signed-distance field.

The rod is :mod:`cwbc.plant.cosserat`'s (the same constitutive terms, the same ODE right-hand
side :func:`~cwbc.plant.cosserat.rod_rhs`, the same RK4 :func:`~cwbc.plant.cosserat.integrate_rod`),
clamped at a given base pose ``(p_base, R_base)`` (world_from_base) inside a lumen whose signed
distance ``sdf`` (world frame, metres, positive in the lumen) is known.  The wall pushes the body
back with a distributed penalty force per unit reference length

    f_c(s) = k phi(r - sdf(x(s))) grad sdf(x(s)),      x(s) = p_base + R_base p(s),

``r`` the body radius (``spec.plant.rod_radius``), ``phi(x) = w log(1 + exp(x / w))`` a softplus
ramp of width ``w`` (``x`` for penetrations ``x >> w``, ``w ln 2`` when the body surface just
touches the wall, ``~ w exp(-c / w)`` at a clearance ``c``), and ``k`` (N/m^2) the wall's stiffness.
The field is the grid's tricubic B-spline (:func:`cwbc.geometry.casadi_grid_sdf`), C2, so the
force is smooth in the shape and Newton gets exact derivatives.

Because ``f = rho A g + f_c`` depends on the position, ``n(s)`` has no closed form: the shooting
unknowns are the six base values ``n(0), m(0)`` (base frame) with the tip conditions
``n(L) = F_tip, m(L) = M_tip``.  The residual and its exact Jacobian are one CasADi function; the
6 x 6 system is solved by Newton's method with a backtracking line search, warm-started from
the previous solution, then (where it stalls) by MINPACK's hybrid Powell method
(``scipy.optimize.root``, method ``hybr``) from the same start.  When that fails: a cold start from the
free rod, then continuation in the stiffness (``k 10^-4 ... k`` in geometric steps, each
warm-started from the last); then a :class:`RuntimeError`.

Stiffness: a penetration ``delta`` carries ``k delta`` per unit length.  The default
:data:`DEFAULT_STIFFNESS` keeps the penetration along the body below :data:`PENETRATION_TOLERANCE`
(0.2 mm) where the wall shapes the body (0.06 mm in a curved tube with a 0.5 mm gap), but not
under concentrated loads: 0.57 mm at a free tip pressed on the wall, 0.39 mm along the body and
2.3 mm at the tip with a segment fully bent by its tendons held straight by the wall
(``benchmarks/contact_stiffness.py``, ``docs/concepts/contact-mechanics.md``).  Single shooting of a rod on a stiff
foundation amplifies errors by ~ ``exp(L_c / lambda)`` over a contact length ``L_c``, with
``lambda = (4 EI / k)^(1/4)`` (10.7 mm on the default robot at the default stiffness): the
Jacobian's condition number grows from 2e3 at k = 1e6 to 7e7 at 1e7 in a 100 mm contact along
a curved tube, which is what bounds ``k`` from above.

Shapes: ``q (nq,)``; backbone ``(m, 3)`` with ``m = n_segments pps`` points (base excluded).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike

from ..geometry import GridSDF, casadi_grid_sdf
from ..model.kinematics import check_points_per_segment
from ..robot import RobotSpec
from .cosserat import integrate_rod, rk4_step, rod_rhs, rod_terms, update_load

__all__ = [
    "DEFAULT_STIFFNESS",
    "DEFAULT_WIDTH",
    "PENETRATION_TOLERANCE",
    "ContactSolution",
    "ContactRod",
    "ContactSolveError",
]

#: Wall stiffness k of the penalty, N/m^2 (force per unit length per metre of penetration).
DEFAULT_STIFFNESS = 1.0e7
#: Width w of the softplus ramp, m.
DEFAULT_WIDTH = 2.0e-5
#: The penetration the default stiffness is chosen to stay under, m.
PENETRATION_TOLERANCE = 2.0e-4
#: Largest accepted residual of the tip conditions (1/m: force and moment residuals scaled by
#: L / EI and 1 / EI), as :class:`~cwbc.plant.CosseratPlant`.
RESIDUAL_TOLERANCE = 1e-8


_Fn = Callable[[np.ndarray], np.ndarray]


class ContactSolveError(RuntimeError):
    """The contact equilibrium was not found (warm start, cold start and stiffness continuation)."""


@dataclass(frozen=True)
class ContactSolution:
    """One static equilibrium of the rod against the wall.

    points : (m, 3) backbone in the base frame.  points_world : (m, 3) the same in the world.
    n0, m0 : (3,) internal force (N) and moment (N m) at the base, base frame (the clamp's
    reaction on the rod is ``-R_base n0``, ``-R_base m0`` in the world).
    penetration : (m,) ``r - sdf`` at the points (m; > 0: the body surface is in the wall).
    contact_force : (m, 3) the wall's force per unit length at the points, world frame (N/m).
    residual : largest tip-condition residual (1/m).  stiffness : the k it was solved with.
    """

    points: np.ndarray
    points_world: np.ndarray
    n0: np.ndarray
    m0: np.ndarray
    penetration: np.ndarray
    contact_force: np.ndarray
    residual: float
    stiffness: float

    @property
    def max_penetration(self) -> float:
        """Largest penetration over the points (m; negative: clear of the wall everywhere)."""
        return float(self.penetration.max())

    @property
    def in_contact(self) -> bool:
        """Whether any point's surface reaches the wall (penetration >= 0)."""
        return bool(self.max_penetration >= 0.0)


def _check_positive(value: float, name: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


@dataclass(frozen=True)
class _Compiled:
    residual: ca.Function  # (z, P) -> residual (6,)
    jacobian: ca.Function  # (z, P) -> dresidual/dz (6, 6)
    outputs: ca.Function  # (z, P) -> (points (3m,), penetration (m,), contact force world (3m,))


class ContactRod:
    """The Cosserat rod of ``spec`` clamped at a base pose, pushed back by the wall of ``sdf``.

    Parameters
    ----------
    spec : RobotSpec
        Geometry, material, coupling (``spec.plant``; its gravity, tip force and moment are the
        initial loads, read as world-frame vectors).
    sdf : GridSDF or casadi.Function
        The lumen's signed distance in the world frame (positive inside).  A grid becomes its
        tricubic B-spline (:func:`cwbc.geometry.casadi_grid_sdf`); a Function must map an MX
        ``x (3, 1)`` to ``(value, gradient (3, 1))`` (smooth).
    stiffness : k, N/m^2 (> 0) [:data:`DEFAULT_STIFFNESS`].  width : softplus width w, m (> 0)
        [:data:`DEFAULT_WIDTH`].
    points_per_segment : default backbone sampling [10].  steps_per_point : RK4 steps between
        points [2; the step must resolve the contact length ``(4 EI / k)^(1/4)``].

    :meth:`solve` ``(q, p_base, R_base) -> ContactSolution``; :meth:`set_load` (world frame).
    """

    def __init__(
        self,
        spec: RobotSpec,
        sdf: GridSDF | ca.Function,
        stiffness: float = DEFAULT_STIFFNESS,
        width: float = DEFAULT_WIDTH,
        points_per_segment: int = 10,
        steps_per_point: int = 2,
    ) -> None:
        if not isinstance(spec, RobotSpec):
            raise ValueError(f"spec must be a RobotSpec, got {type(spec).__name__}")
        self.spec = spec
        if isinstance(sdf, GridSDF):
            self._sdf = casadi_grid_sdf(sdf, "wall_sdf")
        elif isinstance(sdf, ca.Function) and sdf.n_in() == 1 and sdf.n_out() == 2:
            self._sdf = sdf
        else:
            raise ValueError(
                "sdf must be a cwbc.geometry.GridSDF or a casadi.Function x (3, 1) -> (value, gradient (3, 1)), "
                f"got {type(sdf).__name__}"
            )
        self.stiffness = _check_positive(stiffness, "stiffness (N/m^2)")
        self.width = _check_positive(width, "width (m)")
        self.points_per_segment = check_points_per_segment(points_per_segment)
        self.steps_per_point = check_points_per_segment(steps_per_point)
        pl = spec.plant
        self._load = np.concatenate([pl.gravity, pl.tip_force, pl.tip_moment])
        self._compiled: dict[int, _Compiled] = {}
        self._z: dict[int, np.ndarray] = {}
        self.solves = 0  # equilibria found
        self.fallbacks = 0  # of which needed a cold start or continuation

    # -------------------------------------------------------------- configuration
    def set_load(
        self, gravity: ArrayLike | None = None, tip_force: ArrayLike | None = None, tip_moment: ArrayLike | None = None
    ) -> None:
        """Change gravity (m/s^2), tip force (N) or tip moment (N m), world frame; None keeps."""
        update_load(self._load, gravity, tip_force, tip_moment)

    # ------------------------------------------------------------------ compiling
    def _compile(self, pps: int) -> _Compiled:
        spec = self.spec
        q = ca.MX.sym("q", spec.nq)
        g = ca.MX.sym("g", 3)  # base frame
        F_tip = ca.MX.sym("F_tip", 3)
        M_tip = ca.MX.sym("M_tip", 3)
        p_b = ca.MX.sym("p_base", 3)
        R_flat = ca.MX.sym("R_base", 9)  # column-major world_from_base
        k = ca.MX.sym("k")
        z = ca.MX.sym("z", 6)
        P = ca.vertcat(q, g, F_tip, M_tip, p_b, R_flat, k)
        R_b = ca.reshape(R_flat, 3, 3)
        terms = rod_terms(spec, q)
        L = terms.total_length
        r, w = float(spec.plant.rod_radius), self.width

        # the wall's force per unit length at a base-frame position, world frame
        xs = ca.MX.sym("x", 3)
        ks = ca.MX.sym("k")
        Rs = ca.MX.sym("R", 3, 3)
        ps = ca.MX.sym("p", 3)
        d, grad = self._sdf(ps + Rs @ xs)
        pen = r - d
        ramp = ca.fmax(pen, 0.0) + w * ca.log1p(ca.exp(-ca.fabs(pen) / w))
        wall = ca.Function("wall_force", [xs, ps, Rs, ks], [ks * ramp * grad, pen])
        steps = self._step_functions(wall)

        def step(i: int, s: Any, h: Any, y: tuple[Any, Any, Any, Any]) -> tuple[Any, Any, Any, Any]:
            p, R, n, m = steps[i](q, h, *y, g, p_b, R_b, k)
            return p, R, n, m

        # unknowns scaled to curvature-like sizes (1/m): z = [n(0) L / EI, m(0) / EI]
        n0 = z[:3] * terms.EI / L
        m0 = z[3:] * terms.EI
        pts, (_p, _R, n, m) = integrate_rod(
            terms,
            pps,
            self.steps_per_point,
            (ca.MX.zeros(3, 1), ca.MX.eye(3), n0, m0),
            None,
            step=step,
        )
        residual = ca.vertcat((n - F_tip) * L / terms.EI, (m - M_tip) / terms.EI)
        X = ca.horzcat(*pts)  # (3, m) base frame
        fc, pen_pts = wall.map(X.shape[1])(X, p_b, R_b, k)
        return _Compiled(
            residual=ca.Function("contact_residual", [z, P], [residual]),
            jacobian=ca.Function("contact_jacobian", [z, P], [ca.jacobian(residual, z)]),
            outputs=ca.Function("contact_outputs", [z, P], [ca.vec(X), pen_pts.T, ca.vec(fc)]),
        )

    def _step_functions(self, wall: ca.Function) -> list[ca.Function]:
        """One RK4 step (:func:`~cwbc.plant.cosserat.rk4_step` of
        :func:`~cwbc.plant.cosserat.rod_rhs`) of each segment as a CasADi Function
        ``(q, h, p, R, n, m, g, p_base, R_base, k) -> (p, R, n, m)`` under the weight and the
        wall's force: the right-hand side is an SX function (the wall's spline, MX only, the one
        MX call in it), and the shooting graph calls the step once per step instead of holding
        ``pps steps`` copies of it.  The same arithmetic as the inline graph (to rounding: a
        compliant joystick trial's logs agree to 6e-14 m over 600 steps); the residual and its
        Jacobian cost ~30 % less (``docs/concepts/contact-mechanics.md``, Cost)."""
        spec = self.spec
        qx, Rx = ca.SX.sym("q", spec.nq), ca.SX.sym("R", 3, 3)
        nx, mx, fx = ca.SX.sym("n", 3), ca.SX.sym("m", 3), ca.SX.sym("f", 3)
        tx = rod_terms(spec, qx)
        q, h, g, k = ca.MX.sym("q", spec.nq), ca.MX.sym("h"), ca.MX.sym("g", 3), ca.MX.sym("k")
        p, R, n, m = ca.MX.sym("p", 3), ca.MX.sym("R", 3, 3), ca.MX.sym("n", 3), ca.MX.sym("m", 3)
        p_b, R_b = ca.MX.sym("p_base", 3), ca.MX.sym("R_base", 3, 3)
        weight = tx.rho_A * g
        fns = []
        for i in range(spec.n_segments):
            rhs = ca.Function(f"rod_rhs_{i}", [qx, Rx, nx, mx, fx], list(rod_rhs(tx, i, Rx, nx, mx, fx)))

            def d(s: Any, y: tuple[Any, ...], rhs: ca.Function = rhs) -> tuple[Any, ...]:
                return tuple(rhs(q, y[1], y[2], y[3], weight + R_b.T @ wall(y[0], p_b, R_b, k)[0]))

            y_next = rk4_step(d, 0, h, (p, R, n, m))
            fns.append(ca.Function(f"contact_step_{i}", [q, h, p, R, n, m, g, p_b, R_b, k], list(y_next)))
        return fns

    def _get(self, pps: int) -> _Compiled:
        if pps not in self._compiled:
            self._compiled[pps] = self._compile(pps)
        return self._compiled[pps]

    # -------------------------------------------------------------------- solving
    def _params(self, q: np.ndarray, R_base: np.ndarray, p_base: np.ndarray, k: float) -> np.ndarray:
        g, F, M = (R_base.T @ self._load[3 * i : 3 * i + 3] for i in range(3))
        return np.concatenate([q, g, F, M, p_base, R_base.ravel(order="F"), [k]])

    def _free_guess(self, q: np.ndarray, R_base: np.ndarray) -> np.ndarray:
        """The unknowns of the rod without a wall at its straight shape: ``n(0) = F + rho A g L``,
        ``m(0) = 0``."""
        terms_L = float(self.spec.lengths(q).sum())
        pl = self.spec.plant
        EI = pl.youngs_modulus * pl.second_moment
        n0 = R_base.T @ (self._load[3:6] + pl.density * pl.area * terms_L * self._load[:3])
        return np.concatenate([n0 * terms_L / EI, np.zeros(3)])

    @staticmethod
    def _newton(fun: tuple[_Fn, _Fn], z0: np.ndarray, max_iter: int = 12) -> tuple[np.ndarray, float]:
        """Newton's method with the exact Jacobian and a backtracking line search on the largest
        residual: from a warm start (the last step's solution) it converges in a few iterations,
        where hybr's Broyden updates of a stiff contact stall (measured: 26 of 31 warm solves of
        ``benchmarks/bench_contact.py`` fell back to continuation with hybr alone)."""
        z = np.asarray(z0, dtype=float)
        r = fun[0](z)
        err = float(np.abs(r).max()) if np.all(np.isfinite(r)) else math.inf
        for _ in range(max_iter):
            if err <= RESIDUAL_TOLERANCE or not math.isfinite(err):
                break
            try:
                dz = np.linalg.solve(fun[1](z), -r)
            except np.linalg.LinAlgError:
                break
            t = 1.0
            while t > 1e-3:
                zn = z + t * dz
                rn = fun[0](zn)
                en = float(np.abs(rn).max()) if np.all(np.isfinite(rn)) else math.inf
                if en < (1.0 - 1e-4 * t) * err:
                    break
                t *= 0.5
            else:
                break
            z, r, err = zn, rn, en
        return z, err

    @classmethod
    def _root(cls, fun: tuple[_Fn, _Fn], z0: np.ndarray) -> tuple[np.ndarray, float]:
        """Newton (:meth:`_newton`), then MINPACK's hybrid Powell method from where it stopped."""
        z, err = cls._newton(fun, z0)
        if err <= RESIDUAL_TOLERANCE:
            return z, err
        # hybr evaluates the Jacobian once and updates it by Broyden steps (re-evaluating it when
        # progress stalls): the residual alone is what it calls at every step
        try:
            sol = scipy.optimize.root(fun[0], z0, jac=fun[1], method="hybr", options={"xtol": 1e-14, "maxfev": 200})
        except (ValueError, RuntimeError, FloatingPointError):
            return z, err
        res = fun[0](sol.x)
        e2 = float(np.abs(res).max()) if np.all(np.isfinite(res)) else math.inf
        return (sol.x, e2) if e2 < err else (z, err)

    def _continuation(
        self, at: Callable[[float], tuple[_Fn, _Fn]], z0: np.ndarray, k: float
    ) -> tuple[np.ndarray, float]:
        """Raise the stiffness from ``1e-4 k`` to ``k``, each solve warm-started from the last;
        a failed step is retried with the square root of its factor (down to 1.01)."""
        kj, z, err = 1e-4 * k, z0, math.inf
        z, err = self._root(at(kj), z)
        factor = math.sqrt(10.0)
        while err <= RESIDUAL_TOLERANCE and kj < k:
            k_next = min(k, kj * factor)
            z_next, e_next = self._root(at(k_next), z)
            if e_next <= RESIDUAL_TOLERANCE:
                kj, z, err = k_next, z_next, e_next
                factor = min(math.sqrt(10.0), factor**1.5)
            elif factor < 1.01:
                return z, e_next
            else:
                factor = math.sqrt(factor)
        return z, err

    def solve(
        self,
        q: ArrayLike,
        p_base: ArrayLike = (0.0, 0.0, 0.0),
        R_base: ArrayLike | None = None,
        points_per_segment: int | None = None,
    ) -> ContactSolution:
        """The static equilibrium at actuation ``q (nq,)`` with the base at ``p_base (3,)`` and
        turned by ``R_base (3, 3)`` (world_from_base; default identity).  Warm-started from the
        last solve at the same sampling; :class:`ContactSolveError` if no equilibrium is found."""
        pps = self.points_per_segment if points_per_segment is None else check_points_per_segment(points_per_segment)
        q = self.spec.check(q, "q").astype(float)
        if q.shape != (self.spec.nq,):
            raise ValueError(f"q must have shape ({self.spec.nq},), got {q.shape}")
        pb = np.asarray(p_base, dtype=float)
        if pb.shape != (3,) or not np.all(np.isfinite(pb)):
            raise ValueError(f"p_base must be 3 finite numbers (m), got {p_base!r}")
        Rb = np.eye(3) if R_base is None else np.asarray(R_base, dtype=float)
        if Rb.shape != (3, 3) or not np.all(np.isfinite(Rb)) or np.abs(Rb.T @ Rb - np.eye(3)).max() > 1e-6:
            raise ValueError("R_base must be a rotation matrix (3, 3), orthonormal to 1e-6")
        comp = self._get(pps)

        def at(k: float) -> tuple[_Fn, _Fn]:
            P = self._params(q, Rb, pb, k)
            return (
                lambda z: np.asarray(comp.residual(z, P)).ravel(),
                lambda z: np.asarray(comp.jacobian(z, P)),
            )

        k = self.stiffness
        fun = at(k)
        cold = self._free_guess(q, Rb)
        z, err = self._root(fun, self._z.get(pps, cold))
        if err > RESIDUAL_TOLERANCE:
            self.fallbacks += 1
            z, err = self._root(fun, cold)
        if err > RESIDUAL_TOLERANCE:  # continuation in the stiffness, from a nearly absent wall
            z, err = self._continuation(at, cold, k)
        if err > RESIDUAL_TOLERANCE:
            raise ContactSolveError(
                f"contact equilibrium not found for q = {np.array2string(q, precision=5)} at base "
                f"{np.array2string(pb, precision=4)} (tip residual {err:.3g} 1/m) from a warm start, a cold "
                f"start or continuation in the stiffness up to {k:g} N/m^2; the wall may be too stiff for "
                "the rod's sampling (lower stiffness or raise steps_per_point) or the body may be outside the field"
            )
        self._z[pps] = z
        self.solves += 1
        X, pen, fc = comp.outputs(z, self._params(q, Rb, pb, k))
        x = np.asarray(X).reshape(-1, 3)
        pl = self.spec.plant
        EI = pl.youngs_modulus * pl.second_moment
        L = float(self.spec.lengths(q).sum())
        return ContactSolution(
            points=x,
            points_world=pb + x @ Rb.T,
            n0=z[:3] * EI / L,
            m0=z[3:] * EI,
            penetration=np.asarray(pen).ravel(),
            contact_force=np.asarray(fc).reshape(-1, 3),
            residual=err,
            stiffness=k,
        )
