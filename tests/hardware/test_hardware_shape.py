"""Whole-body control on the robot: the shape reference file, whole-shape feedback against the
tip-only correction on the Cosserat emulator, what the log says was asked, and the refusals
(a shape file of the wrong size, a model for another robot, no shape sensor)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cwbc import RobotSpec
from cwbc.hardware.controllers import load_model, make_controller
from cwbc.hardware.emulator import EmulatorConfig, RobotEmulator
from cwbc.hardware.runner import RunConfig, run_on_port, run_session
from cwbc.hardware.shape_task import load_shape_reference, reach_bound
from cwbc.plant import CosseratPlant

from ..conftest import make_spec

SPEC = RobotSpec.default()
PPS = 4


def write_shape(path, pts, header="x,y,z"):
    lines = [header] + [",".join(f"{v:.6f}" for v in p) for p in pts]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_shape_reference_file_is_read_and_every_bad_row_is_named(tmp_path):
    pts = CosseratPlant(SPEC, points_per_segment=PPS).equilibrium(np.full(9, 0.004))
    good = write_shape(tmp_path / "s.csv", pts)
    assert np.allclose(load_shape_reference(good, SPEC, PPS), pts, atol=1e-6)
    with pytest.raises(ValueError, match="11 point rows.*12 backbone points"):
        load_shape_reference(write_shape(tmp_path / "short.csv", pts[:-1]), SPEC, PPS)
    with pytest.raises(ValueError, match="header x,y,z"):
        load_shape_reference(write_shape(tmp_path / "h.csv", pts, header="t,x,y,z"), SPEC, PPS)
    bad = pts.copy()
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match=r"row 5 \(line 6\) holds NaN"):
        load_shape_reference(write_shape(tmp_path / "nan.csv", bad), SPEC, PPS)
    far = pts.copy()
    far[2] = [0.0, 0.0, 0.1]  # point 3 is at most 3/4 of the first segment's 0.08 m away
    with pytest.raises(ValueError, match="row 3 .* outside the workspace"):
        load_shape_reference(write_shape(tmp_path / "far.csv", far), SPEC, PPS)
    mm = write_shape(tmp_path / "mm.csv", pts * 1000)  # millimetres by mistake
    with pytest.raises(ValueError, match="row 1 .*are the units metres"):
        load_shape_reference(mm, SPEC, PPS)
    # the bound is the arc length at full extension: the straight, fully extended robot is on it
    straight = np.zeros((12, 3))
    straight[:, 2] = reach_bound(SPEC, PPS)
    assert np.allclose(load_shape_reference(write_shape(tmp_path / "st.csv", straight), SPEC, PPS), straight)


def test_a_model_for_another_robot_and_a_controller_without_a_model_are_refused(tmp_path):
    from cwbc.learn import HybridModel

    other = make_spec([0.06, 0.045, 0.03], name="other")
    HybridModel(other, points_per_segment=PPS).save(tmp_path / "model.pt")
    with pytest.raises(ValueError, match="another robot"):
        load_model(tmp_path, SPEC)
    # through the session: refused before the port is opened
    with pytest.raises(ValueError, match="another robot"):
        run_session("/dev/does-not-exist", SPEC, "mppi", None, RunConfig(duration_s=1), model_path=tmp_path)
    with pytest.raises(ValueError, match="cannot plan with whole-shape feedback.*tip-feedback"):
        make_controller("pd", SPEC, 0.02, shape_feedback=True)
    with pytest.raises(ValueError, match="shape_feedback.*ShapeSensing"):
        emu = RobotEmulator(SPEC, EmulatorConfig()).start()
        try:
            run_on_port(
                emu.port,
                SPEC,
                make_controller("pd", SPEC, 0.02),
                lambda t: np.zeros(np.shape(t) + (3,)),
                RunConfig(duration_s=1, shape_feedback=True),
            )
        finally:
            emu.stop()


def test_shape_feedback_without_a_shape_sensor_is_refused(tmp_path):
    emu = RobotEmulator(SPEC, EmulatorConfig(shape_hz=0)).start()
    try:
        ctrl = make_controller("mppi", SPEC, 0.02, {"samples": 50}, shape_feedback=True)
        ref = lambda t: np.broadcast_to([0.0, 0.0, 0.15], np.shape(t) + (3,))  # noqa: E731
        res = run_on_port(emu.port, SPEC, ctrl, ref, RunConfig(rate_hz=50, duration_s=1.0, shape_feedback=True))
    finally:
        emu.stop()
    assert res.stop_reason == "HANDSHAKE" and "no SHAPE frame" in res.message
    assert emu.counters["rx_set"] == 0


def test_whole_shape_feedback_holds_the_measured_shape_that_tip_feedback_cannot(tmp_path):
    """A reachable whole-body shape of the Cosserat emulator (its equilibrium at some actuation):
    with the kinematic model and the tip-only correction the tip gets there but the body does
    not; the whole-shape feedback corrects every point and holds the measured shape."""
    q_star = np.array([0.01, 0.006, -0.004, -0.01, -0.006, 0.004, 0.005, 0.008, 0.002])
    shape = CosseratPlant(SPEC, points_per_segment=PPS).equilibrium(q_star)
    csv = write_shape(tmp_path / "shape.csv", shape)
    out = {}
    for mode in ("tip", "shape"):
        emu = RobotEmulator(
            SPEC, EmulatorConfig(plant="cosserat", shape_hz=30, points_per_segment=PPS, watchdog_s=2.0)
        ).start()
        log = tmp_path / f"{mode}.jsonl"
        try:
            cfg = RunConfig(
                rate_hz=50,
                duration_s=5.0,
                settle_s=3.5,
                stale_s=1.5,  # the emulator shares this process (GIL) and a loaded core: no timing here
                max_rate=0.05,
                shape_feedback=mode == "shape",
                tip_feedback=mode == "tip",
            )
            res, _ = run_session(
                emu.port,
                SPEC,
                "mppi",
                None,
                cfg,
                log_path=log,
                controller_options={"samples": 200, "points_per_segment": PPS},
                shape_reference_path=csv,
            )
        finally:
            emu.stop()
        assert res.stop_reason == "COMPLETED", res.message
        out[mode] = res.stats
        recs = [json.loads(line) for line in open(log, encoding="utf-8")]
        cyc = [r for r in recs if r.get("event") == "cycle"]
        sets = [r["tx"] for r in recs if r.get("tx", "").startswith("SET")]
        # every cycle names the SET it sent and the task as given (not the corrected reference)
        assert [int(s.split(",")[1]) for s in sets] == [r["set_seq"] for r in cyc]
        assert np.allclose(cyc[-1]["ref"], shape[-1], atol=1e-6)  # the file has 1 um resolution
        assert np.allclose(cyc[-1]["shape_ref"], shape, atol=1e-6)
        scored = [r for r in cyc if "shape_err_mm" in r]
        assert len(scored) > 30 and all("shape_tip_err_mm" in r for r in cyc if r.get("shape_fresh"))
        assert res.stats["shape_err_final_mm"] == pytest.approx(scored[-1]["shape_err_mm"], abs=1e-3)
    assert out["shape"]["shape_observed"] > 30
    assert out["shape"]["shape_err_ss_mean_mm"] < 0.5 and out["shape"]["shape_tip_final_mm"] < 0.5
    assert out["shape"]["shape_err_ss_mean_mm"] < 0.5 * out["tip"]["shape_err_ss_mean_mm"]
