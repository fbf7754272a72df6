"""The experiment runner: backends agree, results come back in task order, seeds do not depend on
the number of workers, progress is reported, provenance names the code and the machine."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest

from cwbc import experiment
from cwbc.experiment import (
    JoblibBackend,
    SerialBackend,
    get_backend,
    provenance,
    run_map,
    trial_seeds,
    write_provenance,
)


def _draw(i: int, ss: np.random.SeedSequence) -> tuple[int, float]:
    return i, float(np.random.default_rng(ss).standard_normal())


def test_run_map_is_in_task_order_and_backend_independent():
    seeds = trial_seeds(7, 6)
    tasks = [(i, s) for i, s in enumerate(seeds)]
    serial = run_map(_draw, tasks, jobs=1)
    parallel = run_map(_draw, tasks, jobs=2)
    assert [i for i, _ in serial] == list(range(6))
    assert serial == parallel  # bit for bit: the draws depend only on each trial's child
    assert len({v for _, v in serial}) == 6


def test_trial_seeds_are_the_children_of_the_run_seed():
    a = trial_seeds(3, 4)
    b = np.random.SeedSequence(3).spawn(4)
    assert [s.generate_state(2).tolist() for s in a] == [s.generate_state(2).tolist() for s in b]
    assert trial_seeds(3, 2)[1].generate_state(1) == a[1].generate_state(
        1
    )  # a prefix: adding trials keeps the first ones


@pytest.mark.parametrize("bad", [-1, 1.5, True, "0"])
def test_bad_seed_is_refused(bad):
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        trial_seeds(bad, 2)


@pytest.mark.parametrize("bad", [0, -2, 1.0, False])
def test_bad_jobs_is_refused(bad):
    with pytest.raises(ValueError, match="jobs must be a positive integer or -1"):
        get_backend(bad)


def test_backends_by_jobs_and_progress_calls():
    assert isinstance(get_backend(1), SerialBackend) and isinstance(get_backend(-1), JoblibBackend)
    b = SerialBackend()
    assert get_backend(b) is b
    calls = []
    out = run_map(
        pow,
        [(2, 3), (3, 2), (5, 0)],
        jobs=b,
        progress=lambda d, t, label, info="": calls.append((d, t, label)),
        label="powers",
    )
    assert out == [8, 9, 1]
    assert calls == [(0, 3, "powers"), (1, 3, "powers"), (2, 3, "powers"), (3, 3, "powers")]


def test_provenance_names_code_machine_and_command(tmp_path):
    rec = provenance(command=["cwbc", "simulate"], backend=JoblibBackend(2), note="x")
    assert rec["command"] == ["cwbc", "simulate"] and rec["note"] == "x"
    assert rec["backend"] == {"backend": "joblib", "workers": 2}
    assert rec["packages"]["numpy"] == np.__version__
    assert rec["machine"]["cores"] == os.cpu_count() and rec["machine"]["cpu"]
    assert any(lib.get("internal_api") for lib in rec["machine"]["blas"])  # numpy's BLAS and its kernel
    simd = rec["machine"]["numpy_simd"]  # numpy's own SIMD level, beside the BLAS kernels
    assert simd["baseline"] and set(simd["dispatched"]) <= set(np._core._multiarray_umath.__cpu_dispatch__)
    root = os.path.dirname(os.path.dirname(experiment.__file__))
    head = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # a git checkout: the commit is recorded
        assert rec["git_commit"] == head.stdout.strip() and isinstance(rec["git_dirty"], bool)
    path = write_provenance(tmp_path, rec)
    assert json.loads(path.read_text()) == json.loads(json.dumps(rec))


def test_get_backend_with_a_cluster_builds_a_ray_backend_without_connecting():
    from cwbc.cluster import RayBackend

    b = get_backend(2, cluster="local")
    assert isinstance(b, RayBackend) and b.num_cpus == 2 and b.describe()["address"] == "local"
    assert get_backend(-1, cluster="local").num_cpus is None  # every core
    with pytest.raises(ValueError, match="'local', 'HOST:PORT'"):
        get_backend(1, cluster="nowhere")
    with pytest.raises(ValueError, match="either a backend or a cluster"):
        get_backend(SerialBackend(), cluster="local")


class _Recording:
    """A backend that records the order it gets the tasks in (a stand-in for a pool)."""

    def __init__(self) -> None:
        self.seen: list[tuple] = []

    def imap(self, fn, tasks):
        self.seen = list(tasks)
        for i, args in enumerate(tasks):
            yield i, fn(*args)

    def describe(self):
        return {"backend": "recording"}


def test_a_cost_hint_hands_the_longest_tasks_first_and_keeps_the_task_order():
    b = _Recording()
    tasks = [(1.0,), (9.0,), (4.0,), (9.0,)]
    out = run_map(float, tasks, b, cost=[t[0] for t in tasks])
    assert out == [1.0, 9.0, 4.0, 9.0]
    assert b.seen == [(9.0,), (9.0,), (4.0,), (1.0,)]
    plain = SerialBackend()  # one worker: the order changes nothing, the tasks run as given
    assert run_map(float, tasks, plain, cost=[1, 2, 3, 4]) == [1.0, 9.0, 4.0, 9.0]
    with pytest.raises(ValueError, match="one entry per task"):
        run_map(float, tasks, b, cost=[1.0])


def _stop_at_two(i: int) -> int:
    if i == 2:
        raise KeyboardInterrupt
    return i * i


def test_ctrl_c_raises_partial_results_with_the_finished_tasks():
    with pytest.raises(experiment.PartialResults) as err:
        run_map(_stop_at_two, [(i,) for i in range(5)], 1, label="squares")
    assert isinstance(err.value, KeyboardInterrupt)
    assert err.value.results == {0: 0, 1: 1} and err.value.total == 5 and err.value.finished() == [0, 1]
    assert "squares: interrupted after 2 of 5" in str(err.value)


class _StopOnTrial:
    """A controller factory whose second trial is interrupted (Ctrl-C) while running."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, spec, seed):
        self.calls += 1
        stop = self.calls == 2

        class Hold:
            info = None

            def reset(self, seed=None):
                pass

            def step(self, q, tip_ref, shape_ref=None, obstacles=None):
                if stop:
                    raise KeyboardInterrupt
                return np.array(q, dtype=float)

        return Hold()


def test_an_interrupted_simulation_writes_the_finished_trials(tmp_path):
    from cwbc import RobotSpec
    from cwbc.sim import SimConfig, run_scenario
    from cwbc.sim.scenarios import get_scenario

    cfg = SimConfig(dt=0.05, duration=0.3, check_reachability=False)
    with pytest.raises(experiment.PartialResults) as err:
        run_scenario(RobotSpec.default(), get_scenario("circle"), _StopOnTrial(), 3, config=cfg, out=tmp_path)
    assert sorted(err.value.results) == [0]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] == {"trials_finished": 1, "trials_requested": 3}
    assert [t["trial"] for t in summary["trials"]] == [0]
    assert (tmp_path / "trial_000.npz").exists() and not (tmp_path / "trial_001.npz").exists()
    assert (tmp_path / "provenance.json").exists()
