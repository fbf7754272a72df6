"""Gradient-based whole-body MPC: the MPPI objective as a CasADi NLP, solved by IPOPT or SQP.

Shapes: T horizon, nq actuation size, m backbone points, ks spheres, kc capsules.

**Problem.**  The decision variable is the actuation sequence ``U = (q_0 .. q_{T-1})`` (T, nq)
-- with the quasi-static model the actuation is the state, so there are no dynamics
constraints, only bounds (the robot's limits, the run-time bounds of :meth:`GradientMPC.set_bounds`
and an optional trust region ``|q_t - q| <= (t + 1) max_step``).  The objective is the one of
:func:`cwbc.control.costs.horizon_cost` (tip, shape, smoothness, terminal, posture; with the
optional ``tip_metric`` and ``segment_shape_scale``), term by term, except the obstacle term:
the MPPI barrier is a step function (no gradient), so here clearance is a smooth constraint on
the signed distance of *every* backbone point at every step,

    d(x_{t,i}, O_t) >= clearance + clearance_margin - s_t,     s_t >= 0,

with a slack ``s_t`` per step priced ``w_obs (s_t / ramp + (s_t / ramp)^2)`` -- the linear
ramp of the MPPI barrier, an exact L1 penalty: when the clearance can be kept the slack is
zero ("soft", default); ``obstacle_mode="hard"`` drops the slack (infeasible when an obstacle
sweeps over the robot).  Sphere and capsule distances are written in CasADi (parameters: their
positions at every horizon step); an :class:`~cwbc.geometry.SDFObstacle` (any numpy
signed-distance function) is linearized each step at the warm-start backbone: the constraint
becomes ``d(xb) + n . (x - xb) >= clearance`` with ``n`` its central-difference gradient.

**Models.**  ``model="nonlinear"``: the exact closed-form backbone of every step
(:func:`cwbc.model.symbolic.backbone_expr`), exact Hessian of the Lagrangian.
``model="linear"``: the first-order model MPPI uses, ``x_t = x0 + J (q_t - q)`` with the exact
Jacobian at the current actuation (parameters of the NLP); without obstacles this is a convex
QP, and a trust region (``max_step``, default 2 mm with this model as in MPPI) keeps the
prediction honest.  ``GradientMPC(..., model=sym)`` replaces the closed form by any CasADi
backbone function, e.g. the learned hybrid from :func:`cwbc.learn.export.export_symbolic`
(the integrated ODE graph is large: solves are much slower with the nonlinear model).

**Built once.**  Every solver is built at the first step that needs it and cached (per robot,
settings and obstacle structure (ks, kc, sdf)), with everything that changes between steps as
parameters: current actuation, references, weights (so :meth:`set_weights` does not rebuild),
tip metric, posture projector, obstacle positions.  The variables are scaled to millimetres and
the objective by :data:`OBJ_SCALE` so that IPOPT's absolute tolerances and bound pushes mean
something (cable ranges are +-15 mm); IPOPT's own gradient scaling is off.

**Warm start.**  Each step starts from the previous solution shifted by one step (last entry
repeated), primal and dual (bound multipliers and constraint multipliers shifted block by block),
with IPOPT's ``warm_start_init_point``.  :meth:`GradientMPC.step` also takes ``guess=`` (T, nq),
a primal start from elsewhere (the MPPI plan, see :class:`MPCFromMPPI`).

**Warm starts between the two controllers** (the issue's ``mppi+mpc`` and ``mpc<-mppi``):
:class:`MPPIFromMPC` runs the MPC first and seeds the MPPI nominal sequence with its plan, MPPI
returns the command; :class:`MPCFromMPPI` runs MPPI first and starts the MPC from its plan, the
MPC returns the command.  ``benchmarks/bench_mpc.py`` measures both.

Modules: :mod:`.config` (settings, step diagnostics, constants), :mod:`.nlp` (the parametric
NLP and its solver), :mod:`.controller` (:class:`GradientMPC`), :mod:`.pairs` (the two
MPPI/MPC combinations).
"""

from .config import (
    CLEARANCE_ROWS,
    MPC_HESSIANS,
    MPC_MODELS,
    MPC_SOLVERS,
    OBJ_SCALE,
    OBSTACLE_MODES,
    SUCCESS_STATUSES,
    MPCConfig,
    MPCStepInfo,
)
from .controller import GradientMPC
from .pairs import MPCFromMPPI, MPPIFromMPC

__all__ = [
    "MPCConfig",
    "GradientMPC",
    "MPCStepInfo",
    "MPCFromMPPI",
    "MPPIFromMPC",
    "MPC_MODELS",
    "MPC_SOLVERS",
    "CLEARANCE_ROWS",
    "MPC_HESSIANS",
    "OBSTACLE_MODES",
    "OBJ_SCALE",
    "SUCCESS_STATUSES",
]
