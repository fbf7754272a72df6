"""The Ray backend: the same results as a local run (simulate, broncho navigate, a chunked
dataset), a worker killed mid-task is retried, Ctrl-C cancels the outstanding tasks and keeps the
finished ones, a bad or unreachable address is a clear error within seconds.

One private Ray with 2 CPUs serves the whole module (starting one costs several seconds)."""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cwbc import RobotSpec
from cwbc.cluster import ClusterConnectionError, RayBackend, code_fingerprint, parse_address
from cwbc.experiment import PartialResults, provenance, run_map, trial_seeds
from cwbc_cli.main import cli

from .broncho.conftest import FAST as NAV_FAST


@pytest.fixture(scope="module")
def ray_backend():
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    b = RayBackend("local", num_cpus=2).connect()
    yield b
    b.close()


def _draw(i: int, ss: np.random.SeedSequence) -> tuple[int, float, int]:
    return i, float(np.random.default_rng(ss).standard_normal()), os.getpid()


def _die_once(marker: str | None, x: float) -> float:
    """Kills its own worker process the first time it runs with ``marker`` (a file not there yet)."""
    if marker is not None and not Path(marker).exists():
        Path(marker).write_text("died once")
        os._exit(1)
    return 2.0 * x


def _sleep(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------------------- the backend
def test_ray_map_is_the_serial_map_and_runs_in_worker_processes(ray_backend):
    tasks = [(i, s) for i, s in enumerate(trial_seeds(3, 6))]
    serial = run_map(_draw, tasks, 1)
    on_ray = run_map(_draw, tasks, ray_backend)
    assert [r[:2] for r in on_ray] == [r[:2] for r in serial]
    assert os.getpid() not in {r[2] for r in on_ray}
    d = provenance(backend=ray_backend)["backend"]
    assert d["backend"] == "ray" and d["address"] == "local" and d["nodes"] == 1 and d["cpus"] == 2
    assert d["ray_version"] and d["mismatches"] == []
    # every worker reported the driver's code
    mine = {k: code_fingerprint()[k] for k in ("cwbc_version", "source_sha256", "python", "numpy")}
    assert d["worker_code"] == [mine]


def test_a_worker_killed_mid_task_is_retried_and_the_run_completes(ray_backend, tmp_path):
    before = ray_backend.retried
    marker = tmp_path / "died"
    out = run_map(_die_once, [(None, 1.0), (str(marker), 2.0), (None, 3.0)], ray_backend)
    assert marker.exists()  # the task did die once
    assert out == [2.0, 4.0, 6.0]
    assert ray_backend.retried - before == 1
    assert ray_backend.describe()["retried"] == ray_backend.retried


def test_ctrl_c_cancels_the_outstanding_tasks_and_keeps_the_finished(ray_backend):
    import ray

    before = ray_backend.cancelled
    done = []

    def progress(n, total, label, info=""):
        done.append(n)
        if n == 1:
            raise KeyboardInterrupt  # as if Ctrl-C arrived while waiting for the rest

    t0 = time.perf_counter()
    with pytest.raises(PartialResults) as err:
        run_map(_sleep, [(0.05,), (60.0,), (60.0,), (60.0,)], ray_backend, progress=progress, label="sleeps")
    assert time.perf_counter() - t0 < 20.0
    assert isinstance(err.value, KeyboardInterrupt)
    assert err.value.results == {0: 0.05} and err.value.total == 4 and err.value.finished() == [0.05]
    assert ray_backend.cancelled - before == 3
    deadline = time.time() + 60.0  # the cancelled tasks give their CPUs back (slowly on a loaded machine)
    while ray.available_resources().get("CPU", 0) < 2 and time.time() < deadline:
        time.sleep(0.2)
    assert ray.available_resources().get("CPU", 0) == 2


def test_a_trial_error_reaches_the_caller_as_itself(ray_backend):
    with pytest.raises(ValueError, match="could not convert"):
        run_map(float, [("1.5",), ("not a number",)], ray_backend)


# ---------------------------------------------------------------------------- addresses
def test_addresses_are_parsed_and_bad_ones_named():
    assert parse_address("local") == ("local", None, None)
    assert parse_address("10.0.0.5:6379") == ("gcs", "10.0.0.5", 6379)
    assert parse_address("ray://head.lab:10001") == ("client", "head.lab", 10001)
    assert parse_address("ray://head.lab") == ("client", "head.lab", 10001)
    for bad in ("", "head", "head:0", "head:99999", "http://head:80", "ray://"):
        with pytest.raises(ValueError, match="'local', 'HOST:PORT'"):
            parse_address(bad)
    with pytest.raises(ValueError, match="num_cpus"):
        RayBackend("local", num_cpus=0)


@pytest.mark.parametrize("form", ["127.0.0.1:{port}", "ray://127.0.0.1:{port}"])
def test_an_unreachable_address_is_a_clear_error_within_seconds(form):
    address = form.format(port=_free_port())
    t0 = time.perf_counter()
    with pytest.raises(ClusterConnectionError, match="does not answer"):
        RayBackend(address, connect_timeout=2.0).connect()
    assert time.perf_counter() - t0 < 5.0


def test_cli_cluster_errors_are_clear(tmp_path):
    r = CliRunner().invoke(cli, ["simulate", "--scenario", "circle", "--cluster", "nowhere", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "'local', 'HOST:PORT'" in r.output and "--cluster" in r.output
    t0 = time.perf_counter()
    port = _free_port()
    r = CliRunner().invoke(
        cli, ["broncho", "navigate", "--targets", "RB1", "--cluster", f"127.0.0.1:{port}", "--out", str(tmp_path)]
    )
    assert r.exit_code == 1 and "does not answer" in r.output
    assert time.perf_counter() - t0 < 10.0


# -------------------------------------------------------------------- identity with local runs
def _same_npz(a: Path, b: Path) -> None:
    with np.load(a) as x, np.load(b) as y:
        assert set(x.files) == set(y.files)
        for k in x.files:
            if k not in ("step_time", "model_time", "solve_time"):  # wall-clock times per step
                np.testing.assert_array_equal(x[k], y[k], err_msg=f"{a.name}: {k}")


def test_simulate_on_the_cluster_is_the_local_run(ray_backend, tmp_path):
    args = ["simulate", "--scenario", "circle", "--trials", "2", "--duration", "0.4", "--no-figures", "--quiet"]
    local = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "local")])
    assert local.exit_code == 0, local.output
    ray_run = CliRunner().invoke(cli, [*args, "--cluster", "local", "--out", str(tmp_path / "ray")])
    assert ray_run.exit_code == 0, ray_run.output
    for i in range(2):
        _same_npz(tmp_path / "local" / f"trial_{i:03d}.npz", tmp_path / "ray" / f"trial_{i:03d}.npz")
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("local", "ray"))
    for ta, tb in zip(a["trials"], b["trials"]):
        keep = [k for k in ta["metrics"] if not k.startswith("step_time")]
        assert {k: ta["metrics"][k] for k in keep} == {k: tb["metrics"][k] for k in keep}
        assert ta["params"] == tb["params"]
    assert b["provenance"]["backend"]["backend"] == "ray"
    assert json.loads((tmp_path / "ray" / "provenance.json").read_text())["backend"]["backend"] == "ray"


def test_broncho_navigate_on_the_cluster_is_the_local_run(ray_backend, tmp_path):
    from cwbc.broncho import make_airway
    from cwbc.broncho.navigation import NavigationConfig, run_navigation

    airway, spec = make_airway(None), RobotSpec.default()
    cfg = NavigationConfig(**{**NAV_FAST, "time_limit": 1.0, "wall_grid_spacing": 0.004})  # a coarse wall grid: cheap
    kw = dict(mode="assisted", targets="RB1,LB6", seed=2, config=cfg, figures=False)
    local = run_navigation(airway, spec, tmp_path / "local", jobs=1, **kw)
    on_ray = run_navigation(airway, spec, tmp_path / "ray", jobs=ray_backend, **kw)

    def records(s):  # without the trial's wall-clock time
        return [{k: v for k, v in t.items() if k != "wall_time_s"} for t in s["targets"]]

    assert records(on_ray) == records(local) and [t["name"] for t in on_ray["targets"]] == ["RB1", "LB6"]
    for name in ("RB1", "LB6"):
        _same_npz(tmp_path / "local" / f"{name}.npz", tmp_path / "ray" / f"{name}.npz")
    assert on_ray["provenance"]["backend"]["backend"] == "ray"


def test_a_chunked_dataset_is_the_same_on_the_cluster(ray_backend):
    from cwbc.learn.dataset import make_dataset

    spec = RobotSpec.default()
    one = make_dataset(spec, 12, seed=4, plant="nominal", points_per_segment=3)
    three = make_dataset(spec, 12, seed=4, plant="nominal", points_per_segment=3, chunks=3, jobs=ray_backend)
    np.testing.assert_array_equal(one.q, three.q)
    np.testing.assert_array_equal(one.backbone, three.backbone)  # the kinematic model has no warm start
    assert three.meta["chunks"] == 3 and three.meta["provenance"]["backend"]["backend"] == "ray"
    a = make_dataset(spec, 4, seed=4, plant="cosserat", points_per_segment=2, chunks=2, jobs=1)
    b = make_dataset(spec, 4, seed=4, plant="cosserat", points_per_segment=2, chunks=2, jobs=ray_backend)
    np.testing.assert_array_equal(a.backbone, b.backbone)
    with pytest.raises(ValueError, match="chunks"):
        make_dataset(spec, 4, seed=4, plant="nominal", chunks=5)


def test_a_worker_with_other_code_is_a_warning_or_an_error(caplog):
    b = RayBackend("local")
    other = {**code_fingerprint(), "source_sha256": "0" * 64, "host": "node7", "pid": 42}
    with caplog.at_level("WARNING", logger="cwbc.cluster"):
        b._check_worker(other)
    assert "worker node7 pid 42 runs other code than the driver: source_sha256" in caplog.text
    assert b.describe()["mismatches"] and b.describe()["worker_processes"] == 1
    b._check_worker({**code_fingerprint(), "host": "node8", "pid": 1})  # the driver's code: fine
    assert len(b.mismatches) == 1
    strict = RayBackend("local", on_mismatch="error")
    with pytest.raises(RuntimeError, match="python '3.0.0'"):
        strict._check_worker({**code_fingerprint(), "python": "3.0.0", "host": "node9", "pid": 1})


@pytest.mark.slow
def test_simulate_joins_a_cluster_started_with_ray_start(tmp_path):
    """`ray start --head` in a subprocess, `cwbc simulate --cluster HOST:PORT` in another: the code
    travels in the runtime environment and the results are the local run's."""
    import re
    import subprocess
    import sys

    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0", "OMP_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH", "")])
    ray_exe = Path(sys.executable).with_name("ray")
    port = _free_port()
    log = tmp_path / "head.log"
    with open(log, "w") as f:
        head = subprocess.Popen(
            [str(ray_exe), "start", "--head", "--block", "--port", str(port), "--num-cpus", "2"]
            + ["--disable-usage-stats", "--include-dashboard=false"],
            stdout=f,
            stderr=subprocess.STDOUT,
            env=env,
        )
    try:
        address = None
        deadline = time.time() + 90
        while address is None and time.time() < deadline and head.poll() is None:
            m = re.search(r"ray start --address='([^']+)'", log.read_text())
            address = m.group(1) if m else None
            time.sleep(0.5)
        assert address is not None, log.read_text()[-2000:]
        args = ["simulate", "--scenario", "circle", "--trials", "2", "--duration", "0.4", "--no-figures", "--quiet"]
        r = subprocess.run(
            [sys.executable, "-m", "cwbc_cli.main", *args, "--cluster", address, "--out", str(tmp_path / "joined")],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 0, r.stderr[-3000:]
    finally:
        head.terminate()
        head.wait(timeout=60)
        stale = Path("/tmp/ray/ray_current_cluster")  # left by the head; a plain ray.init() would try it
        if address is not None and stale.exists() and stale.read_text().strip() == address:
            stale.unlink()
    local = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "local")])
    assert local.exit_code == 0, local.output
    for i in range(2):
        _same_npz(tmp_path / "local" / f"trial_{i:03d}.npz", tmp_path / "joined" / f"trial_{i:03d}.npz")
    backend = json.loads((tmp_path / "joined" / "provenance.json").read_text())["backend"]
    assert backend["address"] == address and backend["mismatches"] == [] and backend["cpus"] == 2
