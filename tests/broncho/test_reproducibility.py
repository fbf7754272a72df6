"""A navigation trial's log does not depend on where it runs: one process or two worker
processes, one BLAS thread or two.  Short trials (3 simulated seconds, cheap settings and a
coarse wall grid) on two targets; every logged array is compared bit for bit.  (A change of CPU
or of the BLAS kernel does change a trial's rounding: that is what the ensembles of
:mod:`cwbc.broncho.navigation.ensemble` measure, and it cannot be tested on one machine.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

import cwbc
from cwbc.broncho.navigation import NavigationConfig, run_navigation
from cwbc.robot import RobotSpec

#: cheap settings: a 3 s trial takes about a second (the 3 mm wall grid is most of the saving)
SHORT = dict(samples=64, image_size=48, time_limit=3.0, contact_points_per_segment=8, wall_grid_spacing=0.003)
TARGETS = ("RB1", "LB6")
KEYS = ("t", "q", "base", "backbone", "clearance", "in_contact", "speed", "speed_request", "goal", "tip")


def _logs(out: Path) -> dict[str, dict[str, np.ndarray]]:
    logs = {}
    for name in TARGETS:
        with np.load(out / f"{name}.npz") as z:
            logs[name] = {k: z[k] for k in z.files}
    return logs


def _records(out: Path) -> list[dict]:
    recs = json.loads((out / "summary.json").read_text())["targets"]
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in recs]


@pytest.fixture(scope="module")
def serial(airway, tmp_path_factory):
    """The two trials in this process with one BLAS thread: (logs, records)."""
    out = tmp_path_factory.mktemp("jobs1")
    with threadpool_limits(limits=1):
        run_navigation(
            airway, RobotSpec.default(), out, targets=",".join(TARGETS), config=NavigationConfig(**SHORT), figures=False
        )
    return _logs(out), _records(out)


def _assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    for k in KEYS:
        assert a[k].shape == b[k].shape, k
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k, strict=True)


def test_serial_trials_move_and_use_the_controller(serial):
    """The short trials do something worth comparing: the body advances and bends."""
    logs, recs = serial
    for name in TARGETS:
        q, base = logs[name]["q"], logs[name]["base"]
        assert len(q) == 61  # 3 s at 0.05 s, not reached
        assert np.abs(q[-1]).max() > 1e-4  # the cables moved (m)
        assert np.linalg.norm(base[-1, :3, 3] - base[0, :3, 3]) > 0.01  # the insertion advanced 1 cm or more
    assert [r["name"] for r in recs] == list(TARGETS)


def test_trials_are_bit_identical_across_one_and_two_worker_processes(serial, airway, tmp_path):
    logs, recs = serial
    run_navigation(
        airway,
        RobotSpec.default(),
        tmp_path,
        targets=",".join(TARGETS),
        config=NavigationConfig(**SHORT),
        jobs=2,
        figures=False,
    )
    other = _logs(tmp_path)
    for name in TARGETS:
        _assert_same(logs[name], other[name])
    assert _records(tmp_path) == recs


_CHILD = textwrap.dedent(
    """
    import json, sys
    from threadpoolctl import threadpool_info
    from cwbc.broncho import make_airway
    from cwbc.broncho.navigation import NavigationConfig, run_navigation
    from cwbc.robot import RobotSpec

    cfg, targets, out = json.loads(sys.argv[1]), sys.argv[2], sys.argv[3]
    run_navigation(make_airway(None), RobotSpec.default(), out, targets=targets,
                   config=NavigationConfig(**cfg), figures=False)
    print(json.dumps([lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]))
    """
)


def test_trials_are_bit_identical_across_one_and_two_blas_threads(serial, tmp_path):
    """The same trials in a fresh process whose OpenBLAS runs two threads."""
    logs, recs = serial
    root = str(Path(cwbc.__file__).resolve().parent.parent)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2", "OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2"}
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])])
    r = subprocess.run(
        [sys.executable, "-c", _CHILD, json.dumps(SHORT), ",".join(TARGETS), str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    threads = json.loads(r.stdout.strip().splitlines()[-1])
    assert threads and all(n == 2 for n in threads), threads  # the child really ran two BLAS threads
    other = _logs(tmp_path)
    for name in TARGETS:
        _assert_same(logs[name], other[name])
    assert _records(tmp_path) == recs
