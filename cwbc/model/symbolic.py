"""The backbone model in CasADi: the same closed-form equations as :mod:`cwbc.model.kinematics`,
written symbolically so CasADi gives exact Jacobians (and C code, when asked).

* :func:`backbone_expr` builds the backbone as an expression of a CasADi symbol (SX or MX),
  for use inside larger graphs (gradient MPC, the learned hybrid model).
* :func:`symbolic_model` returns cached ``casadi.Function`` objects
  ``backbone: q (nq,) -> x (3m,)`` and ``jacobian: q (nq,) -> J (3m, nq)``; ``x`` is the
  backbone flattened point by point (x, y, z of point 1, then point 2, ...).
* :func:`compile_model` generates C for both, compiles it with the system C compiler into a
  build folder (cached by a hash of the generated code) and loads it with ``casadi.external``.

Smoothness at the straight robot: the terms ``sin(theta)/theta`` and ``(1-cos theta)/theta^2``
are written as functions of ``theta^2`` (which is polynomial in ``q``), with a Taylor series
below ``theta^2 = 0.25`` chosen by ``if_else``; so value and derivatives are exact and finite
at ``q = 0``.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ..robot import RobotSpec
from .kinematics import check_points_per_segment

__all__ = [
    "SymbolicModel",
    "backbone_expr",
    "symbolic_model",
    "compile_model",
    "compile_functions",
    "evaluate",
    "default_build_dir",
]

_SERIES_THETA2 = 0.25  # Taylor series below this theta^2 (truncation error < 1e-17)


def _a_b(theta2: Any) -> tuple[Any, Any]:
    """``A = sin t / t`` and ``B = (1 - cos t) / t^2`` as CasADi expressions of ``t^2``."""
    x = theta2
    a_series = 1 - x / 6 * (1 - x / 20 * (1 - x / 42 * (1 - x / 72 * (1 - x / 110 * (1 - x / 156)))))
    b_series = 0.5 * (1 - x / 12 * (1 - x / 30 * (1 - x / 56 * (1 - x / 90 * (1 - x / 132 * (1 - x / 182))))))
    small = x < _SERIES_THETA2
    xs = ca.if_else(small, 1.0, x)  # keeps the unused branch finite
    t = ca.sqrt(xs)
    a = ca.if_else(small, a_series, ca.sin(t) / t)
    b = ca.if_else(small, b_series, (1 - ca.cos(t)) / xs)
    return a, b


def backbone_expr(spec: RobotSpec, q: Any, points_per_segment: int = 10) -> Any:
    """Backbone points as a CasADi expression, shape (m, 3), of a symbol ``q`` with nq entries."""
    pps = check_points_per_segment(points_per_segment)
    if q.numel() != spec.nq:
        raise ValueError(f"q must have {spec.nq} entries, got a symbol of shape {q.shape}")
    q = ca.reshape(q, spec.nq, 1)
    sym = type(q)
    p_base = sym.zeros(3, 1)
    R_base = sym.eye(3)
    rows = []
    for i, seg in enumerate(spec.segments):
        dl, c1, c2 = q[3 * i], q[3 * i + 1], q[3 * i + 2]
        l = seg.l0 + dl
        ux = -c2 / (l * seg.d)
        uy = c1 / (l * seg.d)
        k2 = ux * ux + uy * uy
        R_end = None
        for j in range(1, pps + 1):
            s = l * (j / pps)
            a, b = _a_b(k2 * s * s)
            sa, s2b = s * a, s * s * b
            p_loc = ca.vertcat(s2b * uy, -s2b * ux, sa)
            rows.append((p_base + R_base @ p_loc).T)
            if j == pps:
                R_end = ca.vertcat(
                    ca.horzcat(1 - s2b * uy * uy, s2b * ux * uy, sa * uy),
                    ca.horzcat(s2b * ux * uy, 1 - s2b * ux * ux, -sa * ux),
                    ca.horzcat(-sa * uy, sa * ux, 1 - s2b * k2),
                )
                p_end = p_base + R_base @ p_loc
        p_base = p_end
        R_base = R_base @ R_end
    return ca.vertcat(*rows)


@dataclass(frozen=True)
class SymbolicModel:
    """CasADi functions of one robot at one sampling.

    Attributes
    ----------
    backbone : casadi.Function
        ``q (nq,) -> x (3m,)``, points flattened point by point.
    jacobian : casadi.Function
        ``q (nq,) -> J (3m, nq)``, exact.
    nq, m : int
    """

    backbone: ca.Function
    jacobian: ca.Function
    nq: int
    m: int


@functools.lru_cache(maxsize=32)
def symbolic_model(spec: RobotSpec, points_per_segment: int = 10) -> SymbolicModel:
    """Build (once per robot and sampling) the SX backbone function and its exact Jacobian."""
    pps = check_points_per_segment(points_per_segment)
    q = ca.SX.sym("q", spec.nq)
    pts = backbone_expr(spec, q, pps)  # (m, 3)
    x = ca.reshape(pts.T, -1, 1)  # point by point
    f = ca.Function("cwbc_backbone", [q], [x], ["q"], ["x"])
    jf = ca.Function("cwbc_backbone_jac", [q], [ca.jacobian(x, q)], ["q"], ["J"])
    return SymbolicModel(backbone=f, jacobian=jf, nq=spec.nq, m=spec.n_segments * pps)


def default_build_dir() -> Path:
    """Folder for generated and compiled code: ``$CWBC_BUILD_DIR`` or ``~/.cache/cwbc/codegen``."""
    env = os.environ.get("CWBC_BUILD_DIR")
    return Path(env) if env else Path.home() / ".cache" / "cwbc" / "codegen"


def compile_model(
    spec: RobotSpec,
    points_per_segment: int = 10,
    build_dir: str | os.PathLike[str] | None = None,
    compiler: str | None = None,
    flags: tuple[str, ...] = ("-O3", "-march=native"),
) -> SymbolicModel:
    """C-compiled version of :func:`symbolic_model` (same inputs and outputs, faster calls).

    The C source is generated by CasADi, compiled once into ``build_dir`` and reused while
    the generated code is unchanged (the file name carries a hash of it).
    """
    model = symbolic_model(spec, points_per_segment)
    f, jf = compile_functions((model.backbone, model.jacobian), build_dir, compiler, tuple(flags))
    return SymbolicModel(backbone=f, jacobian=jf, nq=model.nq, m=model.m)


def compile_functions(
    functions: tuple[ca.Function, ...],
    build_dir: str | os.PathLike[str] | None = None,
    compiler: str | None = None,
    flags: tuple[str, ...] = ("-O3", "-march=native"),
) -> tuple[ca.Function, ...]:
    """Generate C for CasADi ``functions``, compile them into one shared library in
    ``build_dir`` (default :func:`default_build_dir`) and load them with ``casadi.external``.

    Cached twice: in memory for the session and on disk by a hash of the generated code, so a
    library is compiled once per machine.  Returns the external functions in the same order.
    """
    build = (Path(build_dir) if build_dir is not None else default_build_dir()).resolve()
    return _compile_cached(tuple(functions), build, compiler, tuple(flags))


@functools.lru_cache(maxsize=32)
def _compile_cached(
    functions: tuple[ca.Function, ...], build: Path, compiler: str | None, flags: tuple[str, ...]
) -> tuple[ca.Function, ...]:
    cc = compiler or os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("compiling CasADi functions needs a C compiler (set CC or install gcc)")
    build.mkdir(parents=True, exist_ok=True)
    cg = ca.CodeGenerator("cwbc_gen.c", {"with_header": False})
    for fn in functions:
        cg.add(fn)
    code = cg.dump()
    digest = hashlib.sha1((code + " ".join(flags)).encode()).hexdigest()[:16]
    lib = build / f"cwbc_{functions[0].name()}_{digest}.so"
    if not lib.exists():
        src = lib.with_suffix(".c")
        src.write_text(code, encoding="utf-8")
        tmp = lib.with_suffix(f".{os.getpid()}.tmp")
        cmd = [cc, "-shared", "-fPIC", *flags, str(src), "-o", str(tmp), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0 and "-march=native" in flags:  # some compilers reject it
            cmd = [c for c in cmd if c != "-march=native"]
            res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"compiling generated code failed ({' '.join(cmd)}):\n{res.stderr}")
        os.replace(tmp, lib)
    return tuple(ca.external(fn.name(), str(lib)) for fn in functions)


def evaluate(func: ca.Function, spec: RobotSpec, q: ArrayLike) -> np.ndarray:
    """Evaluate a CasADi function ``q (nq,) -> (r, c)`` over any batch ``q (..., nq)``.

    Returns an array of shape ``(..., r, c)``; a batch is evaluated by one mapped call.
    """
    q = spec.validate_q(q)
    batch = q.shape[:-1]
    flat = q.reshape(-1, spec.nq)
    n = flat.shape[0]
    r, c = func.size1_out(0), func.size2_out(0)
    if n == 1:
        return np.asarray(func(flat[0])).reshape(batch + (r, c))
    if n == 0:
        return np.zeros(batch + (r, c))
    out = np.asarray(_mapped(func, n)(flat.T))  # (r, n * c): one block of c columns per sample
    return np.transpose(out.reshape(r, n, c), (1, 0, 2)).reshape(batch + (r, c))


@functools.lru_cache(maxsize=64)
def _mapped(func: ca.Function, n: int) -> ca.Function:
    return func.map(n, "serial")
