"""Validation helpers shared by the configuration dataclasses (one place for the wording)."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Collection, Mapping
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

__all__ = [
    "check_range",
    "check_number",
    "check_int",
    "check_keys",
    "config_from_dict",
    "float_array",
    "check_finite",
    "bounded",
    "choice",
    "flag",
    "validate_fields",
]

_C = TypeVar("_C", bound="DataclassInstance")
_T = TypeVar("_T")


def _g(x: float) -> str:
    """A bound as written in a message: ``1e-06`` for floats, every digit for ints (``4294967296``)."""
    return str(x) if isinstance(x, (int, np.integer)) else f"{x:g}"


def _accepted(lo: float, hi: float, lo_open: bool, hi_open: bool, unit: str) -> str:
    """The accepted range in words: ``"in (1, 170) degrees"``, ``">= 0"``, ``"< 5 m"``, ``"(m)"`` or ``""``."""
    if lo == -math.inf and hi == math.inf:
        return f"({unit})" if unit else ""
    if hi == math.inf:
        rng = f"{'>' if lo_open else '>='} {_g(lo)}"
    elif lo == -math.inf:
        rng = f"{'<' if hi_open else '<='} {_g(hi)}"
    else:
        rng = f"in {'(' if lo_open else '['}{_g(lo)}, {_g(hi)}{')' if hi_open else ']'}"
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


def check_int(
    value: object, name: str, lo: float = 1, hi: float = math.inf, hi_open: bool = False, *, unit: str = ""
) -> int:
    """``value`` as an integer ``>= lo`` and ``<= hi`` (``< hi`` when ``hi_open``; bools refused,
    numpy integers accepted), else ``ValueError`` naming ``name`` and the range (with ``unit``, if
    given), e.g. ``"max_order must be an integer in [4, 12], got 13"``."""
    ok = not isinstance(value, bool) and isinstance(value, (int, np.integer))
    if not (ok and value >= lo and (value < hi if hi_open else value <= hi)):  # type: ignore[operator]
        raise ValueError(f"{name} must be an integer {_accepted(lo, hi, False, hi_open, unit)}, got {value!r}")
    return int(value)  # type: ignore[call-overload]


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


# Declarative field checks.  A config dataclass declares each field's accepted values next to its
# default (``lr: float = bounded(1e-3, gt=0)``) and calls ``validate_fields(self)`` first thing in
# ``__post_init__``; only the checks that relate several fields stay code there.  The wording is
# that of check_range / check_int, so every config refuses a bad value in the same words.
_CHECK = "cwbc.check"  # the field-metadata key that holds a field's check


def _bounded_value(
    value: Any,
    name: str,
    lo: float,
    hi: float,
    lo_open: bool,
    hi_open: bool,
    integer: bool,
    optional: bool,
    unit: str,
) -> Any:
    if optional:
        if value is None:
            return None
        unit = f"{unit} or None" if unit else "or None"
    if integer:
        return check_int(value, name, lo, hi, hi_open, unit=unit)
    return check_range(value, name, lo, hi, lo_open, hi_open, unit=unit)


def bounded(
    default: _T,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    integer: bool = False,
    optional: bool = False,
    unit: str = "",
) -> _T:
    """A dataclass field with ``default`` whose value :func:`validate_fields` checks: a finite
    number (an integer when ``integer``; None too when ``optional``) that is ``> gt``, ``>= ge``,
    ``< lt`` and ``<= le`` (the bounds given), stored as float (int).  ``unit`` goes into the
    message after the range, as in :func:`check_range`."""
    if gt is not None and ge is not None or lt is not None and le is not None:
        raise TypeError("give at most one lower bound (gt or ge) and one upper bound (lt or le)")
    if integer and gt is not None:
        raise TypeError("an integer field takes ge, not gt")
    lo = gt if gt is not None else ge if ge is not None else -math.inf
    hi = lt if lt is not None else le if le is not None else math.inf
    check = functools.partial(
        _bounded_value,
        lo=lo,
        hi=hi,
        lo_open=gt is not None,
        hi_open=lt is not None,
        integer=integer,
        optional=optional,
        unit=unit,
    )
    return dataclasses.field(default=default, metadata={_CHECK: check})


def _choice_value(value: Any, name: str, options: tuple[str, ...]) -> Any:
    if not isinstance(value, str) or value not in options:
        raise ValueError(f"{name} must be one of {', '.join(options)}, got {value!r}")
    return value


def choice(default: str, options: Collection[str]) -> str:
    """A dataclass field with ``default`` that must be one of the strings ``options``."""
    check = functools.partial(_choice_value, options=tuple(options))
    return dataclasses.field(default=default, metadata={_CHECK: check})


def _flag_value(value: Any, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be true or false, got {value!r}")
    return bool(value)


def flag(default: bool) -> bool:
    """A dataclass field with ``default`` that must be true or false (numpy bools accepted, stored
    as bool)."""
    return dataclasses.field(default=default, metadata={_CHECK: _flag_value})


def validate_fields(obj: DataclassInstance, prefix: str = "") -> None:
    """Check every field of the dataclass instance ``obj`` declared with :func:`bounded`,
    :func:`choice` or :func:`flag` and store the checked value (frozen dataclasses too);
    ``ValueError`` names the first bad field as ``prefix + name``."""
    for f in dataclasses.fields(obj):
        check = f.metadata.get(_CHECK)
        if check is not None:
            object.__setattr__(obj, f.name, check(getattr(obj, f.name), prefix + f.name))
