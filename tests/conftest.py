"""Shared fixtures and the one tolerance table of the test suite."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc import RobotSpec, SegmentSpec

#: Every numerical tolerance used by the tests, in one place (SI units; "rel" = relative).
TOL = {
    "analytic_m": 1e-12,  # closed form vs analytic arcs / straight rod (m)
    "ode_vs_closed_m": 1e-9,  # RK4 at small ds vs closed form (m)
    "numpy_vs_casadi_m": 1e-12,  # numpy and CasADi backbone (m)
    "jac_central_vs_exact_rel": 1e-6,  # central differences vs exact Jacobian (relative)
    "rotation_orthonormal": 1e-12,  # ||R^T R - I|| for closed-form frames
    "rk4_order": 0.5,  # fitted convergence order = 4 +- this
    "tendon_roundtrip_m": 1e-15,  # q -> tendons -> q (m)
    "backend_agreement": 1e-6,  # numpy / CasADi / torch / l4casadi agreement (m)
    "casadi_vs_torch": 1e-5,  # learned residual exported to CasADi vs torch (values in m, Jacobians)
}


@pytest.fixture
def tol():
    return TOL


@pytest.fixture
def rng():
    return np.random.default_rng(20251214)


@pytest.fixture
def spec():
    return RobotSpec.default()


def random_q(spec: RobotSpec, rng: np.random.Generator, shape=()) -> np.ndarray:
    """Uniform samples inside the actuation limits, shape (*shape, nq)."""
    return rng.uniform(spec.q_min, spec.q_max, size=tuple(shape) + (spec.nq,))


def make_spec(lengths, d=0.0075, name="test") -> RobotSpec:
    """A robot with the given segment rest lengths (any number of segments)."""
    segs = tuple(
        SegmentSpec(l0=l, d=d, dl_limits=(-0.5 * l, 0.5 * l), c_limits=(-0.015, 0.015)) for l in lengths
    )
    return RobotSpec(segments=segs, name=name)


#: Robots with 1, 3 and 5 segments and unequal lengths: nothing may be hard-wired to 3.
SPECS = {
    "default": RobotSpec.default(),
    "one": make_spec([0.08]),
    "three-unequal": make_spec([0.06, 0.045, 0.03]),
    "five-unequal": make_spec([0.04, 0.035, 0.03, 0.025, 0.02], d=0.005),
}


@pytest.fixture(params=sorted(SPECS))
def any_spec(request):
    return SPECS[request.param]
