"""Task manager: operator intents -> controller weights and bounds, changed while it runs.

The paper's task manager (Kasaei et al. 2025, "Task Manager") is a policy layer between the
operator and the whole-body controller: it maps commands and task descriptors to the weights
``{w_tip, w_shape, w_u, w_term, w_obs, clearance}`` and the actuation bounds
``{q_min, q_max}`` without rebuilding the controller.

Modes (they compose; ``balanced`` is the empty set, i.e. the base weights and bounds):

==============  ===============================================================================
clearance       prioritize wall distance: ``clearance += clearance_extra`` (default +0.01 m),
                ``w_obs *= clearance_obs_scale`` (x10), speed cap ``clearance_speed`` (0.4)
advance         prioritize direct tip progress: ``w_tip, w_term *= advance_tip_scale`` (x3),
                ``w_shape *= advance_shape_scale`` (x0.02), ``w_u *= advance_u_scale`` (x0.2),
                speed cap ``advance_speed`` (1.0: the full rate limit)
directional     a preferred direction d (unit, world frame): tip errors along d weigh
                ``directional_along`` (x2), across it ``directional_across`` (x0.2); realized
                with ``CostWeights.tip_metric = a d d^T + b (I - d d^T)``
segment-free    chosen segments: shape term x ``free_shape_scale`` (0: relaxed) and the full
                hardware limits for their actuation (even if the base bounds are narrower)
segment-stiff   chosen segments: shape term x ``stiff_shape_scale`` (x5) and their actuation
                bounds narrowed to ``+- stiff_range_fraction / 2`` of the hardware range around
                the actuation at the moment the mode is switched on
==============  ===============================================================================

Speed cap: besides position bounds the manager bounds the actuation *speed*: every entry moves at
most ``speed * rate_limit * dt`` per step, ``speed`` a fraction of the hardware rate limit --
``balanced_speed`` (0.5) by default, ``advance_speed`` (1.0) with advance, ``clearance_speed``
(0.4) with clearance (the smallest wins when both are on).  With this robot and controller the
time to reach a target is set by how fast the actuation may move (the tip-tracking weights
already dominate the objective), so "direct progress" means: the operator unlocks the full rate.
The controller plans inside the position bounds; the filter scales its command into the rate
window (a box as tight as the rate window would distort MPPI's LQ guide; see
``docs/concepts/control-notes.md``).

Composition: multipliers multiply, the clearance adds, bounds intersect (free widens only its
own segments); a segment cannot be free and stiff at once (rejected).

Transitions: a change never takes effect at once.  Weights move from the values in use to the
new target linearly over ``transition_time`` (convex combinations of valid weights are valid:
non-negative, positive semi-definite tip metric).  Bounds move the same way, but at most
``rate_limit * dt`` per step in every entry, and the command filter (:meth:`TaskManager.filter`)
moves each entry at most ``speed * rate_limit * dt`` from the previous command and clips it into
the bounds in effect.  Because those bounds move no faster than the command may, the previous
command is always within reach of the new box: no step ever exceeds the rate limit, and no
command ever leaves the bounds, which never leave the robot's hardware limits.

Changes arrive as :class:`~cwbc.control.modes.Command` objects through one entry point,
:meth:`TaskManager.submit` (the text and JSON forms, and the keyboard, are parsed by
:mod:`cwbc.teleop.commands`).  Every change is validated (unknown mode, negative weight, bounds
outside the hardware limits, a zero direction, conflicting segments: rejected with a reason,
state unchanged) and logged with its time (:attr:`TaskManager.history`).

Shapes: nq actuation size.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..geometry import ObstacleLike
from ..robot import RobotSpec
from .costs import WEIGHT_FIELDS, CostWeights
from .interface import ControlInfo, Controller
from .modes import ACTIONS, AXES, COMPOSABLE_MODES, MODES, Change, Command, ModeSettings
from .validation import validate_bounds, validate_instance, validate_number, validate_q

__all__ = [
    "MODES",
    "ACTIONS",
    "AXES",
    "ModeSettings",
    "Command",
    "Change",
    "TaskManager",
    "ManagedController",
    "ManagedStepInfo",
]


def _blend_weights(a: CostWeights, b: CostWeights, alpha: float, n_segments: int) -> CostWeights:
    """Convex combination ``(1 - alpha) a + alpha b`` of two weight sets (valid by convexity)."""
    if alpha >= 1.0:
        return b
    if alpha <= 0.0:
        return a
    d: dict[str, Any] = {}
    for name in WEIGHT_FIELDS:
        d[name] = (1 - alpha) * getattr(a, name) + alpha * getattr(b, name)
    if a.tip_metric is not None or b.tip_metric is not None:
        Ma = np.eye(3) if a.tip_metric is None else np.array(a.tip_metric)
        Mb = np.eye(3) if b.tip_metric is None else np.array(b.tip_metric)
        M = (1 - alpha) * Ma + alpha * Mb
        d["tip_metric"] = 0.5 * (M + M.T)
    if a.segment_shape_scale is not None or b.segment_shape_scale is not None:
        sa = np.ones(n_segments) if a.segment_shape_scale is None else np.array(a.segment_shape_scale)
        sb = np.ones(n_segments) if b.segment_shape_scale is None else np.array(b.segment_shape_scale)
        d["segment_shape_scale"] = tuple((1 - alpha) * sa + alpha * sb)
    return CostWeights(**d)


class TaskManager:
    """Online re-weighting of a whole-body controller (see the module docstring).

    Parameters
    ----------
    spec : RobotSpec
        The robot; its limits are the hardware limits no bound may leave.
    weights : CostWeights
        Base ("balanced") weights.
    settings : ModeSettings
        What the modes do, the transition time and the rate limit.
    dt : float
        Control period (s): the rate limit per step is ``settings.rate_limit * dt``.
    base_bounds : None or (q_min (nq,), q_max (nq,))
        Balanced actuation bounds (default: the hardware limits); validated.
    modes : iterable of mode names active from the start (default none = balanced).
    on_change : callable(Change) or None, called for every submitted change (live logs).
    """

    def __init__(
        self,
        spec: RobotSpec,
        weights: CostWeights | None = None,
        settings: ModeSettings | None = None,
        dt: float = 0.05,
        base_bounds: tuple[ArrayLike, ArrayLike] | None = None,
        modes: Iterable[str] = (),
        on_change: Callable[[Change], None] | None = None,
    ) -> None:
        validate_instance(spec, RobotSpec, "spec")
        self.spec = spec
        self.base_weights = CostWeights() if weights is None else weights
        validate_instance(self.base_weights, CostWeights, "weights")
        self.base_weights.point_scale(spec.n_segments, 1)
        self.settings = ModeSettings() if settings is None else settings
        validate_instance(self.settings, ModeSettings, "settings")
        self.dt = validate_number(dt, "dt", 0.0, open_lo=True)
        self.max_step = self.settings.rate_limit * self.dt
        self.on_change = on_change
        self.history: list[Change] = []
        if base_bounds is None:
            self.base_lo, self.base_hi = spec.q_min.copy(), spec.q_max.copy()
        else:
            self.base_lo, self.base_hi = validate_bounds(spec, base_bounds[0], base_bounds[1])
        self._active: dict[str, dict[str, Any]] = {}
        for m in modes:
            if m == "balanced":
                continue
            if m in ("directional", "segment-free", "segment-stiff"):
                raise ValueError(f"mode {m!r} needs arguments; submit it as a command (e.g. 'enable {m} ...')")
            if m not in COMPOSABLE_MODES:
                raise ValueError(f"unknown mode {m!r}; accepted: {', '.join(MODES)}")
            self._active[m] = {}
        self.t = 0.0
        tw, tlo, thi = self._compose(self._active)
        self._w_from = self._w_to = self._w_now = tw
        self._v_from = self._v_to = self._v_now = self._speed(self._active)
        self._alpha_w = 1.0
        self._b_from = (tlo, thi)
        self._b_to = (tlo, thi)
        self._alpha_b = 1.0
        self.lo, self.hi = tlo.copy(), thi.copy()
        self._prev_cmd: np.ndarray | None = None

    # ------------------------------------------------------------------ state
    @property
    def modes(self) -> tuple[str, ...]:
        """Active modes (empty = balanced), in the canonical order of :data:`MODES`."""
        return tuple(m for m in COMPOSABLE_MODES if m in self._active)

    @property
    def mode_label(self) -> str:
        parts = []
        for m in self.modes:
            p = self._active[m]
            if m == "directional":
                parts.append("directional(" + ",".join(f"{v:.2g}" for v in p["direction"]) + ")")
            elif m.startswith("segment"):
                parts.append(f"{m}(" + ",".join(str(s + 1) for s in sorted(p["segments"])) + ")")
            else:
                parts.append(m)
        return "+".join(parts) or "balanced"

    @property
    def weights(self) -> CostWeights:
        """The weights in effect now (mid-transition: a blend)."""
        return self._w_now

    @property
    def target_weights(self) -> CostWeights:
        return self._w_to

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The bounds in effect now ``(q_min, q_max)`` (copies)."""
        return self.lo.copy(), self.hi.copy()

    @property
    def target_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._b_to[0].copy(), self._b_to[1].copy()

    @property
    def in_transition(self) -> bool:
        return self._alpha_w < 1.0 or self._alpha_b < 1.0

    def reset(self, q0: ArrayLike, t: float = 0.0) -> None:
        """Start (or restart) at actuation ``q0 (nq,)``: the previous command is ``q0``.  If ``q0``
        lies outside the bounds in effect, they are widened to include it (never beyond the
        hardware limits) and then move toward the target at the rate limit, so the first
        commands need not jump."""
        q0 = self.spec.check(q0, "q0").astype(float)
        self.t = float(t)
        self._prev_cmd = q0.copy()
        if np.any(q0 < self.lo) or np.any(q0 > self.hi):
            self.lo = np.minimum(self.lo, q0)
            self.hi = np.maximum(self.hi, q0)
            self._start_bounds_transition(self._b_to)

    # ------------------------------------------------------------------ composition
    def _compose(self, active: Mapping[str, Mapping[str, Any]]) -> tuple[CostWeights, np.ndarray, np.ndarray]:
        """Target weights and bounds of a set of active modes."""
        s, w, spec = self.settings, self.base_weights, self.spec
        ns = spec.n_segments
        ch: dict[str, Any] = {}
        if "clearance" in active:
            ch["clearance"] = w.clearance + s.clearance_extra
            ch["w_obs"] = w.w_obs * s.clearance_obs_scale
        if "advance" in active:
            ch["w_tip"] = w.w_tip * s.advance_tip_scale
            ch["w_term"] = w.w_term * s.advance_tip_scale
            ch["w_shape"] = w.w_shape * s.advance_shape_scale
            ch["w_u"] = w.w_u * s.advance_u_scale
        if "directional" in active:
            d = np.asarray(active["directional"]["direction"], dtype=float)
            P = np.outer(d, d)
            ch["tip_metric"] = s.directional_along * P + s.directional_across * (np.eye(3) - P)
        lo, hi = self.base_lo.copy(), self.base_hi.copy()
        free = set(active.get("segment-free", {}).get("segments", ()))
        stiff = set(active.get("segment-stiff", {}).get("segments", ()))
        if free or stiff:
            scale = np.ones(ns) if w.segment_shape_scale is None else np.array(w.segment_shape_scale, dtype=float)
            for i in free:
                scale[i] *= s.free_shape_scale
                lo[3 * i : 3 * i + 3] = spec.q_min[3 * i : 3 * i + 3]
                hi[3 * i : 3 * i + 3] = spec.q_max[3 * i : 3 * i + 3]
            centers = active.get("segment-stiff", {}).get("centers", {})
            for i in stiff:
                scale[i] *= s.stiff_shape_scale
                sl = slice(3 * i, 3 * i + 3)
                half = 0.5 * s.stiff_range_fraction * (spec.q_max[sl] - spec.q_min[sl])
                c = np.clip(np.asarray(centers[i], dtype=float), lo[sl], hi[sl])
                lo[sl] = np.maximum(lo[sl], c - half)
                hi[sl] = np.minimum(hi[sl], c + half)
            ch["segment_shape_scale"] = tuple(scale)
        return (w.replace(**ch) if ch else w), lo, hi

    def _speed(self, active: Mapping[str, Any]) -> float:
        """Speed cap (fraction of the rate limit) of a set of active modes."""
        s = self.settings
        v = s.balanced_speed
        if "advance" in active:
            v = s.advance_speed
        if "clearance" in active:
            v = min(v, s.clearance_speed) if "advance" in active else s.clearance_speed
        return v

    @property
    def step_cap(self) -> float:
        """Largest change of any entry this step (m): ``speed * rate_limit * dt`` <= ``max_step``."""
        return min(self._v_now * self.max_step, self.max_step)

    def _start_bounds_transition(self, target: tuple[np.ndarray, np.ndarray]) -> None:
        self._b_from = (self.lo.copy(), self.hi.copy())
        self._b_to = (target[0].copy(), target[1].copy())
        self._alpha_b = 0.0 if (np.any(self._b_from[0] != target[0]) or np.any(self._b_from[1] != target[1])) else 1.0

    def _retarget(self) -> None:
        w, lo, hi = self._compose(self._active)
        self._w_from = self._w_now
        self._w_to = w
        self._v_from = self._v_now
        self._v_to = self._speed(self._active)
        self._alpha_w = 0.0
        self._start_bounds_transition((lo, hi))

    # ------------------------------------------------------------------ commands
    def submit(self, cmd: Command, t: float | None = None, q: ArrayLike | None = None) -> Change:
        """Validate and apply one command at time ``t`` (s; default the manager's clock) with the
        current actuation ``q (nq,)`` (used by ``segment-stiff``; default the last command).
        Never raises for a bad command: it is rejected, logged with the reason and the state
        is left unchanged.  Commands that are not for the manager (jog, home, quit) are logged
        and ignored.  Returns the :class:`Change`."""
        t = self.t if t is None else float(t)
        try:
            if not isinstance(cmd, Command):
                raise ValueError(f"expected a Command, got {type(cmd).__name__}")
            kind = "manager" if cmd.for_manager else "session"
            if cmd.for_manager:
                self._apply(cmd, q)
            change = Change(t, cmd.text, cmd.source, True, "", self.modes, kind)
        except ValueError as exc:
            change = Change(
                t, getattr(cmd, "text", repr(cmd)), getattr(cmd, "source", "?"), False, str(exc), self.modes
            )
        return self.record(change)

    def record(self, change: Change) -> Change:
        """Log ``change`` in :attr:`history` and pass it to ``on_change``; returns it.  For
        changes decided outside the manager (a command that did not parse, a jog of the virtual
        robot) so that one log holds them all."""
        self.history.append(change)
        if self.on_change is not None:
            self.on_change(change)
        return change

    def set_modes(self, *modes: str, t: float | None = None) -> None:
        """Convenience: ``mode`` command; ``ValueError`` if rejected."""
        ch = self.submit(Command("mode", modes=tuple(m for m in modes if m != "balanced")), t)
        if not ch.accepted:
            raise ValueError(ch.reason)

    def enable(
        self,
        mode: str,
        t: float | None = None,
        q: ArrayLike | None = None,
        direction: Sequence[float] | None = None,
        segments: Sequence[int] = (),
    ) -> None:
        """Convenience: ``enable`` (segments 0-based here); ``ValueError`` if rejected."""
        ch = self.submit(
            Command(
                "enable",
                modes=(mode,),
                direction=None if direction is None else tuple(direction),
                segments=tuple(segments),
            ),
            t,
            q,
        )
        if not ch.accepted:
            raise ValueError(ch.reason)

    def disable(self, mode: str, t: float | None = None) -> None:
        ch = self.submit(Command("disable", modes=(mode,)), t)
        if not ch.accepted:
            raise ValueError(ch.reason)

    def _mode_params(self, cmd: Command, q: np.ndarray) -> dict[str, Any]:
        m = cmd.modes[0]
        ns = self.spec.n_segments
        if m == "directional":
            if cmd.direction is None:
                raise ValueError("directional needs a direction (x, y, z)")
            d = np.asarray(cmd.direction, dtype=float)
            n = float(np.linalg.norm(d))
            if n < 1e-9:
                raise ValueError("the direction of directional mode must not be zero")
            return {"direction": tuple(d / n)}
        if m in ("segment-free", "segment-stiff"):
            if not cmd.segments:
                raise ValueError(f"{m} needs segments (1 = base)")
            bad = [s + 1 for s in cmd.segments if not 0 <= s < ns]
            if bad:
                raise ValueError(f"segment(s) {bad} do not exist; the robot has segments 1..{ns}")
            p: dict[str, Any] = {"segments": frozenset(cmd.segments)}
            if m == "segment-stiff":
                p["centers"] = {s: tuple(q[3 * s : 3 * s + 3]) for s in cmd.segments}
            return p
        return {}

    def _apply(self, cmd: Command, q: ArrayLike | None) -> None:
        if q is None:
            q_arr = self._prev_cmd if self._prev_cmd is not None else 0.5 * (self.lo + self.hi)
        else:
            q_arr = validate_q(self.spec, q)
        a = cmd.action
        new = {k: dict(v) for k, v in self._active.items()}
        if a == "mode":
            for m in cmd.modes:
                if m in ("directional", "segment-free", "segment-stiff"):
                    raise ValueError(f"'mode' cannot set {m} (it needs arguments); use 'enable {m} ...'")
            new = {m: {} for m in cmd.modes}  # 'mode' replaces the whole set
        elif a in ("enable", "disable", "toggle"):
            m = cmd.modes[0]
            if m == "balanced":
                new = {}
            else:
                on = a == "enable" or (a == "toggle" and not self._has(m, cmd))
                if on:
                    params = self._mode_params(cmd, q_arr)
                    if m in ("segment-free", "segment-stiff") and m in new:
                        old = new[m]
                        segs = set(old["segments"]) | set(params["segments"])
                        params["segments"] = frozenset(segs)
                        if m == "segment-stiff":
                            params["centers"] = {**old["centers"], **params["centers"]}
                    new[m] = params
                elif m in new:
                    if m in ("segment-free", "segment-stiff") and cmd.segments:
                        segs = set(new[m]["segments"]) - set(cmd.segments)
                        if segs:
                            new[m]["segments"] = frozenset(segs)
                        else:
                            del new[m]
                    else:
                        del new[m]
        elif a == "set":
            self.base_weights = self.base_weights.replace(**dict(cmd.weights))  # validates (>= 0, known)
            self.base_weights.point_scale(self.spec.n_segments, 1)
        elif a == "bounds":
            self.base_lo, self.base_hi = validate_bounds(self.spec, cmd.q_min, cmd.q_max)
        free = set(new.get("segment-free", {}).get("segments", ()))
        stiff = set(new.get("segment-stiff", {}).get("segments", ()))
        both = free & stiff
        if both:
            raise ValueError(
                f"segment(s) {sorted(s + 1 for s in both)} cannot be free and stiff at once; disable one first"
            )
        self._active = new
        self._retarget()

    def _has(self, m: str, cmd: Command) -> bool:
        if m not in self._active:
            return False
        if m in ("segment-free", "segment-stiff") and cmd.segments:
            return set(cmd.segments) <= set(self._active[m]["segments"])
        return True

    # ------------------------------------------------------------------ time
    def update(self, t: float | None = None) -> tuple[CostWeights, np.ndarray, np.ndarray]:
        """Advance the transitions by one control period (``t``, when given, is recorded as the
        manager's clock) and return ``(weights, q_min, q_max)`` in effect for this step."""
        self.t = self.t + self.dt if t is None else float(t)
        s = self.settings
        if self._alpha_w < 1.0:
            self._alpha_w = min(1.0, self._alpha_w + self.dt / s.transition_time)
            self._w_now = _blend_weights(self._w_from, self._w_to, self._alpha_w, self.spec.n_segments)
            a = self._alpha_w
            self._v_now = self._v_to if a >= 1.0 else (1 - a) * self._v_from + a * self._v_to
        if self._alpha_b < 1.0:
            lo0, hi0 = self._b_from
            lo1, hi1 = self._b_to
            span = float(max(np.abs(lo1 - lo0).max(), np.abs(hi1 - hi0).max()))
            inc = self.dt / s.transition_time
            if span > 0:  # the bounds move no faster than a command may (the speed cap of this step)
                inc = min(inc, self.step_cap / span)
            self._alpha_b = min(1.0, self._alpha_b + inc)
            if self._alpha_b >= 1.0:
                self.lo, self.hi = lo1.copy(), hi1.copy()
            else:
                a = self._alpha_b
                self.lo = (1 - a) * lo0 + a * lo1
                self.hi = (1 - a) * hi0 + a * hi1
                # float round-off must never leave the hardware limits or invert the box
                np.clip(self.lo, self.spec.q_min, self.spec.q_max, out=self.lo)
                np.clip(self.hi, self.lo, self.spec.q_max, out=self.hi)
        return self._w_now, self.lo.copy(), self.hi.copy()

    def filter(self, q_cmd: ArrayLike, q_prev: ArrayLike | None = None) -> np.ndarray:
        """The command actually sent: the step from the previous command to ``q_cmd (nq,)``
        scaled down (as a whole) so no entry moves more than :attr:`step_cap` (<=
        ``rate_limit * dt``) from the previous command (``q_prev``, default the last
        output) and clipped into the bounds in effect.  ``ValueError`` for a non-finite or
        wrongly shaped command."""
        u = np.asarray(q_cmd, dtype=float)
        if u.shape != (self.spec.nq,) or not np.all(np.isfinite(u)):
            raise ValueError(f"controller command must be {self.spec.nq} finite numbers, got {q_cmd!r}")
        prev = self._prev_cmd if q_prev is None else np.asarray(q_prev, dtype=float)
        if prev is None:
            prev = np.clip(u, self.lo, self.hi)
        cap = self.step_cap
        d = u - prev
        big = float(np.abs(d).max())
        # scale the whole step (not entry by entry): the command moves along the controller's
        # direction, only slower -- clipping entries separately bends the path it checked for
        # obstacles
        out = prev + d * (cap / big) if big > cap else u.copy()
        np.clip(out, prev - cap, prev + cap, out=out)  # round-off
        np.clip(out, self.lo, self.hi, out=out)
        self._prev_cmd = out.copy()
        return out

    def attach(self, controller: object) -> None:
        """Push the weights and bounds in effect into ``controller`` (``set_weights``,
        ``set_bounds`` when it has them)."""
        if hasattr(controller, "set_weights"):
            controller.set_weights(self._w_now)
        if hasattr(controller, "set_bounds"):
            controller.set_bounds(self.lo, self.hi)

    def describe(self) -> dict[str, Any]:
        return {
            "modes": list(self.modes) or ["balanced"],
            "settings": self.settings.to_dict(),
            "base_weights": self.base_weights.to_dict(),
            "base_bounds": {"q_min": self.base_lo.tolist(), "q_max": self.base_hi.tolist()},
            "rate_limit_per_step_m": self.max_step,
            "speed_cap": self._v_now,
        }


@dataclass(frozen=True, kw_only=True)
class ManagedStepInfo(ControlInfo):
    """Diagnostics of the last :meth:`ManagedController.step`: ``t_step_s`` the whole step
    (manager and controller), ``cost`` and ``status`` the controller's; ``controller`` the
    controller's own info (None when it reports none), ``modes`` the active modes, ``step_cap_m``
    the largest change of any entry the filter let through (m), ``raw_command`` (nq,) the
    controller's command before the filter."""

    controller: ControlInfo | None
    modes: tuple[str, ...]
    step_cap_m: float
    raw_command: np.ndarray


class ManagedController:
    """A controller with a task manager attached: every :meth:`step` advances the manager by one
    period, pushes its weights and bounds into the controller, runs it, and filters the command.

    It is a :class:`~cwbc.control.Controller` itself, so the simulation runner and the live loop
    use it like any controller; ``config`` is the controller's.  ``manager.dt`` must equal the
    controller's ``config.dt`` when it has one.  :attr:`info` is a :class:`ManagedStepInfo`.
    """

    def __init__(self, controller: Controller, manager: TaskManager) -> None:
        if not isinstance(controller, Controller):
            raise ValueError(
                "controller must be a cwbc.control.Controller: step(q, tip_ref, shape_ref=None, obstacles=None), "
                f"reset(seed=None) and info; got {type(controller).__name__}"
            )
        dt = getattr(getattr(controller, "config", None), "dt", None)
        if dt is not None and abs(float(dt) - manager.dt) > 1e-12:
            raise ValueError(
                f"the task manager runs at dt = {manager.dt} s but the controller at {dt} s; make them equal"
            )
        self.controller = controller
        self.manager = manager
        self.config = getattr(controller, "config", None)
        self._started = False
        self.last_raw: np.ndarray | None = None
        self.info: ManagedStepInfo | None = None

    def reset(self, seed: int | None = None) -> None:
        """Reset the controller (``seed`` passed on); the manager restarts at the next step's
        actuation."""
        self.controller.reset(seed)
        self._started = False
        self.info = None

    def _trust_region(self, cap: float) -> None:
        """Plan at the speed the filter lets through.  MPPI's trust region (``config.max_step``
        per horizon step) is lowered to the speed cap: a plan checked for obstacles at 2 mm per
        step but executed more slowly leaves the path that was checked.  Controllers without
        ``set_max_step`` are left alone."""
        c = self.controller
        ms = getattr(self.config, "max_step", None)
        if ms is None or not hasattr(c, "set_max_step"):
            return
        step = min(float(ms), cap)
        if getattr(self, "_reach_step", None) != step:
            c.set_max_step(step)
            self._reach_step = step

    def step(
        self, q: ArrayLike, tip_ref: ArrayLike, shape_ref: ArrayLike | None = None, obstacles: ObstacleLike = None
    ) -> np.ndarray:
        t0 = time.perf_counter()
        m = self.manager
        if not self._started:
            m.reset(q, m.t)
            self._started = True
        m.update()
        m.attach(self.controller)
        self._trust_region(m.step_cap)
        u = self.controller.step(q, tip_ref, shape_ref=shape_ref, obstacles=obstacles)
        self.last_raw = np.asarray(u, dtype=float)
        out = m.filter(u)
        inner = self.controller.info
        self.info = ManagedStepInfo(
            t_step_s=time.perf_counter() - t0,
            cost=math.nan if inner is None else inner.cost,
            status="ok" if inner is None else inner.status,
            controller=inner,
            modes=m.modes,
            step_cap_m=m.step_cap,
            raw_command=self.last_raw,
        )
        return out
