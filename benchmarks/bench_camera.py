"""Tip-camera render time (medians) at typical poses in the nominal airway phantom.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_camera.py [--repeats N]

Camera: ``PinholeCamera()`` (128 x 128, 100 degree horizontal field of view, far plane
0.25 m).  Poses: on the centreline of a branch at a fraction of its length, looking along the
centreline toward its distal end (trachea, main, lobar and segmental bronchi of
``make_airway(None)``).  Rows per pose:

* ``analytic`` -- ``render_depth`` (the default: frustum culling, closed-form ray / round-cone
  intervals), the shaded image included;
* ``sphere``  -- ``render_depth(method="sphere")`` (sphere tracing of the culled cones'
  signed distance, eps 2e-4 m, 96 steps at most; its shading takes six more distance
  evaluations per wall pixel for the central-difference normals, and the culled lumen's
  clearance is smaller near the cut, so it is not faster than the peer);
* ``naive``   -- the peer: sphere tracing of ``Airway.signed_distance`` over the whole tree
  (no culling; converged rays dropped every step), same eps and step limit, depth only.

Target (issue): 128 x 128 in well under 100 ms on one core; ours: median < 50 ms.  Also checks
that the methods agree (the sphere tracers stop up to about eps / cos(incidence) short).
"""

from __future__ import annotations

import argparse
import functools
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from cwbc.broncho.airway import Airway, make_airway  # noqa: E402
from cwbc.broncho.camera import CameraPose, PinholeCamera, render_depth  # noqa: E402

POSES = (  # branch, fraction of its centreline
    ("trachea", 0.3),
    ("trachea", 0.85),
    ("RMB", 0.5),
    ("LMB", 0.5),
    ("BI", 0.5),
    ("RUL", 0.4),
    ("LLL", 0.5),
    ("RB1", 0.4),
    ("LB6", 0.4),
)


def centreline_pose(airway: Airway, name: str, frac: float) -> CameraPose:
    b = airway.branch(name)
    seg = np.linalg.norm(np.diff(b.points, axis=0), axis=1)
    s = frac * seg.sum()
    i = min(int(np.searchsorted(np.cumsum(seg), s)), len(seg) - 1)
    w = (s - seg[:i].sum()) / seg[i]
    p = b.points[i] + w * (b.points[i + 1] - b.points[i])
    return CameraPose.look_at(p, b.points[-1] if np.linalg.norm(b.points[-1] - p) > 1e-6 else p + b.direction)


def naive_render(
    airway: Airway, camera: PinholeCamera, pose: CameraPose, max_steps: int = 96, eps: float = 2e-4
) -> tuple[np.ndarray, np.ndarray]:
    """Sphere tracing with ``Airway.signed_distance`` (all 67 branches): depth, hit."""
    rc = camera.rays().reshape(-1, 3)
    D = rc @ pose.rotation.T
    t = np.zeros(len(D))
    t_far = camera.far / rc[:, 2]
    active = np.arange(len(D))
    for _ in range(max_steps):
        if not active.size:
            break
        sd = airway.signed_distance(pose.position + t[active, None] * D[active])
        t[active] += np.maximum(sd, 0.0)
        active = active[~((sd < eps) | (t[active] > t_far[active]))]
    hit = t <= t_far
    depth = np.where(hit, np.maximum(t * rc[:, 2], camera.near), camera.far)
    return depth.reshape(camera.height, camera.width), hit.reshape(camera.height, camera.width)


def median_ms(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_camera.py -r 20",
    )
    ap.add_argument("-r", "--repeats", type=int, default=15, help="timed renders per pose and method (default 15)")
    ap.add_argument("--naive-repeats", type=int, default=3, help="timed renders of the slow peer (default 3)")
    ap.add_argument("--size", type=int, default=128, help="image width = height, pixels (default 128)")
    args = ap.parse_args()
    airway = make_airway(None)
    cam = PinholeCamera(args.size, args.size)
    print(f"camera {cam.width}x{cam.height}, fov {cam.fov_deg:g} deg, far {cam.far:g} m; one core; medians in ms")
    print(
        f"{'pose':16s} {'analytic':>9s} {'sphere':>8s} {'naive':>8s} {'naive/analytic':>15s} "
        f"{'hit %':>6s} {'|d sphere-analytic| p99 mm':>27s} {'|d naive-analytic| p99 mm':>26s}"
    )
    ana_all = []
    for name, frac in POSES:
        pose = centreline_pose(airway, name, frac)
        fa = render_depth(airway, cam, pose)
        fs = render_depth(airway, cam, pose, method="sphere")
        dn, hn = naive_render(airway, cam, pose)
        both = fa.hit & fs.hit
        err_s = np.percentile(np.abs(fs.depth - fa.depth)[both], 99) * 1e3 if both.any() else float("nan")
        bn = fa.hit & hn
        err_n = np.percentile(np.abs(dn - fa.depth)[bn], 99) * 1e3 if bn.any() else float("nan")
        ta = median_ms(functools.partial(render_depth, airway, cam, pose), args.repeats)
        ts = median_ms(functools.partial(render_depth, airway, cam, pose, method="sphere"), max(3, args.repeats // 3))
        tn = median_ms(functools.partial(naive_render, airway, cam, pose), args.naive_repeats)
        ana_all.append(ta)
        print(
            f"{name + f' @{frac:g}':16s} {ta:9.1f} {ts:8.1f} {tn:8.1f} {tn / ta:15.1f} {100 * fa.hit.mean():6.1f} "
            f"{err_s:27.3f} {err_n:26.3f}"
        )
    med = float(np.median(ana_all))
    print(
        f"analytic: median over poses {med:.1f} ms, worst {max(ana_all):.1f} ms "
        f"(target median < 50 ms: {'ok' if med < 50 else 'MISSED'})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
