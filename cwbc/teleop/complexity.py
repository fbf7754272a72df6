"""Command complexity and efficiency of a tele-operation (Kasaei et al. 2025, "Tele-operated
shape tracking").

* command complexity ``C`` of the commanded shape sequence ``X_k (m, 3)``, ``k = 0..N`` at the
  control period, tip ``p_k``, robot rest length ``L``:

      C = 1 + Lambda + Theta + Kappa + Rho
      Lambda = sum_k |p_{k+1} - p_k| / L              tip path length, in robot lengths
      Theta  = sum_k angle(v_k, v_{k+1}) / pi          total turning of the tip path (half
                                                        turns; steps where the tip moves
                                                        > 1 mm/s)
      Kappa  = sum_k mean_j angle(t_{k,j}, t_{k+1,j}) / pi
                                                        rotation of the backbone tangents
                                                        t_j (chords between backbone points,
                                                        from the base) -- shape change
      Rho    = rms_k |v_k| * (1 s) / L                 rate: rms tip speed, robot lengths/s

  Lambda and Kappa are geometric (how far and how much the shape moves), Theta measures
  abruptness (direction changes), Rho the temporal demand.  The leading 1 keeps C >= 1 (an
  idle operator has C = 1).
* efficiency (the paper's ``eta = 1 / (E C)``): ``eta_tip`` with E the final tip error,
  ``eta_shape`` with the final shape error, and ``eta`` with E their mean; E is floored at
  :data:`ERROR_RESOLUTION`, the resolution of the shape sensing this metric assumes (0.1 mm, a
  good fibre-Bragg or electromagnetic shape sensor): a real robot cannot show a smaller error,
  so the efficiency is not credited for one.  Units 1/m.  Where E is below the floor, eta is
  ``1 / (resolution C)`` and measures only the reference's complexity, not the controller: each
  trial says so (``eta_floored`` = 1), and E and C are reported on their own beside eta.

The simulated tele-operation scenario (:mod:`cwbc.sim.scenarios`, ``teleop``) reports them per
trial; the replay of a live session reports ``C`` and ``eta``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["command_complexity", "teleop_metrics", "ERROR_RESOLUTION", "COMPLEXITY_DEFINITION"]

#: Floor of the error E in the efficiency eta = 1 / (E C) (m): the shape-sensing resolution.
ERROR_RESOLUTION = 1e-4
#: Speed below which the tip path's turning is not counted in Theta (m/s).
_TURN_MIN_SPEED = 1e-3

COMPLEXITY_DEFINITION = (
    "C = 1 + Lambda + Theta + Kappa + Rho over the virtual robot's backbone sequence at the control period: "
    "Lambda = tip path length / L; Theta = total turning angle of the tip path / pi (steps with tip speed > 1 mm/s); "
    "Kappa = sum over steps of the mean rotation angle of the backbone chord directions / pi; "
    "Rho = rms tip speed * 1 s / L; L = the robot's rest length"
)


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    c = np.einsum("...i,...i->...", a, b) / np.maximum(na * nb, 1e-300)
    ang: np.ndarray = np.arccos(np.clip(c, -1.0, 1.0))
    return ang


def command_complexity(shape_seq: ArrayLike, dt: float, length: float) -> dict[str, float]:
    """The command complexity of a commanded backbone sequence ``shape_seq (N, m, 3)`` sampled
    every ``dt`` s, for a robot of rest length ``length`` m (module docstring).  Returns
    ``C`` and its terms ``Lambda, Theta, Kappa, Rho``."""
    X = np.asarray(shape_seq, dtype=float)
    if X.ndim != 3 or X.shape[-1] != 3 or X.shape[0] < 2:
        raise ValueError(f"shape_seq must have shape (N >= 2, m, 3), got {X.shape}")
    if not (math.isfinite(dt) and dt > 0 and math.isfinite(length) and length > 0):
        raise ValueError(f"dt and length must be positive, got dt = {dt}, length = {length}")
    p = X[:, -1]
    v = np.diff(p, axis=0) / dt  # (N-1, 3)
    speed = np.linalg.norm(v, axis=-1)
    lam = float(speed.sum() * dt / length)
    moving = (speed[:-1] > _TURN_MIN_SPEED) & (speed[1:] > _TURN_MIN_SPEED)
    theta = float(_angles(v[:-1], v[1:])[moving].sum() / math.pi) if moving.any() else 0.0
    chords = np.diff(np.concatenate([np.zeros((X.shape[0], 1, 3)), X], axis=1), axis=1)  # (N, m, 3)
    kappa = float(_angles(chords[:-1], chords[1:]).mean(axis=-1).sum() / math.pi)
    rho = float(math.sqrt(float(np.mean(speed**2))) * 1.0 / length)
    return {"C": 1.0 + lam + theta + kappa + rho, "Lambda": lam, "Theta": theta, "Kappa": kappa, "Rho": rho}


def teleop_metrics(arrays: Mapping[str, np.ndarray], metrics: Mapping[str, float], length: float) -> dict[str, float]:
    """Per-trial complexity and efficiency from a trial's arrays (``shape_ref (N, m, 3)``, ``dt``)
    and its metrics (final tip and shape error)."""
    cx = command_complexity(arrays["shape_ref"], float(arrays["dt"]), length)
    e_tip = float(metrics["final_tip_error_m"])
    e_sh = float(metrics["final_shape_error_m"])
    C = cx["C"]
    out = {f"complexity_{k}": v for k, v in cx.items() if k != "C"}
    out["complexity_C"] = C
    out["eta_tip"] = 1.0 / (max(e_tip, ERROR_RESOLUTION) * C)
    out["eta_shape"] = 1.0 / (max(e_sh, ERROR_RESOLUTION) * C)
    e = 0.5 * (e_tip + e_sh)
    out["eta"] = 1.0 / (max(e, ERROR_RESOLUTION) * C)
    out["eta_error_m"] = e
    out["eta_floored"] = float(e < ERROR_RESOLUTION)  # eta then measures only C
    return out
