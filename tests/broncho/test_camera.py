"""The tip camera: intrinsics, poses, depth rendering against analytic ray / cylinder, cap and
cone intersections and against the lumen's signed distance, the shaded image, and the
simulated monocular depth estimator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cwbc import RobotSpec
from cwbc.broncho.airway import Airway, Branch, make_airway, round_cone_sd
from cwbc.broncho.camera import (
    CameraPose,
    DepthFrame,
    MonocularDepth,
    PinholeCamera,
    camera_pose_from_tip,
    render_depth,
    sdf_normals,
)
from cwbc.model.kinematics import backbone

from ..conftest import TOL, random_q


def _tube(a, b, r1, r2, name="t"):
    return Airway((Branch(name, None, [a, b], [r1, r2]),), (), 1.0)


@pytest.fixture(scope="module")
def nominal():
    return make_airway(None)


def _centreline_pose(airway, name, frac):
    b = airway.branch(name)
    seg = np.linalg.norm(np.diff(b.points, axis=0), axis=1)
    s = frac * seg.sum()
    i = min(int(np.searchsorted(np.cumsum(seg), s)), len(seg) - 1)
    p = b.points[i] + (s - seg[:i].sum()) / seg[i] * (b.points[i + 1] - b.points[i])
    return CameraPose.look_at(p, b.points[-1])


# --------------------------------------------------------------------------- intrinsics
def test_intrinsics_fov_and_principal_point():
    cam = PinholeCamera(64, 48, fov_deg=90.0)
    K = cam.K
    assert K.shape == (3, 3) and K[0, 0] == K[1, 1] and K[0, 1] == 0 and K[2, 2] == 1
    assert math.degrees(2 * math.atan(0.5 * cam.width / K[0, 0])) == pytest.approx(90.0, abs=1e-12)
    assert (K[0, 2], K[1, 2]) == (31.5, 23.5)  # pixel centres at integers: the image centre
    uv, z = cam.project([[0.0, 0.0, 0.3]])
    np.testing.assert_allclose(uv[0], [31.5, 23.5], atol=1e-12)
    assert z[0] == 0.3
    # the outer pixel edge (u = -0.5) lies at half the field of view
    edge = cam.back_project(np.array([1.0]), np.array([[-0.5, 23.5]]))[0]
    assert math.degrees(math.atan2(-edge[0], edge[2])) == pytest.approx(45.0, abs=1e-12)
    assert cam.vertical_fov_deg == pytest.approx(math.degrees(2 * math.atan(0.75)), abs=1e-12)


def test_project_back_project_roundtrip(rng):
    cam = PinholeCamera(40, 30, fov_deg=110.0)
    depth = rng.uniform(0.01, 0.2, size=(30, 40))
    pts = cam.back_project(depth)
    uv, z = cam.project(pts)
    vv, uu = np.mgrid[0:30, 0:40]
    np.testing.assert_allclose(uv[..., 0], uu, atol=TOL["cam_pixel_roundtrip"])
    np.testing.assert_allclose(uv[..., 1], vv, atol=TOL["cam_pixel_roundtrip"])
    np.testing.assert_allclose(z, depth, rtol=0, atol=1e-15)
    px = rng.uniform(-3, 43, size=(50, 2))
    d = rng.uniform(0.01, 0.3, size=50)
    uv2, z2 = cam.project(cam.back_project(d, px))
    np.testing.assert_allclose(uv2, px, atol=TOL["cam_pixel_roundtrip"])
    np.testing.assert_allclose(z2, d, atol=1e-15)
    # rays: unit, through the pixel centres, cached
    r = cam.rays()
    np.testing.assert_allclose(np.linalg.norm(r, axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(cam.project(r)[0][..., 0], uu, atol=TOL["cam_pixel_roundtrip"])
    assert cam.rays() is r and not r.flags.writeable
    # behind the camera: NaN pixels
    assert np.all(np.isnan(cam.project([[0.0, 0.0, -1.0]])[0]))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"width": 4}, "width"),
        ({"height": 12.0}, "height"),
        ({"width": True}, "width"),
        ({"fov_deg": 170.0}, "fov_deg"),
        ({"fov_deg": 0.5}, "fov_deg"),
        ({"fov_deg": float("nan")}, "fov_deg"),
        ({"near": 0.0}, "near"),
        ({"near": 0.3, "far": 0.25}, "far"),
        ({"far": float("inf")}, "far"),
        ({"far": "x"}, "far"),
    ],
)
def test_camera_validation(kwargs, field):
    with pytest.raises(ValueError, match=f"PinholeCamera.{field}"):
        PinholeCamera(**kwargs)


def test_camera_validation_messages_state_the_accepted_range():
    with pytest.raises(
        ValueError, match=r"PinholeCamera\.fov_deg must be a finite number in \(1, 170\) degrees, got 2"
    ):
        PinholeCamera(fov_deg=200)
    with pytest.raises(ValueError, match=r"PinholeCamera\.width must be an integer >= 8 pixels, got True"):
        PinholeCamera(width=True)
    with pytest.raises(ValueError, match=r"PinholeCamera\.far must be a finite number > 0\.3 m"):
        PinholeCamera(near=0.3, far=0.25)
    with pytest.raises(ValueError, match=r"MonocularDepth\.noise_rel must be a finite number in \[0, 1\), got 1"):
        MonocularDepth(noise_rel=1.0)
    with pytest.raises(ValueError, match=r"MonocularDepth\.scale_drift must be a number in \[0, 1\), got 'x'"):
        MonocularDepth(scale_drift="x")


def test_back_project_shape_errors():
    cam = PinholeCamera(16, 16)
    with pytest.raises(ValueError, match="depth must have shape"):
        cam.back_project(np.ones((8, 8)))
    with pytest.raises(ValueError, match="pixels must have shape"):
        cam.back_project(np.ones(3), np.ones((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        cam.back_project(np.full((16, 16), np.nan))


# -------------------------------------------------------------------------------- poses
def test_pose_roundtrip_and_validation(rng):
    pose = CameraPose.look_at([0.01, 0.02, 0.1], [0.05, -0.03, 0.3])
    R = pose.rotation
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    p = rng.normal(size=(5, 4, 3))
    np.testing.assert_allclose(pose.to_world(pose.to_camera(p)), p, atol=1e-14)
    # the target is on the optical axis, in front
    c = pose.to_camera([0.05, -0.03, 0.3])
    assert c[2] > 0 and np.hypot(c[0], c[1]) < 1e-14
    with pytest.raises(ValueError, match="orthonormal"):
        CameraPose(np.zeros(3), np.diag([1.0, 1.0, 1.1]))
    with pytest.raises(ValueError, match="det"):
        CameraPose(np.zeros(3), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="NaN"):
        CameraPose(np.zeros(3), np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="NaN"):
        CameraPose([0.0, np.nan, 0.0], np.eye(3))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        CameraPose(np.zeros(2), np.eye(3))


def test_camera_pose_from_tip_follows_the_backbone_tangent(rng):
    spec = RobotSpec.default()
    pps = 400
    for _ in range(3):
        q = random_q(spec, rng)
        P, Rs = backbone(spec, q, points_per_segment=pps, frames=True)
        ds = float(np.linalg.norm(P[-1] - P[-2]))
        tangent = (3 * P[-1] - 4 * P[-2] + P[-3]) / (2 * ds)  # second-order backward difference
        tangent /= np.linalg.norm(tangent)
        pose = camera_pose_from_tip(P[-1], Rs[-1], offset=0.004)
        np.testing.assert_allclose(pose.axis, tangent, atol=TOL["cam_tangent_fd"])
        np.testing.assert_allclose(pose.position, P[-1] + 0.004 * Rs[-1][:, 2], atol=1e-15)
        np.testing.assert_allclose(pose.rotation[:, :2], Rs[-1][:, :2], atol=1e-12)
        # a point ahead along the tangent images at the principal point
        cam = PinholeCamera(33, 33)
        uv, z = cam.project(pose.to_camera(P[-1] + 0.05 * tangent))
        np.testing.assert_allclose(uv, cam.principal_point, atol=0.05 * cam.focal * TOL["cam_tangent_fd"] / 0.04)
        assert z > 0
    with pytest.raises(ValueError, match="tip_rotation"):
        camera_pose_from_tip(np.zeros(3), np.ones((3, 3)))
    with pytest.raises(ValueError, match="offset"):
        camera_pose_from_tip(np.zeros(3), np.eye(3), offset=float("nan"))


# ------------------------------------------------------------------- analytic renders
def _cylinder_range(o, d, R):
    """Positive root of |(o + t d)_xy| = R for o inside the infinite cylinder about z."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[0] * d[..., 0] + o[1] * d[..., 1]
    c = o[0] ** 2 + o[1] ** 2 - R * R
    with np.errstate(divide="ignore", invalid="ignore"):
        return (-b + np.sqrt(b * b - a * c)) / a


def test_cylinder_on_axis_depth_is_R_over_tan():
    R = 0.02
    air = _tube([0, 0, 0], [0, 0, 1.0], R, R)
    cam = PinholeCamera(33, 33)  # odd: the centre ray is the axis
    pose = CameraPose([0, 0, 0.3], np.eye(3))
    rays = cam.rays()
    theta = np.arccos(np.clip(rays[..., 2], -1, 1))
    with np.errstate(divide="ignore"):
        want = R / np.tan(theta)
    hit = want <= cam.far
    f = render_depth(air, cam, pose)
    assert isinstance(f, DepthFrame) and f.inside and f.depth.shape == (33, 33)
    np.testing.assert_array_equal(f.hit, hit)
    assert not f.hit[16, 16] and f.depth[16, 16] == cam.far  # straight down the tube: a miss
    np.testing.assert_allclose(f.depth[hit], want[hit], rtol=TOL["cam_analytic_depth_rel"])
    assert np.all(f.depth[~hit] == cam.far)
    # the sphere tracer converges to the same wall (eps small)
    fs = render_depth(air, cam, pose, method="sphere", eps=1e-7, max_steps=4000)
    np.testing.assert_array_equal(fs.hit, hit)
    np.testing.assert_allclose(fs.depth[hit], want[hit], rtol=TOL["cam_sphere_trace_rel"])


def test_cylinder_off_axis_tilted_camera():
    R = 0.025
    air = _tube([0, 0, 0], [0, 0, 1.0], R, R)
    cam = PinholeCamera(40, 30, fov_deg=110.0, far=0.2)
    o = np.array([0.009, -0.006, 0.3])
    pose = CameraPose.look_at(o, o + np.array([0.25, 0.15, 1.0]), up=[1.0, 0.0, 0.0])
    f = render_depth(air, cam, pose)
    d = f.camera.rays() @ pose.rotation.T
    t = _cylinder_range(o, d, R)
    z = t * cam.rays()[..., 2]
    hit = z <= cam.far
    assert 0 < hit.mean() < 1
    np.testing.assert_array_equal(f.hit, hit)
    np.testing.assert_allclose(f.depth[hit], z[hit], rtol=TOL["cam_analytic_depth_rel"])
    # the wall points are on the cylinder
    pw = f.points_world()[hit]
    np.testing.assert_allclose(np.hypot(pw[:, 0], pw[:, 1]), R, atol=1e-12)


def test_hemisphere_end_cap():
    R, L = 0.02, 0.1
    air = _tube([0, 0, 0], [0, 0, L], R, R)
    cam = PinholeCamera(31, 31, far=0.3)
    o = np.array([0.0, 0.0, 0.05])
    f = render_depth(air, cam, CameraPose(o, np.eye(3)))
    assert f.depth[15, 15] == pytest.approx(L - o[2] + R, rel=1e-12)  # the axis meets the cap's pole
    d = cam.rays()
    t = _cylinder_range(o, d, R)
    # beyond z = L the wall is the sphere of radius R about (0, 0, L): its far root
    zc = o[2] + t * d[..., 2]
    w = o - np.array([0.0, 0.0, L])
    bb = d @ w
    with np.errstate(invalid="ignore"):
        ts = -bb + np.sqrt(bb * bb - (w @ w - R * R))
    t = np.where(zc <= L, t, ts)  # (the axis ray has no cylinder root: NaN)
    want = t * d[..., 2]
    assert np.all(f.hit)
    np.testing.assert_allclose(f.depth, want, rtol=TOL["cam_analytic_depth_rel"])


@pytest.mark.parametrize(
    "a, b, r1, r2",
    [
        ([0, 0, 0], [0.01, 0.005, 0.12], 0.022, 0.010),  # tapering
        ([0, 0, 0], [0.0, -0.01, 0.08], 0.012, 0.030),  # widening, steep side
        ([0, 0, 0], [0.0, 0.0, 0.01], 0.030, 0.015),  # degenerate: one end sphere holds the other
    ],
)
def test_round_cone_against_bisection(a, b, r1, r2, rng):
    air = _tube(a, b, r1, r2)
    cam = PinholeCamera(24, 20, fov_deg=120.0, far=0.2)
    a, b = np.asarray(a, float), np.asarray(b, float)
    for _ in range(3):
        # a camera inside, looking somewhere
        while True:
            o = a + rng.uniform(0, 1) * (b - a) + rng.normal(scale=0.4 * min(r1, r2), size=3)
            if round_cone_sd(o, a, b, r1, r2) < -1e-3:
                break
        pose = CameraPose.look_at(o, o + rng.normal(size=3))
        f = render_depth(air, cam, pose)
        d = (cam.rays() @ pose.rotation.T).reshape(-1, 3)
        lo, hi = np.zeros(len(d)), np.ones(len(d))  # convex: exactly one exit in [0, 1 m]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            out = round_cone_sd(o + mid[:, None] * d, a, b, r1, r2) > 0
            hi = np.where(out, mid, hi)
            lo = np.where(out, lo, mid)
        z = (0.5 * (lo + hi) * cam.rays()[..., 2].reshape(-1)).reshape(f.depth.shape)
        hit = z <= cam.far
        np.testing.assert_array_equal(f.hit, hit)
        np.testing.assert_allclose(f.depth[hit], z[hit], rtol=0, atol=TOL["cam_cone_bisection_m"])


# --------------------------------------------------------------------------- the tree
@pytest.mark.parametrize("where", [("trachea", 0.7), ("RMB", 0.5), ("LLL", 0.3), ("RB1", 0.4)])
def test_tree_render_is_the_first_wall_crossing(nominal, where):
    """Every hit is on the wall (signed distance 0) and the ray is inside the lumen all the way
    to it; every miss is inside the lumen up to the far plane."""
    cam = PinholeCamera(24, 24)
    pose = _centreline_pose(nominal, *where)
    f = render_depth(nominal, cam, pose)
    assert f.inside and f.hit.mean() > 0.5
    pw = f.points_world()
    np.testing.assert_allclose(nominal.signed_distance(pw[f.hit]), 0.0, atol=TOL["cam_on_wall_m"])
    s = np.linspace(0.0, 1.0, 120)[1:-1]
    seg = pose.position + s[:, None, None, None] * (pw - pose.position)  # (s, H, W, 3)
    sd = nominal.signed_distance(seg.reshape(-1, 3)).reshape(seg.shape[:-1])
    assert sd.min() > 0, f"the ray left the lumen before the rendered wall ({sd.min():.3g} m)"
    # agreement with sphere tracing: short by at most about eps / cos(incidence)
    fs = render_depth(nominal, cam, pose, method="sphere", eps=1e-5)
    both = f.hit & fs.hit
    diff = (f.depth - fs.depth)[both]
    assert diff.min() > -1e-9 and np.median(diff) < 1e-4


def test_branch_subset_sees_less_lumen(nominal):
    cam = PinholeCamera(24, 24)
    pose = CameraPose.look_at([0.0, 0.0, 0.22], [0.0, 0.0, 1.0])
    full = render_depth(nominal, cam, pose)
    tra = render_depth(nominal, cam, pose, branches=["trachea"])
    assert np.all(tra.depth <= full.depth + 1e-12)  # a sub-lumen is left earlier
    assert np.any(tra.depth < full.depth - 0.01)  # the main bronchi are walled off
    with pytest.raises(ValueError, match="unknown branch"):
        render_depth(nominal, cam, pose, branches=["nope"])


def test_camera_outside_the_lumen(nominal):
    cam = PinholeCamera(16, 16)
    f = render_depth(nominal, cam, CameraPose.look_at([0.2, 0.0, 0.1], [0.2, 0.0, 0.3]))
    assert not f.inside and f.steps == 0
    assert np.all(f.hit) and np.all(f.depth == cam.near) and np.all(f.intensity == 0)
    tube = _tube([0, 0, 0], [0, 0, 0.1], 0.01, 0.01)
    assert not render_depth(tube, cam, CameraPose([0.0100001, 0, 0.05], np.eye(3))).inside
    # a lens a hair inside the wall: rays into the wall stop at once (depth clamped to near)
    f = render_depth(tube, cam, CameraPose.look_at([0.0099999, 0, 0.05], [0.02, 0, 0.05], up=[0, 0, -1]))
    assert f.inside and np.all(f.hit) and np.all(f.depth >= cam.near)
    assert f.depth[8, 8] == cam.near and np.all(np.isfinite(f.intensity))


def test_render_validation(nominal):
    cam = PinholeCamera(16, 16)
    pose = CameraPose.look_at([0, 0, 0.1], [0, 0, 0.2])
    with pytest.raises(ValueError, match="method"):
        render_depth(nominal, cam, pose, method="raymarch")
    with pytest.raises(ValueError, match="max_steps"):
        render_depth(nominal, cam, pose, max_steps=0)
    with pytest.raises(ValueError, match="eps"):
        render_depth(nominal, cam, pose, eps=-1.0)
    with pytest.raises(ValueError, match="camera"):
        render_depth(nominal, None, pose)
    with pytest.raises(ValueError, match="pose"):
        render_depth(nominal, cam, np.eye(4))


# ------------------------------------------------------------------------------ shading
def test_intensity_darker_far_away_on_a_cylinder():
    R = 0.02
    air = _tube([0, 0, 0], [0, 0, 1.0], R, R)
    cam = PinholeCamera(41, 41)
    f = render_depth(air, cam, CameraPose([0, 0, 0.3], np.eye(3)))
    assert np.all((f.intensity >= 0) & (f.intensity <= 1))
    assert f.intensity.max() == 1.0  # auto-exposure
    assert np.all(f.intensity[~f.hit] == 0)  # the open lumen beyond far is black
    d, i = f.depth[f.hit], f.intensity[f.hit]
    order = np.argsort(d)
    assert np.all(np.diff(i[order]) <= 1e-12)  # cos / range^2 = sin^3(theta) / R^2: monotone
    assert i[order][-1] < 0.2 * i[order][0]


def test_sdf_normals_point_into_the_lumen():
    R = 0.02
    air = _tube([0, 0, 0], [0, 0, 1.0], R, R)
    p = np.array([[0.015, 0.0, 0.3], [0.0, -0.019, 0.5], [0.01, 0.01, 0.4]])
    n = sdf_normals(air, p)
    radial = p * [1, 1, 0]
    np.testing.assert_allclose(n, -radial / np.linalg.norm(radial, axis=1, keepdims=True), atol=1e-8)


# ---------------------------------------------------------------------------- monocular
@pytest.fixture(scope="module")
def carina_frame(nominal):
    return render_depth(nominal, PinholeCamera(64, 64), CameraPose.look_at([0, 0, 0.2], [0, 0, 1]))


@pytest.fixture(scope="module")
def tube_frame():
    air = _tube([0, 0, 0], [0, 0, 1.0], 0.02, 0.02)
    return render_depth(air, PinholeCamera(64, 64, far=1.0), CameraPose([0.003, 0, 0.3], np.eye(3)))


def test_monocular_scale_is_hidden_and_recoverable(tube_frame):
    model = MonocularDepth()
    scales = []
    for seed in range(6):
        seq = model.sequence(seed)
        for _ in range(3):
            est = seq.estimate(tube_frame)
            assert est.shape == tube_frame.depth.shape and np.all(np.isfinite(est)) and np.all(est > 0)
            ratio = np.median(est / tube_frame.depth)
            assert ratio == pytest.approx(seq.scale, rel=TOL["cam_monocular_scale_rel"])
            assert 0.5 <= seq.scale <= 2.0
        scales.append(seq.scale)
    assert len(set(np.round(scales, 6))) == 6  # every seed its own scale
    assert max(scales) / min(scales) > 1.3


def test_monocular_same_seed_reproduces(carina_frame):
    model = MonocularDepth()
    a, b = model.sequence(11), model.sequence(11)
    for _ in range(3):
        np.testing.assert_array_equal(a.estimate(carina_frame), b.estimate(carina_frame))
    assert a.scale == b.scale
    assert not np.array_equal(model.sequence(12).estimate(carina_frame), model.sequence(11).estimate(carina_frame))


def test_monocular_scale_drifts_as_a_random_walk(tube_frame):
    seq = MonocularDepth(scale_drift=0.02, noise_rel=0.0, blur_sigma_px=0.0).sequence(5)
    logs = []
    for _ in range(200):
        seq.estimate(tube_frame)
        logs.append(math.log(seq.scale))
    steps = np.diff(logs)
    assert np.std(steps) == pytest.approx(0.02, rel=0.2)
    assert np.all((np.exp(logs) >= 0.5) & (np.exp(logs) <= 2.0))
    fixed = MonocularDepth(scale_drift=0.0).sequence(5)
    s0 = fixed.scale
    for _ in range(5):
        fixed.estimate(tube_frame)
    assert fixed.scale == s0


def _high_freq(img):
    lap = img[1:-1, 1:-1] * 4 - img[:-2, 1:-1] - img[2:, 1:-1] - img[1:-1, :-2] - img[1:-1, 2:]
    return float(np.mean(lap * lap))


def test_monocular_blur_removes_high_frequencies(carina_frame):
    seq = MonocularDepth(noise_rel=0.0, scale_drift=0.0).sequence(0)
    est = seq.estimate(carina_frame) / seq.scale
    assert _high_freq(est) < 0.3 * _high_freq(carina_frame.depth)
    np.testing.assert_allclose(np.median(est / carina_frame.depth), 1.0, rtol=0.02)


@pytest.mark.parametrize("corr", [0.0, 2.0])
def test_monocular_noise_level(tube_frame, corr):
    model = MonocularDepth(blur_sigma_px=0.0, noise_rel=0.05, noise_corr_px=corr, scale_drift=0.0)
    seq = model.sequence(3)
    logs = [np.log(seq.estimate(tube_frame) / (seq.scale * tube_frame.depth)) for _ in range(4)]
    r = np.stack(logs)[:, 8:-8, 8:-8]  # away from the borders
    assert np.std(r) == pytest.approx(0.05, rel=0.15)
    neighbour = np.corrcoef(r[:, :, :-1].ravel(), r[:, :, 1:].ravel())[0, 1]
    if corr == 0:
        assert abs(neighbour) < 0.05  # white
    else:
        assert neighbour > 0.7  # spatially smooth


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"scale_range": (0.0, 1.0)}, "scale_range"),
        ({"scale_range": (2.0, 1.0)}, "scale_range"),
        ({"scale_range": "ab"}, "scale_range"),
        ({"blur_sigma_px": -1.0}, "blur_sigma_px"),
        ({"noise_rel": 1.0}, "noise_rel"),
        ({"noise_rel": float("nan")}, "noise_rel"),
        ({"noise_corr_px": -0.5}, "noise_corr_px"),
        ({"scale_drift": -0.1}, "scale_drift"),
    ],
)
def test_monocular_validation(kwargs, field):
    with pytest.raises(ValueError, match=f"MonocularDepth.{field}"):
        MonocularDepth(**kwargs)


def test_monocular_bad_seed_and_frame(carina_frame):
    with pytest.raises(ValueError, match="seed"):
        MonocularDepth().sequence(-1)
    with pytest.raises(ValueError, match="frame"):
        MonocularDepth().sequence(0).estimate(np.ones((4, 4)))
    out = render_depth(make_airway(None), PinholeCamera(16, 16), CameraPose.look_at([0.3, 0, 0], [0.3, 0, 1]))
    est = MonocularDepth().sequence(0).estimate(out)  # a wall contact frame still gives a finite estimate
    assert np.all(np.isfinite(est)) and np.all(est > 0)
