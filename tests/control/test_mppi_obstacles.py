"""MPPI's later sampling iterations (MPPIConfig.iterations, cwbc.control.mppi_refine)."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc import RobotSpec
from cwbc.control import MPPI, MPPIConfig, Sphere
from cwbc.control.costs import tip_nullspace_projector
from cwbc.control.mppi import _knot_weights
from cwbc.control.mppi_refine import draw_refinement
from cwbc.model.jacobian import jacobian
from cwbc.sim import MPPIFactory, SimConfig
from cwbc.sim.runner import run_trials
from cwbc.sim.scenarios import get_scenario

SPEC = RobotSpec.default()
ONE = dict(iterations=1)
TARGET = [0.03, 0.01, 0.135]
SPHERE = [Sphere([0.02, 0.0, 0.12], 0.01)]


def test_the_second_iteration_never_returns_a_costlier_plan():
    """Same seed, same state: the first iteration is identical, the second starts from its plan
    (sample 0) and may only lower the objective of the step (the obstacle barrier included)."""
    gains = []
    for seed in range(4):
        q = SPEC.zero()
        warm = MPPI(SPEC, MPPIConfig(seed=seed, **ONE))
        for _ in range(3):  # move toward the sphere first, so the barrier matters
            q = warm.step(q, TARGET, obstacles=SPHERE)
        costs = []
        for iters in (1, 2):
            ctrl = MPPI(SPEC, MPPIConfig(seed=seed, iterations=iters))
            ctrl.step(q, TARGET, obstacles=SPHERE)
            plan = ctrl.plan
            costs.append(float(ctrl._cost(np.ascontiguousarray(plan[None]))[0]))  # the step's objective
        assert costs[1] <= costs[0] * (1 + 1e-9) + 1e-12
        gains.append(costs[0] - costs[1])
    assert max(gains) > 0  # and it does lower it


def test_the_null_space_noise_leaves_the_tip_where_it_is():
    q = np.array([0.001, 0.002, -0.001, 0.0, 0.001, 0.0, -0.001, 0.0, 0.002])
    J = jacobian(SPEC, q, 10, method="central")
    Jtip = J[-3:]
    P = tip_nullspace_projector(Jtip)
    T, nq, K = 10, SPEC.nq, 200
    plan = np.broadcast_to(q, (T, nq)).copy()
    out = np.empty((K, T, nq))
    wide = np.full((T, nq), 1.0)
    sig = np.full(nq, 3e-4)
    nr = draw_refinement(
        np.random.default_rng(0), out, plan, plan.copy(), -wide, wide, _knot_weights(T, 2), sig, 3 * sig, sig, P, 100
    )
    assert nr == 100
    assert np.array_equal(out[0], plan)  # the plan itself is sample 0
    moved = out[nr:] - plan  # guide = plan: the blends are only the null-space noise
    assert np.abs(moved).max() > 1e-4  # they do move the body ...
    assert np.abs(moved @ Jtip.T).max() < 1e-12  # ... not the tip (to first order)
    assert np.abs(out[1:nr] - plan).max() > 0


def test_without_obstacles_only_one_iteration_runs():
    """Without obstacles the guide is the bounded minimum of the quadratic: the commands are
    those of one iteration, exactly."""
    a, b = MPPI(SPEC, MPPIConfig(seed=3)), MPPI(SPEC, MPPIConfig(seed=3, **ONE))
    qa = qb = SPEC.zero()
    for _ in range(5):
        qa, qb = a.step(qa, TARGET), b.step(qb, TARGET)
        assert np.array_equal(qa, qb)


def test_the_obstacle_scenario_keeps_clearance_and_tracks_better_with_two_iterations():
    """Trial 0 of seed 0, 5 s (as `cwbc simulate --scenario obstacles --duration 5`): one iteration
    gives a steady mean of 2.4 mm, two 0.4 mm; both keep the 20 mm requirement."""
    cfg = SimConfig(duration=5.0, check_reachability=False)
    scen = get_scenario("obstacles")
    one = run_trials(SPEC, scen, MPPIFactory(MPPIConfig(**ONE)), 1, 0, 1, cfg)[0].metrics
    two = run_trials(SPEC, scen, MPPIFactory(MPPIConfig()), 1, 0, 1, cfg)[0].metrics
    assert two["min_clearance_m"] >= 0.02 and one["min_clearance_m"] >= 0.02
    assert two["tip_ss_mean_m"] <= 1e-3 < one["tip_ss_mean_m"]


@pytest.mark.parametrize(
    ("field", "value"),
    [("iterations", 0), ("refine_sigma_scale", 0.0), ("refine_blend", 1.5), ("refine_nullspace", -1.0),
     ("refine_samples", 1), ("refine_samples", -3), ("refine_trigger", "sometimes")],
)  # fmt: skip
def test_bad_refinement_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        MPPIConfig(**{field: value})


def test_the_guide_trigger_refines_exactly_the_steps_whose_guide_group_is_barred():
    """Three controllers on the same inputs, plan and random stream every step: the default
    (refine where the barrier acts on a guide-group sample), "any" (where it acts on any sample)
    and one iteration.  The default's command is the one-iteration command in steps whose guide
    group is clear and the "any" command in steps where it is barred; both kinds of step occur
    (a sphere beside the body, which only the noisier shifted-plan samples touch, then the one
    beside the target, which bars the guide's neighbourhood)."""
    beside = [Sphere([0.045, 0.0, 0.09], 0.01)]
    ctrls = {
        k: MPPI(SPEC, MPPIConfig(**kw)) for k, kw in (("guide", {}), ("any", dict(refine_trigger="any")), ("one", ONE))
    }
    cost = ctrls["guide"]._cost
    plain = type(cost).obstacle_cost
    guide_barred: list[bool] = []

    def recording(self, U, groups=(), offsets=None):
        out = plain(self, U, groups, offsets)
        if offsets is not None:  # the first iteration: the guide group comes as offsets
            guide_barred.append(bool(out[U.shape[0] :].max() > 0))
        return out

    cost.obstacle_cost = recording.__get__(cost)
    q, plan = SPEC.zero(), None
    kinds = set()
    for k in range(14):
        cmd = {}
        for name, c in ctrls.items():
            c.reset(seed=100 + k)
            if plan is not None:
                c.warm_start(plan)
            cmd[name] = c.step(q, TARGET, obstacles=beside if k < 7 else SPHERE)
        barred = guide_barred[-1]
        acted = not np.array_equal(cmd["any"], cmd["one"])  # the "any" trigger refined
        if barred:
            assert np.array_equal(cmd["guide"], cmd["any"])
        else:
            assert np.array_equal(cmd["guide"], cmd["one"])
        kinds.add((barred, acted))
        q, plan = cmd["guide"], ctrls["guide"].plan
    assert (True, True) in kinds and (False, True) in kinds, kinds  # refined, and skipped where "any" refines


def test_the_later_iterations_draw_at_most_samples(monkeypatch):
    """refine_samples (default 500) above samples draws every sample, no more; below, that many."""
    import cwbc.control.mppi as mppi_module

    drawn = []
    real = mppi_module.draw_refinement

    def recording(rng, out, *args):
        drawn.append(out.shape[0])
        return real(rng, out, *args)

    monkeypatch.setattr(mppi_module, "draw_refinement", recording)
    for samples, refine, want in ((300, 500, 300), (1000, 500, 500), (400, 0, 400)):
        drawn.clear()
        ctrl = MPPI(SPEC, MPPIConfig(samples=samples, refine_samples=refine, refine_trigger="any"))
        q = SPEC.zero()
        for _ in range(4):
            q = ctrl.step(q, TARGET, obstacles=SPHERE)
        assert drawn and set(drawn) == {want}
