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
    # obstacle geometry (tests/geometry)
    "same_code_m": 1e-15,  # one distance by two code paths (norm vs einsum sums of squares), ~0.1 m: a few ulp (m)
    "expanded_sphere_m": 1e-12,  # |p|^2 - 2 p.c + |c|^2 fast path loses ~ eps |p|^2 / d; < 1e-12 m at d >= 1 mm
    "fitted_order": 0.5,  # fitted convergence order of a sampled grid (distance 2, normals 1) = order +- this
    # tip camera (test_broncho_camera.py)
    "cam_pixel_roundtrip": 1e-9,  # project(back_project(.)) in pixels
    "cam_analytic_depth_rel": 1e-9,  # closed-form ray casting vs closed-form cylinder / sphere hits (relative)
    "cam_cone_bisection_m": 1e-8,  # ray casting vs bisection on the exact round-cone distance (m)
    "cam_sphere_trace_rel": 1e-4,  # sphere tracing with eps = 1e-7 m vs the analytic cylinder (relative)
    "cam_on_wall_m": 1e-9,  # |signed distance| at rendered wall points (m)
    "cam_tangent_fd": 1e-3,  # tip tangent from second-order differences of backbone points
    "cam_monocular_scale_rel": 0.02,  # median(estimate / depth) vs the hidden scale (relative)
    # lumen detection and planning (test_broncho_lumen.py)
    "lumen_center_px": 1.0,  # detection centre vs the analytic vanishing point / principal point (px)
    "lumen_bearing_deg": 1.0,  # bearing vs the analytic axis direction (deg)
    "lumen_centerline_deg": 3.0,  # centreline direction vs the cylinder axis (deg)
    "lumen_arc_rel": 0.01,  # planned arc length vs requested (relative)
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
    segs = tuple(SegmentSpec(l0=l, d=d, dl_limits=(-0.5 * l, 0.5 * l), c_limits=(-0.015, 0.015)) for l in lengths)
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
