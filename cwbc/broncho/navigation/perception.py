"""Perception shared by both modes: the tip camera's frame -> monocular depth -> lumen detections
-> the operator's choice of opening (:class:`Perception`), guided by the route on the roadmap
(:class:`RouteGuide`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..airway import Airway
from ..camera import DepthFrame, MonocularDepth, PinholeCamera, camera_pose_from_tip, render_depth
from ..lumen import Detection, LumenDetector, bearing

__all__ = ["Observation", "Perception", "RouteGuide"]


@dataclass
class Observation:
    """One camera frame and what perception made of it."""

    t: float
    frame: DepthFrame  # the true render
    estimate: np.ndarray  # (H, W) monocular depth estimate (unknown scale)
    detections: list[Detection]
    chosen: Detection | None
    goal_world: np.ndarray | None  # unit bearing of the chosen lumen, world frame
    desired_world: np.ndarray  # the operator's desired direction (route), world frame
    bearings_world: list[np.ndarray] = field(
        default_factory=list
    )  # each detection's unit bearing (with the pixel noise), world


class Perception:
    """Tip camera -> monocular depth -> lumen detections -> the operator's choice.

    airway, camera (:class:`~cwbc.broncho.camera.PinholeCamera`), depth model
    (:class:`~cwbc.broncho.camera.MonocularDepth`) and a detector with ``detect(image)``
    (:class:`~cwbc.broncho.lumen.LumenDetector`).
    """

    def __init__(
        self,
        airway: Airway,
        camera: PinholeCamera,
        monocular: MonocularDepth,
        detector: LumenDetector,
        seed: int,
        max_selection_angle_deg: float = 50.0,
    ) -> None:
        self.airway = airway
        self.camera = camera
        self.depth_seq = monocular.sequence(seed)
        self.detector = detector
        self.max_angle = math.radians(max_selection_angle_deg)

    def observe(
        self,
        t: float,
        tip: np.ndarray,
        tip_R: np.ndarray,
        desired_world: np.ndarray,
        pixel_noise: tuple[np.random.Generator, float] | None = None,
    ) -> Observation:
        pose = camera_pose_from_tip(tip, tip_R)
        frame = render_depth(self.airway, self.camera, pose)
        if not frame.inside:
            return Observation(t, frame, np.zeros_like(frame.depth), [], None, None, desired_world)
        est = self.depth_seq.estimate(frame)
        dets = list(self.detector.detect(est))
        K = self.camera.K
        best: Detection | None = None
        best_dir: np.ndarray | None = None
        best_cos = -2.0
        bearings = []
        for d in dets:
            b = np.asarray(bearing(d, K), dtype=float)
            if pixel_noise is not None:
                rng, sd = pixel_noise
                u, v = d.center
                u, v = u + sd * rng.standard_normal(), v + sd * rng.standard_normal()
                b = np.linalg.solve(K, np.array([u, v, 1.0]))
                b /= np.linalg.norm(b)
            w = pose.rotation @ b
            bearings.append(w)
            c = float(w @ desired_world)
            if c > best_cos:
                best, best_cos, best_dir = d, c, w
        if best is not None and best_cos < math.cos(self.max_angle):
            best, best_dir = None, None
        return Observation(t, frame, est, dets, best, best_dir, desired_world, bearings)


class RouteGuide:
    """The operator's knowledge of the route on the roadmap: which opening to take next.

    The tip is located on the route's centreline (projection, never jumping back more than 5 cm
    along it); the desired direction points from the tip to the far end of the *next* branch of
    the route (so at every bifurcation it names the correct side, however far the carina still
    is; a point just inside the next branch lies so close to the carina that, from a tip off the
    axis, the wrong opening can be the closer bearing), or to the target itself within ``final``
    of it or in the last branch.
    """

    def __init__(self, airway: Airway, target: str, final: float) -> None:
        t = airway.target(target)
        self.target = np.asarray(t.point, dtype=float)
        self.route = airway.path_to(t.branch)
        self.branches = [airway.branch(n) for n in self.route]
        self.final = float(final)
        pts, owner = [], []
        for i, b in enumerate(self.branches):
            p = b.points if i == 0 else b.points[1:]
            pts.append(p)
            owner += [i] * len(p)
        self.line = np.concatenate(pts)
        self.owner = np.array(owner)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.line, axis=0), axis=1))])
        self.s_hint = 0.0
        self.index = 0

    def locate(self, tip: np.ndarray) -> int:
        """Index (into the route) of the branch the tip is in, by projection on the centreline."""
        a, b = self.line[:-1], self.line[1:]
        ab = b - a
        L2 = np.maximum((ab * ab).sum(1), 1e-18)
        w = np.clip(((tip - a) * ab).sum(1) / L2, 0.0, 1.0)
        dist = np.linalg.norm(a + w[:, None] * ab - tip, axis=1)
        s_proj = self.s[:-1] + w * np.sqrt(L2)
        dist = np.where(s_proj >= self.s_hint - 0.05, dist, np.inf)
        i = int(np.argmin(dist))
        self.s_hint = max(self.s_hint, float(s_proj[i]))
        self.index = max(self.index, int(self.owner[i + 1]))
        return self.index

    def desired(self, tip: np.ndarray) -> np.ndarray:
        """Unit desired direction (world) from the tip."""
        i = self.locate(tip)
        if i + 1 >= len(self.branches) or np.linalg.norm(self.target - tip) < self.final:
            goal = self.target
        else:  # the far end of the next branch: which opening leads where the route goes
            goal = self.branches[i + 1].points[-1]
        d = goal - tip
        n = float(np.linalg.norm(d))
        return d / n if n > 1e-9 else self.branches[min(i + 1, len(self.branches) - 1)].direction


def _branch_at(airway: Airway, p: np.ndarray, names: Sequence[str]) -> str:
    """The branch of ``names`` whose lumen holds ``p`` deepest."""
    best, bd = names[0], -np.inf
    for n in names:
        d = float(airway.signed_distance(p, branches=[n]))
        if d > bd:
            best, bd = n, d
    return best
