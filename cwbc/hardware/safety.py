"""The last gate before the wire: every command is checked, clipped and rate-limited here.

:class:`CommandGuard` turns whatever a controller returns into a setpoint that may be sent:

1. shape and finiteness: a command that is not ``(nq,)`` finite numbers is **rejected**
   (:class:`UnsafeCommand`); nothing is sent and the caller stops the robot;
2. actuation limits: entries outside ``[q_min, q_max]`` are clipped (counted; with
   ``strict=True`` an entry more than ``limit_tol`` outside is rejected instead);
3. rate limit: each entry moves at most ``max_step`` (m per cycle, to 1e-12 m) from the
   previous command;
4. quantization: values are rounded to the wire resolution (1 micrometre,
   :data:`cwbc.hardware.protocol.VALUE_DECIMALS`) *toward the inside* of the limits and of
   the rate window, so the number the robot parses is inside both.

The clip to the limits is applied last, so the limits hold even when the rate window
reaches outside them; a previous command outside the limits is refused at construction.

Shapes: nq actuation size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ..robot import RobotSpec
from .protocol import VALUE_DECIMALS

__all__ = ["UnsafeCommand", "CommandGuard", "quantize_inside"]

_SCALE = 10.0**VALUE_DECIMALS
#: Tolerance of the rate limit (m): float rounding of ``prev +- max_step``, far below the wire step.
_RATE_SLACK = 1e-12


class UnsafeCommand(ValueError):
    """A controller output that must not reach the robot (NaN/inf, wrong shape, or out of limits
    in strict mode)."""


def quantize_inside(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Round ``v (n,)`` to the wire resolution so that the decimal text sent for every entry,
    read back as a float, stays within ``[lo, hi]``.

    ``v`` must already lie in ``[lo, hi]``, and each interval must be at least one resolution
    step wide; otherwise :class:`UnsafeCommand` is raised.
    """
    n = np.round(v * _SCALE)
    q = np.array([float(f"{x:.{VALUE_DECIMALS}f}") for x in n / _SCALE])
    # step toward the inside where the rounding crossed a bound (at most one step needed)
    up = q > hi
    dn = q < lo
    if up.any() or dn.any():
        n = n - up + dn
        q = np.array([float(f"{x:.{VALUE_DECIMALS}f}") for x in n / _SCALE])
        if np.any(q > hi) or np.any(q < lo):  # only if an interval holds no grid point
            raise UnsafeCommand("no wire-representable value inside the allowed window (window narrower than 1 um)")
    return q


@dataclass
class CommandGuard:
    """Clip to the limits and to a per-cycle rate limit; reject non-finite commands.

    Parameters
    ----------
    spec : RobotSpec
        The robot; its ``q_min`` / ``q_max`` are the limits.
    max_step : float or array (nq,)
        Largest change of any entry between two consecutive commands (m per cycle, > 0).
    q_start : array (nq,)
        The measured actuation when the guard takes over; the first command moves at most
        ``max_step`` from it.  Must be within the limits (tolerance ``start_tol``).
    strict : bool
        If True an entry more than ``limit_tol`` outside the limits raises :class:`UnsafeCommand`
        instead of being clipped.
    """

    spec: RobotSpec
    max_step: float | np.ndarray  # an (nq,) array once constructed
    q_start: ArrayLike
    strict: bool = False
    limit_tol: float = 1e-6
    start_tol: float = 1e-4
    n_clipped: int = field(default=0, init=False)
    n_rate_limited: int = field(default=0, init=False)
    n_rejected: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        nq = self.spec.nq
        step = np.broadcast_to(np.asarray(self.max_step, dtype=float), (nq,)).copy()
        if not np.all(np.isfinite(step)) or np.any(step <= 0):
            raise ValueError(
                f"max_step must be a positive finite number of metres per cycle (or {nq} of them), got {self.max_step!r}"
            )
        if np.any(step < 1.0 / _SCALE):
            raise ValueError(
                f"max_step must be at least the wire resolution {1.0 / _SCALE:g} m per cycle, got {self.max_step!r}"
            )
        self.max_step = step
        if np.any(self.spec.q_max - self.spec.q_min < 2.0 / _SCALE):
            raise ValueError("every actuation range must be at least 2 um wide to be commanded at the wire resolution")
        q0 = self.spec.validate_q(self.q_start, "q_start (measured actuation)")
        if q0.shape != (nq,):
            raise ValueError(f"q_start must have shape ({nq},), got {q0.shape}")
        lo, hi = self.spec.q_min, self.spec.q_max
        if np.any(q0 < lo - self.start_tol) or np.any(q0 > hi + self.start_tol):
            j = int(np.argmax(np.maximum(lo - q0, q0 - hi)))
            raise ValueError(
                f"the robot reports {self.spec.q_labels()[j]} = {q0[j]:.6g} m, outside its limits "
                f"[{lo[j]:.6g}, {hi[j]:.6g}] m; move it inside the limits before starting"
            )
        self._prev: np.ndarray = np.clip(q0, lo, hi)

    @property
    def previous(self) -> np.ndarray:
        """The last command that passed the guard (or the clipped start), shape (nq,)."""
        return self._prev.copy()

    def __call__(self, u: object) -> np.ndarray:
        """Controller output ``u (nq,)`` -> the setpoint to send, shape (nq,).

        Raises :class:`UnsafeCommand` for a wrong shape, NaN/inf, or (strict) out-of-limit
        entries; then nothing must be sent.
        """
        nq = self.spec.nq
        try:
            arr = np.asarray(u, dtype=float)
        except (TypeError, ValueError):
            self.n_rejected += 1
            raise UnsafeCommand(f"controller returned {type(u).__name__}, not an array of {nq} numbers") from None
        if arr.shape != (nq,):
            self.n_rejected += 1
            raise UnsafeCommand(f"controller returned shape {arr.shape}, expected ({nq},)")
        if not np.all(np.isfinite(arr)):
            self.n_rejected += 1
            bad = int(np.argmax(~np.isfinite(arr)))
            raise UnsafeCommand(f"controller returned a non-finite value {arr[bad]!r} for {self.spec.q_labels()[bad]}")
        lo, hi = self.spec.q_min, self.spec.q_max
        outside = (arr < lo) | (arr > hi)
        if outside.any():
            if self.strict and (np.any(arr < lo - self.limit_tol) or np.any(arr > hi + self.limit_tol)):
                self.n_rejected += 1
                j = int(np.argmax(outside))
                raise UnsafeCommand(
                    f"controller returned {self.spec.q_labels()[j]} = {arr[j]:.6g} m outside its limits "
                    f"[{lo[j]:.6g}, {hi[j]:.6g}] m (strict mode)"
                )
            self.n_clipped += 1
        # rate window intersected with the limits (the limits win if they do not intersect)
        # the rate bound gets a 1e-12 m slack so float noise in prev +- step cannot cost a whole
        # wire step; the limits themselves are exact
        wlo = np.maximum(self._prev - self.max_step - _RATE_SLACK, lo)
        whi = np.minimum(self._prev + self.max_step + _RATE_SLACK, hi)
        wlo = np.minimum(wlo, hi)
        whi = np.maximum(whi, lo)
        out = np.clip(arr, wlo, whi)
        if np.any((arr < wlo) & ~(arr < lo)) or np.any((arr > whi) & ~(arr > hi)):
            self.n_rate_limited += 1
        out = quantize_inside(out, wlo, whi)
        self._prev = out
        return out.copy()

    def counters(self) -> dict[str, int]:
        return {"clipped": self.n_clipped, "rate_limited": self.n_rate_limited, "rejected": self.n_rejected}

    @staticmethod
    def max_step_from_rate(max_rate: ArrayLike, dt: float) -> np.ndarray:
        """Rate limit in m/s and a cycle period in s -> ``max_step`` in m per cycle."""
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        return np.asarray(max_rate, dtype=float) * dt
