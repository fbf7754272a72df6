"""A procedural airway phantom: a bronchial tree from the trachea to subsegmental bronchi.

Anatomy and data sources
------------------------
The tree follows the named anatomy (Jackson & Huber 1943; Boyden 1955 nomenclature):
trachea -> right / left main bronchus -> lobar bronchi (right upper lobe, bronchus
intermedius, right middle and lower lobe; left upper lobe with its upper division and
lingula, left lower lobe) -> the 18 segmental bronchi (right RB1..RB10; left LB1+2, LB3,
LB4, LB5, LB6, LB8 (= the anteromedial basal LB7+8), LB9, LB10) -> two subsegmental
bronchi per segment (``<segment>a``, ``<segment>b``).

Dimensions per generation (:data:`LEVELS`, diameter and length in millimetres, human, adult)
are the ones of Weibel's symmetric "model A" (E. R. Weibel, *Morphometry of the Human
Lung*, Springer 1963, table of airway dimensions at about 3/4 of total lung capacity):
generation 0 (trachea) 18.0 / 120, 1 (main) 12.2 / 47.6, 2 (lobar) 8.3 / 19.0,
3 (segmental) 5.6 / 7.6, 4 (subsegmental) 4.5 / 12.7.  Weibel's model is symmetric; the
asymmetry of the real tree (a short, wide, steep right main bronchus and a long, narrow,
flatter left one; per-branch lengths of the lobar airways) and the branching angles follow
Horsfield & Cumming (*J. Appl. Physiol.* 24:373-383, 1968; *Bull. Math. Biophys.*
29:245-259, 1967: the smaller daughter leaves at the larger angle, typical angles 20-60
degrees; the symmetric model of Horsfield et al. 1971 has 36, 35, 28 and 35 degrees for
generations 1-4, as tabulated by Tu, Inthavong & Ahmadi, *Computational Fluid and Particle
Dynamics in the Human Respiratory System*, Springer 2013, table 3.3) and standard anatomy
(right main bronchus about 25 degrees and left about 45 degrees from the tracheal axis).
:data:`LEVELS` holds the per-generation values; the named branches use their own angles in
:data:`BRANCH_TABLE` and the subsegmental branches the generation-4 angle.  The per-branch
values in :data:`BRANCH_TABLE` are rounded, approximate adult values inside the ranges of
:data:`LEVELS`; they are a plausible phantom, not a patient.  Each level's
``diameter_range_mm`` / ``length_range_mm`` is the accepted range used by the tests
(literature spread plus the randomization).

Randomization
-------------
:func:`make_airway` with ``rng=None`` gives the nominal tree.  With a seed or an explicit
``numpy.random.Generator`` every branch's length, diameter, branching angle and azimuth
are perturbed (uniform factors, :class:`PhantomConfig`), and centrelines get a gentle
random bow; a child's radius never exceeds its parent's (radii never grow distally).

Scale
-----
Human airways are too small for the paper's robot (three 50 mm segments, cable offset
7.5 mm, body diameter 17 mm = ``2 * PlantParams.rod_radius``).  Every length is multiplied
by ``scale`` (default :data:`DEFAULT_SCALE` = 5.0), chosen so that the *narrowest*
segmental bronchus of :data:`BRANCH_TABLE` (5.0 mm) at its distal end (taper 0.95) and
randomized 10 % narrower is still 21.4 mm wide: 2.2 mm per side around the 17 mm body
(:func:`scale_for_robot` gives 4.9 for 2 mm per side; rounded up).  At scale 5 the nominal
segmental bronchi are 25-32 mm wide, lobar 35-52 mm, main bronchi 60-70 mm and the trachea
90 mm (300 mm of it modelled, see ``PhantomConfig.trachea_fraction``).  Subsegmental
bronchi (0.8 x their segment: 20-26 mm) admit the body only with 1.5-4.5 mm per side, so
the 18 targets are placed at the distal end of each segmental bronchus, the entrance of its
subsegmental territory.  :func:`scale_for_robot` computes the factor for another body
diameter and clearance.

Frame (metres, after scaling)
-----------------------------
The robot's base sits at the origin with its body along +z (DESIGN.md).  The trachea
therefore starts at the origin (its entrance) and runs along **+z**: +z is caudal (into the
lung), +x the patient's left, +y anterior (a right-handed frame; superior is -z).  The
figure draws -z upward so the tree looks as in an anterior view.

Lumen and signed distance
-------------------------
Each branch is a centreline polyline ``points (n, 3)`` with radii ``radius (n,)``; between
consecutive points the lumen is a *round cone* (the convex hull of the two end spheres,
a capsule whose radius varies linearly).  The lumen is the union of all round cones.
:meth:`Airway.signed_distance` returns the distance to the lumen **wall**, **positive
inside the lumen**, zero on the wall, negative in the tissue -- the convention an
:class:`~cwbc.geometry.SDFObstacle` needs for the wall (positive = free space).  It is
``max_i (-sd_i)`` over the round cones' ordinary signed distances ``sd_i`` (negative
inside): exact outside the lumen and a lower bound of the true clearance inside where
cones overlap (never over-estimates clearance).

Shapes: points ``(..., 3)`` -> distances ``(...)``.  Evaluation is vectorized over spatially
sorted chunks of 512 points, each against only the cones that can be nearest (exact, not an
approximation): about 0.2 s for 300 000 points (1000 rollouts x 10 steps x 30 backbone
points) around a route in the full 67-branch tree, about 0.3 s for points spread over the
whole tree (one CPU core); ``branches=`` restricts the lumen for more speed.

The package: :mod:`~cwbc.broncho.airway.anatomy` (the tables of the tree and the phantom's
settings), :mod:`~cwbc.broncho.airway.generate` (building the tree, nominal or randomized),
:mod:`~cwbc.broncho.airway.tree` (the :class:`Airway` and its branches, queries, signed distance,
JSON), :mod:`~cwbc.broncho.airway.sdf` (round cones, their union, the sampled grid),
:mod:`~cwbc.broncho.airway.plot` (the figure) and :mod:`~cwbc.broncho.airway.registration` (a
misregistered CT roadmap: the airway moved by a random rigid transform of a given target
registration error).
"""

from ...geometry import GridSDF
from .anatomy import (
    BRANCH_TABLE,
    DEFAULT_SCALE,
    LEVELS,
    TARGET_NAMES,
    Level,
    PhantomConfig,
    level_of,
    scale_for_robot,
)
from .generate import export_phantom, make_airway
from .plot import VIEWS, draw_tree, plot_airway, save_figure
from .registration import misregister, registration_error
from .sdf import round_cone_sd
from .tree import CALIBRATION_BRANCHES, Airway, Branch, Target, load_phantom, save_phantom

__all__ = [
    "Level",
    "CALIBRATION_BRANCHES",
    "LEVELS",
    "BRANCH_TABLE",
    "TARGET_NAMES",
    "DEFAULT_SCALE",
    "PhantomConfig",
    "Branch",
    "Target",
    "Airway",
    "GridSDF",
    "make_airway",
    "scale_for_robot",
    "round_cone_sd",
    "load_phantom",
    "save_phantom",
    "plot_airway",
    "level_of",
    "export_phantom",
    "draw_tree",
    "save_figure",
    "VIEWS",
    "misregister",
    "registration_error",
]
