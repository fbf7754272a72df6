"""A misregistered CT roadmap: the airway as the navigation believes it to be.

A real CT-to-patient registration is off by millimetres.  :func:`misregister` draws a random
rigid transform whose **target registration error** -- the RMS displacement of the airway's
centreline points (:meth:`~cwbc.broncho.airway.tree.Airway.centerline_points`) -- is exactly
the requested size, and returns the airway moved by it (:meth:`Airway.transformed`): the
roadmap that the navigation's controller, safety filter and route guide use, while the true
airway stays the patient.

The draw, from a seeded generator: a rotation axis ``a`` and a translation direction ``u``
uniform on the sphere, and a split angle ``phi`` uniform in [0, pi/2].  The rotation turns
about the centreline points' centroid ``c``, so the displacement of a point ``p`` is
``(R - I)(p - c) + t``; the mean of ``p - c`` is zero, so the cross term vanishes and

    TRE^2 = mean |(R - I)(p - c)|^2 + |t|^2 = 4 sin^2(theta / 2) rho_a^2 + |t|^2,

with ``rho_a^2 = mean |a x (p - c)|^2`` (the points' RMS distance from the axis through the
centroid).  The rotation takes ``TRE cos(phi)`` of it (its angle ``theta = 2 asin(TRE cos(phi)
/ (2 rho_a))``, capped at 60 degrees, where the rest goes to the translation) and the
translation ``|t| = sqrt(TRE^2 - (2 sin(theta / 2) rho_a)^2)`` the rest: the TRE is the
requested one to rounding, with no search.  No smooth deformation is added: the roadmap is
the airway moved rigidly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from ..._checks import check_number
from .tree import Airway

__all__ = ["registration_error", "registration_displacement", "random_registration", "misregister"]

#: The largest rotation a draw makes (rad): beyond it the rest of the error is translation.
_MAX_ANGLE = math.radians(60.0)


def registration_displacement(rotation: ArrayLike, translation: ArrayLike, points: ArrayLike) -> np.ndarray:
    """How far the rigid transform ``p -> rotation @ p + translation`` moves each of ``points
    (..., 3)``: ``(...,  3)``, m (where the roadmap shows a patient point, less the point)."""
    P = np.asarray(points, dtype=float)
    d: np.ndarray = P @ np.asarray(rotation, dtype=float).T + np.asarray(translation, dtype=float) - P
    return d


def registration_error(airway: Airway, rotation: ArrayLike, translation: ArrayLike) -> float:
    """The target registration error of the rigid transform ``p -> rotation @ p + translation``
    on ``airway``: the RMS displacement of its centreline points (m)."""
    d = registration_displacement(rotation, translation, airway.centerline_points())
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / float(np.linalg.norm(v))


def random_registration(
    airway: Airway, tre: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """A random rigid transform ``(R (3, 3), t (3,))``, ``p -> R p + t``, with target registration
    error ``tre`` (m) on ``airway`` (see the module docstring), and what was drawn: ``axis``,
    ``angle_deg``, ``centre_m`` (the centroid it turns about), ``shift_m`` (the translation
    after the turn about the centroid, (3,))."""
    tre = check_number(tre, "registration_error")
    P = airway.centerline_points()
    c = P.mean(axis=0)
    D = P - c
    a, u = _unit(rng), _unit(rng)
    phi = rng.uniform(0.0, 0.5 * math.pi)
    rho = math.sqrt(float(np.mean(np.sum(D * D, axis=1) - (D @ a) ** 2)))
    theta = 2.0 * math.asin(min(tre * math.cos(phi) / (2.0 * rho), math.sin(0.5 * _MAX_ANGLE))) if rho > 0 else 0.0
    rot_part = 2.0 * math.sin(0.5 * theta) * rho
    shift = math.sqrt(max(tre * tre - rot_part * rot_part, 0.0)) * u
    R = Rotation.from_rotvec(theta * a).as_matrix()
    t = c - R @ c + shift
    drawn = {"axis": a.tolist(), "angle_deg": math.degrees(theta), "centre_m": c.tolist(), "shift_m": shift.tolist()}
    return R, t, drawn


def misregister(
    airway: Airway, tre: float, seed: int | list[int] | np.random.SeedSequence
) -> tuple[Airway, dict[str, Any]]:
    """The roadmap of ``airway`` misregistered by a random rigid transform with target
    registration error ``tre`` (m, >= 0), drawn from ``seed`` (:func:`random_registration`), and
    its record: ``tre_m`` (the TRE measured on the transform), ``requested_m``, ``rotation``
    (3x3), ``translation_m`` (``p -> rotation p + translation``) and what was drawn.  ``tre`` 0
    returns ``airway`` itself (the same object: nothing changes) with the identity."""
    tre = check_number(tre, "registration_error")
    if tre == 0.0:
        R, t = np.eye(3), np.zeros(3)
        return airway, {"requested_m": 0.0, "tre_m": 0.0, "rotation": R.tolist(), "translation_m": t.tolist()}
    R, t, drawn = random_registration(airway, tre, np.random.default_rng(seed))
    record = {
        "requested_m": tre,
        "tre_m": registration_error(airway, R, t),
        "rotation": R.tolist(),
        "translation_m": t.tolist(),
        **drawn,
    }
    return airway.transformed(R, t), record
