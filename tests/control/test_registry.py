"""Controllers by name: every name builds a Controller of the right kind, wrong names and options
are refused naming what is accepted, and the hardware loop's period reaches the controller."""

from __future__ import annotations

import pytest

from cwbc import RobotSpec
from cwbc.control import CONTROLLER_NAMES, Controller, MPPIConfig, make_controller
from cwbc.control.registry import configured
from cwbc.hardware.controllers import make_controller as hardware_controller

SPEC = RobotSpec.default()
KINDS = {
    "mppi": "MPPI",
    "mpc": "GradientMPC",
    "mppi+mpc": "MPPIFromMPC",
    "mpc<-mppi": "MPCFromMPPI",
    "pd": "JacobianPD",
    "tip-mppi": "TipMPPI",
}


@pytest.mark.parametrize("name", sorted(KINDS))
def test_every_name_builds_its_controller(name):
    ctrl = make_controller(name, SPEC, mppi=MPPIConfig(samples=50))
    assert isinstance(ctrl, Controller) and type(ctrl).__name__ == KINDS[name]


def test_policy_needs_its_folder_and_unknown_names_are_refused():
    assert set(CONTROLLER_NAMES) == {*KINDS, "policy"}
    with pytest.raises(ValueError, match="needs policy_dir"):
        make_controller("policy", SPEC)
    with pytest.raises(ValueError, match="controller must be one of mppi, mpc"):
        make_controller("lqr", SPEC)


def test_options_are_checked_against_the_config_class():
    cfg = configured("mpc", {"horizon": 5}, dt=0.01)
    assert cfg.horizon == 5 and cfg.dt == 0.01
    assert configured("mppi", {"dt": 0.02}, dt=0.01).dt == 0.02  # an option wins over the caller's default
    with pytest.raises(ValueError, match=r"unknown pd option\(s\) \['samples'\]; PDConfig accepts"):
        configured("pd", {"samples": 3})
    with pytest.raises(ValueError, match="takes no options"):
        configured("mppi+mpc", {"samples": 3})


@pytest.mark.parametrize("name", ["mppi", "mpc", "pd", "tip-mppi", "mppi+mpc"])
def test_the_hardware_loop_sets_the_control_period(name):
    ctrl = hardware_controller(name, SPEC, 0.01)
    parts = [getattr(ctrl, a) for a in ("mppi", "mpc") if hasattr(ctrl, a)] or [ctrl]
    assert all(p.config.dt == 0.01 for p in parts)
