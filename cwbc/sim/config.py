"""Simulation settings: :class:`SimConfig`, the MPPI factory of ``cwbc simulate`` and the run
configuration file (``--config``: ``[mppi]``, ``[weights]``, ``[sim]`` tables) it reads and writes back."""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import tomli_w

from .._checks import bounded, flag, validate_fields
from ..control import MPPI, CostWeights, MPPIConfig
from ..control.feedback import DEFAULT_FEEDBACK_GAIN, ShapeCorrectedModel, ShapeFeedback, check_feedback_gain
from ..io import read_text, to_jsonable
from ..metrics import DEFAULT_SETTLE_THRESHOLD, DEFAULT_SETTLE_WINDOW
from ..robot import RobotSpec
from .obstacles import CLEARANCE_THRESHOLD

if TYPE_CHECKING:
    from ..learn import FastHybrid

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["SimConfig", "MPPIFactory", "config_toml", "load_config_file", "DEFAULT_FEEDBACK_GAIN", "config_from_tables"]


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class SimConfig:
    """Simulation settings (SI units).

    dt : control period (s); None -> the controller's ``config.dt`` when it has one, else 0.05.
    horizon : reference horizon T handed to the controller when it has no ``config.horizon``.
    duration : run length (s); None -> the scenario's default.
    settle_window : steady-state metrics use samples with ``t >= settle_window`` (s).
    settle_threshold : settling-time threshold for tip and shape error (m).
    points_per_segment : backbone sampling recorded and used for shape errors.
    clearance_points_per_segment : dense sampling for the obstacle clearance.
    clearance_threshold : required clearance (m), reported as violations.
    check_reachability : solve an IK for every reference sample and report misses.
    sensor_noise : standard deviation (m) of the shape sensor's error on every measured backbone
        point, independent per point, axis and step (0: exact), drawn from the trial's own seed;
        only a controller with shape feedback sees the measured shape.
    """

    dt: float | None = bounded(None, gt=0, optional=True, unit="s")
    horizon: int = bounded(10, ge=1, integer=True)
    duration: float | None = bounded(None, gt=0, optional=True, unit="s")
    settle_window: float = bounded(DEFAULT_SETTLE_WINDOW, ge=0, unit="s")
    settle_threshold: float = bounded(DEFAULT_SETTLE_THRESHOLD, gt=0, unit="m")
    points_per_segment: int = bounded(10, ge=1, integer=True)
    clearance_points_per_segment: int = bounded(50, ge=1, integer=True)
    clearance_threshold: float = bounded(CLEARANCE_THRESHOLD, gt=0, unit="m")
    check_reachability: bool = flag(True)
    sensor_noise: float = bounded(0.0, ge=0, le=0.01, unit="m (a standard deviation)")

    def __post_init__(self) -> None:
        validate_fields(self, "SimConfig.")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class MPPIFactory:
    """Builds one ``cwbc.control.MPPI`` per trial with the trial's seed (imported lazily).

    config : MPPIConfig or None (defaults); weights : CostWeights or None (defaults);
    model_path : None (the kinematic model) or a trained residual model folder
    (``cwbc train-residual --out DIR``), loaded once per worker process and given to MPPI as
    its model; shape_feedback : plan with the model corrected by the measured backbone
    (:class:`cwbc.control.ShapeCorrectedModel`; the controller is a
    :class:`cwbc.control.ShapeFeedback`); feedback_gain : weight in (0, 1] of a new shape
    measurement in the offset estimate.
    """

    def __init__(
        self,
        config: MPPIConfig | None = None,
        weights: CostWeights | None = None,
        model_path: str | os.PathLike[str] | None = None,
        shape_feedback: bool = False,
        feedback_gain: float = DEFAULT_FEEDBACK_GAIN,
    ) -> None:
        self.config = MPPIConfig() if config is None else config
        self.weights = CostWeights() if weights is None else weights
        self.model_path = None if model_path is None else str(model_path)
        if not isinstance(shape_feedback, bool):
            raise ValueError(f"shape_feedback must be true or false, got {shape_feedback!r}")
        self.shape_feedback = shape_feedback
        self.feedback_gain = check_feedback_gain(feedback_gain)
        if self.model_path is not None:
            _load_model(self.model_path)  # fail early, in the parent, on a bad path

    @property
    def dt(self) -> float:
        return float(self.config.dt)

    def __call__(self, spec: RobotSpec, seed: int) -> MPPI | ShapeFeedback:
        cfg = dataclasses.replace(self.config, seed=int(seed)) if _has_field(self.config, "seed") else self.config
        model = None if self.model_path is None else _load_model(self.model_path)
        if not self.shape_feedback:
            return MPPI(spec, config=cfg, weights=self.weights, model=model)
        corrected = ShapeCorrectedModel(spec, model, gain=self.feedback_gain)
        mppi = MPPI(spec, config=cfg, weights=self.weights, model=corrected)
        return ShapeFeedback(mppi, corrected, cfg.points_per_segment)

    def describe(self) -> dict[str, Any]:
        mppi = to_jsonable(self.config)
        if isinstance(mppi, dict) and "seed" in mppi:
            mppi["seed"] = "per trial: trials[i].params.controller_seed (from SeedSequence(seed).spawn)"
        model = "kinematic" if self.model_path is None else f"learned residual: {self.model_path}"
        out = {"controller": "mppi", "model": model, "mppi": mppi, "weights": to_jsonable(self.weights)}
        out["shape_feedback"] = (
            {"gain": self.feedback_gain, "estimate": "offset of every measured backbone point, held over the horizon"}
            if self.shape_feedback
            else False
        )
        return out


def _load_model(path: str) -> FastHybrid:
    """A trained hybrid model behind its fast evaluator, cached per process (torch is imported
    only when one is used)."""
    from ..learn import load_fast

    return load_fast(path)


def _has_field(obj: object, name: str) -> bool:
    return dataclasses.is_dataclass(obj) and any(f.name == name for f in dataclasses.fields(obj))


def config_toml(controller_factory: object, config: SimConfig, dt: float | None = None) -> str | None:
    """The run configuration as TOML that ``--config`` / :func:`load_config_file` reads back
    (``[mppi]``, ``[weights]``, ``[sim]``); None when the controller is not an :class:`MPPIFactory`.
    ``dt`` (s), when given, is written as the control period actually used."""
    if not isinstance(controller_factory, MPPIFactory):
        return None

    def clean(d: Mapping[str, Any]) -> dict[str, Any]:
        out = {}
        for k, v in d.items():
            if v is None:
                continue
            out[k] = list(v) if isinstance(v, tuple) else v
        return out

    mppi = clean(controller_factory.config.to_dict())
    mppi.pop("seed", None)  # per trial, from the run seed
    sim = clean(config.to_dict())
    if dt is not None:
        sim["dt"] = float(dt)
        mppi["dt"] = float(dt)
    header = (
        "# cwbc simulate run configuration (SI units). Re-run with: cwbc simulate --config config.toml ...\n"
        "# [mppi] seed is omitted: every trial's controller seed comes from the run seed (summary.json).\n"
    )
    return header + tomli_w.dumps({"mppi": mppi, "weights": clean(controller_factory.weights.to_dict()), "sim": sim})


# ----------------------------------------------------------------------------- config files
_CONFIG_TABLES = ("mppi", "weights", "sim")


def load_config_file(
    path: str | os.PathLike[str] | None, sim_overrides: Mapping[str, Any] | None = None
) -> tuple[MPPIFactory, SimConfig]:
    """Read a run configuration TOML and return ``(MPPIFactory, SimConfig)``.

    The file may hold three tables, each optional: ``[mppi]`` (fields of
    ``cwbc.control.MPPIConfig``), ``[weights]`` (``cwbc.control.CostWeights``) and ``[sim]``
    (fields of :class:`SimConfig`).  ``sim_overrides`` (non-None values) replace ``[sim]``
    entries.  The control period is the controller's ``dt`` unless ``[sim] dt`` sets both.
    ``path=None`` gives the defaults.  Errors name the file and the table.
    """
    data: dict[str, Any] = {}
    src = "defaults"
    if path is not None:
        src = str(path)
        text = read_text(path, "config file")
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: malformed TOML: {exc}") from None
    return config_from_tables(data, src, sim_overrides)


def config_from_tables(
    data: Mapping[str, Any], src: str = "defaults", sim_overrides: Mapping[str, Any] | None = None
) -> tuple[MPPIFactory, SimConfig]:
    """:func:`load_config_file` of already parsed tables ``{"mppi": {...}, "weights": {...},
    "sim": {...}}`` (each optional); ``src`` names where they came from in the errors."""
    unknown = set(data) - set(_CONFIG_TABLES)
    if unknown:
        raise ValueError(f"{src}: unknown table(s) {sorted(unknown)}; accepted: [mppi], [weights], [sim]")
    for t in _CONFIG_TABLES:
        if t in data and not isinstance(data[t], Mapping):
            raise ValueError(f"{src}: {t} must be a table ([{t}])")
    sim_d = dict(data.get("sim", {}))
    sim_d.update({k: v for k, v in (sim_overrides or {}).items() if v is not None})
    mppi_d = dict(data.get("mppi", {}))
    if sim_d.get("dt") is not None:
        if "dt" in mppi_d and float(mppi_d["dt"]) != float(sim_d["dt"]):
            raise ValueError(f"{src}: [sim] dt = {sim_d['dt']} and [mppi] dt = {mppi_d['dt']} differ; set one of them")
        mppi_d["dt"] = sim_d["dt"]
    try:
        cfg = MPPIConfig.from_dict(mppi_d)
    except ValueError as exc:
        raise ValueError(f"{src}: [mppi]: {exc}") from None
    try:
        w = CostWeights.from_dict(dict(data.get("weights", {})))
    except ValueError as exc:
        raise ValueError(f"{src}: [weights]: {exc}") from None
    names = {f.name for f in dataclasses.fields(SimConfig)}
    unknown = set(sim_d) - names
    if unknown:
        raise ValueError(f"{src}: [sim]: unknown setting(s) {sorted(unknown)}; accepted: {sorted(names)}")
    try:
        sim = SimConfig(**sim_d)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{src}: [sim]: {exc}") from None
    return MPPIFactory(cfg, w), sim
