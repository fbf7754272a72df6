"""Is a bronchoscopy route passable by the robot's shape?  Follow-the-leader along the roadmap.

For tip positions every 10 mm along the route's centreline to a target, the base is put on the
centreline one rest length behind the tip (tangent to it), and the three constant-curvature
segments are fitted (scipy least squares, within the navigation's actuation limits: +-10 mm of
extension) to the centreline over the body's arc length.  Prints the fit's rms error and the
body's smallest clearance from the airway wall (the whole tree, exact distances).  A route whose
fit keeps positive clearance all the way is kinematically passable by follow-the-leader.

    .venv/bin/python examples/broncho_route_fit.py LB4 LB5
    .venv/bin/python examples/broncho_route_fit.py --phantom-seed 2 LB4   # a randomized phantom
"""

import argparse

import numpy as np
from scipy.optimize import least_squares

from cwbc import RobotSpec, backbone
from cwbc.broncho import make_airway
from cwbc.broncho.insertion import frame_from_tangent
from cwbc.broncho.navigation import NavigationConfig, with_extension_limit

PPS = 10  # backbone points per segment
ap = argparse.ArgumentParser(description="Fit the robot's shape along a route's centreline (follow-the-leader).")
ap.add_argument("targets", nargs="*", default=["LB4"], help="target names (default LB4)")
ap.add_argument("--phantom-seed", type=int, default=None, help="a randomized phantom (default: the nominal tree)")
args = ap.parse_args()
airway = make_airway(args.phantom_seed)  # the nominal phantom of the study, or a randomized one
spec = with_extension_limit(RobotSpec.default(), NavigationConfig().extension_limit)
body_r = spec.plant.rod_radius


def on_line(C, S, s):
    return np.stack([np.interp(s, S, C[:, k]) for k in range(3)], axis=-1)


for name in args.targets:
    target = airway.target(name)
    route = airway.path_to(target.branch)
    C = np.concatenate([airway.branch(n).points[(i > 0) :] for i, n in enumerate(route)])  # the centreline
    S = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    s_target = S[np.argmin(np.linalg.norm(C - target.point, axis=1))]
    x0 = backbone(spec, spec.zero(), PPS)
    s_i = np.cumsum(np.linalg.norm(np.diff(np.vstack([np.zeros(3), x0]), axis=0), axis=1))
    q = spec.zero()
    worst, worst_at = np.inf, None
    print(f"{name}: route {' > '.join(route)}, {S[-1] * 1e3:.0f} mm; target at {s_target * 1e3:.0f} mm")
    for s_tip in np.arange(spec.rest_length + 0.01, s_target + 1e-9, 0.01):
        s_b = s_tip - spec.rest_length
        p = on_line(C, S, s_b)
        t = on_line(C, S, s_b + 0.005) - on_line(C, S, max(s_b - 0.005, 0.0))
        R = frame_from_tangent(t / np.linalg.norm(t))
        want = on_line(C, S, s_b + s_i)
        fit = least_squares(
            lambda qq, p=p, R=R, want=want: (p + backbone(spec, qq, PPS) @ R.T - want).ravel(),
            q,
            bounds=(spec.q_min, spec.q_max),
        )
        q = fit.x
        c = airway.signed_distance(p + backbone(spec, q, PPS) @ R.T) - body_r
        if c.min() < worst:
            worst, worst_at = float(c.min()), s_tip
        print(
            f"  tip at {s_tip * 1e3:5.0f} mm: fit rms {np.sqrt(np.mean(fit.fun**2)) * 1e3:4.1f} mm, "
            f"smallest clearance {c.min() * 1e3:5.1f} mm"
        )
    print(f"{name}: smallest clearance along the route {worst * 1e3:.1f} mm (tip at {worst_at * 1e3:.0f} mm)")
