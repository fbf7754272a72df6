"""Scenario registry: what one trial of each simulation task looks like.

=============  ===========================================================================
circle, ...    tracking of one of the paper's references (:mod:`cwbc.references`) with
               random parameters, from the straight robot, 10 s
obstacles      tracking a circle of radius 0.05 m at z = 0.13 m (10 s) while two spheres
               oscillate (:func:`cwbc.sim.obstacles.dynamic_obstacles`), random phases
reaching       a constant target: the tip and the full backbone of a random feasible
               configuration (uniform in the middle :data:`REACH_FRACTION` of every actuation
               range), from the straight robot, 3 s
teleop         tele-operated shape tracking: a random operator drives a virtual robot
               (:mod:`cwbc.teleop`), the robot tracks its present tip and backbone, 10 s
all-tracking   the five tracking scenarios one after the other
file           a user reference from CSV (:func:`file_scenario`)
=============  ===========================================================================

Every trial starts from the straight robot ``q0 = 0``.  A scenario draws everything random
from the Generator it is given (one per trial, see :mod:`cwbc.sim.runner`).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from .._checks import check_range, choice, validate_fields
from ..model import backbone, tip
from ..references import (
    DEFAULT_DURATION,
    TRACKING_KINDS,
    Reference,
    SampledReference,
    load_csv_reference,
    make_reference,
)
from ..robot import RobotSpec
from ..teleop.complexity import teleop_metrics
from ..teleop.operators import RandomOperator, RandomOperatorModel, ScriptOperator
from ..teleop.virtual import VirtualRobot, virtual_trajectory
from .obstacles import MovingSpheres, dynamic_obstacles
from .plots import TrialRecord
from .teleop_report import teleop_report

__all__ = [
    "TrialSetup",
    "Scenario",
    "SCENARIOS",
    "SCENARIO_NAMES",
    "REACH_FRACTION",
    "REACH_DURATION",
    "OBSTACLE_CIRCLE_RADIUS",
    "TELEOP_DURATION",
    "teleop_trial",
    "get_scenario",
    "resolve_scenarios",
    "file_scenario",
]


class ShapeReference(Protocol):
    """A time-varying backbone reference (tele-operation: the virtual robot's
    :class:`~cwbc.teleop.VirtualTrajectory`)."""

    def backbones(self, spec: RobotSpec, t: np.ndarray, points_per_segment: int) -> np.ndarray:
        """Backbones ``(n, m, 3)`` (m) at times ``t (n,)`` (s)."""
        ...


#: ``metrics_hook(arrays, metrics) -> extra metrics`` of a trial (SI, JSON-ready).
MetricsHook = Callable[[Mapping[str, np.ndarray], Mapping[str, float]], Mapping[str, float]]
#: ``report(trials, summary, out_or_None) -> figure paths`` of a scenario (see :class:`Scenario`).
ScenarioReport = Callable[[Sequence[TrialRecord], dict[str, Any], Path | None], list[Path]]

#: Reaching targets are drawn uniformly from this central fraction of each actuation range.
REACH_FRACTION = 0.6
#: Duration of a reaching trial (s).
REACH_DURATION = 3.0
#: Radius of the circle tracked in the dynamic-obstacle scenario (m).
OBSTACLE_CIRCLE_RADIUS = 0.05
#: Default length of a tele-operation trial (s).
TELEOP_DURATION = 10.0


@dataclass(frozen=True)
class TrialSetup:
    """Everything one trial needs besides the robot, controller and plant.

    reference : tip reference p(t) (m).  q0 : (nq,) start configuration.  duration : s.
    shape_q : (nq,) or None, the configuration whose backbone is the shape reference
    (reaching); the runner evaluates it at whatever points per segment it needs.
    obstacles : MovingSpheres or None.  params : JSON-ready random parameters of the trial.
    """

    scenario: str
    reference: Reference
    q0: np.ndarray
    duration: float
    shape_q: np.ndarray | None = None
    obstacles: MovingSpheres | None = None
    params: Mapping[str, Any] = field(default_factory=dict)
    kind: str = choice("tracking", ("tracking", "obstacles", "reaching", "teleop"))
    # optional hooks (tele-operation, :func:`teleop_trial`): a time-varying shape reference
    # with ``backbones(spec, t (n,), pps) -> (n, m, 3)``; ``preview=False`` hands the controller
    # only the references at the present time (held over its horizon), never the future;
    # ``metrics_hook(arrays, metrics) -> dict`` adds per-trial metrics.
    shape_reference: ShapeReference | None = None
    preview: bool = True
    metrics_hook: MetricsHook | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        validate_fields(self)
        object.__setattr__(self, "duration", check_range(self.duration, "duration", 0.0, lo_open=True, unit="s"))

    def shape_ref(self, spec: RobotSpec, points_per_segment: int) -> np.ndarray | None:
        """The reference backbone ``(m, 3)`` at ``points_per_segment``, or None."""
        if self.shape_q is None:
            return None
        return backbone(spec, self.shape_q, points_per_segment)


@dataclass(frozen=True)
class Scenario:
    """A named task: ``make(spec, rng, duration)`` -> :class:`TrialSetup`."""

    name: str
    kind: str
    default_duration: float
    description: str
    make: Callable[[RobotSpec, np.random.Generator, float], TrialSetup] = field(repr=False)
    #: optional ``report(trials, summary, out_or_None) -> [figure paths]``: adds scenario keys to
    #: summary.json before it is written and writes extra figures (tele-operation: efficiency bars)
    report: ScenarioReport | None = field(default=None, repr=False)

    def trial(self, spec: RobotSpec, rng: np.random.Generator, duration: float | None = None) -> TrialSetup:
        """Draw one trial; ``duration`` (s) overrides the default."""
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a numpy.random.Generator")
        if duration is None:
            duration = self.default_duration
        return self.make(spec, rng, check_range(duration, "duration", 0.0, lo_open=True, unit="s"))


def _tracking(kind: str) -> Scenario:
    def make(spec: RobotSpec, rng: np.random.Generator, duration: float) -> TrialSetup:
        ref = make_reference(kind, rng, duration=duration)
        return TrialSetup(
            scenario=kind, reference=ref, q0=spec.zero(), duration=duration, params=dict(ref.params), kind="tracking"
        )

    return Scenario(kind, "tracking", DEFAULT_DURATION, f"track the paper's {kind} reference, random parameters", make)


def _obstacles_make(spec: RobotSpec, rng: np.random.Generator, duration: float) -> TrialSetup:
    ref = make_reference("circle", None, duration=duration, r=OBSTACLE_CIRCLE_RADIUS)
    obs = dynamic_obstacles(rng)
    params = {"r": OBSTACLE_CIRCLE_RADIUS, "phases": [s.phase for s in obs.spheres]}
    return TrialSetup(
        scenario="obstacles",
        reference=ref,
        q0=spec.zero(),
        duration=duration,
        obstacles=obs,
        params=params,
        kind="obstacles",
    )


def _reaching_make(spec: RobotSpec, rng: np.random.Generator, duration: float) -> TrialSetup:
    mid = 0.5 * (spec.q_min + spec.q_max)
    half = 0.5 * (spec.q_max - spec.q_min) * REACH_FRACTION
    q_star = rng.uniform(mid - half, mid + half)
    p = tip(spec, q_star)
    ref = SampledReference(times=np.array([0.0, duration]), points=np.stack([p, p]), name="reaching")
    return TrialSetup(
        scenario="reaching",
        reference=ref,
        q0=spec.zero(),
        duration=duration,
        shape_q=q_star,
        params={"q_target": q_star.tolist(), "tip_target": p.tolist()},
        kind="reaching",
    )


def teleop_trial(
    spec: RobotSpec,
    rng: np.random.Generator,
    duration: float = TELEOP_DURATION,
    model: RandomOperatorModel = RandomOperatorModel(),
    script: str | None = None,
) -> TrialSetup:
    """One tele-operation trial: a random operator (or a ``script`` text) drives the virtual
    robot; the trial's reference is its tip and backbone, seen only at the present time
    (``preview=False``: the current backbone and tip, held over the controller's horizon).
    Per-trial metrics add the command complexity and efficiency of :mod:`cwbc.teleop.complexity`."""
    if script is not None:
        op: ScriptOperator | RandomOperator = ScriptOperator(text=script)
        params: dict[str, Any] = {"operator": "script"}
    else:
        op = RandomOperator(spec, rng, duration, model)
        params = {"operator": "random", **op.params}
    params["n_commands"] = len(op.items)
    params["script"] = "".join(f"{t:.3f} {c.describe()}\n" for t, c in op.items)
    vr = VirtualRobot(spec, jog_c=model.jog_c, jog_dl=model.jog_dl)
    traj = virtual_trajectory(spec, op.items, duration + 1.0, robot=vr, params={"operator": params["operator"]})
    return TrialSetup(
        scenario="teleop",
        reference=traj,
        q0=spec.zero(),
        duration=duration,
        params=params,
        kind="teleop",
        shape_reference=traj,
        preview=False,
        metrics_hook=functools.partial(teleop_metrics, length=float(sum(s.l0 for s in spec.segments))),
    )


def _teleop_make(spec: RobotSpec, rng: np.random.Generator, duration: float) -> TrialSetup:
    return teleop_trial(spec, rng, duration)


SCENARIOS: Mapping[str, Scenario] = MappingProxyType(
    {
        **{k: _tracking(k) for k in TRACKING_KINDS},
        "obstacles": Scenario(
            "obstacles",
            "obstacles",
            DEFAULT_DURATION,
            "track a 0.05 m circle while two spheres oscillate; clearance >= 0.02 m",
            _obstacles_make,
        ),
        "reaching": Scenario(
            "reaching",
            "reaching",
            REACH_DURATION,
            "reach the tip and backbone of a random feasible configuration",
            _reaching_make,
        ),
        "teleop": Scenario(
            "teleop",
            "teleop",
            TELEOP_DURATION,
            "track the tip and backbone of a virtual robot driven by a random operator (cwbc.teleop)",
            _teleop_make,
            teleop_report,
        ),
    }
)

#: Every name accepted by :func:`resolve_scenarios` (and ``cwbc simulate --scenario``).
SCENARIO_NAMES = (*TRACKING_KINDS, "obstacles", "reaching", "teleop", "all-tracking")


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIO_NAMES)}") from None


def resolve_scenarios(name: str) -> list[Scenario]:
    """A scenario name -> the list of scenarios it runs ("all-tracking" -> the five tracking ones)."""
    if name == "all-tracking":
        return [SCENARIOS[k] for k in TRACKING_KINDS]
    return [get_scenario(name)]


def file_scenario(path: str | os.PathLike[str]) -> Scenario:
    """A tracking scenario from a CSV reference (``t,x,y,z``; see
    :func:`cwbc.references.load_csv_reference`); its duration is the file's time span.
    Every trial is the same reference (only the controller's seed differs)."""
    ref = load_csv_reference(path)

    def make(spec: RobotSpec, rng: np.random.Generator, duration: float) -> TrialSetup:
        return TrialSetup(
            scenario="file",
            reference=ref,
            q0=spec.zero(),
            duration=duration,
            params={"source": ref.source},
            kind="tracking",
        )

    return Scenario("file", "tracking", ref.duration, f"track the reference in {ref.source}", make)
