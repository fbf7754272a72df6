"""The joystick operator model: reaction delay and low-pass, insertion speed, pulling back; the
tip-tangent Jacobian its bending command is resolved with."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cwbc.broncho.navigation import JoystickOperator, JoystickParams, Observation
from cwbc.broncho.navigation.joystick import _tangent_jacobian
from cwbc.model import backbone
from cwbc.robot import RobotSpec

from ..conftest import random_q


class _Frame:
    def __init__(self, cam_R, inside=True):
        from cwbc.broncho.camera import CameraPose, PinholeCamera

        self.inside = inside
        self.pose = CameraPose(np.zeros(3), cam_R)
        self.camera = PinholeCamera(width=32, height=32)


def _obs(goal, dets=("d",), est=None):
    est = np.ones((32, 32)) if est is None else est
    return Observation(
        0.0,
        _Frame(np.eye(3)),
        est,
        list(dets),
        None,
        None if goal is None else np.asarray(goal, float),
        np.array([0.0, 0.0, 1.0]),
    )


def test_joystick_command_arrives_after_the_reaction_delay_through_the_low_pass():
    p = JoystickParams(reaction_delay=0.3, bandwidth_hz=1.0, motor_noise=0.0, motor_noise_floor=0.0)
    dt = 0.05
    op = JoystickOperator(p, dt, np.random.default_rng(0))
    g = np.array([math.sin(0.2), 0.0, math.cos(0.2)])  # lumen 0.2 rad to the right
    op.perceive(_obs(g))
    out = [op.command()[0][0] for _ in range(60)]
    delay = int(round(0.3 / dt))
    assert all(o == 0.0 for o in out[:delay])
    assert out[delay] > 0
    # first-order response toward steer_gain * 0.2 with the time constant 1 / (2 pi f)
    target = p.steer_gain * 0.2
    alpha = 1 - math.exp(-2 * math.pi * 1.0 * dt)
    want = [target * (1 - (1 - alpha) ** (k + 1)) for k in range(60 - delay)]
    np.testing.assert_allclose(out[delay:], want, rtol=1e-12)


def test_joystick_insertion_slows_with_an_off_centre_lumen_and_retracts_on_red_out():
    p = JoystickParams(reaction_delay=0.0, motor_noise=0.0, motor_noise_floor=0.0)
    op = JoystickOperator(p, 0.05, np.random.default_rng(0))
    op.perceive(_obs([0.0, 0.0, 1.0]))
    assert op.command()[1] == pytest.approx(p.v_max)
    a = math.radians(60)
    op.perceive(_obs([math.sin(a), 0.0, math.cos(a)]))
    assert op.command()[1] == pytest.approx(p.slow_fraction * p.v_max)
    op.perceive(_obs(None, dets=()))  # no opening in view: red-out
    speeds = [op.command()[1] for _ in range(int(p.retract_time / 0.05) + 2)]
    assert speeds[0] == -p.retract_speed and speeds[-1] >= 0


def test_joystick_pulls_back_farther_after_repeated_sticking():
    p = JoystickParams(reaction_delay=0.0, motor_noise=0.0, motor_noise_floor=0.0, stuck_time=0.5, retract_time=0.5)
    dt = 0.05
    op = JoystickOperator(p, dt, np.random.default_rng(0))
    op.perceive(_obs([0.0, 0.0, 1.0]))

    def stuck_then_count():
        for _ in range(int(0.5 / dt) + 1):
            op.command()
            op.feedback(p.v_max * dt, 0.0)
        n = 0
        while op.command()[1] < 0:
            n += 1
        return n

    first, second = stuck_then_count(), stuck_then_count()
    assert second > first > 0


def test_a_lost_operator_creeps_on_or_with_lost_time_pulls_back():
    dt, period = 0.05, 0.4

    def speeds(lost_time, frames):
        p = JoystickParams(reaction_delay=0.0, motor_noise=0.0, motor_noise_floor=0.0, lost_time=lost_time)
        op = JoystickOperator(p, dt, np.random.default_rng(0))
        out = []
        for k in range(frames):  # openings in view, none toward the route
            obs = _obs(None)
            obs.t = k * period
            op.perceive(obs)
            out += [op.command()[1] for _ in range(int(period / dt))]
        return p, np.array(out)

    p, never = speeds(None, 20)
    assert np.allclose(never, p.slow_fraction * p.v_max)  # the default: creeps on for ever
    p, lost = speeds(2.0, 20)
    first = int(np.argmax(lost < 0)) * dt
    assert lost.min() == -p.retract_speed and first == pytest.approx(2.0, abs=dt)
    assert np.all(lost[: int(round(2.0 / dt))] > 0)  # not before it has been lost for lost_time
    # pulled back for retract_time, then a new spell of lost_time before the next pull-back
    assert (lost < 0).sum() * dt == pytest.approx(2 * p.retract_time, abs=2 * period)
    with pytest.raises(ValueError, match="lost_time"):
        JoystickParams(lost_time=-1.0)


def test_tangent_jacobian_predicts_small_tangent_changes(rng):
    spec = RobotSpec.default()
    for _ in range(5):
        q = random_q(spec, rng) * 0.5
        J = _tangent_jacobian(spec, q)
        dq = rng.normal(scale=1e-7, size=spec.nq)  # second-order terms ~2e-10
        _, R0 = backbone(spec, q, 1, frames=True)
        _, R1 = backbone(spec, q + dq, 1, frames=True)
        np.testing.assert_allclose(R1[-1][:, 2] - R0[-1][:, 2], J @ dq, atol=1e-9, rtol=0)


def test_passive_shaft_takes_the_curvature_of_a_circular_trail_and_only_the_tip_is_steered():
    """A bronchoscope's passive shaft lies along the lumen its tip went through: on a trail that
    is a circular arc of radius rho (in the x-z plane) each passive segment is bent to curvature
    1 / rho (bending angle l0 / rho, c1 = d l0 / rho), its points on the arc; the joystick's bending
    command moves only the distal (active) segment's bending entries."""
    from cwbc.broncho.insertion import InsertionStage, Trail
    from cwbc.broncho.navigation import TipSteering

    spec = RobotSpec.default()
    p = JoystickParams()
    steer = TipSteering(spec, p, 0.05)
    stage = InsertionStage(spec, min_lead=0.12)
    rho = 0.2
    phi = np.linspace(0.0, 1.2, 1201)  # 240 mm of arc turning toward +x, 0.2 mm apart
    stage.trail = Trail(np.column_stack([rho * (1 - np.cos(phi)), np.zeros_like(phi), rho * np.sin(phi)]))
    stage.advance(0.03)  # the base 30 mm along the arc, its frame on the arc's tangent
    q = steer.passive(spec.zero(), stage)
    for j in range(2):
        np.testing.assert_allclose(q[3 * j : 3 * j + 3], [0.0, spec.d[j] * spec.l0[j] / rho, 0.0], rtol=2e-3, atol=2e-6)
    X = stage.backbone_world(q, 10)[:20]  # the two passive segments
    r = np.hypot(X[:, 0] - rho, X[:, 2])
    np.testing.assert_allclose(r, rho, atol=1e-4)  # on the arc (its chords sag by < 0.1 mm)
    assert np.all(q[6:] == 0.0)  # the bending section is left to the operator

    _, R = backbone(spec, q, 1, frames=True)
    tip_R = stage.R @ R[-1]
    q_cmd = steer.command(q, stage, tip_R, np.array([0.5, -0.3]))
    moved = np.flatnonzero(np.abs(q_cmd - q) > 1e-12)
    assert set(moved) <= {7, 8} and len(moved) > 0


def test_joystick_aims_between_the_orifices_until_the_carina_is_near():
    """The carina approach: two openings seen 30 degrees apart (the bifurcation far ahead) are
    aimed between (their bisector); 80 degrees apart (at the carina) the chosen one is aimed at;
    55 degrees apart, halfway between the two (linear in the separation from 40 to 70 degrees)."""
    p = JoystickParams(reaction_delay=0.0, motor_noise=0.0, motor_noise_floor=0.0)
    op = JoystickOperator(p, 0.05, np.random.default_rng(0))

    def unit(deg):
        a = math.radians(deg)
        return np.array([math.sin(a), 0.0, math.cos(a)])

    def aim_deg(chosen, other):
        obs = _obs(unit(chosen))
        obs.bearings_world = [unit(other), unit(chosen)]
        a = op.aim(obs)
        assert np.linalg.norm(a) == pytest.approx(1.0)
        return math.degrees(math.atan2(a[0], a[2]))

    assert aim_deg(20.0, -10.0) == pytest.approx(5.0, abs=1e-9)  # 30 apart: the bisector
    assert aim_deg(50.0, -30.0) == pytest.approx(50.0, abs=1e-9)  # 80 apart: the chosen orifice
    half = aim_deg(35.0, -20.0)  # 55 apart: w = 0.5 between the bisector (7.5) and the chosen (35)
    assert 7.5 < half < 35.0 and half == pytest.approx(21.25, abs=0.2)
    lone = _obs(unit(20.0))
    lone.bearings_world = [unit(20.0)]
    np.testing.assert_allclose(op.aim(lone), unit(20.0))
