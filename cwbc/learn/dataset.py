"""Backbone datasets: actuation samples and the measured (or simulated) backbone.

File format (``.npz``, written atomically; the same format a real robot's logs are converted to)

============== ================ ========================================================
key            shape / type     meaning
============== ================ ========================================================
q              (N, nq) float    actuation ``[dL, c1, c2]`` per segment, metres
backbone       (N, m, 3) float  backbone points, metres, base frame (z up, base at the
                                origin); ``m = n_segments * points_per_segment`` points at
                                ``s = l j / pps, j = 1..pps`` in every segment (base
                                excluded, last point the tip)
points_per_seg () int           ``points_per_segment`` (key name ``points_per_segment``)
robot_toml     () str           optional: the robot description as TOML text; absent means
                                ``RobotSpec.default()``
meta_json      () str           optional: JSON text (plant, seed, sampling, ...)
============== ================ ========================================================

:func:`load_dataset` validates everything and says what is wrong (missing key, shape,
NaN, actuation outside the robot's limits, inconsistent sizes).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import experiment
from ..experiment import Backend, ProgressCallback, provenance
from ..io import save_npz_atomic
from ..model.kinematics import backbone as kin_backbone
from ..model.kinematics import check_points_per_segment
from ..plant import PLANT_KINDS, CosseratPlant
from ..robot import RobotSpec

__all__ = [
    "BackboneDataset",
    "sample_actuation",
    "make_dataset",
    "save_dataset",
    "load_dataset",
    "check_same_robot",
    "PLANTS",
    "SAMPLINGS",
]

PLANTS = PLANT_KINDS  # the plants by name: cwbc.plant.PLANT_KINDS
SAMPLINGS = ("lhs", "uniform")
_REQUIRED = ("q", "backbone", "points_per_segment")
_OPTIONAL = ("robot_toml", "meta_json")
#: actuation may exceed the limits by this much (m) in a file (rounding in converted logs)
LIMIT_TOL = 1e-9


@dataclass(frozen=True)
class BackboneDataset:
    """Actuation and backbone samples of one robot.

    q : (N, nq); backbone : (N, m, 3); points_per_segment : int; spec : RobotSpec;
    robot_toml : the TOML text stored in the file (None if absent); meta : dict.
    """

    q: np.ndarray
    backbone: np.ndarray
    points_per_segment: int
    spec: RobotSpec
    robot_toml: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _validate_arrays(self.q, self.backbone, self.points_per_segment, self.spec, "dataset")

    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    @property
    def m(self) -> int:
        return int(self.backbone.shape[1])

    def subset(self, idx: np.ndarray) -> BackboneDataset:
        return BackboneDataset(
            self.q[idx], self.backbone[idx], self.points_per_segment, self.spec, self.robot_toml, dict(self.meta)
        )

    def digest(self) -> str:
        """Short hash of the arrays (identifies the data a model was trained on)."""
        h = hashlib.sha1()
        h.update(np.ascontiguousarray(self.q, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(self.backbone, dtype=np.float64).tobytes())
        h.update(str(self.points_per_segment).encode())
        return h.hexdigest()[:16]


def _validate_arrays(q: object, bb: object, pps: object, spec: RobotSpec, source: str) -> None:
    if not isinstance(q, np.ndarray) or q.ndim != 2 or q.shape[1] != spec.nq:
        shape = getattr(q, "shape", None)
        raise ValueError(
            f"{source}: 'q' must have shape (N, {spec.nq}) (3 entries [dL, c1, c2] per segment of "
            f"robot {spec.name!r}), got {shape}"
        )
    pps = check_points_per_segment(pps)
    m = spec.n_segments * pps
    if not isinstance(bb, np.ndarray) or bb.ndim != 3 or bb.shape[1:] != (m, 3):
        shape = getattr(bb, "shape", None)
        raise ValueError(
            f"{source}: 'backbone' must have shape (N, {m}, 3) ({spec.n_segments} segments x "
            f"points_per_segment {pps} points, xyz), got {shape}"
        )
    if bb.shape[0] != q.shape[0]:
        raise ValueError(f"{source}: 'q' has {q.shape[0]} samples but 'backbone' has {bb.shape[0]}")
    if q.shape[0] == 0:
        raise ValueError(f"{source}: no samples (N = 0)")
    for name, arr in (("q", q), ("backbone", bb)):
        if not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"{source}: '{name}' must hold floating-point numbers, got dtype {arr.dtype}")
        finite = np.isfinite(arr)
        if not finite.all():
            rows = np.unique(np.argwhere(~finite)[:, 0])
            raise ValueError(
                f"{source}: '{name}' contains NaN or inf in {rows.size} sample(s) (first: sample {int(rows[0])}); "
                "drop those samples before saving"
            )
    bad = (q < spec.q_min - LIMIT_TOL) | (q > spec.q_max + LIMIT_TOL)
    if bad.any():
        i, j = (int(v) for v in np.argwhere(bad)[0])
        raise ValueError(
            f"{source}: q[{i}, {j}] ({spec.q_labels()[j]}) = {q[i, j]:.6g} m is outside the limits "
            f"[{spec.q_min[j]:.6g}, {spec.q_max[j]:.6g}] m of robot {spec.name!r} "
            f"({int(bad.any(axis=1).sum())} sample(s) out of range); is this the right robot description?"
        )


# ------------------------------------------------------------------------------ sampling
def sample_actuation(spec: RobotSpec, n: int, rng: np.random.Generator, method: str = "lhs") -> np.ndarray:
    """``n`` actuation vectors inside the limits, shape (n, nq).

    ``method="lhs"``: Latin hypercube (scipy.stats.qmc, seeded from ``rng``); ``"uniform"``:
    independent uniform samples.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n (number of samples) must be an integer >= 1, got {n!r}")
    if method == "lhs":
        from scipy.stats import qmc

        unit = qmc.LatinHypercube(d=spec.nq, seed=rng).random(int(n))
    elif method == "uniform":
        unit = rng.random((int(n), spec.nq))
    else:
        raise ValueError(f"sampling method must be one of {SAMPLINGS}, got {method!r}")
    q: np.ndarray = spec.q_min + unit * (spec.q_max - spec.q_min)
    return q


def _evaluate_part(spec: RobotSpec, plant: str, pps: int, q: np.ndarray) -> np.ndarray:
    """The backbones ``(k, m, 3)`` of one part ``q (k, nq)`` of a chunked dataset, by a fresh plant."""
    if plant == "nominal":
        out: np.ndarray = kin_backbone(spec, q, pps)
        return out
    return CosseratPlant(spec, points_per_segment=pps).equilibrium(q)


def make_dataset(
    spec: RobotSpec,
    n: int,
    seed: int,
    plant: str = "cosserat",
    points_per_segment: int = 10,
    sampling: str = "lhs",
    progress: ProgressCallback | None = None,
    chunk: int = 100,
    chunks: int = 1,
    jobs: int | Backend = 1,
) -> BackboneDataset:
    """Sample ``n`` actuations (seeded by ``seed``) and evaluate the chosen plant on them.

    ``plant="cosserat"``: the Cosserat rod "real robot" (:class:`cwbc.plant.CosseratPlant`,
    ``spec.plant`` gives gravity, load, coupling); ``"nominal"``: the kinematic model.
    The samples are evaluated in Latin-hypercube order with warm starts, ``chunk`` at a time;
    ``progress(done, total, "make-dataset (PLANT)")`` is called after each chunk.

    chunks : split the samples into this many consecutive parts, each evaluated by a fresh plant
    (its own warm-start chain) as one task of :func:`cwbc.experiment.run_map` on ``jobs``
    (worker processes or a backend, e.g. a Ray cluster); progress then counts parts.  The
    actuations do not depend on ``chunks``; the kinematic backbones do not either; a Cosserat
    backbone can differ within the solver's tolerance at the start of each part (cold instead of
    warm start).  ``chunks=1`` (default) is the single chain, in this process.
    """
    if plant not in PLANTS:
        raise ValueError(f"plant must be one of {PLANTS}, got {plant!r}")
    pps = check_points_per_segment(points_per_segment)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    q = sample_actuation(spec, n, rng, sampling)
    if isinstance(chunks, bool) or not isinstance(chunks, (int, np.integer)) or not 1 <= chunks <= q.shape[0]:
        raise ValueError(f"chunks must be an integer in [1, n = {q.shape[0]}], got {chunks!r}")
    label = f"make-dataset ({plant})"
    if chunks > 1:
        tasks = [(spec, plant, pps, part) for part in np.array_split(q, int(chunks))]
        bb = np.concatenate(experiment.run_map(_evaluate_part, tasks, jobs, progress, label=label), axis=0)
    else:
        bb = np.empty((q.shape[0], spec.n_segments * pps, 3))
        evaluate: Callable[[np.ndarray], np.ndarray]
        if plant == "nominal":
            evaluate = lambda qq: kin_backbone(spec, qq, pps)  # noqa: E731
        else:
            evaluate = CosseratPlant(spec, points_per_segment=pps).equilibrium
        if progress is not None:
            progress(0, q.shape[0], label)
        for start in range(0, q.shape[0], chunk):
            stop = min(start + chunk, q.shape[0])
            bb[start:stop] = evaluate(q[start:stop])
            if progress is not None:
                progress(stop, q.shape[0], label)
    meta = {
        "plant": plant,
        "seed": int(seed),
        "sampling": sampling,
        "n": int(q.shape[0]),
        "generator": "cwbc make-dataset",
        "provenance": provenance(backend=None if chunks == 1 else experiment.get_backend(jobs)),
    }
    if chunks > 1:
        meta["chunks"] = int(chunks)
    return BackboneDataset(q, bb, pps, spec, spec.to_toml_string(), meta)


# ------------------------------------------------------------------------------ file I/O
def save_dataset(path: str | os.PathLike[str], ds: BackboneDataset) -> None:
    """Write ``ds`` to ``path`` (.npz) atomically, with the robot description as TOML text."""
    arrays: dict[str, np.ndarray] = {
        "q": np.asarray(ds.q, dtype=np.float64),
        "backbone": np.asarray(ds.backbone, dtype=np.float64),
        "points_per_segment": np.asarray(ds.points_per_segment, dtype=np.int64),
        "robot_toml": np.asarray(ds.robot_toml if ds.robot_toml is not None else ds.spec.to_toml_string()),
    }
    if ds.meta:
        arrays["meta_json"] = np.asarray(json.dumps(ds.meta))
    save_npz_atomic(path, **arrays)


def load_dataset(path: str | os.PathLike[str], spec: RobotSpec | None = None) -> BackboneDataset:
    """Load and validate a dataset file.

    ``spec``: the robot the caller expects (e.g. the one a model was trained for); the file's
    own description (``robot_toml``, or the default robot when absent) must describe the same
    geometry and limits, else ``ValueError`` says what differs.  Raises ``ValueError`` naming
    the problem for missing keys, wrong shapes, NaN/inf, out-of-limit actuation.
    """
    path = Path(path)
    src = str(path)
    if not path.exists():
        raise ValueError(f"dataset {src} does not exist")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{src}: not a readable .npz dataset ({exc})") from None
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise ValueError(
            f"{src}: missing key(s) {missing}; a dataset needs q (N, nq), backbone (N, m, 3), "
            "points_per_segment and optionally robot_toml"
        )
    unknown = sorted(set(data) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise ValueError(f"{src}: unknown key(s) {unknown}; accepted keys are {list(_REQUIRED + _OPTIONAL)}")
    toml_text = None
    if "robot_toml" in data:
        arr = data["robot_toml"]
        if arr.ndim != 0 or arr.dtype.kind != "U":
            raise ValueError(
                f"{src}: 'robot_toml' must be a single string (TOML text), got dtype {arr.dtype} shape {arr.shape}"
            )
        toml_text = str(arr)
        file_spec = RobotSpec.from_toml_string(toml_text, source=f"{src}: robot_toml")
    else:
        file_spec = RobotSpec.default()
    if spec is not None:
        check_same_robot(spec, file_spec, what=f"{src}")
    pps_arr = data["points_per_segment"]
    if pps_arr.ndim != 0 or pps_arr.dtype.kind not in "iu":
        raise ValueError(f"{src}: 'points_per_segment' must be a single integer, got {pps_arr!r}")
    pps = int(pps_arr)
    if pps < 1:
        raise ValueError(f"{src}: 'points_per_segment' must be >= 1, got {pps}")
    meta: dict[str, Any] = {}
    if "meta_json" in data:
        try:
            meta = json.loads(str(data["meta_json"]))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{src}: 'meta_json' is not valid JSON ({exc})") from None
    q = data["q"]
    bb = data["backbone"]
    _validate_arrays(q, bb, pps, file_spec, src)
    return BackboneDataset(q.astype(np.float64), bb.astype(np.float64), pps, file_spec, toml_text, meta)


def check_same_robot(expected: RobotSpec, got: RobotSpec, what: str = "dataset") -> None:
    """Raise ``ValueError`` listing the differences when ``got`` does not have the geometry and
    actuation limits of ``expected`` (names and ``[plant]`` properties may differ: the plant is
    what is being learned, not part of the model)."""
    diffs = []
    if got.n_segments != expected.n_segments:
        diffs.append(f"{got.n_segments} segments instead of {expected.n_segments}")
    else:
        for i, (a, b) in enumerate(zip(expected.segments, got.segments)):
            for key in ("l0", "d", "dl_limits", "c_limits"):
                va, vb = getattr(a, key), getattr(b, key)
                if not np.allclose(va, vb, rtol=1e-12, atol=0.0):
                    diffs.append(f"segments[{i}].{key} = {vb} instead of {va}")
    if diffs:
        raise ValueError(
            f"{what} is for a different robot ({got.name!r}) than expected ({expected.name!r}): "
            + "; ".join(diffs[:6])
            + ("; ..." if len(diffs) > 6 else "")
        )
