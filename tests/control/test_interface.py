"""The controller interface: every controller of cwbc.control is a Controller, reports a
ControlInfo after a step, resets with a seed, and validates its inputs and bounds the same way."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cwbc import RobotSpec
from cwbc.control import (
    MPPI,
    Command,
    ControlInfo,
    Controller,
    GradientMPC,
    JacobianPD,
    ManagedController,
    MPCConfig,
    MPCFromMPPI,
    MPPIConfig,
    MPPIFromMPC,
    TaskManager,
    TipMPPI,
)
from cwbc.control.policy import PolicyConfig, train_policy

SPEC = RobotSpec.default()
TARGET = np.array([0.03, 0.0, 0.14])
SMALL = {"samples": 64, "horizon": 6}


@pytest.fixture(scope="module")
def policy():
    cfg = PolicyConfig(hidden=(8,), n_states=200, iterations=3, batch=16, horizon=6)
    return train_policy(SPEC, cfg)


def _mpc() -> GradientMPC:
    return GradientMPC(SPEC, MPCConfig(model="linear", horizon=6))


FACTORIES = {
    "MPPI": (lambda p: MPPI(SPEC, MPPIConfig(seed=1, **SMALL)), True),
    "TipMPPI": (lambda p: TipMPPI(SPEC, MPPIConfig(seed=1, **SMALL)), True),
    "GradientMPC": (lambda p: _mpc(), True),
    "JacobianPD": (lambda p: JacobianPD(SPEC), False),
    "LearnedPolicy": (lambda p: p, False),
    "ManagedController": (
        lambda p: ManagedController(MPPI(SPEC, MPPIConfig(seed=1, **SMALL)), TaskManager(SPEC)),
        True,
    ),
    "ManagedPD": (lambda p: ManagedController(JacobianPD(SPEC), TaskManager(SPEC)), False),
    "MPCFromMPPI": (lambda p: MPCFromMPPI(MPPI(SPEC, MPPIConfig(seed=1, **SMALL)), _mpc()), True),
    "MPPIFromMPC": (lambda p: MPPIFromMPC(MPPI(SPEC, MPPIConfig(seed=1, **SMALL)), _mpc()), True),
}


@pytest.mark.parametrize("name", list(FACTORIES))
def test_every_controller_is_a_controller_with_info(name, policy):
    make, has_cost = FACTORIES[name]
    ctrl = make(policy)
    assert isinstance(ctrl, Controller)
    ctrl.reset()
    assert ctrl.info is None
    q = ctrl.step(SPEC.zero(), np.tile(TARGET, (6, 1)))
    assert q.shape == (SPEC.nq,) and SPEC.within_limits(q)
    info = ctrl.info
    assert isinstance(info, ControlInfo)
    assert info.t_step_s > 0 and isinstance(info.status, str) and info.status
    assert math.isfinite(info.cost) if has_cost else math.isnan(info.cost)
    ctrl.reset(seed=2)
    assert ctrl.info is None
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        ctrl.reset(seed=-1)


def test_info_keeps_each_controllers_fields():
    mppi = MPPI(SPEC, MPPIConfig(seed=1, **SMALL))
    mppi.step(SPEC.zero(), TARGET)
    assert mppi.info.cost == mppi.info.cost_min and mppi.info.status == "ok" and mppi.info.ess >= 1
    mpc = _mpc()
    mpc.step(SPEC.zero(), TARGET)
    assert mpc.info.success and mpc.info.t_solve_s > 0 and mpc.info.t_step_s >= mpc.info.t_solve_s
    pair = MPCFromMPPI(MPPI(SPEC, MPPIConfig(seed=1, **SMALL)), _mpc())
    pair.step(SPEC.zero(), TARGET)
    assert pair.info.status == pair.mpc.info.status and pair.info.mppi is pair.mppi.info
    assert pair.info.t_step_s >= pair.mpc.info.t_step_s + pair.info.mppi_time_s * 0.99
    pair2 = MPPIFromMPC(MPPI(SPEC, MPPIConfig(seed=1, **SMALL)), _mpc())
    pair2.step(SPEC.zero(), TARGET)
    assert pair2.info.ess == pair2.mppi.info.ess and pair2.info.mpc is pair2.mpc.info
    managed = ManagedController(MPPI(SPEC, MPPIConfig(seed=1, **SMALL)), TaskManager(SPEC, modes=("clearance",)))
    managed.step(SPEC.zero(), TARGET)
    info = managed.info
    assert info.controller is managed.controller.info and info.cost == info.controller.cost
    assert info.modes == ("clearance",) and info.step_cap_m == managed.manager.step_cap
    np.testing.assert_array_equal(info.raw_command, managed.last_raw)
    pd = JacobianPD(SPEC)
    pd.step(SPEC.zero(), TARGET)
    assert pd.info.tip_error_m > 0


def test_managed_controller_needs_a_controller():
    class StepOnly:
        def step(self, q, tip_ref, shape_ref=None, obstacles=None):
            return q

    assert not isinstance(StepOnly(), Controller)
    with pytest.raises(ValueError, match="must be a cwbc.control.Controller"):
        ManagedController(StepOnly(), TaskManager(SPEC))


BOUNDED = {
    "MPPI": lambda p: MPPI(SPEC, MPPIConfig(**SMALL)),
    "GradientMPC": lambda p: _mpc(),
    "JacobianPD": lambda p: JacobianPD(SPEC),
    "LearnedPolicy": lambda p: p,
}


@pytest.mark.parametrize("name", list(BOUNDED))
def test_one_validation_for_bounds_and_step_inputs(name, policy):
    ctrl = BOUNDED[name](policy)
    lo, hi = SPEC.q_min.copy(), SPEC.q_max.copy()
    lo[2], hi[2] = 0.01, 0.0
    with pytest.raises(
        ValueError, match=r"q_min\[2\] \(c2_1\) = 0.01 m is above q_max\[2\] = 0 m; bounds must satisfy"
    ):
        ctrl.set_bounds(lo, hi)
    hi = SPEC.q_max.copy()
    hi[0] = 0.05
    with pytest.raises(ValueError, match=r"q_max\[0\].*outside its limits"):
        ctrl.set_bounds(None, hi)
    with pytest.raises(ValueError, match=r"q_min must have shape \(\.\.\., 9\)"):
        ctrl.set_bounds(np.zeros(3))
    ctrl.set_bounds(0.5 * SPEC.q_min, 0.5 * SPEC.q_max)
    np.testing.assert_array_equal(ctrl.bounds[1], 0.5 * SPEC.q_max)
    q = SPEC.zero()
    q[1] = 0.02
    with pytest.raises(ValueError, match=r"q\[1\] \(c1_1\) = 0.02 m is outside its limits"):
        ctrl.step(q, TARGET)
    with pytest.raises(ValueError, match=r"q must have shape \(9,\) \(one actuation vector\)"):
        ctrl.step(np.zeros((2, 9)), TARGET)
    with pytest.raises(ValueError, match=r"tip_ref must have shape"):
        ctrl.step(SPEC.zero(), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="tip_ref contains NaN"):
        ctrl.step(SPEC.zero(), [np.nan, 0.0, 0.1])
    if name != "JacobianPD":  # the tip-only PD ignores the shape reference without reading it
        with pytest.raises(ValueError, match=r"shape_ref must have shape \(30, 3\)"):
            ctrl.step(SPEC.zero(), TARGET, shape_ref=np.zeros((29, 3)))
    cmd = ctrl.step(SPEC.zero(), TARGET)
    assert np.all(cmd <= 0.5 * SPEC.q_max) and np.all(cmd >= 0.5 * SPEC.q_min)


def test_task_manager_bounds_use_the_same_validation():
    tm = TaskManager(SPEC)
    lo, hi = SPEC.q_min.copy(), SPEC.q_max.copy()
    lo[2], hi[2] = 0.01, 0.0
    with pytest.raises(ValueError, match=r"q_min\[2\] \(c2_1\) = 0.01 m is above q_max\[2\]"):
        TaskManager(SPEC, base_bounds=(lo, hi))
    ch = tm.submit(Command("bounds", q_min=tuple(lo), q_max=tuple(hi)))
    assert not ch.accepted and "bounds must satisfy q_min <= q_max" in ch.reason
