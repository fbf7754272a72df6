"""The airway phantom: round-cone signed distance against analytic values, the tree's anatomy,
randomization, JSON round trip and validation, the figure."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cwbc.broncho import (
    LEVELS,
    TARGET_NAMES,
    Airway,
    Branch,
    PhantomConfig,
    Target,
    level_of,
    load_phantom,
    make_airway,
    plot_airway,
    round_cone_sd,
    scale_for_robot,
)
from cwbc.control import SDFObstacle

from ..conftest import TOL

EXACT = 1e-12  # closed-form distances (m), see TOL["analytic_m"]


@pytest.fixture(scope="module")
def nominal():
    return make_airway(None)


@pytest.fixture(scope="module")
def seeded():
    return make_airway(7)


def _tube(a, b, r1, r2, name="t"):
    return Airway((Branch(name, None, [a, b], [r1, r2]),), (), 1.0)


# ------------------------------------------------------------------- signed distance
def test_cylinder_exact_distances():
    tol = TOL["analytic_m"]
    r, L = 0.01, 0.1
    air = _tube([0, 0, 0], [0, 0, L], r, r)
    pts = np.array(
        [
            [0, 0, 0.05],  # on the axis: r to the wall
            [0.004, 0, 0.05],  # inside, 4 mm off axis
            [0, 0.025, 0.03],  # outside, radially
            [0, 0, -0.004],  # inside the round end cap
            [0, 0, L + 0.03],  # beyond the far cap
            [0.02, 0.0, -0.02],  # beyond the near cap, off axis
        ]
    )
    want = np.array([r, r - 0.004, -(0.025 - r), r - 0.004, -(0.03 - r), -(math.hypot(0.02, 0.02) - r)])
    np.testing.assert_allclose(air.signed_distance(pts), want, atol=tol, rtol=0)


def test_cone_exact_distances():
    tol = TOL["analytic_m"]
    r1, r2, L = 0.012, 0.006, 0.1
    sin_t = (r1 - r2) / L
    cos_t = math.sqrt(1 - sin_t**2)
    # closest point on the lateral surface: sd = rho cos(t) + z sin(t) - r1 (axial z from a)
    rho, z = np.array([0.0, 0.005, 0.02, 0.003]), np.array([0.05, 0.04, 0.06, 0.08])
    pts = np.stack([rho, np.zeros_like(rho), z], axis=1)
    want = rho * cos_t + z * sin_t - r1
    np.testing.assert_allclose(round_cone_sd(pts, [0, 0, 0], [0, 0, L], r1, r2), want, atol=tol, rtol=0)
    air = _tube([0, 0, 0], [0, 0, L], r1, r2)
    np.testing.assert_allclose(air.signed_distance(pts), -want, atol=tol, rtol=0)
    # end spheres
    p = np.array([[0.0, 0.0, -0.02], [0.0, 0.0, L + 0.02]])
    np.testing.assert_allclose(round_cone_sd(p, [0, 0, 0], [0, 0, L], r1, r2), [0.02 - r1, 0.02 - r2], atol=tol)


def test_cone_random_orientation_matches_brute_force_union_of_spheres(rng):
    """The round cone is the union of spheres swept along its axis: compare with a dense sweep
    (outside the cone the union-of-spheres distance is exact)."""
    a, b = rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.05
    r1, r2 = 0.01, 0.004
    pts = rng.normal(size=(200, 3)) * 0.06
    s = np.linspace(0, 1, 20001)
    c = a + s[:, None] * (b - a)
    rs = r1 + s * (r2 - r1)
    brute = (np.linalg.norm(pts[:, None] - c[None], axis=-1) - rs).min(axis=1)
    got = round_cone_sd(pts, a, b, r1, r2)
    out = brute > 0
    assert out.sum() > 50
    np.testing.assert_allclose(got[out], brute[out], atol=1e-7)
    assert np.all(got[~out] <= 1e-7)


def test_degenerate_cone_is_the_larger_sphere():
    # one end sphere inside the other (|r1 - r2| >= L) and a zero-length segment
    p = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]])
    np.testing.assert_allclose(round_cone_sd(p, [0, 0, 0], [0, 0, 0.001], 0.01, 0.002), [-0.01, 0.04], atol=EXACT)
    np.testing.assert_allclose(round_cone_sd(p, [0, 0, 0], [0, 0, 0], 0.01, 0.01), [-0.01, 0.04], atol=EXACT)


def test_union_is_min_and_sign(rng):
    b1 = Branch("a", None, [[0, 0, 0], [0, 0, 0.1]], [0.01, 0.01])
    b2 = Branch("b", "a", [[0, 0, 0.1], [0.05, 0, 0.15]], [0.008, 0.006])
    air = Airway((b1, b2), (), 1.0)
    pts = rng.uniform(-0.05, 0.2, size=(500, 3))
    d1 = -round_cone_sd(pts, b1.points[0], b1.points[1], 0.01, 0.01)
    d2 = -round_cone_sd(pts, b2.points[0], b2.points[1], 0.008, 0.006)
    np.testing.assert_allclose(air.signed_distance(pts), np.maximum(d1, d2), atol=EXACT)
    assert air.signed_distance([0, 0, 0.05]) > 0  # inside the lumen: positive
    assert air.signed_distance([0.3, 0, 0.05]) < 0  # in the tissue: negative
    np.testing.assert_allclose(air.signed_distance([0, 0, 0.05], branches=["a"]), 0.01, atol=EXACT)


def test_chunked_culled_evaluation_equals_every_cone(seeded, rng):
    """Many points (the spatially sorted, culled path) against the plain max over all cones."""
    line = seeded.route_centerline("LB10")
    pts = np.concatenate(
        [
            rng.uniform(*seeded.bounds(), size=(3000, 3)),
            line[rng.integers(0, len(line), 3000)] + rng.normal(0, 0.01, (3000, 3)),
        ]
    )
    want = np.full(len(pts), -np.inf)
    for b in seeded.branches:
        for j in range(len(b.radius) - 1):
            cone = -round_cone_sd(pts, b.points[j], b.points[j + 1], b.radius[j], b.radius[j + 1])
            want = np.maximum(want, cone)
    np.testing.assert_allclose(seeded.signed_distance(pts), want, atol=EXACT, rtol=0)
    assert (want > 0).sum() > 1000 and (want < 0).sum() > 1000


def test_vectorized_shapes_and_bad_points(seeded):
    for shape in [(3,), (5, 3), (2, 4, 6, 3)]:
        p = np.zeros(shape) + [0.0, 0.0, 0.05]
        d = seeded.signed_distance(p)
        assert d.shape == shape[:-1]
        np.testing.assert_allclose(d, seeded.signed_distance([0.0, 0.0, 0.05]))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        seeded.signed_distance(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="NaN"):
        seeded.signed_distance([np.nan, 0, 0])
    with pytest.raises(ValueError, match="unknown branch"):
        seeded.signed_distance([0, 0, 0], branches=["nope"])


def test_wall_obstacle_sign_matches_sdfobstacle_convention(seeded, rng):
    wall = seeded.wall_obstacle()
    assert isinstance(wall, SDFObstacle)
    pts = np.stack([t.point for t in seeded.targets])[None]  # (1, 18, 3)
    d = wall.signed_distance(pts)
    assert d.shape == (1, 18) and np.all(d > 0)  # the lumen is free space
    far = np.array([[[1.0, 1.0, -1.0]]])
    assert wall.signed_distance(far)[0, 0] < 0  # the tissue is the obstacle
    p = rng.uniform(-0.1, 0.3, size=(4, 7, 3))
    np.testing.assert_allclose(wall.signed_distance(p), seeded.signed_distance(p), atol=EXACT)
    sub = seeded.wall_obstacle(branches=seeded.path_to("RB1"))
    np.testing.assert_allclose(sub.signed_distance(pts[:, :1]), d[:, :1], atol=EXACT)


# --------------------------------------------------------------------------- anatomy
def test_frame_base_at_trachea_entrance(nominal):
    tr = nominal.root
    assert tr.name == "trachea" and tr.parent is None
    np.testing.assert_allclose(tr.points[0], 0.0, atol=EXACT)
    np.testing.assert_allclose(tr.direction, [0, 0, 1], atol=1e-12)  # robot base: z up into it
    np.testing.assert_allclose(nominal.signed_distance([0, 0, 0]), tr.radius[0], atol=EXACT)
    # the right main bronchus goes to -x (patient's right), the left to +x; steeper on the right
    rmb, lmb = nominal.branch("RMB").direction, nominal.branch("LMB").direction
    assert rmb[0] < 0 < lmb[0]
    assert math.degrees(math.acos(rmb[2])) < math.degrees(math.acos(lmb[2]))


@pytest.mark.parametrize("seed", [None, 0, 7, 123])
def test_targets_present_inside_and_reachable(seed):
    air = make_airway(seed)
    assert tuple(t.name for t in air.targets) == TARGET_NAMES
    assert len(TARGET_NAMES) == 18
    assert sum(n.startswith("R") for n in TARGET_NAMES) == 10
    assert sum(n.startswith("L") for n in TARGET_NAMES) == 8
    d = air.signed_distance(np.stack([t.point for t in air.targets]))
    assert np.all(d > 0)
    for t in air.targets:
        path = air.path_to(t.name)
        assert path[0] == "trachea" and path[-1] == t.branch
        assert all(air.branch(c).parent == p for p, c in zip(path[:-1], path[1:]))
        assert level_of(t.branch) == "segmental"
        line = air.route_centerline(t.name)
        # the centreline from the entrance to the target stays inside the lumen (densely sampled)
        s = np.linspace(0, 1, 30)[:, None, None]
        dense = (line[:-1] + s * (line[1:] - line[:-1])).reshape(-1, 3)
        assert np.all(air.signed_distance(dense) > 0), t.name
        np.testing.assert_allclose(line[-1], t.point)


@pytest.mark.parametrize("seed", [None, 1, 2, 3])
def test_radii_and_lengths_by_generation_in_literature_ranges(seed):
    air = make_airway(seed)
    s_mm = air.scale * 1e-3
    tf = PhantomConfig().trachea_fraction
    for b in air.branches:
        lv = LEVELS[level_of(b.name)]
        dmm = 2 * b.radius / s_mm
        lo, hi = lv.diameter_range_mm
        assert lo * 0.9 <= dmm.min() and dmm.max() <= hi, (b.name, dmm)  # 0.9: the distal taper
        L = b.length / s_mm / (tf if b.parent is None else 1.0)
        assert lv.length_range_mm[0] <= L <= lv.length_range_mm[1], (b.name, L)
        if b.parent is not None:  # radii never grow distally
            assert b.radius.max() <= air.branch(b.parent).radius[-1] + EXACT
            np.testing.assert_allclose(b.points[0], air.branch(b.parent).points[-1], atol=EXACT)
    by_level = {k: [] for k in LEVELS}
    for b in air.branches:
        by_level[level_of(b.name)].append(b.radius.mean())
    means = [np.mean(by_level[k]) for k in ("trachea", "main", "lobar", "segmental", "subsegmental")]
    assert all(x > y for x, y in zip(means[:-1], means[1:]))
    assert [LEVELS[k].diameter_mm for k in LEVELS] == sorted((LEVELS[k].diameter_mm for k in LEVELS), reverse=True)


def test_scale_lets_the_robot_into_segmental_bronchi():
    body = 2 * 0.0085  # PlantParams.rod_radius default
    assert 4.0 < scale_for_robot(body) < 5.0
    air = make_airway(5)
    seg = [b for b in air.branches if level_of(b.name) == "segmental"]
    assert min(b.radius.min() for b in seg) * 2 > body + 2 * 0.002  # >= 2 mm clearance per side


def test_determinism_and_variation():
    a1, a2, b = make_airway(11), make_airway(np.random.default_rng(11)), make_airway(12)
    assert a1.to_dict() == a2.to_dict()
    p1 = np.concatenate([x.points for x in a1.branches])
    pb = np.concatenate([x.points for x in b.branches])
    assert p1.shape == pb.shape and np.abs(p1 - pb).max() > 0.005
    nom = make_airway(None)
    assert nom.to_dict() == make_airway(None).to_dict()


def test_config_validation():
    with pytest.raises(ValueError, match="scale"):
        PhantomConfig(scale=0)
    with pytest.raises(ValueError, match="points_per_branch"):
        PhantomConfig(points_per_branch=1)
    with pytest.raises(ValueError, match="length_jitter"):
        PhantomConfig(length_jitter=0.9)
    with pytest.raises(ValueError, match="rng"):
        make_airway("seed")
    air = make_airway(3, PhantomConfig(points_per_branch=2, subsegmental=False, scale=3.0))
    assert len(air.branches) == 31 and air.scale == 3.0
    assert all(len(b.radius) == 2 for b in air.branches)


# ------------------------------------------------------------------------------ JSON
def test_json_round_trip(tmp_path, seeded):
    path = seeded.save(tmp_path / "phantom.json")
    data = json.loads(path.read_text())
    assert {"branches", "targets", "scale"} <= set(data)
    assert set(data["branches"][0]) == {"name", "parent", "points", "radius"}
    assert set(data["targets"][0]) == {"name", "branch", "point"}
    back = load_phantom(path)
    assert back.to_dict() == seeded.to_dict()
    p = np.random.default_rng(0).uniform(-0.1, 0.3, size=(100, 3))
    np.testing.assert_array_equal(back.signed_distance(p), seeded.signed_distance(p))
    assert not list(tmp_path.glob(".*tmp"))  # atomic writer left nothing behind


def _bad(tmp_path, data):
    path = tmp_path / "bad.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d.pop("scale"), r"missing key\(s\) \['scale'\]"),
        (lambda d: d.update(scale=-1), "scale must be a number > 0"),
        (lambda d: d.update(extra=1), "unknown key"),
        (lambda d: d["branches"][3].update(parent="nowhere"), "parent 'nowhere' is not a branch"),
        (lambda d: d["branches"][2].update(radius=[0.01]), r"branches\[2\].*radius must have shape"),
        (lambda d: d["branches"][2].update(points=[[0, 0]]), r"branches\[2\].*points must have shape"),
        (lambda d: d["branches"][4].update(radius=[-0.01] * len(d["branches"][4]["radius"])), "> 0 m"),
        (lambda d: d["branches"].append(dict(d["branches"][1])), "appears twice"),
        (lambda d: d["branches"][0].update(parent="RMB"), "root|loops"),
        (lambda d: d["targets"][0].update(branch="XX"), "target 'RB1': branch 'XX'"),
        (lambda d: d["targets"][0].update(point=[5.0, 5.0, 5.0]), r"outside the lumen.*RB1"),
        (lambda d: d["targets"][0].pop("point"), r"targets\[0\]: missing key"),
        (lambda d: d.update(branches={}), "branches must be a list"),
    ],
)
def test_bad_json_names_what_is_wrong(tmp_path, seeded, mutate, match):
    data = json.loads(json.dumps(seeded.to_dict()))
    mutate(data)
    with pytest.raises(ValueError, match=match):
        load_phantom(_bad(tmp_path, data))


def test_bad_json_files(tmp_path):
    with pytest.raises(ValueError, match="not valid JSON"):
        load_phantom(_bad(tmp_path, "{nope"))
    with pytest.raises(ValueError, match="no such file"):
        load_phantom(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="top level must be an object"):
        load_phantom(_bad(tmp_path, [1, 2]))


def test_target_and_branch_validation():
    with pytest.raises(ValueError, match="point must be 3 finite"):
        Target("x", "t", [0, 0])
    with pytest.raises(ValueError, match="exactly one root"):
        Airway((Branch("a", None, [[0, 0, 0], [0, 0, 1]], [1, 1]), Branch("b", None, [[0, 0, 0], [0, 0, 1]], [1, 1])))


# ---------------------------------------------------------------------------- figure
def test_figure_written(tmp_path, seeded):
    path = plot_airway(seeded, tmp_path / "phantom.png")
    head = path.read_bytes()[:8]
    assert head == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 20_000


def test_cli_phantom(tmp_path):
    from click.testing import CliRunner

    from cwbc_cli.main import cli

    res = CliRunner().invoke(cli, ["broncho", "phantom", "--seed", "4", "--out", str(tmp_path)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    air = load_phantom(tmp_path / "phantom.json")
    assert air.to_dict() == make_airway(4).to_dict()
    assert (tmp_path / "phantom.png").stat().st_size > 20_000
    assert "Examples" in CliRunner().invoke(cli, ["broncho", "phantom", "--help"]).output
    bad = CliRunner().invoke(cli, ["broncho", "phantom", "--scale", "0", "--out", str(tmp_path)])
    assert bad.exit_code != 0 and "--scale" in bad.output
