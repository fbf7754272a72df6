"""Lumen detection, centreline estimates and path plans, against analytic depth images.

The synthetic images are built here in closed form, independently of the module under test:
a camera inside a circular cylinder of radius R sees, along the unit ray d, the wall at the
range t solving |w_perp + t d_perp| = R (w = camera - axis point, perp = normal to the axis);
its z-depth is t d_z, capped at the far plane.  A bifurcation is the union of two cylinders
through the camera whose axes diverge: along each axis the view is open (far), between them
the two walls meet in a nearer "carina" ridge.  The last tests render the real phantom with
:mod:`cwbc.broncho.camera` and look at the main carina from the trachea.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cwbc.broncho.lumen import (
    ClassicalLumenDetector,
    Detection,
    LumenDetector,
    OnnxLumenDetector,
    back_project,
    bearing,
    centerline_direction,
    decode_detections,
    estimate_centerline,
    lumen_points,
    make_detector,
    plan_path,
    select_detection,
)

from ..conftest import TOL

EXACT = 1e-12  # closed-form geometry (m, unit vectors)

FAR = 0.25  # far plane (m), as PinholeCamera's default
N = 128  # image side (px)


# ------------------------------------------------------------------- analytic images
def intrinsics(n: int = N, fov_deg: float = 100.0) -> np.ndarray:
    f = (n / 2) / math.tan(math.radians(fov_deg) / 2)
    c = (n - 1) / 2
    return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])


K = intrinsics()


def unit_rays(K: np.ndarray, n: int = N) -> np.ndarray:
    v, u = np.mgrid[0:n, 0:n].astype(float)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


RAYS = unit_rays(K)


def cylinder_range(d: np.ndarray, origin, point, axis, R: float) -> np.ndarray:
    """Range along unit rays ``d (..., 3)`` from ``origin`` (inside) to an infinite cylinder's wall."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    w = np.asarray(origin, float) - np.asarray(point, float)
    dp = d - (d @ a)[..., None] * a
    wp = w - (w @ a) * a
    A, B, C = np.sum(dp * dp, axis=-1), dp @ wp, wp @ wp - R * R
    assert C < 0, "the camera must be inside the cylinder"
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-B + np.sqrt(B * B - A * C)) / A
    return np.where(A > 1e-15, t, np.inf)


def zdepth(t: np.ndarray, d: np.ndarray = RAYS, far: float = FAR) -> np.ndarray:
    z = t * d[..., 2]
    return np.minimum(np.where(np.isfinite(z) & (z > 0), z, far), far)


def axis_dir(tilt_deg: float, azimuth_deg: float = 0.0) -> np.ndarray:
    t, a = math.radians(tilt_deg), math.radians(azimuth_deg)
    return np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])


def tube_depth(tilt_deg=0.0, azimuth_deg=0.0, R=0.04, offset=(0.0, 0.0, 0.0)):
    a = axis_dir(tilt_deg, azimuth_deg)
    return zdepth(cylinder_range(RAYS, offset, [0, 0, 0], a, R)), a


def bifurcation_depth(half_angle_deg=25.0, R=0.03, azimuth_deg=0.0):
    a1 = axis_dir(half_angle_deg, azimuth_deg)
    a2 = axis_dir(half_angle_deg, azimuth_deg + 180.0)
    t = np.maximum(cylinder_range(RAYS, [0, 0, 0], [0, 0, 0], a1, R), cylinder_range(RAYS, [0, 0, 0], [0, 0, 0], a2, R))
    return zdepth(t), a1, a2


def vanishing_point(a: np.ndarray) -> np.ndarray:
    p = K @ a
    return p[:2] / p[2]


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


DET = ClassicalLumenDetector()


# ---------------------------------------------------------------------- Detection
def test_detection_is_validated():
    d = Detection((1, 2, 3, 4), 0.5, (2, 3))
    assert d.box == (1.0, 2.0, 3.0, 4.0) and d.label == "lumen" and not d.touches_border
    with pytest.raises(ValueError, match="u0 < u1"):
        Detection((3, 2, 1, 4), 0.5, (2, 3))
    with pytest.raises(ValueError, match=r"score.*\[0, 1\]"):
        Detection((1, 2, 3, 4), 1.5, (2, 3))
    with pytest.raises(ValueError, match="center"):
        Detection((1, 2, 3, 4), 0.5, (float("nan"), 3))
    assert isinstance(DET, LumenDetector)


# ------------------------------------------------------------ classical detector
def test_tube_seen_along_its_axis_is_centred_on_the_principal_point():
    depth, _ = tube_depth(0.0)
    dets = DET.detect(depth)
    assert len(dets) == 1
    d = dets[0]
    assert np.allclose(d.center, (K[0, 2], K[1, 2]), atol=1e-6)  # symmetric image: exact
    u0, v0, u1, v1 = d.box
    assert u0 < K[0, 2] < u1 and v0 < K[1, 2] < v1
    assert 0 < d.score <= 1 and not d.touches_border
    assert angle_deg(bearing(d, K), [0, 0, 1]) < 1e-6


@pytest.mark.parametrize("tilt,azimuth", [(10, 0), (20, 60), (30, 135), (40, 250)])
def test_tilted_tube_centre_is_the_projected_axis(tilt, azimuth):
    depth, a = tube_depth(tilt, azimuth)
    dets = DET.detect(depth)
    assert len(dets) == 1
    assert np.linalg.norm(np.array(dets[0].center) - vanishing_point(a)) < TOL["lumen_center_px"]
    assert angle_deg(bearing(dets[0], K), a) < TOL["lumen_bearing_deg"]


def test_off_axis_camera_sees_the_far_axis_point():
    # camera 1.5 cm off the axis of a tube along z: the deep (capped) region is the tube's
    # cross-section at the far plane, centred on the axis at z = far
    off = 0.015
    depth, _ = tube_depth(0.0, R=0.04, offset=(off, 0.0, 0.0))
    (d,) = DET.detect(depth)
    want = K[0, 2] - K[0, 0] * off / FAR
    assert abs(d.center[0] - want) < TOL["lumen_center_px"] and abs(d.center[1] - K[1, 2]) < 1e-6


@pytest.mark.parametrize("half_angle,azimuth", [(12, 0), (20, 0), (30, 90), (40, 30)])
def test_bifurcation_gives_two_detections_along_the_two_axes(half_angle, azimuth):
    depth, a1, a2 = bifurcation_depth(half_angle, azimuth_deg=azimuth)
    dets = DET.detect(depth)
    assert len(dets) == 2
    bearings = [bearing(d, K) for d in dets]
    for a in (a1, a2):
        best = min(angle_deg(b, a) for b in bearings)
        assert best < TOL["lumen_bearing_deg"]
    # the two detections are different openings: each close to one axis only
    assert angle_deg(bearings[0], bearings[1]) > 2 * half_angle - 2 * TOL["lumen_bearing_deg"]
    # and their boxes do not contain each other's centre
    for d, e in ((dets[0], dets[1]), (dets[1], dets[0])):
        u0, v0, u1, v1 = d.box
        assert not (u0 <= e.center[0] <= u1 and v0 <= e.center[1] <= v1)


def test_carina_ridge_merges_at_shallow_and_separates_at_deep_thresholds():
    # the hierarchy itself: one component at the shallowest level, two at the deepest
    from scipy import ndimage

    depth, _, _ = bifurcation_depth(15)
    r = depth / np.median(depth)
    lv = DET.levels(float(r.max()))
    n_lo = ndimage.label(r >= lv[0], np.ones((3, 3)))[1]
    n_hi = ndimage.label(r >= lv[-1], np.ones((3, 3)))[1]
    assert n_lo == 1 and n_hi == 2


def _signature(dets):
    return [(d.box, d.center, d.score) for d in dets]


@given(scale=st.floats(0.3, 3.0))
@settings(max_examples=30, deadline=None)
def test_detections_do_not_depend_on_the_depth_scale(scale):
    for depth in (tube_depth(25, 40)[0], bifurcation_depth(30, azimuth_deg=20)[0]):
        ref = DET.detect(depth)
        got = DET.detect(depth * scale)
        assert len(got) == len(ref)
        for g, r in zip(got, ref):
            assert np.allclose(g.box, r.box) and np.allclose(g.center, r.center, atol=1e-6)
            assert abs(g.score - r.score) < 1e-6
            assert np.allclose(bearing(g, K), bearing(r, K), atol=1e-8)


def test_robust_to_blur_noise_and_unknown_scale():
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(3)
    depth, a = tube_depth(25, 200)
    bif, a1, a2 = bifurcation_depth(30, azimuth_deg=70)
    for _ in range(5):
        s = rng.uniform(0.5, 2.0)
        corr = gaussian_filter(rng.standard_normal(depth.shape), 1.0) / 0.282  # unit-variance, correlated
        noisy = s * gaussian_filter(depth, 1.5) * np.exp(0.05 * corr)
        (d,) = DET.detect(noisy)
        assert angle_deg(bearing(d, K), a) < 2.0
        noisy = s * gaussian_filter(bif, 1.5) * np.exp(0.05 * rng.standard_normal(bif.shape))
        dets = DET.detect(noisy)
        assert len(dets) == 2
        assert all(min(angle_deg(bearing(d, K), x) for d in dets) < 2.0 for x in (a1, a2))


def test_facing_a_wall_gives_no_detection():
    # a flat wall 2 cm ahead, seen frontally or 15 degrees tilted: nothing is deep enough
    for tilt in (0.0, 15.0):
        n = axis_dir(tilt)
        t = 0.02 / (RAYS @ n)
        assert DET.detect(zdepth(t)) == []
    assert DET.detect(np.full((N, N), 0.01)) == []  # uniform depth (lens against the wall)


def test_lumen_beyond_the_image_edge_is_flagged_and_penalised():
    # axis 60 degrees off the optical axis: its vanishing point is outside the 100-degree view
    depth, a = tube_depth(60)
    assert vanishing_point(a)[0] > N
    (d,) = DET.detect(depth)
    assert d.touches_border
    assert d.center[0] > N - 10  # pushed against the right border, toward the true lumen
    inside = DET.detect(tube_depth(20)[0])[0]
    assert not inside.touches_border and d.score < inside.score


def test_detector_parameters_and_inputs_are_validated():
    with pytest.raises(ValueError, match="min_ratio"):
        ClassicalLumenDetector(min_ratio=1.0)
    with pytest.raises(ValueError, match="n_levels"):
        ClassicalLumenDetector(n_levels=1)
    with pytest.raises(ValueError, match="min_area"):
        ClassicalLumenDetector(min_area=0.0)
    with pytest.raises(ValueError, match="top_fraction"):
        ClassicalLumenDetector(top_fraction=1.5)
    bad = {
        "2-D": np.ones(10),
        "at least": np.ones((2, 40)),
        "NaN or inf": np.where(np.eye(16) > 0, np.nan, 1.0),
        "> 0": -np.ones((16, 16)),
    }
    for msg, img in bad.items():
        with pytest.raises(ValueError, match=msg):
            DET.detect(img)
    with pytest.raises(ValueError, match="image"):
        DET.detect(np.zeros((0, 0)))


def test_make_detector():
    assert make_detector() == ClassicalLumenDetector()
    assert make_detector("classical", min_ratio=2.0).min_ratio == 2.0
    with pytest.raises(ValueError, match="unknown detector kind"):
        make_detector("yolo")
    with pytest.raises(ValueError, match="accepted"):
        make_detector("classical", threshold=3)
    with pytest.raises(FileNotFoundError, match="nope.onnx"):
        make_detector("onnx", path="nope.onnx")


# ------------------------------------------------------------------------ geometry
def test_back_project_is_the_pinhole_inverse(rng):
    Kr = np.array([[70.0, 0.0, 30.2], [0.0, 65.0, 20.7], [0.0, 0.0, 1.0]])
    depth = rng.uniform(0.01, 0.3, size=(40, 60))
    P = back_project(depth, Kr)
    assert P.shape == (40, 60, 3)
    v, u = 13, 47
    z = depth[v, u]
    assert np.allclose(P[v, u], [(u - 30.2) * z / 70.0, (v - 20.7) * z / 65.0, z], atol=EXACT)
    # projecting back gives the pixel grid
    uvw = P @ Kr.T
    vv, uu = np.mgrid[0:40, 0:60]
    assert np.allclose(uvw[..., 0] / uvw[..., 2], uu, atol=1e-9)
    assert np.allclose(uvw[..., 1] / uvw[..., 2], vv, atol=1e-9)

    class Cam:  # any object with .K is accepted
        pass

    cam = Cam()
    cam.K = Kr
    assert np.array_equal(back_project(depth, cam), P)
    with pytest.raises(ValueError, match="K"):
        back_project(depth, np.eye(2))
    with pytest.raises(ValueError, match="depth"):
        back_project(-depth, Kr)


def test_lumen_points_are_the_deep_points_inside_the_box():
    depth, a = tube_depth(20, 30)
    (d,) = DET.detect(depth)
    pts = lumen_points(depth, K, d, quantile=0.5)
    assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 50
    uv = pts @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    u0, v0, u1, v1 = d.box
    assert np.all((uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1))
    # deep: at least the box's median depth, and the whole box gives more points
    assert len(lumen_points(depth, K, d, quantile=0.0)) > len(pts)
    with pytest.raises(ValueError, match="quantile"):
        lumen_points(depth, K, d, quantile=1.0)


@pytest.mark.parametrize("tilt,azimuth", [(0, 0), (15, 45), (30, 200), (40, 300)])
def test_centerline_of_a_tilted_cylinder_follows_its_axis(tilt, azimuth):
    depth, a = tube_depth(tilt, azimuth)
    (d,) = DET.detect(depth)
    cl = estimate_centerline(depth, K, d, n_bins=5)
    assert cl.shape[1] == 3 and 2 <= len(cl) <= 5
    assert np.all(np.diff(cl[:, 2]) > 0)  # ordered from near to far
    assert angle_deg(centerline_direction(cl), a) < TOL["lumen_centerline_deg"]
    # every bin centroid lies near the axis (which passes through the camera centre)
    off_axis = np.linalg.norm(cl - np.outer(cl @ a, a), axis=1)
    assert np.all(off_axis < 0.1 * 0.04 + 0.002)
    # scale-free direction, scaled points
    cl2 = estimate_centerline(1.7 * depth, K, d, n_bins=5)
    assert np.allclose(cl2, 1.7 * cl, rtol=1e-9)


def test_centerline_direction_validation():
    with pytest.raises(ValueError, match="k >= 2"):
        centerline_direction(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="coincide"):
        centerline_direction(np.ones((3, 3)))
    assert np.allclose(centerline_direction([[0, 0, 0], [0, 0, 1], [0, 0, 2.0]]), [0, 0, 1])


# ------------------------------------------------------------------------ planning
def _arc(p):
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _max_turn(p):
    s = np.diff(p, axis=0)
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    return float(np.degrees(np.arccos(np.clip((s[1:] * s[:-1]).sum(1), -1, 1))).max())


def test_plan_path_straight_ahead():
    start = np.array([0.01, -0.02, 0.3])
    g = np.array([1.0, 2.0, 2.0]) / 3.0
    p = plan_path(start, g, g, 0.05, n=11)
    assert p.shape == (11, 3)
    assert np.allclose(p[0], start, atol=EXACT) and np.allclose(p[-1], start + 0.05 * g, atol=1e-9)
    assert np.allclose(np.linalg.norm(np.diff(p, axis=0), axis=1), 0.005, atol=1e-9)


@pytest.mark.parametrize("turn_deg", [20.0, 60.0, 90.0])
def test_plan_path_turns_smoothly_with_the_requested_arc_length(turn_deg):
    start = np.array([0.0, 0.0, 0.2])
    t0 = np.array([0.0, 0.0, 1.0])
    g = axis_dir(turn_deg, 30.0)
    L = 0.04
    for n in (20, 200):
        p = plan_path(start, t0, g, L, n=n)
        assert p.shape == (n, 3)
        assert np.allclose(p[0], start, atol=EXACT)
        assert abs(_arc(p) - L) < TOL["lumen_arc_rel"] * L
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)  # uniform in arc length
        assert seg.max() - seg.min() < 0.02 * seg.mean()
        # the end lies on the goal ray from the start, arriving along it
        e = p[-1] - start
        assert angle_deg(e, g) < 1e-6
        assert np.linalg.norm(e) < L
    fine = plan_path(start, t0, g, L, n=400)
    assert angle_deg(fine[1] - fine[0], t0) < 1.0 and angle_deg(fine[-1] - fine[-2], g) < 1.0
    # C1: the turn per step halves when the sampling doubles (no kink anywhere)
    assert _max_turn(fine) < 0.6 * _max_turn(plan_path(start, t0, g, L, n=200))


def test_plan_path_through_a_centerline():
    start = np.zeros(3)
    t0 = np.array([0.0, 0.0, 1.0])
    # an arc of radius 0.1 m bending toward +x
    s = np.linspace(0.01, 0.06, 5)
    cl = np.stack([0.1 * (1 - np.cos(s / 0.1)), np.zeros_like(s), 0.1 * np.sin(s / 0.1)], axis=1)
    g = np.array([math.sin(0.6), 0.0, math.cos(0.6)])  # the arc's tangent at s = 0.06
    p = plan_path(start, t0, g, 0.08, n=400, centerline=cl)
    assert np.allclose(p[0], start) and abs(_arc(p) - 0.08) < TOL["lumen_arc_rel"] * 0.08
    dist = np.min(np.linalg.norm(p[:, None] - cl[None], axis=-1), axis=0)
    assert dist.max() < 2e-4  # passes through (the sampling is 0.2 mm)
    assert _max_turn(p) < 1.0
    # beyond the centreline it continues straight along the goal direction
    assert angle_deg(p[-1] - p[-50], g) < 0.1
    # shorter than the centreline: cut at the requested arc length
    q = plan_path(start, t0, g, 0.03, n=50, centerline=cl)
    assert abs(_arc(q) - 0.03) < TOL["lumen_arc_rel"] * 0.03


def test_plan_path_validation():
    z = np.array([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="start must have shape"):
        plan_path(np.zeros(2), z, z, 0.1)
    with pytest.raises(ValueError, match="start_tangent.*non-zero"):
        plan_path(np.zeros(3), np.zeros(3), z, 0.1)
    with pytest.raises(ValueError, match="goal_direction.*NaN"):
        plan_path(np.zeros(3), z, [np.nan, 0, 1], 0.1)
    with pytest.raises(ValueError, match=r"length must be a finite number > 0, got 0\.0"):
        plan_path(np.zeros(3), z, z, 0.0)
    with pytest.raises(ValueError, match="n must be an integer >= 2"):
        plan_path(np.zeros(3), z, z, 0.1, n=1)
    with pytest.raises(ValueError, match="centerline"):
        plan_path(np.zeros(3), z, z, 0.1, centerline=np.zeros((3, 2)))


# ------------------------------------------------------------------------ selection
def test_select_detection_picks_the_opening_toward_the_desired_direction():
    depth, a1, a2 = bifurcation_depth(30)  # a1 toward camera +x, a2 toward -x
    dets = DET.detect(depth)
    assert select_detection(dets, K, np.eye(3), a1) is min(dets, key=lambda d: angle_deg(bearing(d, K), a1))
    right = select_detection(dets, K, np.eye(3), [1.0, 0.0, 0.5])
    assert bearing(right, K)[0] > 0
    # the camera rolled 180 degrees about its axis: the same world direction is now the other opening
    roll = np.diag([-1.0, -1.0, 1.0])
    flipped = select_detection(dets, K, roll, [1.0, 0.0, 0.5])
    assert flipped is not right and bearing(flipped, K)[0] < 0
    assert select_detection([], K, np.eye(3), a1) is None
    assert select_detection(dets, K, np.eye(3), [0.0, 1.0, 0.0], max_angle_deg=10.0) is None

    class Pose:  # any object with .rotation
        rotation = roll

    assert select_detection(dets, K, Pose(), [1.0, 0.0, 0.5]) is flipped
    with pytest.raises(ValueError, match="rotation"):
        select_detection(dets, K, 2 * np.eye(3), a1)
    with pytest.raises(ValueError, match="desired_direction_world"):
        select_detection(dets, K, np.eye(3), [0, 0, 0])


# ------------------------------------------------------------------------------ ONNX
class FakeSession:
    """Stands in for onnxruntime.InferenceSession: records its input, returns a fixed output."""

    def __init__(self, output):
        self.output = np.asarray(output, dtype=np.float32)
        self.seen = None

    def get_inputs(self):
        class Input:
            name = "images"

        return [Input()]

    def run(self, names, feeds):
        self.seen = feeds
        return [self.output]


def test_onnx_detector_decodes_boxes_and_rescales_to_the_image():
    out = [[[16, 32, 48, 64, 0.9, 0], [0, 0, 8, 8, 0.1, 0], [60, 0, 64, 16, 0.5, 1]]]  # (1, N, 6), 64x64 input
    sess = FakeSession(out)
    det = OnnxLumenDetector(session=sess, input_size=(64, 64), score_threshold=0.25, class_names=("lumen", "carina"))
    image = np.random.default_rng(0).uniform(0.01, 0.2, size=(128, 128))
    dets = det.detect(image)
    x = sess.seen["images"]
    assert x.shape == (1, 1, 64, 64) and x.dtype == np.float32 and x.min() >= 0 and x.max() <= 1
    assert len(dets) == 2 and dets[0].score == pytest.approx(0.9) and dets[1].label == "carina"
    assert np.allclose(dets[0].box, (31.5, 63.5, 95.5, 127.5))  # x2, in pixel-centre coordinates
    assert np.allclose(dets[0].center, (63.5, 95.5))
    assert dets[1].touches_border
    # scale-free input normalisation
    det.detect(3.0 * image)
    assert np.allclose(sess.seen["images"], x, atol=1e-6)
    # three channels
    det3 = OnnxLumenDetector(session=FakeSession(out), input_size=(64, 64), channels=3)
    assert det3.preprocess(image).shape == (1, 3, 64, 64)


def test_decode_yolov8_raw_layout():
    # (1, 4 + nc, N): cx, cy, w, h, class scores; two overlapping anchors on one lumen and one elsewhere
    raw = np.array([[[32, 33, 100], [32, 32, 100], [20, 20, 10], [20, 20, 10], [0.8, 0.7, 0.6]]])
    dets = decode_detections(raw, (128, 128), (128, 128), score_threshold=0.3)
    assert len(dets) == 2  # NMS removed the duplicate
    assert np.allclose(dets[0].box, (21.5, 21.5, 41.5, 41.5)) and dets[0].score == pytest.approx(0.8)
    with pytest.raises(ValueError, match="output"):
        decode_detections(np.zeros((2, 3, 4, 5)), (8, 8), (8, 8))


def test_onnx_detector_errors(tmp_path, monkeypatch):
    missing = tmp_path / "lumen_yolo.onnx"
    with pytest.raises(FileNotFoundError, match="lumen_yolo.onnx"):
        OnnxLumenDetector(missing)
    missing.write_bytes(b"not a model")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails as if not installed
    with pytest.raises(ImportError, match="pip install onnxruntime"):
        OnnxLumenDetector(missing)
    with pytest.raises(ValueError, match="path"):
        OnnxLumenDetector()
    with pytest.raises(ValueError, match="normalization"):
        OnnxLumenDetector(session=FakeSession(np.zeros((0, 6))), normalization="z")
    with pytest.raises(ValueError, match="input_size"):
        OnnxLumenDetector(session=FakeSession(np.zeros((0, 6))), input_size=(0, 64))


def test_onnx_detector_runs_a_real_model(tmp_path):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper, numpy_helper

    # a tiny model: boxes = constant + 0 * mean(input), output (1, 1, 6) in a 32x32 input
    const = numpy_helper.from_array(np.array([[[8, 4, 24, 20, 0.75, 0]]], dtype=np.float32), "boxes0")
    zero = numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero")
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "zero"], ["m0"]),
        helper.make_node("Add", ["boxes0", "m0"], ["boxes"]),
    ]
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 1, 32, 32])
    y = helper.make_tensor_value_info("boxes", TensorProto.FLOAT, [1, 1, 6])
    graph = helper.make_graph(nodes, "lumen", [x], [y], [const, zero])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    path = tmp_path / "tiny.onnx"
    onnx.save(model, str(path))
    det = make_detector("onnx", path=path, input_size=(32, 32))
    (d,) = det.detect(np.full((64, 64), 0.1))
    assert np.allclose(d.box, (15.5, 7.5, 47.5, 39.5)) and d.score == pytest.approx(0.75)


# ------------------------------------------------------------- the phantom, rendered
@pytest.fixture(scope="module")
def carina_view():
    from cwbc.broncho import camera, make_airway

    air = make_airway(None)
    cam = camera.PinholeCamera(width=N, height=N, fov_deg=100.0)
    trachea = air.branch("trachea")
    carina = trachea.points[-1]
    pose = camera.CameraPose.look_at(carina - 0.05 * trachea.direction, carina)  # 5 cm above the carina
    frame = camera.render_depth(air, cam, pose)
    assert frame.inside
    return air, cam, pose, frame, camera


def _side(air, name):
    """The names of ``name`` and all its descendants."""
    return [b.name for b in air.branches if name in air.path_to(b.name)]


@pytest.mark.parametrize("seed", [None, 0, 1, 2])
def test_carina_view_shows_the_two_main_bronchi(carina_view, seed):
    air, cam, pose, frame, camera = carina_view
    image = frame.depth if seed is None else camera.MonocularDepth().sequence(seed).estimate(frame)
    dets = DET.detect(image)
    assert len(dets) == 2
    right, left = _side(air, "RMB"), _side(air, "LMB")
    seen = set()
    for d in dets:
        b = pose.rotation @ bearing(d, cam.K)
        # follow the bearing ray into the true lumen: 90 % of the way to the wall it meets
        u, v = (int(round(c)) for c in d.center)
        depth = frame.depth[v, u]
        p = pose.position + 0.9 * depth / (pose.rotation.T @ b)[2] * b
        in_r = float(air.signed_distance(p, branches=right)) > 0
        in_l = float(air.signed_distance(p, branches=left)) > 0
        assert in_r != in_l, "the bearing must look into exactly one main bronchus"
        side = "RMB" if in_r else "LMB"
        other = "LMB" if in_r else "RMB"
        assert angle_deg(b, air.branch(side).direction) < angle_deg(b, air.branch(other).direction)
        assert angle_deg(b, air.branch(side).direction) < 20.0
        seen.add(side)
    assert seen == {"RMB", "LMB"}
    # the operator's choice follows the route
    for name in ("RMB", "LMB"):
        chosen = select_detection(dets, cam.K, pose.rotation, air.branch(name).direction)
        b = pose.rotation @ bearing(chosen, cam.K)
        assert angle_deg(b, air.branch(name).direction) < 20.0


def test_trachea_centerline_from_a_monocular_estimate(carina_view):
    air, cam, _, _, camera = carina_view
    trachea = air.branch("trachea")
    start = trachea.points[0] + 0.02 * trachea.direction
    tilt = np.array([math.sin(0.3), 0.0, math.cos(0.3)])  # looking 17 degrees off the tracheal axis
    pose = camera.CameraPose.look_at(start, start + tilt)
    frame = camera.render_depth(air, cam, pose)
    est = camera.MonocularDepth().sequence(5).estimate(frame)
    (d,) = DET.detect(est)
    cl = estimate_centerline(est, cam.K, d)
    assert angle_deg(pose.rotation @ centerline_direction(cl), trachea.direction) < TOL["lumen_centerline_deg"]
    assert angle_deg(pose.rotation @ bearing(d, cam.K), trachea.direction) < 5.0
