"""The compliant wall in the airway plant: a body pushed from its base into a curved lumen
deflects along the wall instead of leaving it, and the configuration refuses unknown walls."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc.broncho.insertion import InsertionStage
from cwbc.broncho.navigation import AirwayPlant, NavigationConfig
from cwbc.geometry import GridSDF
from cwbc.plant.contact import PENETRATION_TOLERANCE

R_C = 0.1  # centreline radius of the curved lumen (m)


def test_compliant_body_follows_a_curved_lumen_the_rigid_model_leaves(spec):
    rho = spec.plant.rod_radius + 0.003

    def lumen(P):  # a torus through the origin, tangent to +z there, bending toward +x
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        return rho - np.sqrt((np.sqrt((x - R_C) ** 2 + z**2) - R_C) ** 2 + y**2)

    grid = GridSDF.sample(lumen, [-0.015, -0.015, -0.015], [0.11, 0.015, 0.115], 0.0015)
    stage = InsertionStage(spec)  # base at the origin along +z
    rigid = AirwayPlant(spec)
    compliant = AirwayPlant(spec, wall="compliant", wall_sdf=grid)
    assert rigid.is_model and not compliant.is_model
    q = spec.zero()
    r = spec.plant.rod_radius
    straight = rigid.body_world(stage, q, 10)
    X, Rs = compliant.body_world(stage, q, 10, frames=True)
    assert float((r - lumen(straight)).max()) > 0.01  # the straight body would cut 10 mm into the wall
    # the compliant one bends along it (the free tip, a concentrated load, goes deeper)
    pen = r - lumen(X)
    assert float(pen[:-1].max()) < PENETRATION_TOLERANCE and float(pen[-1]) < 3 * PENETRATION_TOLERANCE
    assert compliant.last_contact is not None and compliant.last_contact.in_contact
    # the tip frame is turned onto the body's tangent
    t = X[-1] - X[-2]
    assert float(Rs[-1][:, 2] @ (t / np.linalg.norm(t))) > 0.99
    with pytest.raises(ValueError, match="p_base"):
        compliant.backbone(q, 10, np.eye(3))


def test_wall_choice_is_validated(spec):
    assert NavigationConfig().wall == "rigid"
    assert NavigationConfig(wall="compliant").wall == "compliant"
    with pytest.raises(ValueError, match="wall must be one of rigid, compliant"):
        NavigationConfig(wall="soft")
    with pytest.raises(ValueError, match="wall_sdf"):
        AirwayPlant(spec, wall="compliant")
