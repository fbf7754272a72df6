"""Fixtures of the bronchoscopy tests: the nominal phantom, a cheap trial's settings."""

from __future__ import annotations

import pytest

from cwbc.broncho import make_airway

#: A cheap trial: few samples, small images, a few simulated seconds.
FAST = dict(samples=64, image_size=48, time_limit=1.5, contact_points_per_segment=8)


@pytest.fixture(scope="module")
def airway():
    return make_airway(None)
