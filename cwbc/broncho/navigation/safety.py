"""The assisted mode's safety filter: the MPPI's command and the insertion are checked against the
roadmap's wall before they are sent (:func:`_shield`), with repair steps up the gradient of the
body's clearance (:func:`_clearance_gradient`) for a body the plain filter would freeze."""

from __future__ import annotations

import numpy as np

from ...control.interface import BackboneModel
from ...geometry import GridSDF
from ...model import backbone as model_backbone
from ...robot import RobotSpec
from ..insertion import InsertionStage
from .assisted import _wall_at


def _shield(
    stage: InsertionStage,
    wall: GridSDF,
    spec: RobotSpec,
    q: np.ndarray,
    q_cmd: np.ndarray,
    v: float,
    dt: float,
    body_r: float,
    margin: float,
    pps: int,
    repair: float | None = None,
    body: BackboneModel | None = None,
) -> tuple[np.ndarray, float]:
    """The assisted mode's safety filter on the MPPI's output: the step with the most progress
    -- of the commanded actuation change scaled by 1, 1/2, 1/4, 0 and the insertion by 1, 1/2,
    0 -- that keeps the body ``margin`` from the roadmap's wall, or at least does not bring it
    closer than it is now.  Uses only what the controller knows (the roadmap's wall ``wall``,
    the kinematic model, or ``body``: a model with ``backbone(Q, pps)`` such as
    :class:`~cwbc.broncho.navigation.plant.ShapeCorrectedModel`), like the MPPI itself; returns (actuation, insertion speed).

    repair : when only standing still passes (every fraction of the command brings a body that
    is already within ``margin`` closer), step the actuation up the gradient of the body's
    (soft) smallest clearance instead, by at most ``repair`` per entry (m), if that gives it more
    room (see :func:`_clearance_gradient`).  Without it the body freezes there: the MPPI keeps
    sampling commands toward the goal, each of which the filter holds back (measured with
    ``repair=None``: LB4, LB5, LB6 stand still from 60-75 s until the time limit).  Backing off (``v < 0``) with every
    retreat coming closer, it first (before any step without insertion) tries the retreat with
    the most clearance, its actuation moved by up to four Gauss-Newton steps on the clearance at
    the retreated base pose (each entry at most ``repair`` from ``q``, or as far as the
    command), and sends it if that keeps the body where a plain step must.  Constant-curvature
    segments cannot slide exactly along their own curve, so a plain retreat of a body wedged at
    the margin comes out 0.2-0.4 mm closer and is refused (without the reshaping, LB4 of
    randomized phantom 2 stands still from 58 s to the time limit)."""
    fa = np.array([1.0, 0.5, 0.25, 0.0])
    fv = np.array([1.0, 0.5, 0.0]) if v > 0 else np.array([1.0, 0.0])
    A, V = np.meshgrid(fa, fv)  # rows: insertion fraction; within a row, the actuation fraction
    A, V = A.ravel(), V.ravel()
    Q = q + A[:, None] * (q_cmd - q)[None]
    c = _roadmap_clearances(stage, wall, spec, Q, V * v * dt, body_r, pps, body).min(axis=1)
    c_now = c[-1]  # nothing changed (actuation 0, insertion 0)
    need = min(margin, c_now)
    ok = c >= need
    i = int(np.argmax(ok))  # the first: most insertion, then most actuation change
    if repair is not None and v < 0 and not ok[V > 0].any():
        # backing off, and every retreat comes closer: the segments cannot slide exactly along
        # their own curve.  Take the best retreat and move its actuation by Gauss-Newton steps
        # on the clearance at the retreated base pose (with a halving line search), at most
        # ``repair`` per entry from the current actuation (or as far as the command), until it
        # keeps ``need``.
        j = int(np.argmax(np.where(V > 0, c, -np.inf)))
        qr, cr = Q[j], float(c[j])
        lo, hi = np.minimum(q - repair, qr), np.maximum(q + repair, qr)
        for _ in range(4):
            g = _clearance_gradient(stage, wall, spec, qr, body_r, pps, body=body, advance=v * dt)
            gg = float(g @ g)
            if gg <= 0:
                break
            step = (need - cr + 1e-5) / gg * g
            Qn = spec.clip(np.clip(qr + np.array([1.0, 0.5, 0.25])[:, None] * step[None], lo, hi))
            cn = _roadmap_clearances(stage, wall, spec, Qn, np.full(3, v * dt), body_r, pps, body).min(axis=1)
            b = int(np.argmax(cn))
            if cn[b] <= cr:
                break
            qr, cr = Qn[b], float(cn[b])
            if cr >= need:
                return qr, float(v)
    if repair is not None and i == len(ok) - 1 and c_now < margin:
        g = _clearance_gradient(stage, wall, spec, q, body_r, pps, body=body)
        gmax = float(np.abs(g).max())
        if gmax > 0:
            Qr = spec.clip(q + np.array([1.0, 0.5, 0.25])[:, None] * (repair / gmax) * g[None])
            cr = _roadmap_clearances(stage, wall, spec, Qr, np.zeros(3), body_r, pps, body).min(axis=1)
            better = cr > c_now
            if better.any():
                return Qr[int(np.argmax(better))], 0.0
    return Q[i], float(V[i] * v)


def _roadmap_clearances(
    stage: InsertionStage,
    wall: GridSDF,
    spec: RobotSpec,
    Q: np.ndarray,
    advances: np.ndarray,
    body_r: float,
    pps: int,
    body: BackboneModel | None = None,
) -> np.ndarray:
    """Clearance (m) of the body surface from the roadmap's wall at each backbone point, for
    actuations ``Q (n, nq)`` with the base advanced by ``advances (n,)`` m: ``(n, m)``.  The body
    is the kinematic model's, or ``body.backbone(Q, pps)``."""
    P, R = stage.predict(advances)
    x = model_backbone(spec, Q, pps) if body is None else body.backbone(Q, pps)
    return _wall_at(wall, x, P, R) - body_r


def _clearance_gradient(
    stage: InsertionStage,
    wall: GridSDF,
    spec: RobotSpec,
    q: np.ndarray,
    body_r: float,
    pps: int,
    h: float = 1e-4,
    tau: float = 3e-4,
    body: BackboneModel | None = None,
    advance: float = 0.0,
) -> np.ndarray:
    """Gradient over the actuation (central differences, step ``h`` m) of the body's soft
    smallest clearance from the roadmap's wall, ``-tau log sum exp(-c_j / tau)`` over the
    backbone points (tau 0.3 mm: the points within about a millimetre of the closest count),
    with the base advanced by ``advance`` m along the trail (negative: backed off)."""
    nq = spec.nq
    E = h * np.eye(nq)
    Q = spec.clip(np.concatenate([q + E, q - E]))
    step = (Q[:nq] - Q[nq:]).diagonal()
    c = _roadmap_clearances(stage, wall, spec, Q, np.full(2 * nq, float(advance)), body_r, pps, body)
    lo = c.min(axis=1, keepdims=True)
    soft = lo[:, 0] - tau * np.log(np.exp(-(c - lo) / tau).sum(axis=1))
    return np.where(step > 0, (soft[:nq] - soft[nq:]) / np.where(step > 0, step, 1.0), 0.0)
