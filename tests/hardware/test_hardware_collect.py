"""`cwbc collect-dataset` (library part) against the in-process emulator: the kept samples are the
plant's shape at the measured actuation, the excitation respects the limits, margin and rate
limit, and every bad input of the issue is refused or ends with what was collected kept."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from cwbc import RobotSpec, backbone
from cwbc.hardware.collect import CollectConfig, Excitation, collect_on_port
from cwbc.hardware.emulator import EmulatorConfig, RobotEmulator
from cwbc.hardware.host import EXIT_CODES, shape_resampler
from cwbc.hardware.link import RobotClock
from cwbc.learn import load_dataset

SPEC = RobotSpec.default()
PPS = 4


def collect(tmp_path, emu_cfg, duration=3.0, spec=SPEC, stop_emulator_after=None, **cfg):
    cfg.setdefault("stale_s", 0.5)  # a shared, loaded machine: see test_hardware_driver.run
    cfg.setdefault("max_rate", 0.05)
    emu = RobotEmulator(spec, emu_cfg).start()
    timer = None
    if stop_emulator_after is not None:  # the port closes mid-collection
        timer = threading.Timer(stop_emulator_after, emu.stop)
        timer.start()
    out = tmp_path / "robot.npz"
    try:
        res = collect_on_port(
            emu.port, spec, CollectConfig(duration_s=duration, **cfg), out, log_path=tmp_path / "c.jsonl"
        )
    finally:
        if timer is not None:
            timer.join()
        emu.stop()
    return res, emu, out


def test_kept_samples_pair_each_shape_with_the_actuation_it_was_measured_at(tmp_path):
    res, emu, out = collect(tmp_path, EmulatorConfig(shape_hz=30, points_per_segment=PPS, lag_s=0.02), duration=4.0)
    assert res.stop_reason == "COMPLETED" and res.exit_code == 0, res.message
    ds = load_dataset(out, SPEC)  # the format cwbc train-residual reads
    assert ds.points_per_segment == PPS and ds.n == res.n_kept >= 10
    # the nominal plant's SHAPE is the kinematic backbone of the actuator position at its robot
    # time: paired right, the kept samples agree with the model to the wire's resolution (1 um)
    err = np.linalg.norm(backbone(SPEC, ds.q, PPS) - ds.backbone, axis=-1)
    assert err.max() < 2e-5
    meta = ds.meta
    assert meta["complete"] is True and meta["firmware"] == "cwbc-emulator" and meta["kept"] == ds.n
    assert meta["dropped"]["moving"] > 0  # frames taken while moving are not kept
    assert meta["kept"] + sum(meta["dropped"].values()) <= meta["shape_frames"]
    assert set(meta["coverage"]) == set(SPEC.q_labels())
    assert all(0 < c["span"] <= 1 for c in meta["coverage"].values())
    assert 3.5 < meta["duration_s"] < 5.0 and "provenance" in meta
    # every SET was inside the limits minus the margin (after the first move into the box), and
    # no entry moved faster than the rate limit
    sets = np.array(emu.received_sets)
    rng = SPEC.q_max - SPEC.q_min
    assert np.all(sets >= SPEC.q_min + 0.05 * rng - 1e-9) and np.all(sets <= SPEC.q_max - 0.05 * rng + 1e-9)
    assert np.abs(np.diff(sets, axis=0)).max() <= 0.05 / 50 + 1e-9


def test_collection_pairs_shapes_across_the_robot_clock_wrap(tmp_path):
    """The robot's t_ms is a 32-bit millisecond counter; started 1.5 s before it wraps, the
    collection keeps pairing SHAPE frames with the actuation at their robot time, and keeps as
    many steady samples as a run without the wrap (compared side by side: with raw t_ms the
    settle window spans the wrap and 55 % of the samples were dropped as moving)."""
    kept = {}
    for start in (0, 2**32 - 1500):
        emu_cfg = EmulatorConfig(shape_hz=30, points_per_segment=PPS, lag_s=0.02, clock_start_ms=start)
        (tmp_path / str(start)).mkdir()
        res, _, out = collect(tmp_path / str(start), emu_cfg, duration=4.0)
        assert res.stop_reason == "COMPLETED" and res.exit_code == 0, res.message
        ds = load_dataset(out, SPEC)
        err = np.linalg.norm(backbone(SPEC, ds.q, PPS) - ds.backbone, axis=-1)
        # paired right on both sides of the wrap (a frame paired across it would be millimetres
        # off); the bound on the worst sample leaves room for a loaded machine's scheduling
        assert np.median(err) < 2e-5 and err.max() < 5e-4
        kept[start] = ds.meta["kept"]
    assert kept[0] >= 10 and kept[2**32 - 1500] >= 0.75 * kept[0], kept


def test_the_robot_clock_unwraps_32_bit_time_and_passes_resets_and_reordering():
    clock = RobotClock()
    wrap = 2**32
    assert [clock.extend(t) for t in (wrap - 20, wrap - 10, 5, 15)] == [wrap - 20, wrap - 10, wrap + 5, wrap + 15]
    assert clock.extend(wrap - 5) == wrap - 5  # a late frame from before the wrap keeps its time
    assert clock.extend(12) == wrap + 12  # a small step back (reordered SHAPE/STATE) is no wrap
    assert clock.extend(25) == wrap + 25
    with pytest.raises(ValueError, match="clock_start_ms"):
        EmulatorConfig(clock_start_ms=wrap)


def test_the_excitation_keeps_below_the_rate_limit_and_dwells():
    """Half-cosine moves at most 0.9 max_rate fast (the guard never clips them), then a dwell."""
    cfg = CollectConfig(duration_s=10, settle_s=0.1, dwell_s=0.4, steady_tol=5e-5)
    exc = Excitation(SPEC, cfg, SPEC.zero())
    t = np.arange(0, 10, 0.02)
    sp = np.array([exc.setpoint(x) for x in t])
    assert exc.waypoints >= 3
    speed = np.abs(np.diff(sp, axis=0)) / 0.02
    assert speed.max() <= 0.9 * cfg.max_rate * 1.001  # the guard's rate limit never has to act
    still = np.all(speed < 1e-9, axis=1)
    assert still.mean() > 0.2  # it dwells


def test_a_robot_without_a_shape_sensor_is_refused_before_anything_moves(tmp_path):
    res, emu, out = collect(tmp_path, EmulatorConfig(shape_hz=0), duration=2.0)
    assert res.stop_reason == "HANDSHAKE" and res.exit_code == EXIT_CODES["HANDSHAKE"] == 3
    assert "no SHAPE frame within 2 s" in res.message and "shape sensor" in res.message
    assert emu.counters["rx_set"] == 0 and not out.exists()


def test_shape_frames_that_do_not_fit_the_robot_are_refused(tmp_path):
    # the sensor's sampling is given (4 points per segment on the robot, 5 expected)
    res, emu, out = collect(tmp_path, EmulatorConfig(shape_hz=30, points_per_segment=PPS), points_per_segment=5)
    assert res.stop_reason == "HANDSHAKE" and res.exit_code == 3
    assert "4 points per segment" in res.message and not out.exists()
    assert emu.counters["rx_set"] == 0
    # a count that is no whole number of points per segment (e.g. the base included)
    with pytest.raises(ValueError, match="13 points.*3 segments"):
        shape_resampler(13, SPEC, None)
    assert shape_resampler(12, SPEC, None) == (4, 1) and shape_resampler(12, SPEC, 2) == (4, 2)


def test_a_port_that_closes_mid_collection_keeps_what_was_collected(tmp_path):
    res, emu, out = collect(
        tmp_path, EmulatorConfig(shape_hz=30, points_per_segment=PPS), duration=20.0, stop_emulator_after=3.0
    )
    assert res.stop_reason in ("LINK", "STALE") and res.exit_code in (8, 4), res.message
    ds = load_dataset(out, SPEC)
    assert ds.n == res.n_kept > 0 and ds.meta["complete"] is False and ds.meta["stop_reason"] == res.stop_reason
    assert ds.meta["duration_s"] < 10


def test_a_fault_ends_the_collection_with_the_samples_marked_incomplete(tmp_path):
    res, emu, out = collect(
        tmp_path, EmulatorConfig(shape_hz=30, points_per_segment=PPS, fault_after_s=2.5), duration=20.0
    )
    assert res.stop_reason == "FAULT" and res.exit_code == 6
    ds = load_dataset(out, SPEC)
    assert ds.meta["complete"] is False and ds.n > 0
    log = [json.loads(line) for line in open(tmp_path / "c.jsonl", encoding="utf-8")]
    assert log[-1]["event"] == "end" and log[-1]["stop_reason"] == "FAULT"


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="margin"):
        CollectConfig(margin=0.6)
    with pytest.raises(ValueError, match="dwell_s"):
        CollectConfig(dwell_s=0.05, settle_s=0.1)
    with pytest.raises(ValueError, match="duration_s"):
        CollectConfig(duration_s=0)
