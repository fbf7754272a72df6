"""Navigation settings: the configuration's validation, the operator's and the policy's parameters,
the robot limits and the stage lead they imply."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc.broncho.navigation import InsertionPolicy, JoystickParams, NavigationConfig, with_extension_limit
from cwbc.broncho.navigation.config import _min_lead
from cwbc.robot import RobotSpec


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("dt", 0.0, "dt"),
        ("time_limit", -1.0, "time_limit"),
        ("camera_period", 0.01, "camera_period"),  # below dt
        ("max_selection_angle_deg", 200.0, "max_selection_angle_deg"),
        ("samples", 1, "samples"),
        ("clearance_extra", float("nan"), "clearance_extra"),
        ("reach_fraction", 0.0, "reach_fraction"),
        ("min_lead", -0.01, "min_lead"),
        ("heading_length", -0.01, "heading_length"),
        ("trail_centring", -0.01, "trail_centring"),
        ("barrier_follow", -0.001, "barrier_follow"),
        ("barrier_follow", float("inf"), "barrier_follow"),
        ("plant", "rigid", "plant"),
        ("gravity", (0.0, float("nan"), 0.0), "gravity"),
        ("gravity", (0.0, 9.81), "gravity"),
        ("shape_feedback", "yes", "shape_feedback"),
    ],
)
def test_navigation_config_rejects_bad_values(field, value, match):
    with pytest.raises(ValueError, match=match):
        NavigationConfig(**{field: value})


def test_joystick_params_and_policy_validation():
    with pytest.raises(ValueError, match="bandwidth_hz"):
        JoystickParams(bandwidth_hz=0.0)
    with pytest.raises(ValueError, match="centred_deg"):
        JoystickParams(centred_deg=40.0, off_deg=30.0)
    with pytest.raises(ValueError, match="reaction_delay"):
        JoystickParams(reaction_delay=-0.1)
    with pytest.raises(ValueError, match="turn_angle_deg"):
        InsertionPolicy(turn_angle_deg=90.0)
    with pytest.raises(ValueError, match="min_fraction"):
        InsertionPolicy(min_fraction=1.5)
    with pytest.raises(ValueError, match="back_off_speed"):
        InsertionPolicy(back_off_speed=0.0)
    with pytest.raises(ValueError, match="stuck_time"):
        InsertionPolicy(stuck_time=float("nan"))


def test_min_lead_is_the_shortest_body_by_default():
    spec = RobotSpec.default()
    assert _min_lead(spec, NavigationConfig()) == pytest.approx(spec.rest_length - 3 * 0.01)
    assert _min_lead(spec, NavigationConfig(extension_limit=None)) == pytest.approx(0.5 * spec.rest_length)
    assert _min_lead(spec, NavigationConfig(min_lead=0.05)) == 0.05


def test_extension_limit_narrows_only_the_extensions():
    spec = RobotSpec.default()
    assert with_extension_limit(spec, None) is spec
    nav = with_extension_limit(spec, 0.01)
    ext = np.arange(spec.nq) % 3 == 0
    np.testing.assert_array_equal(nav.q_max[ext], np.minimum(spec.q_max[ext], 0.01))
    np.testing.assert_array_equal(nav.q_min[ext], np.maximum(spec.q_min[ext], -0.01))
    np.testing.assert_array_equal(nav.q_max[~ext], spec.q_max[~ext])  # bending untouched
    np.testing.assert_array_equal(nav.q_min[~ext], spec.q_min[~ext])
    wide = with_extension_limit(spec, 1.0)  # never widens the robot's own bounds
    np.testing.assert_array_equal(wide.q_max, spec.q_max)
    with pytest.raises(ValueError, match="extension_limit"):
        NavigationConfig(extension_limit=0.0)
