"""The joystick-only mode: the human operator model (:class:`JoystickParams`,
:class:`JoystickOperator`) and the bending command it gives, resolved over the segments like a
bronchoscope's bending section (:class:`TipSteering`)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..._checks import bounded, validate_fields
from ...model import backbone as model_backbone
from ...robot import RobotSpec
from ..insertion import InsertionStage
from .perception import Observation

__all__ = ["JoystickParams", "JoystickOperator", "TipSteering"]


@dataclass(frozen=True)
class JoystickParams:
    """The human operator model of the joystick-only mode (SI units).

    reaction_delay : 0.25 s -- visuo-motor delay of a human in compensatory tracking, 0.2-0.3 s
        (McRuer & Jex, "A review of quasi-linear pilot models", IEEE Trans. HFE 8(3), 1967: the
        crossover model's effective delay; simple visual reaction times are 0.2-0.25 s).
    bandwidth_hz : 1.0 Hz -- first-order low-pass on the joystick deflection: humans track with a
        crossover frequency of about 0.5-1.5 Hz (McRuer & Jex 1967).
    steer_gain : 0.8 1/s -- bending rate of the tip (rad/s of its tangent) per radian of the
        lumen's offset from the image centre: a lumen 30 degrees off is turned toward at 24 deg/s,
        i.e. centred with a time constant of about 1.25 s (our choice: a gain of 2.0 1/s, or a
        camera frame every 0.1 s, reaches no more targets than 0.8 does, see
        ``examples/broncho_joystick_variants.py``).
    damping / max_step : the joystick's bending command is resolved over the bending section's
        segments by damped least squares on the tip-tangent Jacobian (damping 0.05 rad, at most
        1 mm per actuation entry and step), each segment ``proximal_mobility`` (0.3) times as
        mobile as the next one (with one active segment, the default, it does not matter).
    motor_noise : 0.15 -- signal-dependent motor noise, the standard deviation of the deflection
        noise as a fraction of the deflection (Harris & Wolpert, Nature 394, 1998: noise grows
        with the command; 10-20 % is typical of hand movements), plus ``motor_noise_floor``
        0.02 rad/s of constant tremor-like noise.
    The operator's error in placing the lumen centre (2 px) is not here: it is the perception
    noise every mode gets, :attr:`NavigationConfig.perception_noise_px`.
    v_max : 0.015 m/s -- insertion speed with the lumen centred (same as the assisted mode's).
    centred_deg / off_deg : full insertion speed with the aim within 10 degrees of the image
        centre, ``slow_fraction`` (0.1) of it beyond 25 degrees (linear in between): steer first,
        then push (the bronchoscopist's rule of advancing only with the lumen centred in view;
        calibrated on the calibration targets: 15 / 35 degrees and 0.3 pushed the tip into the
        wall before it had turned).
    carina_far_deg / carina_near_deg : the carina approach (:meth:`JoystickOperator.aim`): with
        two openings in view, the aim is their midpoint while they look closer together than
        40 degrees, the chosen opening once they look 70 degrees apart (linear in between).
    active_segments : 1 -- the bending section: the distal segments the lever bends; the rest are
        the passive shaft (:class:`TipSteering`).  ``n_segments`` (3) restores the earlier
        model, every segment bent by the lever and held bent.
    near_wall_ratio / wall_gain : when the nearest tenth of the image is closer than 0.5 x the
        frame's median depth (a wall close on one side; a scale-free test), the aim moves away from
        that region's direction by ``wall_gain`` (0.5) x its angular offset: lumen centring.
    retract_speed / retract_time : the operator pulls back at 5 mm/s for 2.0 s when no opening
        is in view ("red-out": the wall fills the image; the usual reaction) or the lens touches
        the wall, or after pushing ``stuck_time`` (1.0 s) without the insertion moving; every
        further attempt that sticks (without 2 cm of progress in between) pulls back one
        ``retract_time`` longer, up to 4x.
    lost_time : None -- with no opening toward the route in view the operator creeps on at
        ``slow_fraction`` of ``v_max`` without steering; with ``lost_time`` (s) they pull back
        (``retract_time`` at ``retract_speed``) once that has lasted ``lost_time``, and again
        after each further ``lost_time`` lost once the pull-back is over: "when lost, withdraw until the anatomy is
        recognized".  None (never) is the rigid wall's calibration, where a tip that creeps into
        the wall sticks and the stuck rule pulls it back; on the compliant wall the body slides
        along the wall, the insertion never sticks, and the tip crept past its target or on into
        a wrong branch (``docs/howto/bronchoscopy.md``, "Joystick only").
    """

    reaction_delay: float = bounded(0.25, ge=0, unit="s")
    bandwidth_hz: float = bounded(1.0, gt=0, unit="Hz")
    steer_gain: float = bounded(0.8, ge=0, unit="1/s")
    motor_noise: float = bounded(0.15, ge=0, unit="(fraction of the deflection)")
    motor_noise_floor: float = bounded(0.02, ge=0, unit="rad/s")
    damping: float = bounded(0.05, ge=0, unit="rad")
    max_step: float = bounded(0.001, ge=0, unit="m")
    proximal_mobility: float = bounded(0.3, ge=0)
    active_segments: float = bounded(1, ge=0)
    v_max: float = bounded(0.015, ge=0, unit="m/s")
    centred_deg: float = bounded(10.0, ge=0, unit="degrees")
    off_deg: float = bounded(25.0, ge=0, unit="degrees")
    slow_fraction: float = bounded(0.1, gt=0, le=1)
    retract_speed: float = bounded(0.005, ge=0, unit="m/s")
    retract_time: float = bounded(2.0, ge=0, unit="s")
    stuck_time: float = bounded(1.0, ge=0, unit="s")
    near_wall_ratio: float = bounded(0.5, ge=0, unit="(fraction of the median depth)")
    wall_gain: float = bounded(0.5, ge=0)
    carina_far_deg: float = bounded(40.0, ge=0, unit="degrees")
    carina_near_deg: float = bounded(70.0, ge=0, unit="degrees")
    lost_time: float | None = bounded(None, ge=0, optional=True, unit="s")

    def __post_init__(self) -> None:
        validate_fields(self, "JoystickParams.")
        if not self.centred_deg < self.off_deg < 90:
            raise ValueError("JoystickParams needs 0 <= centred_deg < off_deg < 90")


class JoystickOperator:
    """The human operator of the joystick-only mode (see :class:`JoystickParams`).

    Each camera frame gives a perceived offset of the chosen lumen from the image centre; the
    operator's deflection ``omega = steer_gain * offset`` (bending rate about the camera's x / y
    axes, rad/s) reaches the joystick ``reaction_delay`` later, through a first-order low-pass of
    ``bandwidth_hz``, with signal-dependent motor noise.  :meth:`command` returns the bending
    rate and the insertion speed for this control step.
    """

    def __init__(self, params: JoystickParams, dt: float, rng: np.random.Generator) -> None:
        self.p = params
        self.dt = float(dt)
        self.rng = rng
        n = max(0, int(round(params.reaction_delay / self.dt)))
        self._queue: deque[tuple[np.ndarray, float]] = deque([(np.zeros(2), 0.0)] * n)
        self._lat = np.zeros(2)
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * params.bandwidth_hz * self.dt)
        self._intent = (np.zeros(2), 0.0)
        self._retract_left = 0.0
        self._stuck = 0.0
        self._attempts = 0
        self._progress = 0.0
        self._t = 0.0
        self._lost_since: float | None = None  # the first frame of the current spell without the route's opening

    def perceive(self, obs: Observation) -> None:
        """Update the operator's intent from a camera frame."""
        p = self.p
        frame = obs.frame
        if not frame.inside:
            self._retract_left = p.retract_time
            self._intent = (np.zeros(2), 0.0)
            return
        if not obs.detections:  # "red-out": no opening in view, the wall fills the image
            self._retract_left = p.retract_time
        if obs.goal_world is None:  # no opening toward the route in view: creep on, or pull back when lost
            if self._lost_since is None and self._retract_left <= 0:  # a spell starts once not pulling back
                self._lost_since = obs.t
            lost = self._lost_since is not None and obs.t - self._lost_since >= (p.lost_time or 0.0)
            if p.lost_time is not None and lost:
                self._retract_left = p.retract_time
                self._lost_since = None
            self._intent = (np.zeros(2), p.slow_fraction * p.v_max)
            return
        self._lost_since = None
        g = frame.pose.rotation.T @ self.aim(obs)  # camera frame
        off = np.array([math.atan2(g[0], g[2]), math.atan2(g[1], g[2])])
        # the wall that looks close (the nearest tenth of the image, much nearer than the
        # frame's median) pushes the aim away from it: lumen centring as a human does it
        est = obs.estimate
        near = est <= np.quantile(est, 0.1)
        if float(np.median(est[near])) < p.near_wall_ratio * float(np.median(est)):
            K = frame.camera.K
            vv, uu = np.nonzero(near)
            wall_off = np.array(
                [math.atan((uu.mean() - K[0, 2]) / K[0, 0]), math.atan((vv.mean() - K[1, 2]) / K[1, 1])]
            )
            off = off - p.wall_gain * wall_off
        ang = math.degrees(math.acos(max(-1.0, min(1.0, g[2]))))
        f = (
            1.0
            if ang <= p.centred_deg
            else (
                p.slow_fraction
                if ang >= p.off_deg
                else 1.0 - (1.0 - p.slow_fraction) * (ang - p.centred_deg) / (p.off_deg - p.centred_deg)
            )
        )
        self._intent = (p.steer_gain * off, f * p.v_max)  # (tangent rate about camera x/y, rad/s; m/s)

    def aim(self, obs: Observation) -> np.ndarray:
        """The direction (world, unit) the operator steers toward: the chosen opening, or, while
        the bifurcation ahead is still far, a point between it and its nearest neighbour in the
        image (the carina): a bronchoscopist keeps to the middle of the airway they are in and
        turns into the chosen orifice at the carina, judging how near it is by how far apart
        the two orifices look.  Their angular separation ``sep`` blends the aim from the
        midpoint (``sep <= carina_far_deg``) to the chosen opening (``sep >= carina_near_deg``);
        a lone opening is aimed at directly."""
        p = self.p
        goal = obs.goal_world
        assert goal is not None
        others = [b for b in obs.bearings_world if float(b @ goal) < 1.0 - 1e-12]
        if not others or p.carina_near_deg <= 0:
            return goal
        near = max(others, key=lambda b: float(b @ goal))
        sep = math.degrees(math.acos(max(-1.0, min(1.0, float(near @ goal)))))
        w = min(1.0, max(0.0, (sep - p.carina_far_deg) / max(p.carina_near_deg - p.carina_far_deg, 1e-9)))
        mid = goal + near
        mid /= np.linalg.norm(mid)
        out = (1.0 - w) * mid + w * goal
        aim: np.ndarray = out / np.linalg.norm(out)
        return aim

    def feedback(self, commanded: float, moved: float) -> None:
        """What the operator sees of the insertion: pushing without moving for ``stuck_time``
        (the view does not change, the shaft resists) makes them pull back."""
        if commanded > 0 and moved < 0.25 * commanded:
            self._stuck += self.dt
        else:
            self._stuck = 0.0
        if self._stuck >= self.p.stuck_time and self._retract_left <= 0:
            # each further attempt that sticks pulls back farther (up to 4x) before the next try
            self._attempts = min(self._attempts + 1, 4)
            self._retract_left = self.p.retract_time * self._attempts
            self._stuck = 0.0
        elif moved > 0 and self._retract_left <= 0 and self._stuck == 0.0:
            self._progress += moved
            if self._progress > 0.02:  # 2 cm of progress: the obstacle is behind
                self._attempts, self._progress = 0, 0.0

    def command(self) -> tuple[np.ndarray, float]:
        p = self.p
        self._t += self.dt
        self._queue.append((self._intent[0].copy(), self._intent[1]))
        lat, v = self._queue.popleft()
        self._lat += self._alpha * (lat - self._lat)
        noise = self.rng.standard_normal(2) * (p.motor_noise * np.abs(self._lat) + p.motor_noise_floor)
        out = self._lat + noise
        if self._retract_left > 0:
            self._retract_left -= self.dt
            return out, -p.retract_speed
        return out, v


class TipSteering:
    """What the joystick's bending command does to the robot, as on a flexible bronchoscope: the
    distal ``active_segments`` (1) are the bending section the operator's lever drives, the
    segments proximal to it are a passive shaft that lies along the path its tip has travelled.

    Bending section: a tip-tangent rate ``omega`` about the camera's x / y axes (rad/s) is
    resolved over the active segments by damped least squares on the tip-tangent Jacobian
    (:func:`_tangent_jacobian`), each active segment ``proximal_mobility`` times as mobile as the
    next one, at most ``max_step`` per actuation entry and step.  Passive shaft
    (:meth:`passive`): a passive segment has no bending of its own; guided by the airway wall
    it takes the shape of the lumen its tip went through, which we idealize as the trail of the
    tip (:class:`~cwbc.broncho.insertion.Trail`), the same idealization that places the shaft
    behind the insertion stage's base.  No perception of the wall, no shape plan: the body
    follows only where the operator has already steered the tip."""

    def __init__(self, spec: RobotSpec, params: JoystickParams, dt: float) -> None:
        self.spec = spec
        self.p = params
        self.dt = dt
        n_active = int(params.active_segments)
        if not 1 <= n_active <= spec.n_segments or n_active != params.active_segments:
            raise ValueError(
                f"JoystickParams.active_segments must be an integer in [1, {spec.n_segments}] "
                f"(the robot's segments), got {params.active_segments}"
            )
        self.n_passive = spec.n_segments - n_active
        mobility = np.zeros(spec.n_segments)
        mobility[self.n_passive :] = params.proximal_mobility ** np.arange(n_active - 1, -1, -1.0)  # ... tip = 1
        self.weights = np.repeat(mobility, 3)
        self.weights[0::3] = 0.0  # the lever bends; it does not extend the segments

    def passive(self, q: np.ndarray, stage: InsertionStage) -> np.ndarray:
        """``q`` with each passive segment (base first) bent along the trail: the constant
        curvature arc from the segment's start (point and tangent, given by the segments before
        it) through the trail's point one segment length further along, unextended.  A segment
        on a circular trail takes its curvature exactly (its chord spans twice the arc's turn)."""
        q = np.array(q, dtype=float, copy=True)
        if self.n_passive == 0:
            return q
        p_b, R_b = stage.pose()
        d = self.spec.d
        s = stage.s_base
        point, frame = p_b, R_b
        for j in range(self.n_passive):
            q[3 * j] = 0.0
            s += float(self.spec.l0[j])
            local = frame.T @ (stage.trail.at(s) - point)
            r_xy = float(np.hypot(local[0], local[1]))
            theta = 2.0 * math.atan2(r_xy, local[2])  # the chord leaves the tangent at half the turn
            n = local[:2] / r_xy if r_xy > 1e-12 else np.zeros(2)
            q[3 * j + 1 : 3 * j + 3] = d[j] * theta * n  # (c1, c2): the tangent turns toward (c1, c2)
            q = self.spec.clip(q)
            X, R = model_backbone(self.spec, q, 1, frames=True)
            point, frame = p_b + R_b @ X[j], R_b @ R[j]
        return q

    def command(self, q: np.ndarray, stage: InsertionStage, tip_R: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """The actuation command ``(nq,)`` for the bending rate ``omega (2,)``, from actuation ``q``
        on the insertion ``stage`` (its base pose and trail) with the tip frame ``tip_R``
        (world_from_tip): the passive shaft on the trail, then the bending section steered."""
        p = self.p
        R_b = stage.R
        q = self.passive(q, stage)
        _, R = model_backbone(self.spec, q, 1, frames=True)
        t_b = R[-1][:, 2]  # the tip tangent (base frame) with the shaft where it now lies
        turn = R_b.T @ (tip_R[:, 0] * omega[0] + tip_R[:, 1] * omega[1]) * self.dt
        t_des = t_b + turn
        t_des /= np.linalg.norm(t_des)
        Jt = _tangent_jacobian(self.spec, q)
        Wi = self.weights
        G = (Jt * Wi) @ Jt.T + p.damping**2 * np.eye(3)
        dq = Wi * (Jt.T @ np.linalg.solve(G, t_des - t_b))
        q_new: np.ndarray = q + np.clip(dq, -p.max_step, p.max_step)
        return q_new


def _tangent_jacobian(spec: RobotSpec, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d(tip tangent, base frame)/dq (3, nq) by central differences (one batch of 2 nq tips)."""
    nq = spec.nq
    Q = np.repeat(q[None], 2 * nq, axis=0)
    Q[np.arange(nq), np.arange(nq)] += h
    Q[nq + np.arange(nq), np.arange(nq)] -= h
    _, R = model_backbone(spec, Q, 1, frames=True)
    t = R[:, -1, :, 2]
    jac: np.ndarray = ((t[:nq] - t[nq:]) / (2 * h)).T
    return jac
