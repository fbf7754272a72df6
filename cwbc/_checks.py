"""Validation helpers shared by the configuration dataclasses (one place for the wording)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import numpy as np

__all__ = ["check_number", "check_int", "config_from_dict"]


def check_number(value: Any, name: str, lo: float = 0.0, strict: bool = False) -> float:
    """``value`` as a finite float ``>= lo`` (``> lo`` when ``strict``), else ``ValueError`` naming ``name``."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < lo or (strict and v == lo):
        raise ValueError(f"{name} must be a finite number {'>' if strict else '>='} {lo:g}, got {value!r}")
    return v


def check_int(value: Any, name: str, lo: int = 1) -> int:
    """``value`` as an integer ``>= lo`` (bools refused), else ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


def config_from_dict(cls: type, data: Mapping[str, Any], what: str) -> Any:
    """Build the dataclass ``cls`` from ``data``, refusing unknown keys (``what`` names the settings)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown {what} setting(s) {sorted(unknown)}; accepted: {sorted(names)}")
    return cls(**dict(data))
