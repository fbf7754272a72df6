"""The sweep specification: a TOML file naming a grid of set-ups for ``simulate`` or ``broncho``.

A spec names the kind of trial, how many trials each cell runs, the grid axes (seeds, phantom
seeds, scenarios, plants, modes, tasks and any config field by its dotted name), fixed settings
and, optionally, two named settings to compare trial by trial (``[compare]``)::

    kind = "simulate"             # or "broncho"
    trials = 2                    # simulate: trials per cell; broncho: `targets` instead
    [grid]
    seed = [0, 1]
    scenario = ["circle", "obstacles"]
    plant = ["nominal"]
    [grid.settings]               # any config field, dotted; each value a list
    "mppi.samples" = [200, 1000]
    [settings]                    # fixed for every cell
    "sim.duration" = 2.0
    [compare]                     # optional: every cell under both, paired trial by trial
    a = { "mppi.lq_guide" = 0.75 }
    b = { "mppi.lq_guide" = 0.0 }

Dotted names address the config dataclasses: for ``simulate`` ``mppi.*`` (:class:`cwbc.control.MPPIConfig`),
``weights.*`` (:class:`cwbc.control.CostWeights`), ``sim.*`` (:class:`cwbc.sim.SimConfig`) and
``plant.*`` (:class:`cwbc.plant.PlantFactory`: ``lag_tau``); for ``broncho`` ``navigation.*``
(:class:`cwbc.broncho.navigation.NavigationConfig`, with ``navigation.joystick.*``).  Every cell's
configs are built while the spec is read, so an unknown field or a bad value is an error naming
the field before any trial runs.

A cell is one set-up (one ``cwbc simulate`` or ``cwbc broncho navigate`` run); its trials are keyed
by a hash of the resolved set-up (every config field, the robot, the seed) and the trial (index or
target), so a trial's key and result do not depend on the rest of the grid.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..broncho.airway import TARGET_NAMES
from ..broncho.navigation import NavigationConfig
from ..broncho.navigation.config import MODES, TASKS
from ..control import CostWeights, MPPIConfig
from ..io import read_text, to_jsonable
from ..plant import PLANT_KINDS, PlantFactory
from ..robot import RobotSpec
from ..sim.config import MPPIFactory, SimConfig, config_from_tables
from ..sim.scenarios import SCENARIO_NAMES, resolve_scenarios

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["KINDS", "Cell", "SpecError", "SweepSpec", "load_spec", "parse_spec", "setup_key", "trial_key"]

KINDS = ("simulate", "broncho")

#: The setting namespaces of each kind: dotted prefix -> config dataclass.
NAMESPACES: dict[str, dict[str, type]] = {
    "simulate": {"mppi": MPPIConfig, "weights": CostWeights, "sim": SimConfig, "plant": PlantFactory},
    "broncho": {"navigation": NavigationConfig},
}

#: The named grid axes of each kind (besides ``settings``) and their defaults.
AXES: dict[str, dict[str, list[Any]]] = {
    "simulate": {"seed": [0], "scenario": ["circle"], "plant": ["nominal"]},
    "broncho": {
        "seed": [0],
        "phantom_seed": ["nominal"],
        "mode": ["assisted"],
        "task": ["balanced"],
        "plant": ["nominal"],
    },
}

_TOP_KEYS = {"kind", "trials", "targets", "robot", "grid", "settings", "compare", "description"}


class SpecError(ValueError):
    """A sweep spec that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Cell:
    """One set-up of the grid.

    coords : the grid coordinates (axis name or dotted setting -> value), the compare arm excluded.
    arm : "a" or "b" under ``[compare]``, else None.
    settings : every dotted override of the cell (fixed, grid and arm), as given.
    setup : the resolved set-up, JSON-ready (every config field, the robot, the seed ...); what
        the trial keys hash.
    trials : the cell's trial ids: indices 0..trials-1 (simulate) or target names (broncho).
    payload : what the trial function needs (built configs, picklable).
    """

    index: int
    coords: dict[str, Any]
    arm: str | None
    settings: dict[str, Any]
    setup: dict[str, Any]
    trials: list[Any]
    payload: dict[str, Any] = field(repr=False)

    @property
    def key(self) -> str:
        return setup_key(self.setup)

    def trial_keys(self) -> list[str]:
        return [trial_key(self.setup, t) for t in self.trials]


def _canonical(obj: Any) -> str:
    return json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"), default=str)


def setup_key(setup: Mapping[str, Any]) -> str:
    """A short hash of a resolved set-up (hex)."""
    return hashlib.sha256(_canonical(setup).encode()).hexdigest()[:16]


def trial_key(setup: Mapping[str, Any], trial: Any) -> str:
    """The key of one trial: a hash of its set-up and its id (index or target name)."""
    return hashlib.sha256(_canonical({"setup": setup, "trial": trial}).encode()).hexdigest()[:20]


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep spec (see the module docstring); :attr:`cells` is the whole grid."""

    kind: str
    source: str
    text: str
    trials: int | None
    targets: list[str] | None
    axes: dict[str, list[Any]]
    settings_axes: dict[str, list[Any]]
    fixed: dict[str, Any]
    arms: dict[str, dict[str, Any]] | None
    tolerances: dict[str, float]
    robot: RobotSpec
    cells: list[Cell]
    description: str = ""

    @property
    def n_trials(self) -> int:
        return sum(len(c.trials) for c in self.cells)


# ------------------------------------------------------------------------- setting names
def _field_map(cls: type) -> dict[str, dataclasses.Field[Any]]:
    return {f.name: f for f in dataclasses.fields(cls)}


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _resolve(kind: str, name: str, where: str) -> bool:
    """True when the dotted ``name`` is a setting (a leaf), False when it is a group of
    settings (a namespace or a nested config); an error naming the accepted names otherwise."""
    roots = NAMESPACES[kind]
    parts = name.split(".")
    if parts[0] not in roots:
        raise SpecError(
            f"{where}: unknown setting {name!r}: a {kind} setting starts with one of "
            f"{', '.join(n + '.' for n in roots)} (e.g. {next(iter(roots))}.{next(iter(_field_map(next(iter(roots.values())))))})"
        )
    cls: type = roots[parts[0]]
    if len(parts) == 1:
        return False
    for i, part in enumerate(parts[1:], start=1):
        fields = _field_map(cls)
        if part not in fields:
            raise SpecError(
                f"{where}: unknown setting {name!r}: {cls.__name__} has no field {part!r}; "
                f"accepted: {', '.join(sorted(fields))}"
            )
        default = _default(fields[part])
        nested = dataclasses.is_dataclass(default) and not isinstance(default, type)
        if i == len(parts) - 1:
            return not nested
        if not nested:
            raise SpecError(f"{where}: unknown setting {name!r}: {'.'.join(parts[: i + 1])} has no sub-fields")
        cls = type(default)
    return True  # pragma: no cover - the loop returns


def _flatten(kind: str, table: Mapping[str, Any], where: str, prefix: str = "") -> dict[str, Any]:
    """Nested TOML tables (``mppi.samples = ...`` written unquoted) -> dotted names, checked."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        name = f"{prefix}.{k}" if prefix else str(k)
        leaf = _resolve(kind, name, where)
        if leaf:
            out[name] = v
        elif isinstance(v, Mapping):
            out.update(_flatten(kind, v, where, name))
        else:
            raise SpecError(
                f"{where}: {name!r} is a group of settings, not a setting; name a field, e.g. {name}.<field>"
            )
    return out


def _nest(settings: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Dotted names -> ``{namespace: {field or nested.field: value}}``."""
    out: dict[str, dict[str, Any]] = {}
    for name, v in settings.items():
        ns, rest = name.split(".", 1)
        out.setdefault(ns, {})[rest] = v
    return out


def _build_dc(cls: type, flat: Mapping[str, Any]) -> Any:
    """Build the dataclass ``cls`` from ``{field: value, "nested.field": value}``."""
    direct = {k: v for k, v in flat.items() if "." not in k}
    nested: dict[str, dict[str, Any]] = {}
    for k, v in flat.items():
        if "." in k:
            head, rest = k.split(".", 1)
            nested.setdefault(head, {})[rest] = v
    fields = _field_map(cls)
    for head, sub in nested.items():
        base = _default(fields[head])  # a nested config (NavigationConfig.joystick): its default, changed
        changed = _build_dc(type(base), sub)
        direct[head] = dataclasses.replace(base, **{k: getattr(changed, k) for k in {n.split(".")[0] for n in sub}})
    return cls(**direct)


# ---------------------------------------------------------------------- building a cell
def _simulate_configs(settings: Mapping[str, Any], where: str) -> tuple[MPPIFactory, SimConfig, PlantFactory]:
    tables = _nest(settings)
    plant_kw = tables.pop("plant", {})
    try:
        factory, sim = config_from_tables(tables, where)
    except (ValueError, TypeError) as exc:
        raise SpecError(str(exc)) from None
    try:
        plant = PlantFactory(**plant_kw)
    except (ValueError, TypeError) as exc:
        raise SpecError(f"{where}: plant: {exc}") from None
    return factory, sim, plant


def _broncho_config(settings: Mapping[str, Any], where: str) -> NavigationConfig:
    try:
        cfg: NavigationConfig = _build_dc(NavigationConfig, _nest(settings).get("navigation", {}))
    except (ValueError, TypeError) as exc:
        raise SpecError(f"{where}: navigation: {exc}") from None
    return cfg


def _check_values(kind: str, settings: Mapping[str, Any], where: str) -> None:
    """Build every setting on its own on top of the defaults, so an error names its field."""
    for name, v in settings.items():
        w = f"{where}: {name} = {v!r}"
        if kind == "simulate":
            _simulate_configs({name: v}, w)
        else:
            _broncho_config({name: v}, w)


def _plant_setting(kind: str) -> str:
    return "plant.kind" if kind == "simulate" else "navigation.plant"


def _cell_payload(
    kind: str, spec_robot: RobotSpec, coords: Mapping[str, Any], settings: Mapping[str, Any], where: str
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(payload, setup) of one cell: the built configs and their JSON-ready resolution."""
    robot = to_jsonable(spec_robot.to_dict())
    if kind == "simulate":
        factory, sim, plant = _simulate_configs(settings, where)
        mppi = factory.config.to_dict()
        mppi.pop("seed", None)  # per trial, from the run seed
        setup = {
            "kind": kind,
            "robot": robot,
            "seed": int(coords["seed"]),
            "scenario": coords["scenario"],
            "mppi": mppi,
            "weights": factory.weights.to_dict(),
            "sim": sim.to_dict(),
            "plant": dataclasses.asdict(plant),
        }
        payload = {"factory": factory, "sim": sim, "plant": plant}
        return payload, setup
    cfg = _broncho_config(settings, where)
    setup = {
        "kind": kind,
        "robot": robot,
        "seed": int(coords["seed"]),
        "phantom_seed": coords["phantom_seed"],
        "mode": coords["mode"],
        "task": coords["task"],
        "navigation": cfg.to_dict(),
    }
    return {"config": cfg}, setup


# ------------------------------------------------------------------------------ parsing
def _as_list(v: Any, where: str) -> list[Any]:
    if not isinstance(v, list) or not v:
        raise SpecError(f"{where} must be a non-empty list of values, e.g. [{v!r}], got {v!r}")
    seen: list[str] = []
    for x in v:
        c = _canonical(x)
        if c in seen:
            raise SpecError(f"{where} lists {x!r} twice")
        seen.append(c)
    return list(v)


def _check_axis(kind: str, axis: str, values: list[Any], where: str) -> list[Any]:
    def bad(accepted: str) -> SpecError:
        return SpecError(f"{where}: {axis} = {values!r}: every value must be {accepted}")

    if axis == "seed":
        if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in values):
            raise bad("a non-negative integer")
    elif axis == "phantom_seed":
        if not all(s == "nominal" or (isinstance(s, int) and not isinstance(s, bool) and s >= 0) for s in values):
            raise bad('"nominal" (the literature tree) or a non-negative integer')
    elif axis == "scenario":
        out: list[Any] = []
        for s in values:
            if s not in SCENARIO_NAMES:
                raise bad(f"one of {', '.join(SCENARIO_NAMES)}")
            out += [sc.name for sc in resolve_scenarios(s) if sc.name not in out]
        return out
    elif axis == "plant":
        if not all(p in PLANT_KINDS for p in values):
            raise bad(f"one of {', '.join(PLANT_KINDS)}")
    elif axis == "mode":
        if not all(m in MODES for m in values):
            raise bad(f"one of {', '.join(MODES)}")
    elif axis == "task":
        if not all(t in TASKS for t in values):
            raise bad(f"one of {', '.join(TASKS)}")
    return values


def _int_at_least(v: Any, name: str, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise SpecError(f"{name} must be an integer >= {lo}, got {v!r}")
    return v


def _load_robot(value: Any, base: Path, where: str) -> RobotSpec:
    if value is None:
        return RobotSpec.default()
    if not isinstance(value, str):
        raise SpecError(f"{where}: robot must be the path of a robot TOML, got {value!r}")
    p = Path(value)
    p = p if p.is_absolute() else base / p
    try:
        return RobotSpec.from_toml(p)
    except (ValueError, OSError) as exc:
        raise SpecError(f"{where}: robot = {value!r}: {exc}") from None


def _toml_error(source: str, text: str, exc: Exception) -> str:
    """``FILE, line N: malformed TOML: what`` from tomllib's "what (at line N, column M)"."""
    msg = str(exc)
    m = re.search(r"\s*\(at line (\d+), column (\d+)\)", msg)
    if m:
        return f"{source}, line {m.group(1)}: malformed TOML: {msg[: m.start()]} (column {m.group(2)})"
    if "(at end of document)" in msg:
        line = text.count("\n") + (0 if text.endswith("\n") else 1)
        return (
            f"{source}, line {line} (the end of the file): malformed TOML: {msg.replace(' (at end of document)', '')}"
        )
    return f"{source}: malformed TOML: {msg}"


def parse_spec(text: str, source: str = "<spec>", base: str | os.PathLike[str] | None = None) -> SweepSpec:
    """Parse and check a sweep spec given as TOML text; ``source`` names it in the errors and
    ``base`` is the folder relative paths (``robot``) start from (default: the working folder)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(_toml_error(source, text, exc)) from None
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise SpecError(f"{source}: unknown key(s) {sorted(unknown)}; accepted: {', '.join(sorted(_TOP_KEYS))}")
    kind = data.get("kind")
    if kind not in KINDS:
        raise SpecError(f"{source}: kind must be one of {', '.join(repr(k) for k in KINDS)}, got {kind!r}")
    trials: int | None = None
    targets: list[str] | None = None
    if kind == "simulate":
        if "targets" in data:
            raise SpecError(f"{source}: targets is a broncho key; a simulate sweep gives trials = N")
        trials = _int_at_least(data.get("trials", 1), f"{source}: trials", 1)
    else:
        if "trials" in data:
            raise SpecError(f"{source}: a broncho cell runs one trial per target: give targets = [...], not trials")
        raw = data.get("targets", "all")
        names = list(TARGET_NAMES) if raw == "all" else raw
        if not isinstance(names, list) or not names or not all(isinstance(t, str) for t in names):
            raise SpecError(f'{source}: targets must be "all" or a list of target names, got {raw!r}')
        bad = [t for t in names if t not in TARGET_NAMES]
        if bad:
            raise SpecError(f"{source}: unknown target(s) {bad}; accepted: {', '.join(TARGET_NAMES)}")
        targets = _as_list(names, f"{source}: targets")

    grid = data.get("grid", {})
    if not isinstance(grid, Mapping):
        raise SpecError(f"{source}: grid must be a table ([grid])")
    accepted = [*AXES[kind], "settings"]
    unknown = set(grid) - set(accepted)
    if unknown:
        raise SpecError(f"{source}: [grid]: unknown axis {sorted(unknown)}; accepted: {', '.join(accepted)}")
    axes: dict[str, list[Any]] = {}
    for axis, default in AXES[kind].items():
        vals = _as_list(grid[axis], f"{source}: [grid] {axis}") if axis in grid else list(default)
        axes[axis] = _check_axis(kind, axis, vals, f"{source}: [grid]")
    gs = grid.get("settings", {})
    if not isinstance(gs, Mapping):
        raise SpecError(f"{source}: grid.settings must be a table ([grid.settings])")
    settings_axes = {
        n: _as_list(v, f"{source}: [grid.settings] {n}")
        for n, v in _flatten(kind, gs, f"{source}: [grid.settings]").items()
    }
    fixed_raw = data.get("settings", {})
    if not isinstance(fixed_raw, Mapping):
        raise SpecError(f"{source}: settings must be a table ([settings])")
    fixed = _flatten(kind, fixed_raw, f"{source}: [settings]")
    plant_name = _plant_setting(kind)
    for n in settings_axes:
        if n in fixed:
            raise SpecError(f"{source}: {n} is both in [settings] and in [grid.settings]; keep one")
    for n in (*settings_axes, *fixed):
        if n == plant_name:
            raise SpecError(f"{source}: set the plant with the [grid] plant axis, not {n}")
    for n, vals in settings_axes.items():
        for v in vals:
            _check_values(kind, {n: v}, f"{source}: [grid.settings]")
    _check_values(kind, fixed, f"{source}: [settings]")

    arms: dict[str, dict[str, Any]] | None = None
    tolerances: dict[str, float] = {}
    cmp = data.get("compare")
    if cmp is not None:
        if not isinstance(cmp, Mapping) or set(cmp) - {"a", "b", "tolerance"} or not {"a", "b"} <= set(cmp):
            raise SpecError(
                f"{source}: [compare] takes a = {{...}} and b = {{...}} (two sets of settings) and an optional "
                f"tolerance = {{metric = value}}, got {sorted(cmp) if isinstance(cmp, Mapping) else cmp!r}"
            )
        arms = {}
        for arm in ("a", "b"):
            if not isinstance(cmp[arm], Mapping):
                raise SpecError(f"{source}: [compare] {arm} must be a table of settings, got {cmp[arm]!r}")
            arms[arm] = _flatten(kind, cmp[arm], f"{source}: [compare] {arm}")
            for n in arms[arm]:
                if n in settings_axes or n == plant_name:
                    raise SpecError(f"{source}: [compare] {arm} sets {n}, which is a grid axis; compare other settings")
            _check_values(kind, arms[arm], f"{source}: [compare] {arm}")
        tol = cmp.get("tolerance", {})
        if not isinstance(tol, Mapping):
            raise SpecError(f"{source}: [compare] tolerance must be a table {{metric = value}}")
        for m, v in tol.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise SpecError(f"{source}: [compare] tolerance {m} must be a number >= 0, got {v!r}")
            tolerances[str(m)] = float(v)

    robot = _load_robot(data.get("robot"), Path(base) if base is not None else Path.cwd(), source)
    cells = _cells(kind, axes, settings_axes, fixed, arms, robot, trials, targets, source)
    desc = data.get("description", "")
    return SweepSpec(
        kind=kind,
        source=source,
        text=text,
        trials=trials,
        targets=targets,
        axes=axes,
        settings_axes=settings_axes,
        fixed=fixed,
        arms=arms,
        tolerances=tolerances,
        robot=robot,
        cells=cells,
        description=str(desc),
    )


def _cells(
    kind: str,
    axes: Mapping[str, list[Any]],
    settings_axes: Mapping[str, list[Any]],
    fixed: Mapping[str, Any],
    arms: Mapping[str, Mapping[str, Any]] | None,
    robot: RobotSpec,
    trials: int | None,
    targets: Sequence[str] | None,
    source: str,
) -> list[Cell]:
    names = [*axes, *settings_axes]
    values = [*axes.values(), *settings_axes.values()]
    plant_name = _plant_setting(kind)
    cells: list[Cell] = []
    for combo in itertools.product(*values):
        coords = dict(zip(names, combo, strict=True))
        if kind == "broncho" and coords["mode"] == "joystick" and coords["task"] != "balanced":
            continue  # the joystick mode has no task manager: its cells take task = balanced only
        arm_list: list[tuple[str | None, Mapping[str, Any]]] = list(arms.items()) if arms else [(None, {})]
        for arm, extra in arm_list:
            settings = {**fixed, **{n: coords[n] for n in settings_axes}, **extra, plant_name: coords["plant"]}
            where = f"{source}: cell {_canonical(coords)}" + (f" under [compare] {arm}" if arm else "")
            payload, setup = _cell_payload(kind, robot, coords, settings, where)
            ids: list[Any] = list(range(trials or 1)) if kind == "simulate" else list(targets or [])
            cells.append(Cell(len(cells), coords, arm, settings, setup, ids, payload))
    if not cells:
        raise SpecError(f"{source}: the grid has no valid cell (the joystick mode takes only task = balanced)")
    return cells


def load_spec(path: str | os.PathLike[str]) -> SweepSpec:
    """Read and check a sweep spec file (relative paths in it start from its folder)."""
    text = read_text(path, "sweep spec")
    return parse_spec(text, str(path), Path(path).resolve().parent)
