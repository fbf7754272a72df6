"""Validation helpers shared by the configuration dataclasses (one place for the wording)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection, Mapping
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

__all__ = ["check_range", "check_number", "check_int", "check_keys", "config_from_dict", "float_array", "check_finite"]

_C = TypeVar("_C", bound="DataclassInstance")


def _accepted(lo: float, hi: float, lo_open: bool, hi_open: bool, unit: str) -> str:
    """The accepted range in words: ``"in (1, 170) degrees"``, ``">= 0"``, ``"< 5 m"``, ``"(m)"`` or ``""``."""
    if lo == -math.inf and hi == math.inf:
        return f"({unit})" if unit else ""
    if hi == math.inf:
        rng = f"{'>' if lo_open else '>='} {lo:g}"
    elif lo == -math.inf:
        rng = f"{'<' if hi_open else '<='} {hi:g}"
    else:
        rng = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    return f"{rng} {unit}" if unit else rng


# The checks take whatever a TOML file or a caller passed as ``value`` (anything ``float()`` accepts
# is a number) and refuse the rest with a message naming the field.
def check_range(
    value: Any,
    name: str,
    lo: float = -math.inf,
    hi: float = math.inf,
    lo_open: bool = False,
    hi_open: bool = False,
    *,
    unit: str = "",
) -> float:
    """``value`` as a finite float in the range from ``lo`` to ``hi`` (each end excluded when its
    ``*_open`` is true; an infinite end means no bound), else ``ValueError`` naming ``name`` and the
    accepted range (with ``unit``, if given), e.g. ``"fov_deg must be a finite number in (1, 170),
    got 200"``.  Bools are refused; anything ``float()`` accepts is converted."""
    if isinstance(value, bool):
        v = math.nan
        number = False
    else:
        try:
            v = float(value)
            number = True
        except OverflowError:  # an int too large for a float
            v = math.inf
            number = True
        except (TypeError, ValueError):
            v = math.nan
            number = False
    lo_ok = v > lo if lo_open else v >= lo
    hi_ok = v < hi if hi_open else v <= hi
    if not (math.isfinite(v) and lo_ok and hi_ok):
        acc = _accepted(lo, hi, lo_open, hi_open, unit)
        what = "a finite number" if number else "a number"
        raise ValueError(f"{name} must be {what}{' ' + acc if acc else ''}, got {value!r}")
    return v


def check_number(value: Any, name: str, lo: float = 0.0, strict: bool = False) -> float:
    """``value`` as a finite float ``>= lo`` (``> lo`` when ``strict``), else ``ValueError`` naming
    ``name``: :func:`check_range` with no upper bound."""
    return check_range(value, name, lo, math.inf, lo_open=strict)


def check_int(value: object, name: str, lo: int = 1, *, unit: str = "") -> int:
    """``value`` as an integer ``>= lo`` (bools refused; numpy integers accepted), else
    ``ValueError`` naming ``name`` and the bound (with ``unit``, if given)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}{' ' + unit if unit else ''}, got {value!r}")
    return int(value)


def check_keys(data: Mapping[str, Any], accepted: Collection[str], where: str, *, what: str = "keys") -> None:
    """Refuse the keys of ``data`` that are not in ``accepted``: ``ValueError`` ``"{where}: unknown
    key(s) [...]; accepted {what} are [...]"`` (both lists sorted)."""
    unknown = set(data) - set(accepted)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; accepted {what} are {sorted(accepted)}")


def config_from_dict(cls: type[_C], data: Mapping[str, Any], what: str) -> _C:
    """Build the dataclass ``cls`` from ``data``, refusing unknown keys (``what`` names the settings)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown {what} setting(s) {sorted(unknown)}; accepted: {sorted(names)}")
    return cls(**dict(data))


def float_array(value: ArrayLike, name: str, expected: str, *, copy: bool = False) -> np.ndarray:
    """``value`` as a float array (a copy when ``copy``), else ``ValueError`` ``"{name} must be
    {expected}"`` (``expected`` says what is accepted, e.g. ``"numbers with shape (3,)"``).  The
    shape and the values are the caller's to check (see :func:`check_finite`)."""
    try:
        return np.array(value, dtype=float) if copy else np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {expected}") from None


def check_finite(arr: np.ndarray, name: str) -> np.ndarray:
    """``arr`` itself when every entry is finite, else ``ValueError`` ``"{name} contains NaN or inf"``."""
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr
