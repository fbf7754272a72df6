"""Datasets: sampling, the npz format round trip, and clear errors for bad files."""

from __future__ import annotations

import io

import numpy as np
import pytest

import cwbc
from cwbc import RobotSpec
from cwbc.learn.dataset import (
    BackboneDataset,
    check_same_robot,
    load_dataset,
    make_dataset,
    sample_actuation,
    save_dataset,
)

from ..conftest import TOL, make_spec


@pytest.mark.parametrize("method", ["lhs", "uniform"])
def test_sampling_inside_limits_and_seeded(spec, method):
    a = sample_actuation(spec, 200, np.random.default_rng(3), method)
    b = sample_actuation(spec, 200, np.random.default_rng(3), method)
    c = sample_actuation(spec, 200, np.random.default_rng(4), method)
    assert a.shape == (200, spec.nq)
    assert np.all(a >= spec.q_min) and np.all(a <= spec.q_max)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_lhs_is_stratified(spec):
    n = 50
    q = sample_actuation(spec, n, np.random.default_rng(0), "lhs")
    unit = (q - spec.q_min) / (spec.q_max - spec.q_min)
    for j in range(spec.nq):  # exactly one sample in each of the n bins of every coordinate
        assert sorted(np.floor(unit[:, j] * n).astype(int).tolist()) == list(range(n))


def test_nominal_dataset_roundtrip(tmp_path, spec):
    ds = make_dataset(spec, 20, seed=5, plant="nominal", points_per_segment=4)
    np.testing.assert_allclose(ds.backbone, cwbc.backbone(spec, ds.q, 4), atol=TOL["analytic_m"])
    path = tmp_path / "d.npz"
    save_dataset(path, ds)
    back = load_dataset(path, spec=spec)
    np.testing.assert_array_equal(back.q, ds.q)
    np.testing.assert_array_equal(back.backbone, ds.backbone)
    assert back.points_per_segment == 4 and back.spec == spec
    assert back.meta["plant"] == "nominal" and back.meta["seed"] == 5
    assert back.digest() == ds.digest()
    assert not list(tmp_path.glob(".*tmp"))  # atomic write left no temporary file


def test_cosserat_dataset_and_seed(tmp_path, spec):
    a = make_dataset(spec, 8, seed=1, plant="cosserat", points_per_segment=3)
    b = make_dataset(spec, 8, seed=1, plant="cosserat", points_per_segment=3)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_allclose(a.backbone, b.backbone, atol=1e-12)
    err = np.linalg.norm(a.backbone - cwbc.backbone(spec, a.q, 3), axis=-1)
    assert err.mean() > 5e-4  # the plant really differs from the kinematic model


def test_other_robot_roundtrip(tmp_path):
    spec = make_spec([0.06, 0.045], name="two")
    ds = make_dataset(spec, 6, seed=0, plant="nominal", points_per_segment=2)
    save_dataset(tmp_path / "two.npz", ds)
    back = load_dataset(tmp_path / "two.npz")
    assert back.spec == spec and back.q.shape == (6, 6) and back.backbone.shape == (6, 4, 3)


def _write(path, **arrays):
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())
    return path


def _good(spec, n=4, pps=2):
    q = np.zeros((n, spec.nq))
    return {"q": q, "backbone": cwbc.backbone(spec, q, pps), "points_per_segment": np.asarray(pps)}


def test_absent_robot_toml_means_default(tmp_path, spec):
    back = load_dataset(_write(tmp_path / "d.npz", **_good(spec)))
    assert back.spec == RobotSpec.default() and back.robot_toml is None


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda d: d.pop("backbone"), r"missing key\(s\) \['backbone'\]"),
        (lambda d: d.update(q=np.zeros((4, 8))), r"'q' must have shape \(N, 9\)"),
        (lambda d: d.update(q=np.zeros(9)), r"'q' must have shape \(N, 9\)"),
        (lambda d: d.update(backbone=np.zeros((4, 5, 3))), r"'backbone' must have shape \(N, 6, 3\)"),
        (lambda d: d.update(backbone=np.zeros((4, 6, 2))), r"'backbone' must have shape"),
        (lambda d: d.update(backbone=np.zeros((3, 6, 3))), "4 samples but 'backbone' has 3"),
        (lambda d: d.update(points_per_segment=np.asarray(0)), "points_per_segment"),
        (lambda d: d.update(points_per_segment=np.asarray(2.5)), "points_per_segment"),
        (lambda d: d["q"].__setitem__((2, 1), np.nan), r"'q' contains NaN or inf in 1 sample\(s\) \(first: sample 2\)"),
        (lambda d: d["backbone"].__setitem__((1, 0, 0), np.inf), "'backbone' contains NaN or inf"),
        (lambda d: d["q"].__setitem__((0, 0), 0.05), r"q\[0, 0\] \(dL_1\) = 0.05 m is outside the limits"),
        (lambda d: d.update(robot_toml=np.asarray("name = ")), "malformed TOML"),
        (lambda d: d.update(extra=np.zeros(2)), r"unknown key\(s\) \['extra'\]"),
        (lambda d: d.update(q=np.zeros((0, 9)), backbone=np.zeros((0, 6, 3))), "no samples"),
    ],
)
def test_bad_files_are_explained(tmp_path, spec, change, match):
    d = _good(spec)
    change(d)
    path = _write(tmp_path / "bad.npz", **d)
    with pytest.raises(ValueError, match=match):
        load_dataset(path)


def test_not_a_dataset(tmp_path):
    p = tmp_path / "x.npz"
    p.write_text("hello")
    with pytest.raises(ValueError, match="not a readable .npz"):
        load_dataset(p)
    with pytest.raises(ValueError, match="does not exist"):
        load_dataset(tmp_path / "missing.npz")


def test_different_robot_is_refused(tmp_path, spec):
    other = make_spec([0.05, 0.05, 0.05], name="other")  # same sizes, other limits
    ds = make_dataset(other, 4, seed=0, plant="nominal", points_per_segment=2)
    save_dataset(tmp_path / "o.npz", ds)
    with pytest.raises(ValueError, match=r"different robot \('other'\).*segments\[0\]\.dl_limits"):
        load_dataset(tmp_path / "o.npz", spec=spec)
    with pytest.raises(ValueError, match="2 segments instead of 3"):
        check_same_robot(spec, make_spec([0.05, 0.05]))
    # a different [plant] (the thing being learned) is not a different robot
    import dataclasses

    check_same_robot(spec, dataclasses.replace(spec, plant=dataclasses.replace(spec.plant, density=900.0)))


def test_dataset_constructor_validates(spec):
    with pytest.raises(ValueError, match="'backbone' must have shape"):
        BackboneDataset(np.zeros((2, 9)), np.zeros((2, 7, 3)), 2, spec)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"n": 0}, "n "), ({"plant": "rigid"}, "plant"), ({"seed": -1}, "seed"), ({"sampling": "sobol"}, "sampling")],
)
def test_make_dataset_errors(spec, kwargs, match):
    args = {"n": 3, "seed": 0, "plant": "nominal", **kwargs}
    with pytest.raises(ValueError, match=match):
        make_dataset(spec, **args)
