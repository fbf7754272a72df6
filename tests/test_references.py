"""References: the paper's formulas at given times, parameter ranges, CSV files, reachability."""

from __future__ import annotations

import math

import numpy as np
import pytest

import cwbc
from cwbc.references import (
    DEFAULT_DURATION,
    PARAM_RANGES,
    TIMING,
    TRACKING_KINDS,
    AnalyticReference,
    SampledReference,
    check_reachability,
    load_csv_reference,
    make_reference,
    sample_params,
)

from .conftest import random_q


def test_circle_formula():
    ref = make_reference("circle", r=0.05)
    w = TIMING["circle"]["w"]
    t = np.array([0.0, 0.5 * math.pi / w, math.pi / w, 1.234])
    expect = np.stack([0.05 * np.cos(w * t), 0.05 * np.sin(w * t), np.full(4, 0.13)], axis=-1)
    np.testing.assert_allclose(ref(t), expect, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ref(0.0), [0.05, 0.0, 0.13], atol=1e-15)
    np.testing.assert_allclose(ref(0.5 * math.pi / w), [0.0, 0.05, 0.13], atol=1e-15)


def test_curvy_edge_formula():
    ref = make_reference("curvy-edge", r=0.04, eps=0.015, c=0.012)
    w = TIMING["curvy-edge"]["w"]
    t = 0.7
    expect = [
        0.04 * math.cos(w * t),
        0.04 * math.sin(w * t) + 0.015 * math.cos(3 * w * t),
        0.13 + 0.012 * abs(math.sin(2 * w * t)),
    ]
    np.testing.assert_allclose(ref(t), expect, atol=1e-15)
    np.testing.assert_allclose(ref(0.0), [0.04, 0.015, 0.13], atol=1e-15)


def test_ellipse_formula():
    ref = make_reference("ellipse", a=0.06, b=0.03, c=0.02)
    w = TIMING["ellipse"]["w"]
    t = 2.1
    expect = [0.06 * math.cos(w * t), 0.03 * math.sin(w * t), 0.13 + 0.02 * math.sin(0.5 * w * t)]
    np.testing.assert_allclose(ref(t), expect, atol=1e-15)


def test_butterfly_formula():
    ref = make_reference("butterfly", a=0.05, b=0.04, c=0.015)
    T = TIMING["butterfly"]["T"]
    np.testing.assert_allclose(ref(0.0), [0.0, 0.04, 0.1], atol=1e-15)
    np.testing.assert_allclose(ref(T / 4), [0.05, 0.04 * math.cos(math.pi / 4), 0.1 + 0.015], atol=1e-15)
    np.testing.assert_allclose(ref(T), [0.0, -0.04, 0.1], atol=1e-15)


def test_helix_formula():
    ref = make_reference("helix", r=0.03)
    p = TIMING["helix"]
    np.testing.assert_allclose(ref(0.0), [0.0, 0.03, p["z0"]], atol=1e-15)
    t = 3.3
    expect = [0.03 * math.sin(p["w"] * t), 0.03 * math.cos(p["w"] * t), p["z0"] - p["alpha"] * t]
    np.testing.assert_allclose(ref(t), expect, atol=1e-15)


@pytest.mark.parametrize("kind", TRACKING_KINDS)
def test_curves_close_over_default_duration(kind):
    """Each curve is traced exactly once in the default duration (documented choice)."""
    params = {k: 0.5 * (lo + hi) for k, (lo, hi) in PARAM_RANGES[kind].items()}
    ref = make_reference(kind, **params)
    start, end = ref(0.0), ref(DEFAULT_DURATION)
    if kind == "helix":
        np.testing.assert_allclose(end[:2], start[:2], atol=1e-12)
        assert end[2] == pytest.approx(start[2] - TIMING["helix"]["alpha"] * DEFAULT_DURATION)
    else:
        np.testing.assert_allclose(end, start, atol=1e-12)


def test_reference_holds_after_duration_and_sample_grid():
    ref = make_reference("circle", r=0.03, duration=2.0)
    np.testing.assert_array_equal(ref(5.0), ref(2.0))
    np.testing.assert_array_equal(ref(-1.0), ref(0.0))
    t, p = ref.sample(0.05)
    assert t.shape == (41,) and p.shape == (41, 3)
    np.testing.assert_allclose(t, 0.05 * np.arange(41))


@pytest.mark.parametrize("kind", TRACKING_KINDS)
def test_random_parameters_in_paper_ranges_and_seeded(kind):
    rng = np.random.default_rng(3)
    draws = [sample_params(kind, rng) for _ in range(200)]
    for name, (lo, hi) in PARAM_RANGES[kind].items():
        vals = np.array([d[name] for d in draws])
        assert vals.min() >= lo and vals.max() <= hi
        assert vals.max() - vals.min() > 0.5 * (hi - lo)  # really random, not a constant
    assert sample_params(kind, np.random.default_rng(7)) == sample_params(kind, np.random.default_rng(7))


def test_paper_ranges():
    for kind in TRACKING_KINDS:
        for name, rng_ in PARAM_RANGES[kind].items():
            assert rng_ == ((0.02, 0.07) if name in ("a", "b", "r") else (0.01, 0.02))


def test_bad_reference_parameters():
    with pytest.raises(ValueError, match="kind must be one of"):
        make_reference("square", r=0.03)
    with pytest.raises(ValueError, match="missing parameter"):
        make_reference("ellipse", a=0.03)
    with pytest.raises(ValueError, match="unknown parameter"):
        make_reference("circle", r=0.03, q=1.0)
    with pytest.raises(ValueError, match="finite"):
        make_reference("circle", r=float("nan"))
    with pytest.raises(ValueError, match="duration"):
        make_reference("circle", r=0.03, duration=0)
    with pytest.raises(ValueError, match="Generator"):
        sample_params("circle", 3)


# ------------------------------------------------------------------------------- CSV
def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def test_csv_linear_data_interpolated_exactly(tmp_path):
    times = np.array([0.0, 0.13, 0.4, 0.41, 1.0, 1.7])
    x, y, z = 0.01 + 0.02 * times, -0.03 * times, 0.12 + 0.005 * times
    lines = ["t,x,y,z"] + [",".join(repr(float(v)) for v in row) for row in zip(times, x, y, z)]
    ref = load_csv_reference(_write(tmp_path / "lin.csv", "\n".join(lines) + "\n"))
    assert ref.duration == pytest.approx(1.7)
    t, p = ref.sample(0.05)
    expect = np.stack([0.01 + 0.02 * t, -0.03 * t, 0.12 + 0.005 * t], axis=-1)
    np.testing.assert_allclose(p, expect, rtol=0, atol=1e-15)


def test_csv_times_shifted_to_zero(tmp_path):
    ref = load_csv_reference(_write(tmp_path / "s.csv", "t,x,y,z\n2.0,0,0,0.1\n3.0,0.01,0,0.1\n"))
    np.testing.assert_allclose(ref.times, [0.0, 1.0])
    np.testing.assert_allclose(ref(0.5), [0.005, 0.0, 0.1])


@pytest.mark.parametrize(
    "text, match",
    [
        ("0,0,0,0.1\n1,0,0,0.1\n", r":1: header must be exactly 't,x,y,z'"),
        ("time,x,y,z\n0,0,0,0.1\n1,0,0,0.1\n", r":1: header"),
        ("t,x,y,z\n0,0,0,0.1\n1,nan,0,0.1\n", r":3: column x is nan"),
        ("t,x,y,z\n0,0,0,0.1\n1,0,0,0.1\n0.5,0,0,0.1\n", r":4: time t = 0.5 s is not greater"),
        ("t,x,y,z\n0,0,0,0.1\n0,0,0,0.1\n", r":3: time t = 0 s is not greater"),
        ("t,x,y,z\n0,0,0,0.1\n1,0,0\n", r":3: expected 4 comma-separated values"),
        ("t,x,y,z\n0,0,0,0.1\n1,0,abc,0.1\n", r":3: column y is not a number: 'abc'"),
        ("t,x,y,z\n0,0,0,0.1\n", r"at least 2 data rows"),
        ("", r"empty file"),
    ],
)
def test_csv_errors_name_the_line(tmp_path, text, match):
    path = _write(tmp_path / "bad.csv", text)
    with pytest.raises(ValueError, match=match):
        load_csv_reference(path)


def test_csv_missing_file(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_csv_reference(tmp_path / "nope.csv")


def test_sampled_reference_validation():
    with pytest.raises(ValueError, match="strictly increasing"):
        SampledReference(times=[0.0, 1.0, 1.0], points=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="start at 0"):
        SampledReference(times=[1.0, 2.0], points=np.zeros((2, 3)))


# ------------------------------------------------------------------------ reachability
def test_reachability_finds_tips_of_random_configurations(spec, rng):
    q = random_q(spec, rng, (30,))
    rep = check_reachability(spec, cwbc.tip(spec, q))
    assert rep.ok and rep.residual.max() < 1e-6
    assert np.all(spec.within_limits(rep.q))


def test_reachability_reports_points_outside_the_workspace(spec):
    # straight up beyond the longest robot (0.24 m): the closest tip is the fully extended one
    pts = np.array([[0.0, 0.0, 0.30], [0.0, 0.0, 0.13], [0.5, 0.0, 0.0]])
    rep = check_reachability(spec, pts)
    np.testing.assert_array_equal(rep.unreachable, [0, 2])
    assert rep.residual[0] == pytest.approx(0.30 - 3 * 0.08, abs=1e-6)
    assert rep.residual[1] < 1e-6
    d = rep.to_dict(times=np.array([0.0, 1.0, 2.0]))
    assert d["n_unreachable"] == 2 and d["unreachable_times_s"] == [0.0, 2.0]


@pytest.mark.parametrize("kind", TRACKING_KINDS)
def test_paper_references_reachable_at_extreme_parameters(spec, kind):
    for pick in (0, 1):
        params = {k: r[pick] for k, r in PARAM_RANGES[kind].items()}
        _, pts = make_reference(kind, **params).sample(0.2)
        rep = check_reachability(spec, pts)
        assert rep.ok, (kind, params, rep.to_dict())


def test_reachability_bad_input(spec):
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        check_reachability(spec, np.zeros((3, 2)))


def test_analytic_reference_is_frozen():
    ref = AnalyticReference(kind="circle", params={"r": 0.03})
    with pytest.raises(AttributeError):  # frozen dataclass
        ref.duration = 3.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        ref.params["r"] = 0.05  # type: ignore[index]
