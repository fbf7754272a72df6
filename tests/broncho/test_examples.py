"""The bronchoscopy examples (examples/broncho_*.py) run and print what the documentation reads
from them."""

from __future__ import annotations

import json

import numpy as np

from cwbc.broncho.navigation import NavigationConfig, navigate_target
from cwbc.robot import RobotSpec

from .conftest import FAST


def test_route_fit_example_runs_and_reports_the_lingula_as_marginal():
    """examples/broncho_route_fit.py backs a README claim: the centreline fit reaches LB4 with a
    smallest clearance within a millimetre of zero (neither clearly free nor deep in the wall)."""
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, str(root / "examples" / "broncho_route_fit.py"), "LB4"],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    ).stdout
    last = [ln for ln in out.splitlines() if "smallest clearance along the route" in ln]
    assert len(last) == 1
    worst_mm = float(last[0].split("route ")[1].split(" mm")[0])
    assert -1.0 < worst_mm < 1.0
    # every fitted body along the way was reported, tip positions increasing
    tips = [float(ln.split("tip at")[1].split("mm")[0]) for ln in out.splitlines() if ln.startswith("  tip at")]
    assert len(tips) > 40 and tips == sorted(tips)


def test_mismatch_example_predicts_a_logged_cosserat_trials_steps(airway, tmp_path):
    """examples/broncho_mismatch.py backs a README claim (one step of the rod's tip motion is
    predicted well by the model's Jacobian); its ``predict`` part on a short logged trial."""
    import pathlib
    import subprocess
    import sys

    r = navigate_target(
        airway, RobotSpec.default(), "RB1", "assisted", config=NavigationConfig(**FAST, plant="cosserat"), seed=0
    )
    np.savez(tmp_path / "RB1.npz", **r.log)
    root = pathlib.Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, str(root / "examples" / "broncho_mismatch.py"), "predict", str(tmp_path / "RB1.npz")],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    ).stdout
    line = [ln for ln in out.splitlines() if "kinematic Jacobian" in ln]
    assert len(line) == 1 and "learned" not in out
    moved = float(out.split("tip moved ")[1].split(" mm")[0])
    err = float(line[0].split("error ")[1].split(" mm")[0])
    assert moved > 0 and 0 <= err < 0.5 * moved


def test_contacts_example_names_the_body_part_and_branch_of_each_contact(airway, tmp_path):
    """examples/broncho_contacts.py backs the README's reading of the joystick baseline: a made-up
    log on the trachea's axis with the tip pushed into the wall at one step and a distal-segment
    point at another is counted as one tip and one segment-3 contact, both in the trachea."""
    import pathlib
    import subprocess
    import sys

    from cwbc.broncho.airway import save_phantom

    save_phantom(airway, tmp_path / "phantom.json")
    tr = airway.branch("trachea")
    a, d = tr.points[0], tr.direction
    side = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    n, m = 12, 30
    X = np.repeat((a + np.outer(np.linspace(0.01, 0.1, m), d))[None], n, axis=0)
    out = 2.0 * float(tr.radius.max())
    X[3:5, -1] += out * side  # the tip in the wall at steps 3-4
    X[8, 25] += out * side  # a distal-segment point (segment 3 of 3) at step 8
    on = np.zeros(n, bool)
    on[[3, 4, 8]] = True
    clearance = np.where(np.arange(n) < 3, 5e-4, 2.5e-3)  # 3 of 12 steps within 1 mm, all within 3 mm
    np.savez(
        tmp_path / "RB1.npz",
        backbone=X,
        in_contact=on,
        body_radius=np.asarray(0.002),
        t=np.arange(n) * 0.1,
        clearance=clearance,
    )
    (tmp_path / "summary.json").write_text(json.dumps({"targets": [{"name": "RB1", "reached": True}]}))
    root = pathlib.Path(__file__).resolve().parents[2]
    res = subprocess.run(
        [sys.executable, str(root / "examples" / "broncho_contacts.py"), str(tmp_path), "--near", "1,3"],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout
    assert "over the 1 targets every run reached" in res and "1 mm 25.0 %, 3 mm 100.0 %" in res
    assert "2 contacts in 1 trials" in res
    assert "segment 3 1 (50 %)" in res and "tip 1 (50 %)" in res
    assert "tip in: trachea 2" in res and "RB1 trachea 0.3 s" in res


def test_joystick_variants_example_reports_each_variant():
    """examples/broncho_joystick_variants.py backs the README's line that a stronger or faster
    joystick operator does not reach more targets; a 2 s run prints one line per variant."""
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [
            sys.executable,
            str(root / "examples" / "broncho_joystick_variants.py"),
            "--targets",
            "RB1",
            "--time-limit",
            "2",
            "--jobs",
            "1",
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    ).stdout
    lines = [ln for ln in out.splitlines() if ": reached " in ln]
    assert [ln.split(":")[0] for ln in lines] == [
        "default",
        "steer gain 2.0",
        "camera 0.1 s",
        "both",
        "insertion 8 mm/s",
        "all segments bent (the earlier body)",
    ]
    assert all("reached 0/1 (none)" in ln for ln in lines)  # 2 s: still in the trachea


def test_broncho_examples_refuse_bad_arguments_with_a_message(tmp_path):
    """The two examples name the bad argument instead of a traceback."""
    import pathlib
    import subprocess
    import sys

    ex = pathlib.Path(__file__).resolve().parents[2] / "examples"
    cases = [
        (["broncho_contacts.py", str(tmp_path), "--near", "1,x"], "--near must be comma-separated"),
        (["broncho_contacts.py", str(tmp_path), "--near", "0"], "--near distances must be > 0"),
        (["broncho_contacts.py", str(tmp_path / "none")], "phantom.json"),
        (["broncho_joystick_variants.py", "--targets", "RB99"], "--targets: unknown RB99"),
    ]
    for args, msg in cases:
        r = subprocess.run([sys.executable, str(ex / args[0]), *args[1:]], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)


def test_stalls_example_reports_where_a_trial_that_did_not_arrive_stopped(airway, tmp_path):
    """examples/broncho_stalls.py backs the stall classification of the unseen airways: on a short
    logged run (not reached) it prints one row, with the branch of the route the tip got to, what
    held the insertion (every column filled from the new log keys) and the final branch."""
    import pathlib
    import subprocess
    import sys

    from cwbc.broncho.navigation import run_navigation

    run_navigation(
        airway, RobotSpec.default(), tmp_path, targets="RB1", config=NavigationConfig(**FAST), figures=False, gif=False
    )
    root = pathlib.Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, str(root / "examples" / "broncho_stalls.py"), str(tmp_path)],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    ).stdout
    rows = [ln for ln in out.splitlines() if ln.startswith("| nominal | RB1 |")]
    assert len(rows) == 1
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[2].startswith("trachea +") and "?" not in rows[0]
    assert cells[-1] == "trachea"
