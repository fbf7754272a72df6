"""RobotSpec: defaults, validation, TOML round trip, limits, tendon mapping."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cwbc import RobotSpec, SegmentSpec
from cwbc.robot import TENDON_ANGLES

from .conftest import SPECS, TOL, random_q

REPO = Path(__file__).resolve().parents[1]


def test_default_is_the_papers_robot():
    spec = RobotSpec.default()
    assert spec.n_segments == 3 and spec.nq == 9
    for s in spec.segments:
        assert (s.l0, s.d, s.dl_limits, s.c_limits) == (0.05, 0.0075, (-0.03, 0.03), (-0.015, 0.015))
    np.testing.assert_array_equal(spec.q_min, np.tile([-0.03, -0.015, -0.015], 3))
    np.testing.assert_array_equal(spec.q_max, np.tile([0.03, 0.015, 0.015], 3))
    assert spec.rest_length == pytest.approx(0.15)


def test_repo_default_toml_matches_default():
    assert RobotSpec.from_toml(REPO / "robots" / "default.toml") == RobotSpec.default()


@pytest.mark.parametrize("name", sorted(SPECS))
def test_toml_round_trip(tmp_path, name):
    spec = SPECS[name]
    path = tmp_path / "sub" / "robot.toml"
    spec.to_toml(path)
    assert RobotSpec.from_toml(path) == spec
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]


def test_limits_are_read_only():
    spec = RobotSpec.default()
    with pytest.raises(ValueError):
        spec.q_min[0] = 1.0


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(l0=0.0, d=0.0075), "l0"),
        (dict(l0=-0.05, d=0.0075), "l0"),
        (dict(l0=0.05, d=0.0), "d"),
        (dict(l0=0.05, d=-1e-3), "d"),
        (dict(l0=0.05, d=0.0075, dl_limits=(-0.05, 0.03)), "dl_limits"),
        (dict(l0=0.05, d=0.0075, dl_limits=(-0.06, 0.03)), "dl_limits"),
        (dict(l0=0.05, d=0.0075, dl_limits=(0.03, -0.03)), "dl_limits"),
        (dict(l0=0.05, d=0.0075, c_limits=(0.01, 0.01)), "c_limits"),
        (dict(l0=0.05, d=0.0075, c_limits=(0.0, 1.0, 2.0)), "c_limits"),
        (dict(l0=float("nan"), d=0.0075), "l0"),
        (dict(l0=0.05, d=float("inf")), "d"),
        (dict(l0="long", d=0.0075), "l0"),
    ],
)
def test_segment_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SegmentSpec(**kwargs)


def test_robot_needs_segments():
    with pytest.raises(ValueError, match="segments"):
        RobotSpec(segments=())
    with pytest.raises(ValueError, match=r"segments\[0\]"):
        RobotSpec(segments=({"l0": 0.05, "d": 0.0075},))


@pytest.mark.parametrize(
    "text, match",
    [
        ("name = 'x'\n[[segments]]\nl0 = 0.05\nd = 0.0075\nstiffness = 3\n", r"segments\[0\].*unknown key.*stiffness"),
        ("colour = 'red'\n[[segments]]\nl0 = 0.05\nd = 0.0075\n", "unknown key.*colour"),
        ("name = 'x'\n", "missing.*segments"),
        ("[[segments]]\nl0 = 0.05\n", r"segments\[0\].*missing.*'d'"),
        ("[[segments]]\nl0 = 0.05\nd = 0.0075\ndl_limits = [-0.06, 0.0]\n", r"segments\[0\].*dl_limits"),
        ("[[segments]]\nl0 = 0.05\nd = 0.0075\n[[segments]]\nl0 = 'a'\nd = 0.0075\n", r"segments\[1\].*l0"),
        ("[[segments]\nl0 = 0.05\n", "malformed TOML"),
        ("segments = 3\n", "segments must be"),
        ("name = 5\n[[segments]]\nl0 = 0.05\nd = 0.0075\n", "name"),
    ],
)
def test_bad_toml_gives_clear_error(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        RobotSpec.from_toml(path)


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        RobotSpec.from_toml(tmp_path / "nope.toml")
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="UTF-8|malformed"):
        RobotSpec.from_toml(p)


@pytest.mark.parametrize(
    "q, match",
    [
        (np.zeros(8), r"shape \(\.\.\., 9\)"),
        (np.zeros((4, 10)), r"shape \(\.\.\., 9\)"),
        (np.float64(0.0), r"shape \(\.\.\., 9\)"),
        (np.r_[np.zeros(8), np.nan], "NaN or inf"),
        (np.r_[np.inf, np.zeros(8)], "NaN or inf"),
        ([["a"] * 9], "array of numbers"),
    ],
)
def test_validate_q(spec, q, match):
    with pytest.raises(ValueError, match=match):
        spec.validate_q(q)


def test_check_names_the_entry_and_range(spec):
    q = np.zeros((2, 9))
    q[1, 4] = 0.02
    with pytest.raises(ValueError, match=r"q\[1, 4\] \(c1_2\) = 0\.02 m is outside its limits \[-0\.015, 0\.015\]"):
        spec.check(q)
    assert spec.check(np.zeros(9)) is not None
    assert spec.within_limits(q).tolist() == [True, False]


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, (5, 9), elements=st.floats(-1.0, 1.0, allow_nan=False)))
def test_clip_is_inside_limits_and_identity_inside(q):
    spec = RobotSpec.default()
    c = spec.clip(q)
    assert np.all(c >= spec.q_min) and np.all(c <= spec.q_max)
    inside = spec.within_limits(q)
    np.testing.assert_array_equal(c[inside], q[inside])
    spec.check(c)  # never raises on clipped values


def test_clip_rejects_nan(spec):
    with pytest.raises(ValueError, match="NaN"):
        spec.clip(np.full(9, np.nan))


def test_curvature_convention(spec):
    q = np.zeros(9)
    q[0], q[1], q[2] = 0.01, 0.003, -0.002
    u = spec.curvatures(q)
    l = 0.06
    assert u[0, 0] == pytest.approx(0.002 / (l * 0.0075))
    assert u[0, 1] == pytest.approx(0.003 / (l * 0.0075))
    assert np.all(u[1:] == 0) and np.all(u[..., 2] == 0)
    np.testing.assert_allclose(spec.lengths(q), [0.06, 0.05, 0.05])


def test_tendon_mapping_round_trip_and_geometry(any_spec, rng):
    q = random_q(any_spec, rng, (50,))
    t = any_spec.to_tendons(q)
    assert t.shape == (50, any_spec.n_segments, 3)
    np.testing.assert_allclose(any_spec.from_tendons(t), q, atol=TOL["tendon_roundtrip_m"])
    # tendon length change = the arc-length change of a fibre at radius d and angle phi:
    # t_j = l * (ux * ry - uy * rx) + dL for r = d (cos phi_j, sin phi_j), to first order
    u = any_spec.curvatures(q)
    l = any_spec.lengths(q)
    d = any_spec.d
    rx = d[:, None] * np.cos(TENDON_ANGLES)
    ry = d[:, None] * np.sin(TENDON_ANGLES)
    fibre = l[..., None] * (u[..., 0:1] * ry - u[..., 1:2] * rx) + q[..., 0::3][..., None]
    np.testing.assert_allclose(t, fibre, atol=1e-15)


def test_pulling_the_x_tendon_bends_toward_x(spec):
    t = np.zeros((3, 3))
    t[0, 0] = -0.005  # pull tendon 0 (at +x) of segment 1
    q = spec.from_tendons(t)
    from cwbc import tip

    assert tip(spec, q)[0] > 0.0
    assert q[0] == pytest.approx(-0.005 / 3)  # pulling one tendon also shortens the segment


def test_from_tendons_validation(spec):
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        spec.from_tendons(np.zeros(9))
    with pytest.raises(ValueError, match="NaN"):
        spec.from_tendons(np.full((3, 3), np.nan))


def test_tendon_angles():
    assert np.allclose(np.degrees(TENDON_ANGLES), [0, 120, 240])
    assert abs(np.cos(TENDON_ANGLES).sum()) < 1e-15 and abs(np.sin(TENDON_ANGLES).sum()) < 1e-15
    assert math.isclose(np.cos(TENDON_ANGLES) @ np.cos(TENDON_ANGLES), 1.5)


def test_atomic_writes_are_complete_and_ordinary_files(tmp_path):
    import os
    import stat

    from cwbc.io import save_npz_atomic, write_text_atomic

    write_text_atomic(tmp_path / "a" / "x.txt", "hello")
    save_npz_atomic(tmp_path / "a" / "y.npz", q=np.arange(3.0))
    assert (tmp_path / "a" / "x.txt").read_text() == "hello"
    np.testing.assert_array_equal(np.load(tmp_path / "a" / "y.npz")["q"], np.arange(3.0))
    mask = os.umask(0)
    os.umask(mask)
    mode = stat.S_IMODE((tmp_path / "a" / "x.txt").stat().st_mode)
    assert mode == 0o666 & ~mask
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["x.txt", "y.npz"]  # no temporaries left
