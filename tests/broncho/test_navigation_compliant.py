"""The compliant wall in the airway plant: a body pushed from its base into a curved lumen
deflects along the wall instead of leaving it, a step without an equilibrium is not taken, and
the configuration refuses unknown walls."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc.broncho.insertion import InsertionStage
from cwbc.broncho.navigation import AirwayPlant, NavigationConfig
from cwbc.broncho.navigation.plant import _compliant_step
from cwbc.geometry import GridSDF
from cwbc.plant.contact import PENETRATION_TOLERANCE, ContactSolveError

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


class _Unsolvable(AirwayPlant):
    """The compliant plant of a straight lumen whose contact solver fails (as ContactRod.solve
    does) for the actuations in ``bad`` and, with ``stuck_base``, for any base beyond it."""

    def __init__(self, spec, grid, bad, stuck_base=None):
        super().__init__(spec, wall="compliant", wall_sdf=grid)
        self.bad, self.stuck_base = bad, stuck_base

    def body_world(self, stage, q, pps, frames=False):
        if any(np.array_equal(q, b) for b in self.bad) or (
            self.stuck_base is not None and stage.s_base > self.stuck_base + 1e-12
        ):
            raise ContactSolveError("no equilibrium")
        return super().body_world(stage, q, pps, frames)


def test_a_step_without_an_equilibrium_is_not_taken(spec):
    grid = GridSDF.sample(
        lambda P: 0.02 - np.linalg.norm(P[..., :2], axis=-1), [-0.03, -0.03, -0.02], [0.03, 0.03, 0.25], 0.003
    )
    q0 = spec.zero()
    q_cmd = spec.clip(q0 + 0.001)
    for bad, stuck, want_q, want_moved in (
        ([], None, q_cmd, 0.005),  # solvable: the whole step
        ([q_cmd], None, q0, 0.005),  # the bend has no equilibrium: the insertion alone
        ([], 0.0, q_cmd, 0.0),  # the insertion has none: the bend alone, the base where it was
        ([q_cmd], 0.0, q0, 0.0),  # neither: nothing moves
    ):
        stage = InsertionStage(spec)
        plant = _Unsolvable(spec, grid, bad, stuck)
        p_before = stage.p.copy()
        q, moved, refused = _compliant_step(stage, plant, q0, q_cmd, 0.005, 5)
        np.testing.assert_array_equal(q, want_q)
        assert moved == pytest.approx(want_moved) and refused == (bad != [] or stuck is not None)
        assert stage.s_base == pytest.approx(want_moved)
        if want_moved == 0.0:
            np.testing.assert_array_equal(stage.p, p_before)
        plant.body_world(stage, q, 5)  # the body taken is a solved one
