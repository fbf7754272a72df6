"""Cosserat plant against analytic rod mechanics, its reduction to the kinematic model, and
the lag / noise wrappers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import cwbc
from cwbc import RobotSpec
from cwbc.plant import ActuatorLag, CosseratPlant, SensorNoise
from cwbc.robot import PlantParams

from ..conftest import random_q

G = 9.81


def with_plant(spec: RobotSpec, **changes) -> RobotSpec:
    return dataclasses.replace(spec, plant=dataclasses.replace(spec.plant, **changes))


def ideal(spec: RobotSpec) -> RobotSpec:
    return with_plant(spec, gravity=(0.0, 0.0, 0.0), tendon_coupling=0.0)


def test_weightless_unloaded_uncoupled_plant_is_the_kinematic_model(any_spec, rng):
    spec = ideal(any_spec)
    q = random_q(spec, rng, (6,))
    fine = CosseratPlant(spec, steps_per_point=16).equilibrium(q)
    np.testing.assert_allclose(fine, cwbc.backbone(spec, q), atol=1e-9)
    # the default discretization (2 RK4 steps between points) is micrometre-accurate even at
    # the 300 1/m curvature of the five-segment robot
    default = CosseratPlant(spec).equilibrium(q)
    np.testing.assert_allclose(default, cwbc.backbone(spec, q), atol=5e-6)


def test_straight_rod_compresses_under_its_own_weight(spec):
    # axial strain n_z / EA with n_z(s) = -rho A g (L - s): the tip drops by rho g L^2 / (2 E)
    sp = with_plant(spec, tendon_coupling=0.0)
    tip = CosseratPlant(sp, 1).equilibrium(sp.zero())[-1]
    L, p = sp.rest_length, sp.plant
    expected = L - p.density * G * L**2 / (2 * p.youngs_modulus)
    assert tip[2] == pytest.approx(expected, abs=1e-10)
    assert np.abs(tip[:2]).max() < 1e-12


def test_horizontal_cantilever_sag_matches_timoshenko_beam(spec):
    # gravity across the straight rod (as if it were mounted horizontally); a stiff rod keeps
    # the deflection small so linear beam theory holds: w L^4 / (8 EI) + w L^2 / (2 k GA)
    sp = with_plant(spec, youngs_modulus=2e9, shear_modulus=0.7e9, gravity=(-G, 0.0, 0.0), tendon_coupling=0.0)
    tip = CosseratPlant(sp, 1, steps_per_point=16).equilibrium(sp.zero())[-1]
    p = sp.plant
    w = p.density * p.area * G
    EI = p.youngs_modulus * p.second_moment
    GA = p.shear_modulus * p.area
    L = sp.rest_length
    expected = w * L**4 / (8 * EI) + w * L**2 / (2 * GA)
    assert -tip[0] == pytest.approx(expected, rel=2e-3)


def test_tip_force_deflection(spec):
    sp = with_plant(spec, youngs_modulus=2e9, shear_modulus=0.7e9, gravity=(0.0, 0.0, 0.0), tendon_coupling=0.0)
    plant = CosseratPlant(sp, 1, steps_per_point=16)
    F = 0.05
    plant.set_load(tip_force=(0.0, F, 0.0))
    tip = plant.equilibrium(sp.zero())[-1]
    p = sp.plant
    L = sp.rest_length
    expected = F * L**3 / (3 * p.youngs_modulus * p.second_moment) + F * L / (p.shear_modulus * p.area)
    assert tip[1] == pytest.approx(expected, rel=2e-3)


def test_pure_tip_moment_bends_into_an_exact_arc(spec):
    # a moment M about y on a weightless straight rod: constant curvature M / EI (exact, large deflection)
    sp = with_plant(spec, gravity=(0.0, 0.0, 0.0), tendon_coupling=0.0)
    p = sp.plant
    EI = p.youngs_modulus * p.second_moment
    kappa = 10.0  # 1/m: a 0.15 m rod bends by 1.5 rad
    plant = CosseratPlant(sp, 5, steps_per_point=8)
    plant.set_load(tip_moment=(0.0, kappa * EI, 0.0))
    pts = plant.equilibrium(sp.zero())
    s = sp.rest_length * np.arange(1, 16) / 15
    # extension of the neutral axis is zero (no axial force); arc toward +x
    exp = np.stack([(1 - np.cos(kappa * s)) / kappa, np.zeros_like(s), np.sin(kappa * s) / kappa], axis=-1)
    np.testing.assert_allclose(pts, exp, atol=1e-8)


def test_tendon_coupling_equals_a_modified_kinematic_model(spec):
    # bend only the distal segment; coupling adds gamma * u_3 to segments 1 and 2 and compresses them
    gamma = 0.05
    sp = with_plant(spec, gravity=(0.0, 0.0, 0.0), tendon_coupling=gamma)
    q = np.zeros(9)
    q[6], q[7], q[8] = 0.01, 0.008, -0.004
    pts = CosseratPlant(sp, 4, steps_per_point=8).equilibrium(q)
    p = sp.plant
    EI, EA = p.youngs_modulus * p.second_moment, p.youngs_modulus * p.area
    seg = sp.segments
    l3 = seg[2].l0 + q[6]
    u3 = np.array([-q[8] / (l3 * seg[2].d), q[7] / (l3 * seg[2].d)])
    vz = 1 - gamma * EI * np.linalg.norm(u3) / (seg[2].d * EA)
    q_equiv = q.copy()
    for i in range(2):
        l = seg[i].l0
        angle_y, angle_x = gamma * u3[1] * l, gamma * u3[0] * l  # bending angles keep their value
        q_equiv[3 * i] = l * vz - seg[i].l0
        q_equiv[3 * i + 1] = angle_y * seg[i].d
        q_equiv[3 * i + 2] = -angle_x * seg[i].d
    np.testing.assert_allclose(pts, cwbc.backbone(sp, q_equiv, 4), atol=1e-8)


def test_default_plant_differs_from_the_model_by_millimetres(spec, rng):
    q = random_q(spec, rng, (40,))
    err = np.linalg.norm(CosseratPlant(spec).equilibrium(q) - cwbc.backbone(spec, q), axis=-1)
    assert 1e-3 < err.mean() < 2e-2  # several millimetres on average, not metres
    assert err[:, 0].mean() < err[:, -1].mean()  # errors grow from the base to the tip


def test_warm_start_does_not_change_the_answer(spec, rng):
    q = random_q(spec, rng, (5,))
    warm = CosseratPlant(spec)
    seq = warm.equilibrium(q)
    cold = np.stack([CosseratPlant(spec).equilibrium(qi) for qi in q])
    np.testing.assert_allclose(seq, cold, atol=1e-10)


def test_plant_protocol_and_checks(spec, rng):
    plant = CosseratPlant(spec)
    q = random_q(spec, rng)
    plant.reset(spec.zero())
    np.testing.assert_array_equal(plant.apply(q, 0.02), q)
    np.testing.assert_allclose(plant.backbone(), plant.equilibrium(q), atol=1e-12)
    assert plant.backbone(3).shape == (9, 3)
    bad = q.copy()
    bad[2] = 0.5
    with pytest.raises(ValueError, match=r"q_cmd\[2\].*outside its limits"):
        plant.apply(bad, 0.02)
    with pytest.raises(ValueError, match="NaN"):
        plant.apply(np.full(9, np.nan), 0.02)
    with pytest.raises(ValueError, match="tip_force"):
        plant.set_load(tip_force=(1.0, 2.0))


def test_soft_rod_is_solved_by_load_continuation(spec):
    # so soft that Newton from zero fails: the solver ramps the load up and still finds the
    # hanging equilibrium (a bent rod drops far below its unloaded tip)
    soft = with_plant(spec, youngs_modulus=1e5, shear_modulus=3e4)
    q = np.zeros(9)
    q[1::3] = 0.01
    plant = CosseratPlant(soft)
    tip = plant.equilibrium(q)[-1]
    assert plant.last_residual < 1e-8
    assert tip[2] < cwbc.tip(spec, q)[2] - 0.02


def test_actuator_lag_step_response(spec):
    plant = ActuatorLag(CosseratPlant(ideal(spec)), tau=0.1)
    plant.reset(spec.zero())
    target = np.full(9, 0.01)
    dt, t = 0.01, 0.0
    for _ in range(30):
        q = plant.apply(target, dt)
        t += dt
        np.testing.assert_allclose(q, target * (1 - np.exp(-t / 0.1)), rtol=1e-12)
        assert np.all(q <= spec.q_max) and np.all(q >= spec.q_min)
    with pytest.raises(ValueError, match="tau"):
        ActuatorLag(plant, tau=0.0)
    with pytest.raises(ValueError, match="dt"):
        plant.apply(target, -1.0)


def test_sensor_noise_is_seeded_and_metrics_see_the_truth(spec, rng):
    q = random_q(spec, rng)

    def run(seed):
        noisy = SensorNoise(CosseratPlant(spec), np.random.default_rng(seed), sigma_q=1e-4, sigma_backbone=1e-4)
        noisy.reset(spec.zero())
        return noisy.apply(q, 0.02), noisy.measured_backbone(), noisy.backbone()

    a, b = run(1), run(1)
    c = run(2)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])
    np.testing.assert_array_equal(a[2], c[2])  # the true backbone is not noisy
    assert 1e-5 < np.std(a[0] - q) < 1e-3
    with pytest.raises(ValueError, match="rng"):
        SensorNoise(CosseratPlant(spec), rng=42)


def test_plant_params_validation_and_toml(tmp_path):
    with pytest.raises(ValueError, match="youngs_modulus"):
        PlantParams(youngs_modulus=-1.0)
    with pytest.raises(ValueError, match="tendon_coupling"):
        PlantParams(tendon_coupling=1.5)
    with pytest.raises(ValueError, match="gravity"):
        PlantParams(gravity=(0.0, 9.81))
    path = tmp_path / "r.toml"
    path.write_text("[[segments]]\nl0 = 0.05\nd = 0.0075\n[plant]\nyoungs_modulus = 1e7\nviscosity = 3\n")
    with pytest.raises(ValueError, match=r"\[plant\].*unknown key.*viscosity"):
        RobotSpec.from_toml(path)
    path.write_text("[[segments]]\nl0 = 0.05\nd = 0.0075\n[plant]\nyoungs_modulus = 1e7\ngravity = [0, 0, -1.62]\n")
    spec = RobotSpec.from_toml(path)
    assert spec.plant.youngs_modulus == 1e7 and spec.plant.gravity == (0.0, 0.0, -1.62)
    assert spec.plant.density == PlantParams().density


def test_plant_factory(spec):
    from cwbc.plant import NominalPlant, PlantFactory

    assert isinstance(PlantFactory()(spec), NominalPlant)
    assert isinstance(PlantFactory("cosserat")(spec), CosseratPlant)
    lagged = PlantFactory("cosserat", lag_tau=0.03)(spec)
    assert isinstance(lagged, ActuatorLag) and lagged.tau == 0.03
    assert PlantFactory("cosserat", 0.03).__name__ == "cosserat+lag(0.03 s)"
    with pytest.raises(ValueError, match="plant must be one of nominal, cosserat"):
        PlantFactory("rubber")
    with pytest.raises(ValueError, match="lag_tau"):
        PlantFactory("nominal", lag_tau=-1.0)
    import pickle

    assert pickle.loads(pickle.dumps(PlantFactory("cosserat", 0.05))) == PlantFactory("cosserat", 0.05)


def test_simulate_on_the_cosserat_plant_is_scored_on_the_plant(tmp_path):
    # the nominal-model MPPI cannot see the sag: the error measured on the Cosserat plant is
    # millimetres while the same run on the nominal plant is sub-millimetre in steady state
    from click.testing import CliRunner

    from cwbc_cli.main import cli

    def run(plant):
        out = tmp_path / plant
        res = CliRunner().invoke(
            cli,
            [
                "simulate",
                "--scenario",
                "circle",
                "--trials",
                "1",
                "--duration",
                "2",
                "--plant",
                plant,
                "--out",
                str(out),
                "--no-figures",
                "--quiet",
            ],
            catch_exceptions=False,
        )
        assert res.exit_code == 0, res.output
        import json

        summary = json.loads((out / "summary.json").read_text())
        assert summary["config"]["plant"] == plant
        return summary["trials"][0]["metrics"]["tip_ss_mean_m"]

    nominal, cosserat = run("nominal"), run("cosserat")
    assert nominal < 1e-3 < cosserat
