"""The one experiment runner: per-trial seeds, a parallel map behind a backend, progress, provenance.

Every batch of independent trials in cwbc (``cwbc simulate``, ``cwbc compare``, ``cwbc broncho
navigate/study``) goes through :func:`run_map`:

* **Seeds.** :func:`trial_seeds` gives trial ``i`` the ``i``-th child of ``SeedSequence(seed)``;
  a trial's result depends only on its child, never on the backend or the number of workers.
* **Backends.** A :class:`Backend` maps a picklable function over a list of argument tuples and
  yields ``(index, result)`` as trials finish. :class:`SerialBackend` runs in this process,
  :class:`JoblibBackend` in local worker processes; a cluster engine is one more class with
  the same two methods, so callers never change.
* **Progress.** The library never draws a bar: it calls ``progress(done, total, label)`` after
  every finished trial, and the command line turns that into a bar.
* **Provenance.** :func:`provenance` records what made a result (cwbc version and git commit,
  Python and library versions, the machine and its BLAS kernels, the command line); result
  writers put it beside their outputs (``provenance.json``) through :func:`write_provenance`.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import logging
import os
import platform
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from ._checks import check_int
from .io import write_json_atomic

__all__ = [
    "Backend",
    "SerialBackend",
    "JoblibBackend",
    "PartialResults",
    "ProgressCallback",
    "get_backend",
    "run_map",
    "trial_seeds",
    "check_seed",
    "check_jobs",
    "provenance",
    "write_provenance",
]

log = logging.getLogger(__name__)

R = TypeVar("R")


class ProgressCallback(Protocol):
    """``progress(done, total, label, info="")``: called once before the first unit of work
    (done = 0) and after each one; ``label`` names what is being counted (a scenario, a
    controller, a target list) and ``info`` is an optional status text (a current loss)."""

    def __call__(self, done: int, total: int, label: str, info: str = "") -> None: ...


# ------------------------------------------------------------------------------ validation
def check_seed(seed: object, name: str = "seed") -> int:
    """``seed`` as an int >= 0 (numpy integers accepted, bools refused), else ``ValueError``."""
    return check_int(seed, name, 0)


def check_jobs(jobs: object) -> int:
    """``jobs`` as an int: a positive number of worker processes, or -1 for all cores."""
    if isinstance(jobs, bool) or not isinstance(jobs, (int, np.integer)) or jobs == 0 or jobs < -1:
        raise ValueError(f"jobs must be a positive integer or -1 (all cores), got {jobs!r}")
    return int(jobs)


def trial_seeds(seed: int, n_trials: int) -> list[np.random.SeedSequence]:
    """The per-trial seed sequences: the ``n_trials`` children of ``SeedSequence(seed)``."""
    seed = check_seed(seed)
    if isinstance(n_trials, bool) or not isinstance(n_trials, (int, np.integer)) or n_trials < 1:
        raise ValueError(f"n_trials must be an integer >= 1, got {n_trials!r}")
    return list(np.random.SeedSequence(seed).spawn(int(n_trials)))


# -------------------------------------------------------------------------------- backends
@runtime_checkable
class Backend(Protocol):
    """Where the trials run.

    ``imap(fn, tasks)`` calls ``fn(*tasks[i])`` for every ``i`` and yields ``(i, result)`` in the
    order the trials finish; ``describe()`` says what it is, for the provenance record.
    """

    def imap(self, fn: Callable[..., R], tasks: Sequence[tuple[Any, ...]]) -> Iterator[tuple[int, R]]: ...

    def describe(self) -> dict[str, Any]: ...


class SerialBackend:
    """Every trial in this process, in order."""

    def imap(self, fn: Callable[..., R], tasks: Sequence[tuple[Any, ...]]) -> Iterator[tuple[int, R]]:
        for i, args in enumerate(tasks):
            yield i, fn(*args)

    def describe(self) -> dict[str, Any]:
        return {"backend": "serial", "workers": 1}


def _indexed(fn: Callable[..., R], i: int, args: tuple[Any, ...]) -> tuple[int, R]:
    return i, fn(*args)


class JoblibBackend:
    """Trials in ``n_jobs`` local worker processes (joblib's loky backend; -1: every core)."""

    def __init__(self, n_jobs: int) -> None:
        self.n_jobs = check_jobs(n_jobs)

    def imap(self, fn: Callable[..., R], tasks: Sequence[tuple[Any, ...]]) -> Iterator[tuple[int, R]]:
        from joblib import Parallel, delayed

        par = Parallel(n_jobs=self.n_jobs, return_as="generator_unordered")
        yield from par(delayed(_indexed)(fn, i, args) for i, args in enumerate(tasks))

    def describe(self) -> dict[str, Any]:
        return {"backend": "joblib", "workers": self.n_jobs}


def get_backend(jobs: int | Backend = 1, cluster: str | None = None) -> Backend:
    """A backend from ``jobs`` and ``cluster``: without a cluster, 1 -> :class:`SerialBackend`,
    n > 1 or -1 -> :class:`JoblibBackend`; with ``cluster`` (``"local"``, ``"HOST:PORT"``,
    ``"ray://HOST:PORT"``) a :class:`cwbc.cluster.RayBackend` there (a ``"local"`` one with
    ``jobs`` CPUs, -1: every core; a joined cluster brings its own CPUs).  A :class:`Backend`
    instance is returned as it is (then ``cluster`` must be None)."""
    if isinstance(jobs, Backend):
        if cluster is not None:
            raise ValueError("give either a backend or a cluster address, not both")
        return jobs
    n = check_jobs(jobs)
    if cluster is not None:
        from .cluster import RayBackend

        return RayBackend(cluster, num_cpus=None if n == -1 else n)
    return SerialBackend() if n == 1 else JoblibBackend(n)


class PartialResults(KeyboardInterrupt):
    """A run interrupted by Ctrl-C: ``results`` maps the index of every finished task to its
    result, ``total`` is the number of tasks, ``label`` what was being run.  A
    ``KeyboardInterrupt``, so code that does not know it still stops."""

    def __init__(self, results: dict[int, Any], total: int, label: str = "trials") -> None:
        super().__init__(f"{label}: interrupted after {len(results)} of {total} task(s)")
        self.results = results
        self.total = total
        self.label = label

    def finished(self) -> list[Any]:
        """The finished results in task order."""
        return [self.results[i] for i in sorted(self.results)]


def run_map(
    fn: Callable[..., R],
    tasks: Sequence[tuple[Any, ...]],
    jobs: int | Backend = 1,
    progress: ProgressCallback | None = None,
    label: str = "trials",
    describe: Callable[[R], str] | None = None,
    cluster: str | None = None,
    cost: Sequence[float] | None = None,
) -> list[R]:
    """``[fn(*t) for t in tasks]``, run on the backend that ``jobs`` and ``cluster`` name
    (:func:`get_backend`), in task order.

    fn and the tasks must be picklable for a multi-process backend (a module-level function and
    plain data). ``progress(done, total, label, info)`` is called before the first and after every
    finished task, ``info = describe(result)`` of the task that finished (empty without ``describe``).
    cost : one number per task (larger: longer); a parallel backend gets the tasks in decreasing
    cost (ties in task order), a serial one in task order.  Ctrl-C raises :class:`PartialResults`
    with the finished tasks.
    """
    backend = get_backend(jobs, cluster)
    tasks = list(tasks)
    total = len(tasks)
    order = list(range(total))
    if cost is not None:
        c = [float(v) for v in cost]
        if len(c) != total:
            raise ValueError(f"cost must have one entry per task ({total}), got {len(c)}")
        if not isinstance(backend, SerialBackend):  # one worker: the order changes nothing
            order.sort(key=lambda i: -c[i])
    out: dict[int, Any] = {}
    log.info("%s: %d task(s) on %s", label, total, backend.describe())
    if progress is not None:
        progress(0, total, label)
    it = backend.imap(fn, [tasks[i] for i in order])
    owned = cluster is not None  # a cluster this call connected to is closed by it too
    try:
        for k, res in it:
            out[order[k]] = res
            if progress is not None:
                progress(len(out), total, label, describe(res) if describe is not None else "")
    except KeyboardInterrupt as exc:
        raise PartialResults(out, total, label) from exc
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()  # stops the backend's outstanding work now, not when the generator is collected
        if owned:
            getattr(backend, "close", lambda: None)()
    return [out[i] for i in range(total)]


# ------------------------------------------------------------------------------ provenance
_PACKAGES = ("numpy", "scipy", "casadi", "torch", "torchdiffeq", "l4casadi", "joblib", "ray")


def _git(*args: str) -> str | None:
    root = Path(__file__).resolve().parent.parent
    try:
        r = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _blas() -> list[dict[str, Any]]:
    """The BLAS/OpenMP libraries numpy loaded, with the kernel architecture OpenBLAS picked."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:  # pragma: no cover - a dependency of cwbc
        return []
    keep = ("internal_api", "version", "architecture", "num_threads", "threading_layer")
    return [{k: v for k, v in lib.items() if k in keep} for lib in threadpool_info()]


def _numpy_simd() -> dict[str, Any]:
    """The SIMD levels numpy was built for (baseline) and dispatches to on this CPU: two machines
    with the same libraries can still round differently when these differ."""
    try:  # a private module: imported by name so type checkers do not need its stubs
        mu = importlib.import_module("numpy._core._multiarray_umath")
    except ImportError:  # pragma: no cover - numpy < 2
        return {}
    features = getattr(mu, "__cpu_features__", {})
    return {
        "baseline": list(getattr(mu, "__cpu_baseline__", [])),
        "dispatched": [k for k in getattr(mu, "__cpu_dispatch__", []) if features.get(k)],
    }


def _version(pkg: str) -> str | None:
    try:
        return importlib.metadata.version(pkg)
    except importlib.metadata.PackageNotFoundError:
        return None


def provenance(command: Sequence[str] | None = None, backend: Backend | None = None, **extra: Any) -> dict[str, Any]:
    """What made a result: code version, libraries, machine, command line and run settings.

    command : the command line (default ``sys.argv``); backend : where the trials ran;
    extra : anything else the caller wants on record (JSON-ready values).
    """
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    env_threads = {
        k: os.environ[k]
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_CORETYPE")
        if k in os.environ
    }
    rec: dict[str, Any] = {
        "cwbc_version": _version("cwbc"),
        "git_commit": commit,
        "git_dirty": None if status is None else bool(status),
        "command": list(sys.argv if command is None else command),
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "packages": {p: v for p in _PACKAGES if (v := _version(p)) is not None},
        "machine": {
            "platform": platform.platform(),
            "cpu": _cpu_model(),
            "cores": os.cpu_count(),
            "blas": _blas(),
            "numpy_simd": _numpy_simd(),
            "thread_env": env_threads,
        },
    }
    if backend is not None:
        rec["backend"] = backend.describe()
    rec.update(extra)
    return rec


def write_provenance(out: str | os.PathLike[str], record: dict[str, Any] | None = None, **kw: Any) -> Path:
    """Write ``out/provenance.json`` atomically (``record``, or :func:`provenance` of ``kw``)."""
    path = Path(out) / "provenance.json"
    write_json_atomic(path, provenance(**kw) if record is None else record)
    return path
