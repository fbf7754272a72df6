"""The QP guide's share of MPPI's importance weight, reported per step (StepInfo.guide_weight)."""

from __future__ import annotations

import numpy as np

from cwbc import RobotSpec
from cwbc.control import MPPI, MPPIConfig, Sphere
from cwbc.sim import MPPIFactory, SimConfig
from cwbc.sim.runner import run_trials
from cwbc.sim.scenarios import get_scenario

SPEC = RobotSpec.default()


def test_guide_weight_is_a_share_and_zero_without_a_guide():
    target = np.array([0.03, 0.01, 0.135])
    for frac, expect_zero in ((0.75, False), (0.0, True)):
        ctrl = MPPI(SPEC, MPPIConfig(seed=0, lq_guide=frac))
        q = SPEC.zero()
        shares = []
        for _ in range(10):
            q = ctrl.step(q, target)
            shares.append(ctrl.info.guide_weight)
        assert all(0.0 <= s <= 1.0 + 1e-12 for s in shares)
        assert (max(shares) == 0.0) == expect_zero


def test_an_obstacle_across_the_qp_step_takes_the_weight_from_the_guide():
    """The guide ignores obstacles: with a sphere in the way the sampling decides."""
    ctrl = MPPI(SPEC, MPPIConfig(seed=0))
    q = SPEC.zero()
    for _ in range(5):
        q = ctrl.step(q, [0.03, 0.01, 0.135], obstacles=[Sphere([0.02, 0.0, 0.12], 0.01)])
        assert ctrl.info.guide_weight < 0.5


def test_in_free_space_the_guide_carries_nearly_all_the_weight():
    """Where the cost is quadratic the QP minimum wins: the default controller is QP-guided MPPI."""
    cfg = SimConfig(duration=3.0, check_reachability=False)
    r = run_trials(SPEC, get_scenario("circle"), MPPIFactory(), 1, 0, 1, cfg)[0]
    assert r.metrics["guide_weight_median"] > 0.99
    assert r.arrays["guide_weight"].shape == r.arrays["t"].shape
