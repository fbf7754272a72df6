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
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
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
    root = os.path.dirname(os.path.dirname(experiment.__file__))
    head = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # a git checkout: the commit is recorded
        assert rec["git_commit"] == head.stdout.strip() and isinstance(rec["git_dirty"], bool)
    path = write_provenance(tmp_path, rec)
    assert json.loads(path.read_text()) == json.loads(json.dumps(rec))
