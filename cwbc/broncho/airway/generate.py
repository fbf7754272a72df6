"""Building the phantom from the anatomy tables: the nominal tree, or a randomized one whose
branch lengths, diameters, angles and bows are perturbed (:func:`make_airway`), and its export as
``phantom.json`` plus a figure (:func:`export_phantom`)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from .anatomy import BRANCH_TABLE, LEVELS, TARGET_NAMES, PhantomConfig
from .plot import plot_airway
from .tree import Airway, Branch, Target

__all__ = ["make_airway", "export_phantom"]


def _unit(v: np.ndarray) -> np.ndarray:
    u: np.ndarray = v / np.linalg.norm(v)
    return u


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    axis = _unit(axis)
    rotated: np.ndarray = (
        v * math.cos(angle) + np.cross(axis, v) * math.sin(angle) + axis * (axis @ v) * (1 - math.cos(angle))
    )
    return rotated


def _perp(d: np.ndarray, hint: np.ndarray) -> np.ndarray:
    h = hint - (hint @ d) * d
    if np.linalg.norm(h) < 1e-6:  # hint along d: any normal
        h = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    return _unit(h)


def make_airway(rng: int | np.random.Generator | None = None, config: PhantomConfig | None = None) -> Airway:
    """Build the phantom.  ``rng``: ``None`` = the nominal (literature) tree; an int seed or a
    ``numpy.random.Generator`` = a randomized tree (same seed, same tree).  Metres."""
    cfg = PhantomConfig() if config is None else config
    if not isinstance(cfg, PhantomConfig):
        raise ValueError(f"config must be a PhantomConfig, got {type(cfg).__name__}")
    if rng is None:
        gen = None
    elif isinstance(rng, np.random.Generator):
        gen = rng
    elif isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        if rng < 0:
            raise ValueError(f"seed must be an integer >= 0, got {rng}")
        gen = np.random.default_rng(int(rng))
    else:
        raise ValueError(f"rng must be None, an integer seed >= 0 or a numpy Generator, got {rng!r}")

    def u(half: float) -> float:  # uniform in [-half, half]; 0 for the nominal tree
        return 0.0 if gen is None else float(gen.uniform(-half, half))

    s_mm = cfg.scale * 1e-3
    n = cfg.points_per_branch
    tt = np.linspace(0.0, 1.0, n)
    built: dict[str, Branch] = {}
    end_dir: dict[str, np.ndarray] = {}
    order: list[Branch] = []

    def add(name: str, parent: str | None, diam_mm: float, len_mm: float, angle_deg: float, hint: ArrayLike) -> None:
        if parent is None:
            start = np.zeros(3)
            d = _unit(np.asarray(hint, dtype=float))
            r_max = np.inf
        else:
            pb = built[parent]
            start = pb.points[-1]
            pd = end_dir[parent]
            h = _perp(pd, np.asarray(hint, dtype=float))
            h = _rotate(h, pd, math.radians(u(cfg.azimuth_jitter_deg)))
            ang = math.radians(max(0.0, angle_deg + u(cfg.angle_jitter_deg)))
            d = _unit(math.cos(ang) * pd + math.sin(ang) * h)
            r_max = float(pb.radius[-1])
        length = len_mm * (1.0 + u(cfg.length_jitter)) * s_mm
        if parent is None:
            length *= cfg.trachea_fraction
        r0 = min(0.5 * diam_mm * (1.0 + u(cfg.diameter_jitter)) * s_mm, r_max)
        radius = r0 * (1.0 - (1.0 - cfg.taper) * tt)
        bow_dir = _perp(d, np.asarray([1.0, 0.3, 0.1]) if gen is None else gen.normal(size=3))
        bow = (0.5 * cfg.bow if gen is None else float(gen.uniform(0.0, cfg.bow))) * length
        if parent is None:
            bow = 0.0  # a straight trachea: the robot's base looks straight down it
        pts = start + np.outer(tt * length, d) + np.outer(4.0 * tt * (1.0 - tt) * bow, bow_dir)
        b = Branch(name, parent, pts, radius)
        built[name] = b
        end_dir[name] = _unit(pts[-1] - pts[-2]) if n > 2 else d
        order.append(b)

    for name, parent, level, diam, length, angle, hint in BRANCH_TABLE:
        add(name, parent, diam, length, angle, hint)
        if level == "segmental" and cfg.subsegmental:
            sub = LEVELS["subsegmental"]
            pd = end_dir[name]
            h = _perp(pd, np.array([0.0, 0.0, -1.0]) if abs(pd[2]) < 0.9 else np.array([1.0, 0.0, 0.0]))
            h = _rotate(h, pd, math.radians(90.0 if gen is None else float(gen.uniform(0.0, 180.0))))
            for suffix, sign in (("a", 1.0), ("b", -1.0)):
                add(
                    name + suffix,
                    name,
                    sub.diameter_mm * diam / LEVELS["segmental"].diameter_mm,
                    sub.length_mm,
                    sub.branch_angle_deg,
                    sign * h,
                )
    targets = tuple(Target(t, t, built[t].points[-1]) for t in TARGET_NAMES)
    return Airway(tuple(order), targets, cfg.scale)


def export_phantom(
    out_dir: str | os.PathLike[str], seed: int | None = None, config: PhantomConfig | None = None
) -> dict[str, Path]:
    """Build the phantom for ``seed`` (``None`` = nominal) and write ``out_dir/phantom.json``
    and ``out_dir/phantom.png`` (atomically).  Returns ``{"json": path, "png": path}``."""
    airway = make_airway(seed, config)
    out = Path(out_dir)
    js = airway.save(out / "phantom.json")
    title = (
        f"airway phantom ({'nominal' if seed is None else f'seed {seed}'}), {len(airway.branches)} branches, "
        f"18 targets, scale {airway.scale:g}x human"
    )
    png = plot_airway(airway, out / "phantom.png", title=title)
    return {"json": js, "png": png}
