"""End to end through the command line: `cwbc emulate-robot` on a pty, `cwbc run-robot` with the
MPPI controller tracking a circle, `cwbc replay`; the tip error against the simulation of the
same controller on the same reference; exit codes of the fault paths; Ctrl-C."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cwbc import RobotSpec

ROOT = Path(__file__).resolve().parents[2]
CWBC = [sys.executable, "-m", "cwbc_cli.main"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


class Emulator:
    """`cwbc emulate-robot` in a subprocess; .port is read from its first stdout line."""

    def __init__(self, *args, duration=40):
        self.proc = subprocess.Popen(
            CWBC + ["emulate-robot", "--duration", str(duration), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=ROOT,
            env=ENV,
        )
        ready, _, _ = select.select([self.proc.stdout], [], [], 20)
        assert ready, "emulator printed no PORT line within 20 s"
        line = self.proc.stdout.readline().decode().strip()
        assert line.startswith("PORT "), line
        self.port = line.split(" ", 1)[1]

    def close(self):
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


def run_robot(port, *args, timeout=90):
    return subprocess.run(
        CWBC + ["run-robot", "--port", port, "--json", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=timeout,
    )


def test_mppi_tracks_a_circle_through_the_emulator_like_in_simulation(tmp_path):
    from cwbc.control import MPPI, MPPIConfig
    from cwbc.hardware.runner import make_run_reference
    from cwbc.sim import SimConfig, run_trial
    from cwbc.sim.scenarios import TrialSetup

    duration, rate = 4.0, 100.0
    emu = Emulator("--link", "pty", "--lag-ms", "0")
    try:
        log = tmp_path / "run.jsonl"
        res = run_robot(
            emu.port,
            "--scenario",
            "circle",
            "--seed",
            "0",
            "--duration",
            str(duration),
            "--rate",
            str(rate),
            "--log",
            str(log),
            "--max-rate",
            "0.05",
            "--stale-ms",
            "500",
        )  # shared machine, see driver tests
    finally:
        emu.close()
    assert res.returncode == 0, res.stderr
    hw = json.loads(res.stdout)
    assert hw["stop_reason"] == "COMPLETED"
    # MPPI at the paper's K = 1000, T = 10 keeps the rate; 20 % slack for a loaded machine
    # (89.9 of 100 Hz was seen with two other jobs on the 2 cores): the speed itself is the
    # benchmark's, benchmarks/bench_hardware.py
    assert hw["loop_rate_hz"] >= 0.8 * rate
    assert hw["link"]["rx_bad"] == 0

    spec = RobotSpec.default()
    ref = make_run_reference("circle", seed=0, duration=duration)
    ctrl = MPPI(spec, config=MPPIConfig(dt=1 / rate))
    sim = run_trial(
        spec,
        TrialSetup(scenario="circle", reference=ref, q0=np.zeros(spec.nq), duration=duration),
        ctrl,
        config=SimConfig(dt=1 / rate, check_reachability=False),
    ).metrics
    sim_ss_mm = sim["tip_ss_mean_m"] * 1e3
    # steady state: the same controller through the wire tracks like the simulation (the
    # emulator adds up to one telemetry period of measurement delay, 5 ms ~ 0.16 mm here)
    assert hw["tip_ss_mean_mm"] <= 2 * sim_ss_mm + 0.2, (hw["tip_ss_mean_mm"], sim_ss_mm)
    # no gross excursion (a late cycle on a loaded machine costs a fraction of a millimetre)
    assert hw["tip_ss_max_mm"] <= 3.0

    out = tmp_path / "figs"
    rep = subprocess.run(
        CWBC + ["replay", str(log), "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=60,
    )
    assert rep.returncode == 0, rep.stderr
    stats = json.loads(rep.stdout)
    assert stats["sets_outside_limits"] == 0 and stats["complete"]
    assert stats["max_set_step_m"] <= 0.05 / rate + 1e-12
    assert stats["tip_ss_mean_mm"] == pytest.approx(hw["tip_ss_mean_mm"])
    assert all(Path(f).exists() for f in stats["figures"]) and len(stats["figures"]) == 4


@pytest.mark.parametrize(
    "emu_args, code, words",
    [
        (["--n-actuators", "6"], 3, "6 actuators"),
        (["--freeze-after", "0.8"], 4, "stale"),
        (["--fault-after", "0.8"], 6, "FAULT INJECTED"),
    ],
    ids=["wrong-actuator-count", "telemetry-stops", "fault"],
)
def test_fault_exit_codes_through_the_cli(tmp_path, emu_args, code, words):
    emu = Emulator("--link", "socket://127.0.0.1:0", *emu_args)
    try:
        res = run_robot(
            emu.port,
            "--controller",
            "python:tests.hardware.test_hardware_driver:make_dls",
            "--duration",
            "5",
            "--log",
            str(tmp_path / "r.jsonl"),
            timeout=60,
        )
    finally:
        emu.close()
    assert res.returncode == code, res.stderr
    assert words in res.stderr and "STOP sent" in res.stderr
    summary = json.loads((tmp_path / "r.jsonl.summary.json").read_text())
    assert summary["stop_reason"] and summary["provenance"]["packages"]["numpy"] == np.__version__  # names its code


def test_ctrl_c_stops_the_robot_and_exits_130(tmp_path):
    emu = Emulator("--link", "pty")
    log = tmp_path / "r.jsonl"
    try:
        proc = subprocess.Popen(
            CWBC + ["run-robot", "--port", emu.port, "--controller", "hold", "--duration", "30", "--log", str(log)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=ROOT,
            env=ENV,
        )
        end = time.monotonic() + 20
        while time.monotonic() < end and not (log.exists() and '"event":"start"' in log.read_text()):
            time.sleep(0.05)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        emu.close()
    assert proc.returncode == 130, err
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    assert any(r.get("tx", "").startswith("STOP") for r in recs)
    assert [r["reason"] for r in recs if r.get("event") == "stop"] == ["INTERRUPTED"]
    assert b"interrupted" in err


def test_csv_reference_and_usage_errors(tmp_path):
    csv = tmp_path / "ref.csv"
    t = np.linspace(0, 1.0, 21)
    csv.write_text("t,x,y,z\n" + "".join(f"{a},{0.01 * a},0.0,{0.149 - 0.005 * a}\n" for a in t))
    emu = Emulator("--link", "socket://127.0.0.1:0")
    try:
        res = run_robot(
            emu.port,
            "--reference",
            str(csv),
            "--controller",
            "python:tests.hardware.test_hardware_driver:make_dls",
            "--log",
            str(tmp_path / "r.jsonl"),
            "--stale-ms",
            "500",
            timeout=60,
        )
        assert res.returncode == 0, res.stderr
        s = json.loads(res.stdout)
        assert s["cycles"] >= 80 and s["tip_mean_mm"] < 1.0
        bad = run_robot(emu.port, "--controller", "no-such-controller", timeout=60)
        assert bad.returncode == 2 and "controller must be one of" in bad.stderr
        both = run_robot(emu.port, "--reference", str(csv), "--scenario", "circle", timeout=60)
        assert both.returncode == 2
    finally:
        emu.close()


def _cli(*args, timeout=300):
    return subprocess.run(CWBC + list(args), capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=timeout)


@pytest.mark.slow
def test_shape_sensor_to_whole_body_control_on_the_cosserat_emulator(tmp_path):
    """The how-to's four commands: emulate-robot (Cosserat, SHAPE at 30 Hz) -> collect-dataset ->
    train-residual --quick -> run-robot --model --shape-reference --shape-feedback.  The learned
    model is slow to plan with until the fast hybrid lands, so the run is at 2 Hz with a long
    stale period; what is checked is the workflow: every file, the refusal-free run, the log."""
    emu = Emulator(
        "--plant", "cosserat", "--shape-hz", "30", "--points-per-segment", "4", "--watchdog-ms", "3000", duration=240
    )
    try:
        data = tmp_path / "robot.npz"
        r = _cli(
            "collect-dataset",
            "--port",
            emu.port,
            "--duration",
            "12",
            "--out",
            str(data),
            "--max-rate",
            "0.05",
            "--quiet",
        )
        assert r.returncode == 0, r.stdout + r.stderr
        ds = np.load(data)
        meta = json.loads(str(ds["meta_json"]))
        assert meta["complete"] and meta["kept"] == ds["q"].shape[0] >= 30 and int(ds["points_per_segment"]) == 4
        model = tmp_path / "model"
        r = _cli("train-residual", "--data", str(data), "--out", str(model), "--quick")
        assert r.returncode == 0, r.stdout + r.stderr
        shape = tmp_path / "shape.csv"
        pts = ds["backbone"][ds["q"].shape[0] // 2]  # a measured, hence reachable, shape
        shape.write_text("x,y,z\n" + "\n".join(",".join(f"{v:.6f}" for v in p) for p in pts) + "\n")
        log = tmp_path / "run.jsonl"
        res = run_robot(
            emu.port,
            "--model",
            str(model),
            "--shape-reference",
            str(shape),
            "--shape-feedback",
            "--duration",
            "4",
            "--rate",
            "2",
            "--stale-ms",
            "2000",
            "--controller-option",
            "points_per_segment=4",
            "--controller-option",
            "samples=50",
            "--log",
            str(log),
            timeout=240,
        )
        assert res.returncode == 0, res.stdout + res.stderr
        s = json.loads(res.stdout)
        assert s["stop_reason"] == "COMPLETED" and s["cycles"] >= 4 and s["shape_observed"] >= 2
        assert "shape_err_final_mm" in s and "shape_tip_final_mm" in s
        header = json.loads(log.read_text().splitlines()[0])
        assert header["model"]["path"] == str(model) and header["points_per_segment"] == 4
    finally:
        emu.close()


def test_collect_dataset_and_a_bad_shape_file_through_the_command_line(tmp_path):
    """The default-run check of the same commands: a short collection on the nominal emulator and
    the refusals, each a clear message and nothing sent."""
    emu = Emulator("--shape-hz", "30", "--points-per-segment", "4", "--lag-ms", "0")
    try:
        data = tmp_path / "robot.npz"
        r = _cli(
            "collect-dataset",
            "--port",
            emu.port,
            "--duration",
            "3",
            "--out",
            str(data),
            "--max-rate",
            "0.05",
            "--stale-ms",
            "1500",
            "--quiet",
        )
        assert r.returncode == 0, r.stdout + r.stderr
        assert "samples kept" in r.stdout and data.exists()
        with np.load(data) as z:  # the stale period reaches the collection's recorded settings
            assert json.loads(str(z["meta_json"]))["config"]["stale_s"] == 1.5
        bad = tmp_path / "shape.csv"
        bad.write_text("x,y,z\n0,0,0.01\n")
        res = run_robot(emu.port, "--shape-reference", str(bad), "--duration", "1")
        assert res.returncode == 2 and "1 point rows" in res.stderr and "30 backbone points" in res.stderr
    finally:
        emu.close()
    none = Emulator("--lag-ms", "0")  # no shape sensor
    try:
        r = _cli("collect-dataset", "--port", none.port, "--duration", "3", "--out", str(tmp_path / "x.npz"), "--quiet")
        assert r.returncode == 3 and "no SHAPE frame within 2 s" in r.stderr and not (tmp_path / "x.npz").exists()
    finally:
        none.close()


def test_ctrl_c_during_a_collection_keeps_what_was_collected(tmp_path):
    emu = Emulator("--shape-hz", "30", "--points-per-segment", "4", "--lag-ms", "0")
    data, log = tmp_path / "robot.npz", tmp_path / "robot.jsonl"
    try:
        proc = subprocess.Popen(
            CWBC
            + [
                "collect-dataset",
                "--port",
                emu.port,
                "--duration",
                "60",
                "--out",
                str(data),
                "--quiet",
                "--max-rate",
                "0.05",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=ROOT,
            env=ENV,
        )
        end = time.monotonic() + 30
        # wait until the first sample is kept (the progress of the log: a SET after a dwell)
        while time.monotonic() < end and not (log.exists() and log.read_text().count('"tx":"SET') > 60):
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=180)  # writing imports torch: slow on a loaded machine
    finally:
        emu.close()
    assert proc.returncode == 130, err
    ds = np.load(data)
    meta = json.loads(str(ds["meta_json"]))
    assert meta["complete"] is False and meta["stop_reason"] == "INTERRUPTED" and meta["kept"] == ds["q"].shape[0] > 0
    assert b"INCOMPLETE" in out
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    assert [r["reason"] for r in recs if r.get("event") == "stop"] == ["INTERRUPTED"]
