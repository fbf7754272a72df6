"""The files of a sweep folder that more than one part reads: the plan (``DIR/sweep.json``) and
the stored trials (``DIR/trials/<key>.json``); see :mod:`cwbc.sweep.run`."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["FORMAT", "trial_path", "load_trials", "read_plan"]

log = logging.getLogger(__name__)

FORMAT = "cwbc-sweep"


def trial_path(out: Path, key: str) -> Path:
    return out / "trials" / f"{key}.json"


def _read_trial(path: Path, key: str) -> dict[str, Any] | None:
    """A stored trial, or None when it is missing, unreadable or not this key (then it reruns)."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(rec, dict) or rec.get("key") != key or "metrics" not in rec:
        log.warning("%s: not a stored trial of key %s; it runs again", path, key)
        return None
    return rec


def load_trials(out: str | os.PathLike[str], keys: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The stored trials of ``keys`` under ``out/trials/`` (missing ones left out)."""
    out = Path(out)
    found = {}
    for k in keys:
        p = trial_path(out, k)
        if p.exists() and (rec := _read_trial(p, k)) is not None:
            found[k] = rec
    return found


def read_plan(out: str | os.PathLike[str]) -> dict[str, Any]:
    """``DIR/sweep.json`` of a sweep folder (a clear error when it is not one)."""
    p = Path(out) / "sweep.json"
    try:
        plan = json.loads(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"{out} is not a sweep folder: {p} does not exist") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: not a readable sweep plan ({exc})") from None
    if not isinstance(plan, dict) or plan.get("format") != FORMAT:
        raise ValueError(f"{p}: not a cwbc sweep plan (format {FORMAT!r})")
    return plan
