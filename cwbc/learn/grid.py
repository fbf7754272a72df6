"""torchdiffeq's fixed-grid solvers with unit steps, written over any array type that supports
``+`` and scalar ``*`` (CasADi MX in :mod:`.export`, numpy value-and-tangent stacks in
:mod:`.fast`), so every re-implementation of the hybrid model integrates exactly as
:class:`~cwbc.learn.anode.HybridBackbone` does through ``torchdiffeq.odeint``.

* ``rk4``: torchdiffeq's ``rk4_alt_step_func`` (3/8 rule); ``midpoint``; ``euler``
* ``fixed_adams`` / ``implicit_adams``: RK4 for the first two steps, then Adams-Bashforth of
  order ``min(history, max_order - 1)`` with the Adams-Moulton corrector applied once (PECE);
  ``explicit_adams``: the predictor only.  Coefficients are torchdiffeq's own tables.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["rk4_step", "integrate_unit_grid"]


def rk4_step(f: Callable[[float, Any], Any], t0: float, y0: Any, f0: Any) -> Any:
    """torchdiffeq's rk4_alt_step_func (3/8 rule) with dt = 1: the increment of ``y``."""
    k1 = f0
    k2 = f(t0 + 1.0 / 3.0, y0 + k1 * (1.0 / 3.0))
    k3 = f(t0 + 2.0 / 3.0, y0 + (k2 - k1 * (1.0 / 3.0)))
    k4 = f(t0 + 1.0, y0 + (k1 - k2 + k3))
    return (k1 + 3 * (k2 + k3) + k4) * 0.125


def integrate_unit_grid(solver: str, max_order: int, f: Callable[[float, Any], Any], y0: Any, n: int) -> list[Any]:
    """States at tau = 0..n of ``y' = f(tau, y)`` with unit steps, as torchdiffeq computes them."""
    ys = [y0]
    y = y0
    if solver in ("fixed_adams", "implicit_adams", "explicit_adams"):
        from torchdiffeq._impl.fixed_adams import _BASHFORTH_DIVISOR, _MOULTON_DIVISOR

        implicit = solver != "explicit_adams"
        prev_f: list[Any] = []
        for step in range(n):
            t0 = float(step)
            f0 = f(t0, y)
            prev_f.insert(0, f0)
            del prev_f[max_order - 1 :]
            order = min(len(prev_f), max_order - 1)
            if order < 3:
                dy = rk4_step(f, t0, y, prev_f[0])
            else:
                bc = _BASHFORTH_DIVISOR[order].tolist()
                dy = sum(c * fi for c, fi in zip(bc, prev_f))
                if implicit:
                    mc = _MOULTON_DIVISOR[order + 1].tolist()
                    delta = sum(c * fi for c, fi in zip(mc[1:], prev_f))
                    f1 = f(t0 + 1.0, y + dy)
                    dy = mc[0] * f1 + delta
            y = y + dy
            ys.append(y)
        return ys
    for step in range(n):
        t0 = float(step)
        f0 = f(t0, y)
        if solver == "rk4":
            dy = rk4_step(f, t0, y, f0)
        elif solver == "midpoint":
            dy = f(t0 + 0.5, y + 0.5 * f0)
        elif solver == "euler":
            dy = f0
        else:  # pragma: no cover - validated by HybridConfig
            raise ValueError(f"solver {solver!r} has no fixed-grid re-implementation")
        y = y + dy
        ys.append(y)
    return ys
