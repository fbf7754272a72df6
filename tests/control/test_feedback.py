"""Whole-shape feedback: the offset estimate, the wrapper, and what it buys on a robot that is not the model."""

from __future__ import annotations

import numpy as np
import pytest

from cwbc import RobotSpec, backbone
from cwbc.control import MPPI, Controller, MPPIConfig, ShapeCorrectedModel, ShapeFeedback, ShapeSensing
from cwbc.plant import PlantFactory
from cwbc.sim import MPPIFactory, SimConfig
from cwbc.sim.runner import run_trials
from cwbc.sim.scenarios import get_scenario


def test_offset_is_an_exponential_filter_of_the_measured_offsets():
    spec = RobotSpec.default()
    q = spec.zero()
    x0 = backbone(spec, q, 5)
    m = ShapeCorrectedModel(spec, gain=0.25)
    d1, d2 = np.full_like(x0, 1e-3), np.full_like(x0, -2e-3)
    m.measure(q, x0 + d1, 5)  # the first measurement is taken as it is
    np.testing.assert_allclose(m.backbone(q, 5), x0 + d1, atol=1e-15)
    m.measure(q, x0 + d2, 5)
    np.testing.assert_allclose(m.offset[5], d1 + 0.25 * (d2 - d1), atol=1e-15)
    # the offset is held at any other actuation; the sampling without a measurement is the model
    q2 = spec.q_min * 0.3
    np.testing.assert_allclose(m.backbone(q2, 5), backbone(spec, q2, 5) + m.offset[5], atol=1e-15)
    np.testing.assert_allclose(m.backbone(q2, 4), backbone(spec, q2, 4), atol=0)
    m.reset()
    np.testing.assert_allclose(m.backbone(q, 5), x0, atol=0)


@pytest.mark.parametrize("gain", [0.0, -0.1, 1.5, float("nan"), "0.5", True])
def test_gain_outside_the_range_is_refused(gain):
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        ShapeCorrectedModel(RobotSpec.default(), gain=gain)


def test_measured_backbone_of_the_wrong_size_or_nan_is_refused():
    spec = RobotSpec.default()
    m = ShapeCorrectedModel(spec)
    with pytest.raises(ValueError, match=r"\(15, 3\)"):
        m.measure(spec.zero(), np.zeros((14, 3)), 5)
    bad = backbone(spec, spec.zero(), 5)
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        m.measure(spec.zero(), bad, 5)


def test_wrapper_is_a_controller_that_senses_and_reset_forgets_the_offset():
    spec = RobotSpec.default()
    corrected = ShapeCorrectedModel(spec)
    ctrl = ShapeFeedback(MPPI(spec, MPPIConfig(seed=0, samples=50), model=corrected), corrected, 10)
    assert isinstance(ctrl, Controller) and isinstance(ctrl, ShapeSensing)
    assert not isinstance(MPPI(spec, MPPIConfig(seed=0, samples=50)), ShapeSensing)
    assert ctrl.config.horizon == 10  # the wrapped controller's settings
    q = spec.zero()
    ctrl.observe_shape(q, backbone(spec, q, 10) + 1e-3)
    assert corrected.offset
    ctrl.reset()
    assert not corrected.offset


def test_a_constant_shape_offset_is_removed_by_feedback():
    """A plant whose every point sits 3 mm off the model: without feedback the controller puts
    the *model's* tip on the target (3 mm error on the plant); with it, the plant's tip."""
    spec = RobotSpec.default()
    off = np.array([0.003, 0.0, 0.0])
    target = np.array([0.03, 0.01, 0.135])
    errs = {}
    for fb in (False, True):
        corrected = ShapeCorrectedModel(spec, gain=1.0)
        mppi = MPPI(spec, MPPIConfig(seed=1), model=corrected if fb else None)
        q = spec.zero()
        for _ in range(40):
            q = mppi.step(q, target)
            if fb:
                corrected.measure(q, backbone(spec, q, 10) + off, 10)
        errs[fb] = float(np.linalg.norm(backbone(spec, q, 10)[-1] + off - target))
    assert errs[False] == pytest.approx(0.003, abs=3e-4)
    assert errs[True] < 3e-4


def test_shape_feedback_on_the_cosserat_plant_with_lag():
    """The Cosserat rod with 20 ms lag is not the kinematic model: feedback of the measured shape
    cuts the steady-state tip error several fold, with and without sensor noise, and the noise
    stream is the trial's own (same seed, same result; it does not move the scenario's draws)."""
    spec = RobotSpec.default()
    plant = PlantFactory("cosserat", 0.02)
    circle = get_scenario("circle")

    def run(fb: bool, noise: float = 0.0) -> list:
        cfg = SimConfig(duration=3.0, settle_window=1.5, sensor_noise=noise, check_reachability=False)
        return run_trials(spec, circle, MPPIFactory(shape_feedback=fb), 1, 0, 1, cfg, plant)

    plain, fed, noisy = run(False)[0], run(True)[0], run(True, 5e-4)[0]
    ss = {k: r.metrics["tip_ss_mean_m"] for k, r in (("plain", plain), ("fed", fed), ("noisy", noisy))}
    assert ss["plain"] > 3e-3  # the model mismatch the feedback is for
    assert ss["fed"] < ss["plain"] / 5
    assert ss["noisy"] < ss["plain"] / 3
    np.testing.assert_array_equal(plain.arrays["tip_ref"], noisy.arrays["tip_ref"])
    assert not np.array_equal(fed.arrays["q"], noisy.arrays["q"])
    np.testing.assert_array_equal(run(True, 5e-4)[0].arrays["q"], noisy.arrays["q"])


def test_cli_options_reach_the_controller(tmp_path):
    """cwbc simulate --shape-feedback --feedback-gain G --sensor-noise-mm S: the run records them."""
    import json

    from click.testing import CliRunner

    from cwbc_cli.main import cli

    out = tmp_path / "fb"
    args = ["simulate", "--scenario", "circle", "--duration", "0.2", "--plant", "cosserat", "--shape-feedback"]
    args += ["--feedback-gain", "0.3", "--sensor-noise-mm", "0.2", "--no-figures", "--quiet", "--out", str(out)]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["controller"]["shape_feedback"]["gain"] == 0.3
    assert summary["config"]["sim"]["sensor_noise"] == pytest.approx(2e-4)
