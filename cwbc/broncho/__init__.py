"""Bronchoscopy application.  :mod:`cwbc.broncho.airway`: the procedural airway phantom.

>>> from cwbc.broncho import make_airway
>>> airway = make_airway(rng=1)
>>> len(airway.targets)
18
>>> bool(airway.signed_distance(airway.target("RB1").point) > 0)  # positive inside the lumen
True
"""

from .airway import (
    BRANCH_TABLE,
    DEFAULT_SCALE,
    LEVELS,
    TARGET_NAMES,
    export_phantom,
    Airway,
    Branch,
    Level,
    PhantomConfig,
    Target,
    level_of,
    load_phantom,
    make_airway,
    plot_airway,
    round_cone_sd,
    save_phantom,
    scale_for_robot,
)

__all__ = [
    "Airway",
    "Branch",
    "Target",
    "Level",
    "LEVELS",
    "BRANCH_TABLE",
    "TARGET_NAMES",
    "DEFAULT_SCALE",
    "export_phantom",
    "PhantomConfig",
    "make_airway",
    "scale_for_robot",
    "round_cone_sd",
    "level_of",
    "load_phantom",
    "save_phantom",
    "plot_airway",
]
