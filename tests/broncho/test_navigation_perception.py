"""The operator's route knowledge on the roadmap."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc.broncho.navigation import RouteGuide


@pytest.mark.parametrize("target,side", [("RB1", -1), ("RB10", -1), ("LB6", +1), ("LB1+2", +1)])
def test_route_guide_names_the_correct_main_bronchus_from_the_trachea(airway, target, side):
    """From anywhere in the trachea the desired direction leans toward the target's side
    (patient's right = -x, left = +x), even where the straight route line is still vertical."""
    g = RouteGuide(airway, target, final=0.06)
    for z in (0.15, 0.25, 0.29):
        for x in (-0.02, 0.0, 0.02):
            d = g.desired(np.array([x, 0.0, z]))
            assert d[0] * side > 0.1
            assert np.linalg.norm(d) == pytest.approx(1.0)
    assert g.index == 0  # still in the trachea


def test_route_guide_locates_monotonically_along_the_route(airway):
    g = RouteGuide(airway, "LB10", final=0.06)
    line = airway.route_centerline("LB10")
    idx = [g.locate(p) for p in line[::3]]
    assert idx[0] == 0 and idx[-1] == len(g.route) - 1
    assert np.all(np.diff(idx) >= 0)
    # near the target, the desired direction is the target itself
    p = airway.target("LB10").point - 0.03 * airway.branch("LB10").direction
    np.testing.assert_allclose(g.desired(p), airway.branch("LB10").direction, atol=1e-6)
