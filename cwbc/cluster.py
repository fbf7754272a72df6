"""Trials on a Ray cluster: :class:`RayBackend`, one more backend of :func:`cwbc.experiment.run_map`.

Where the cluster is (``address``):

* ``"local"``: start a private Ray on this machine (``num_cpus`` CPUs, all cores when None,
  no dashboard), shut down again by :meth:`RayBackend.close`;
* ``"HOST:PORT"``: join a cluster started with ``ray start --head --port PORT`` on HOST;
* ``"ray://HOST:PORT"``: the Ray client (the head's client server, port 10001 by default; needs
  ``ray[client]`` on the head and here).

How it runs: every task is one ``ray.remote`` call of ``fn(*args)`` (one CPU each, submitted in
the order of ``tasks``, so a caller that sorts the longest first gets them started first) and the
results are collected with ``ray.wait`` as they finish.  No scheduling of our own.

* **Code.** On a cluster the driver's own ``cwbc`` and ``cwbc_cli`` package folders travel to the
  workers in the job's runtime environment (``py_modules``, ``__pycache__`` left out; about
  1 MiB), so every worker runs the driver's code whatever is installed there; a ``"local"`` Ray's
  workers put the driver's package folders first on their ``sys.path`` instead (no upload; a
  runtime environment would cost each new worker seconds here).  Pass ``runtime_env={}`` to use the
  workers' installed package instead.  A Ray already initialized in this process is reused with
  the runtime environment it was started with.  On its first task each worker process reports its
  :func:`code_fingerprint` (cwbc version, a hash of its source files, git commit when it has one,
  Python and numpy versions); one that differs from the driver's is logged as a warning and
  recorded in :meth:`RayBackend.describe` (``on_mismatch="error"`` makes it an error).
* **Data.** Arguments shared by several tasks (a robot, an airway) are put into the object
  store once; results come back to the driver, which writes every file: workers need no shared
  filesystem.
* **Failures.** A task whose worker process dies (killed, out of memory, node lost) is run again,
  up to ``max_retries`` times (Ray's task retry); how many were retried is logged and counted in
  ``describe()["retried"]``.  An exception raised by the trial itself is not retried: it stops
  the run and reaches the caller as the same exception type.
* **Interruption.** When the caller stops consuming the results (Ctrl-C in
  :func:`cwbc.experiment.run_map`, an error) the outstanding tasks are cancelled
  (``ray.cancel(force=True)``); ``describe()["cancelled"]`` counts them.
* **Connecting.** An address is checked with a plain TCP connection first (``connect_timeout``
  seconds), so an unreachable cluster is a :class:`ClusterConnectionError` within seconds instead
  of Ray's minute-long retries.

``ray`` is imported only when a backend connects, so importing cwbc stays fast.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import platform
import re
import socket
import subprocess
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["RayBackend", "ClusterConnectionError", "parse_address", "code_fingerprint"]

log = logging.getLogger(__name__)

R = TypeVar("R")

_ADDRESS_HELP = "'local', 'HOST:PORT' (a head started with `ray start --head --port PORT`) or 'ray://HOST:PORT'"
_HOST_PORT = re.compile(r"^(?P<host>[A-Za-z0-9._\-]+|\[[0-9A-Fa-f:]+\]):(?P<port>[0-9]{1,5})$")
_PACKAGES = ("cwbc", "cwbc_cli")


class ClusterConnectionError(ConnectionError):
    """The cluster's address does not answer (or Ray refused to join it)."""


def parse_address(address: str) -> tuple[str, str | None, int | None]:
    """``address`` -> ``(kind, host, port)``, kind ``"local"``, ``"gcs"`` (HOST:PORT) or
    ``"client"`` (ray://HOST:PORT, port 10001 when left out); a clear error for anything else."""
    if not isinstance(address, str) or not address.strip():
        raise ValueError(f"cluster address must be {_ADDRESS_HELP}, got {address!r}")
    a = address.strip()
    if a == "local":
        return "local", None, None
    kind = "gcs"
    if a.startswith("ray://"):
        kind, a = "client", a[len("ray://") :]
        if ":" not in a.strip("[]"):
            a += ":10001"
    m = _HOST_PORT.match(a)
    if m is None or not 0 < int(m["port"]) < 65536:
        raise ValueError(f"cluster address must be {_ADDRESS_HELP} (port 1-65535), got {address!r}")
    return kind, m["host"].strip("[]"), int(m["port"])


# ------------------------------------------------------------------------ code fingerprint
def _package_dir(name: str) -> Path:
    import importlib

    mod = importlib.import_module(name)
    return Path(str(mod.__file__)).resolve().parent


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> dict[str, Any]:
    """What code this process runs: cwbc's version, a SHA-256 over its ``.py`` files (path and
    content), the git commit of its checkout (None outside one, e.g. code shipped by Ray), the
    Python and numpy versions.  Two processes with the same fingerprint compute the same trial."""
    import numpy

    import cwbc

    root = _package_dir("cwbc")
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(p.read_bytes())
    try:
        r = subprocess.run(
            ["git", "-C", str(root.parent), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
        commit = r.stdout.strip() if r.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {
        "cwbc_version": cwbc.__version__,
        "source_sha256": h.hexdigest(),
        "git_commit": commit,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
    }


#: The fingerprint entries that must agree between driver and workers (the git commit may be
#: missing on a worker that got the code through Ray; the source hash is the check).
_MUST_MATCH = ("cwbc_version", "source_sha256", "python", "numpy")

_reported = False  # per worker process: has it sent its fingerprint yet?


def _run_task(fn: Callable[..., R], i: int, *args: Any) -> tuple[int, R, int, dict[str, Any] | None]:
    """One task on a worker: ``(i, fn(*args), attempt number, fingerprint on this process's first
    task else None)``."""
    global _reported
    fp = None
    if not _reported:
        fp = {**code_fingerprint(), "host": platform.node(), "pid": os.getpid()}
        _reported = True
    attempt = 0
    try:  # the retry counter of the task (0 on the first attempt); private Ray API, best effort
        from ray._private.worker import global_worker

        attempt = int(global_worker.core_worker.get_current_task_attempt_number())  # type: ignore[attr-defined]
    except Exception:  # pragma: no cover - a Ray without it only loses the retry count
        pass
    return i, fn(*args), attempt, fp


def _is_scalar(a: object) -> bool:
    return a is None or isinstance(a, (bool, int, float, str, bytes))


# ------------------------------------------------------------------------------- backend
class RayBackend:
    """Trials as Ray tasks on the cluster at ``address`` (see the module docstring).

    num_cpus : CPUs of a ``"local"`` cluster (None: every core; ignored when joining one);
    max_retries : runs of a task again after its worker died; connect_timeout : seconds to wait
    for the address to answer; runtime_env : Ray runtime environment of the job (default: ship
    the driver's cwbc and cwbc_cli packages to a cluster, none for ``"local"``; ``{}``: use what
    the workers have installed);
    on_mismatch : ``"warn"`` or ``"error"`` when a worker's code fingerprint differs.

    Connects on :meth:`connect` (or the first :meth:`imap`) and reuses an already initialized
    Ray in this process; :meth:`close` shuts down only a Ray it started itself.  Also a context
    manager.
    """

    def __init__(
        self,
        address: str = "local",
        num_cpus: int | None = None,
        *,
        max_retries: int = 3,
        connect_timeout: float = 5.0,
        runtime_env: dict[str, Any] | None = None,
        on_mismatch: str = "warn",
    ) -> None:
        self.kind, self.host, self.port = parse_address(address)
        self.address = address.strip()
        if num_cpus is not None and (isinstance(num_cpus, bool) or not isinstance(num_cpus, int) or num_cpus < 1):
            raise ValueError(f"num_cpus must be a positive integer or None (every core), got {num_cpus!r}")
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
            raise ValueError(f"max_retries must be an integer >= 0, got {max_retries!r}")
        if not isinstance(connect_timeout, (int, float)) or not connect_timeout > 0:
            raise ValueError(f"connect_timeout must be a positive number of seconds, got {connect_timeout!r}")
        if on_mismatch not in ("warn", "error"):
            raise ValueError(f"on_mismatch must be 'warn' or 'error', got {on_mismatch!r}")
        self.num_cpus = num_cpus
        self.max_retries = max_retries
        self.connect_timeout = float(connect_timeout)
        self.on_mismatch = on_mismatch
        self._runtime_env = runtime_env
        self._ray: Any = None
        self._owns = False
        self._remote: Any = None
        self.retried = 0
        self.cancelled = 0
        self.workers: dict[tuple[str, int], dict[str, Any]] = {}
        self.mismatches: list[str] = []

    # ------------------------------------------------------------------ connection
    def runtime_env(self) -> dict[str, Any]:
        """The job's runtime environment: the given one; else none for ``"local"`` (its workers
        import the driver's files directly) and the driver's code packages for a cluster."""
        if self._runtime_env is not None:
            return dict(self._runtime_env)
        if self.kind == "local":
            return {}
        return {
            "py_modules": [str(_package_dir(p)) for p in _PACKAGES],
            "excludes": ["__pycache__/", "*.pyc"],
        }

    def _probe(self) -> None:
        assert self.host is not None and self.port is not None
        try:
            with socket.create_connection((self.host, self.port), timeout=self.connect_timeout):
                pass
        except OSError as exc:
            start = "ray start --head --port PORT" if self.kind == "gcs" else "ray start --head, ray[client] installed"
            raise ClusterConnectionError(
                f"cluster address {self.address!r} does not answer within {self.connect_timeout:g} s ({exc}); "
                f"is a Ray head running there (`{start}`) and reachable from this machine?"
            ) from None

    def connect(self) -> RayBackend:
        """Join or start the cluster (idempotent); a :class:`ClusterConnectionError` when the
        address does not answer.  Returns self."""
        if self._ray is not None:
            return self
        import ray

        if self.kind != "local":
            self._probe()
        if ray.is_initialized():  # reuse it, with the runtime environment it was started with
            current = ray.get_runtime_context().gcs_address
            if self.kind == "gcs" and self.host is not None and current.rsplit(":", 1)[-1] != str(self.port):
                raise ClusterConnectionError(
                    f"this process is already connected to the Ray cluster at {current}, not {self.address!r}; "
                    "call ray.shutdown() first"
                )
            self._owns = False
        else:
            env = self.runtime_env()
            if self.kind == "local":
                from ray.job_config import JobConfig

                # workers on this machine import the driver's own files: its package folders go
                # first on their sys.path (no upload, and the prestarted workers serve the job)
                paths = sorted({str(_package_dir(p).parent) for p in _PACKAGES})
                ray.init(
                    address="local",  # always a new instance, never a cluster `ray start` left running here
                    num_cpus=self.num_cpus,
                    include_dashboard=False,
                    logging_level=logging.WARNING,
                    runtime_env=env or None,
                    job_config=JobConfig(_py_driver_sys_path=paths),
                )
            else:
                addr = self.address if self.kind == "client" else f"{self.host}:{self.port}"
                try:
                    ray.init(address=addr, logging_level=logging.WARNING, runtime_env=env)
                except (ConnectionError, RuntimeError, TimeoutError) as exc:
                    raise ClusterConnectionError(
                        f"could not join the Ray cluster at {self.address!r}: {exc} (a cluster with token "
                        "authentication needs its token here: ~/.ray/auth_token or RAY_AUTH_TOKEN)"
                    ) from exc
            self._owns = True
        self._ray = ray
        self._remote = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(_run_task)
        log.info("ray: connected to %s", self.describe())
        return self

    def close(self) -> None:
        """Shut down the Ray this backend started (a joined or reused one is left running)."""
        if self._ray is not None and self._owns:
            self._ray.shutdown()
        self._ray = None
        self._remote = None
        self._owns = False

    def __enter__(self) -> RayBackend:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the map
    def _check_worker(self, fp: dict[str, Any]) -> None:
        key = (str(fp.get("host")), int(fp.get("pid", 0)))
        self.workers[key] = fp
        mine = code_fingerprint()
        diff = [f"{k} {fp.get(k)!r} (driver {mine[k]!r})" for k in _MUST_MATCH if fp.get(k) != mine[k]]
        if diff:
            msg = (
                f"worker {key[0]} pid {key[1]} runs other code than the driver: {', '.join(diff)}; its trials "
                "may differ from a local run (ship the driver's code with the default runtime_env, or install "
                "the same cwbc commit and Python on every node)"
            )
            self.mismatches.append(msg)
            if self.on_mismatch == "error":
                raise RuntimeError(msg)
            log.warning(msg)

    def imap(self, fn: Callable[..., R], tasks: Sequence[tuple[Any, ...]]) -> Iterator[tuple[int, R]]:
        """Submit every task now (in the order given) and yield ``(index, result)`` as they finish;
        cancels the outstanding ones when the consumer stops early (Ctrl-C, an error)."""
        self.connect()
        ray = self._ray
        counts: dict[int, int] = {}
        for args in tasks:
            for a in args:
                if not _is_scalar(a):
                    counts[id(a)] = counts.get(id(a), 0) + 1
        shared: dict[int, Any] = {}
        keep = []  # the objects whose id() names a put, alive until every task is submitted
        fn_ref = ray.put(fn)
        pending: dict[Any, int] = {}
        for i, args in enumerate(tasks):
            call = []
            for a in args:
                if not _is_scalar(a) and counts[id(a)] > 1:
                    if id(a) not in shared:
                        shared[id(a)] = ray.put(a)
                        keep.append(a)
                    call.append(shared[id(a)])
                else:
                    call.append(a)
            pending[self._remote.remote(fn_ref, i, *call)] = i
        del keep
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    i = pending.pop(ref)
                    try:
                        _, res, attempt, fp = ray.get(ref)
                    except ray.exceptions.RaySystemError as exc:
                        if "No module named" not in str(exc):
                            raise
                        raise RuntimeError(
                            f"a worker of {self.address} cannot load cwbc's code ({str(exc).splitlines()[-1]}): its "
                            "cwbc is missing or older than the driver's; ship the driver's code (the default "
                            "runtime_env) or install the driver's cwbc on every node"
                        ) from exc
                    if fp is not None:
                        self._check_worker(fp)
                    if attempt > 0:
                        self.retried += 1
                        log.warning("task %d ran %d time(s): its worker died and Ray retried it", i, attempt + 1)
                    yield i, res
        finally:
            if pending:
                for ref in pending:
                    ray.cancel(ref, force=True)
                self.cancelled += len(pending)
                log.warning("cancelled %d outstanding task(s) on %s", len(pending), self.address)
            if self.retried:
                log.info("%d task(s) retried after a worker died", self.retried)

    def describe(self) -> dict[str, Any]:
        """Address, Ray version, nodes and CPUs (once connected), retry and cancel counts, the
        workers' code fingerprints and any mismatch with the driver."""
        d: dict[str, Any] = {"backend": "ray", "address": self.address, "max_retries": self.max_retries}
        if self.kind == "local":
            d["num_cpus"] = self.num_cpus
        if self._ray is not None:
            ray = self._ray
            d["ray_version"] = ray.__version__
            nodes = [n for n in ray.nodes() if n.get("Alive")]
            d["nodes"] = len(nodes)
            d["cpus"] = int(sum(n.get("Resources", {}).get("CPU", 0) for n in nodes))
            d["workers"] = d["cpus"]
        d["retried"] = self.retried
        d["cancelled"] = self.cancelled
        if self.workers:
            prints = {
                tuple(sorted((k, str(v)) for k, v in fp.items() if k in _MUST_MATCH)) for fp in self.workers.values()
            }
            d["worker_processes"] = len(self.workers)
            d["worker_code"] = [dict(p) for p in sorted(prints)]
        d["mismatches"] = list(self.mismatches)
        return d
