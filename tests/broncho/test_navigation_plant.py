"""The robot's body in the airway: the rigid-wall rule, the nominal and Cosserat plants, the
shape-corrected model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cwbc.broncho.insertion import ContactMonitor, InsertionStage
from cwbc.broncho.navigation import AirwayPlant, ShapeCorrectedModel, with_extension_limit
from cwbc.broncho.navigation.plant import _wall_blocks
from cwbc.model import backbone
from cwbc.robot import RobotSpec

from ..conftest import make_spec, random_q


def test_wall_rule_never_lets_the_body_deeper_than_allowed(airway, rng):
    spec = RobotSpec.default()
    st = InsertionStage(spec)
    mon = ContactMonitor(airway, spec.plant.rod_radius)
    q = spec.zero()
    for _ in range(40):
        c_now = float(mon.clearance(st.backbone_world(q, 8)).min())
        q_cmd = spec.clip(q + rng.normal(scale=0.004, size=spec.nq))
        q, moved = _wall_blocks(st, mon, spec, q, q_cmd, 0.01, c_now, 0.001, 8)
        c = float(mon.clearance(st.backbone_world(q, 8)).min())
        assert c >= min(-0.001, c_now) - 1e-12
        assert 0.0 <= moved <= 0.01 + 1e-12


def test_nominal_airway_plant_is_the_kinematic_model_exactly(rng):
    spec = RobotSpec.default()
    st = InsertionStage(spec)
    st.advance(0.02)
    plant = AirwayPlant(spec, "nominal")
    assert plant.is_model
    for q in random_q(spec, rng, (3,)):
        X, R = plant.body_world(st, q, 10, frames=True)
        X0, R0 = st.backbone_world(q, 10, frames=True)
        np.testing.assert_array_equal(X, X0)
        np.testing.assert_array_equal(R, R0)
        np.testing.assert_array_equal(plant.backbone(q, 10, st.R), backbone(spec, q, 10))
    with pytest.raises(ValueError, match="plant"):
        AirwayPlant(spec, "rigid")
    with pytest.raises(ValueError, match="gravity"):
        AirwayPlant(spec, "cosserat", gravity=(0.0, 1.0))


def test_cosserat_airway_plant_sags_toward_the_patients_back_whichever_way_the_base_points():
    """Gravity is given in the phantom's frame (supine: -y posterior): a straight rod sags toward
    -y with the base along +z and still toward -y with the base turned; without gravity the
    straight rod is the model's straight line."""
    spec = RobotSpec.default()
    q = spec.zero()
    st = InsertionStage(spec)
    still = AirwayPlant(spec, "cosserat", gravity=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(still.body_world(st, q, 10), st.backbone_world(q, 10), atol=1e-9)
    plant = AirwayPlant(spec, "cosserat", gravity=(0.0, -9.81, 0.0))
    for tangent in [(0.0, 0.0, 1.0), (1.0, 0.0, 1.0), (0.0, 0.3, 1.0)]:
        st = InsertionStage(spec, direction=tangent)
        X = plant.body_world(st, q, 10)
        straight = st.backbone_world(q, 10)
        sag = X[-1] - straight[-1]
        t = np.asarray(tangent) / np.linalg.norm(tangent)
        g_perp = np.array([0.0, -1.0, 0.0]) - t * (-t[1])  # gravity's part across the rod
        assert np.linalg.norm(sag) > 1e-3  # a soft 150 mm rod sags by millimetres
        cos = float(sag @ g_perp) / (np.linalg.norm(sag) * np.linalg.norm(g_perp))
        assert cos > 0.99
        # the tip frame is turned onto the plant's tip tangent
        _, R = plant.body_world(st, q, 10, frames=True)
        fine = plant.body_world(st, q, 200)
        t_fine = fine[-1] - fine[-2]
        assert float(R[-1][:, 2] @ t_fine / np.linalg.norm(t_fine)) > math.cos(math.radians(1.0))
        np.testing.assert_allclose(R[-1].T @ R[-1], np.eye(3), atol=1e-12)


def test_shape_corrected_model_matches_the_measured_body_and_keeps_the_model_jacobian(rng):
    spec = RobotSpec.default()
    plant = AirwayPlant(spec, "cosserat")
    R = np.eye(3)
    q = random_q(spec, rng) * 0.3
    meas = plant.backbone(q, 10, R)
    model = ShapeCorrectedModel(spec)
    np.testing.assert_array_equal(model.backbone(q, 10), backbone(spec, q, 10))  # nothing measured yet
    model.measure(q, meas, 10)
    np.testing.assert_allclose(model.backbone(q, 10), meas, atol=1e-15)
    assert np.abs(meas - backbone(spec, q, 10)).max() > 2e-4  # the plant differs from the model
    dq = 1e-4 * rng.standard_normal((4, spec.nq))
    np.testing.assert_allclose(
        model.backbone(q + dq, 10) - model.backbone(q, 10),
        backbone(spec, q + dq, 10) - backbone(spec, q, 10),
        atol=1e-15,
    )
    # within a control step (0.2 mm of cable) of a measured shape the corrected model is far closer
    # to the plant than the model alone: the mismatch is nearly constant over a step
    err_corr, err_model = [], []
    for q0 in random_q(spec, rng, (4,)) * 0.3:
        m = ShapeCorrectedModel(spec)
        m.measure(q0, plant.backbone(q0, 10, R), 10)
        q2 = spec.clip(q0 + 2e-4 * rng.standard_normal(spec.nq))
        truth = plant.backbone(q2, 10, R)
        err_corr.append(np.abs(m.backbone(q2, 10) - truth).max())
        err_model.append(np.abs(backbone(spec, q2, 10) - truth).max())
    assert sum(err_corr) < 0.2 * sum(err_model)
    with pytest.raises(ValueError, match=r"\(30, 3\)"):
        model.measure(q, meas[:-1], 10)
    bad = meas.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        model.measure(q, bad, 10)


def test_shape_corrected_model_wraps_a_learned_model_of_the_same_robot(rng):
    spec = with_extension_limit(RobotSpec.default(), 0.01)

    class Scaled:  # a stand-in "learned" model: the kinematic model bent 10 % less
        def __init__(self, spec):
            self.spec = spec

        def backbone(self, q, pps):
            q = np.array(q, dtype=float)
            q[..., 1::3] *= 0.9
            q[..., 2::3] *= 0.9
            return backbone(self.spec, q, pps)

    base = Scaled(RobotSpec.default())  # other limits, same geometry: accepted
    m = ShapeCorrectedModel(spec, base)
    q = random_q(spec, rng) * 0.5
    np.testing.assert_array_equal(m.backbone(q, 10), base.backbone(q, 10))
    meas = backbone(spec, q, 10)
    m.measure(q, meas, 10)
    np.testing.assert_allclose(m.backbone(q, 10), meas, atol=1e-15)
    q2 = q + 1e-4
    np.testing.assert_allclose(
        m.backbone(q2, 10) - m.backbone(q, 10), base.backbone(q2, 10) - base.backbone(q, 10), atol=1e-15
    )
    other = Scaled(make_spec([0.04, 0.05, 0.06]))
    with pytest.raises(ValueError, match="another robot"):
        ShapeCorrectedModel(spec, other)
    with pytest.raises(ValueError, match="backbone"):
        ShapeCorrectedModel(spec, object())
