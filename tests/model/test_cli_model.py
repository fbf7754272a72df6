"""`cwbc model`, `cwbc demo`, `cwbc bench model` through click's runner."""

from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner

import cwbc
from cwbc_cli.main import cli


def run(*args):
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def test_help_everywhere():
    for args in ([], ["model"], ["bench"], ["bench", "model"], ["demo"]):
        res = run(*args, "--help")
        assert res.exit_code == 0, res.output
        assert "Usage" in res.output
    assert "Examples" in run("model", "--help").output


def test_model_json_matches_library(spec):
    q = "0.01,0.005,0,0,0,0.004,-0.01,-0.003,0.002"
    res = run("model", "--q", q, "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    qv = np.array([float(v) for v in q.split(",")])
    np.testing.assert_allclose(data["backbone"], cwbc.backbone(spec, qv), atol=1e-15)
    np.testing.assert_allclose(data["tip"], cwbc.tip(spec, qv), atol=1e-15)


def test_model_table_and_png(tmp_path):
    png = tmp_path / "shape.png"
    res = run("model", "--q", "0,0.01,0,0,0,0,0,0,0", "--png", str(png))
    assert res.exit_code == 0, res.output
    assert "tip" in res.output and "(mm)" in res.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_model_bad_q_is_a_clear_error():
    res = run("model", "--q", "0,1")
    assert res.exit_code == 2 and "expected 9" in res.output
    res = run("model", "--q", "0,0.1,0,0,0,0,0,0,0")
    assert res.exit_code == 2 and "c1_1" in res.output and "[-0.015, 0.015]" in res.output
    res = run("model", "--q", "0,abc,0,0,0,0,0,0,0")
    assert res.exit_code == 2 and "numbers" in res.output
    res = run("model", "--q", "0,nan,0,0,0,0,0,0,0")
    assert res.exit_code == 2 and "NaN" in res.output
    res = run("model", "--q", "0,0.1,0,0,0,0,0,0,0", "--allow-outside-limits", "--json")
    assert res.exit_code == 0


def test_model_with_robot_file(tmp_path):
    path = tmp_path / "one.toml"
    path.write_text("[[segments]]\nl0 = 0.1\nd = 0.01\n")
    res = run("model", "--robot", str(path), "--q", "0,0,0", "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["tip"] == [0.0, 0.0, 0.1]
    bad = tmp_path / "bad.toml"
    bad.write_text("[[segments]]\nl0 = -0.1\nd = 0.01\n")
    res = run("model", "--robot", str(bad))
    assert res.exit_code == 2 and "l0" in res.output


def test_demo_writes_results(tmp_path):
    res = run("demo", "--out", str(tmp_path / "demo"))
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "demo" / "model_demo.json").read_text())
    assert len(data["configurations"]) >= 5
    for row in data["configurations"]:
        assert row["ode_vs_closed_form_max_m"] < 1e-6
        assert row["jacobian_central_vs_exact_rel"] < 1e-6
    assert (tmp_path / "demo" / "shapes.png").stat().st_size > 10_000
    assert cwbc.RobotSpec.from_toml(tmp_path / "demo" / "robot.toml") == cwbc.RobotSpec.default()


def test_bench_model_runs(tmp_path):
    out = tmp_path / "b.json"
    res = run("bench", "model", "--repeats", "3", "--json", str(out))
    assert res.exit_code == 0, res.output
    rows = json.loads(out.read_text())
    assert {r["batch"] for r in rows} >= {1, 1000, 10000}
    assert all(r["median_ms"] > 0 for r in rows)
