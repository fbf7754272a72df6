"""Re-registration from the tip camera: the roadmap's local offset from the patient, estimated by
comparing the camera's depth image with the one the roadmap predicts (:class:`CameraReregistration`).

A CT roadmap registered to the patient is off by millimetres
(:func:`~cwbc.broncho.airway.registration.misregister`); in the segmental bronchi that is as
much room as the body has.  Image-based registration, the standard fix of bronchoscopic
navigation systems, compares the real video with the virtual bronchoscopy rendered from the
CT at the camera's pose (the robot's kinematics know the pose in the patient frame).  Here the
comparison is of depth: the monocular depth estimate of the real frame (right up to an unknown
scale, see :class:`~cwbc.broncho.camera.MonocularDepth`) against the roadmap's depth rendered
at the same pose and blurred as the estimator blurs.

If the roadmap near the tip is the patient moved by an offset ``o`` (roadmap = patient + o),
a ray of unit direction ``d`` that meets the roadmap's wall at range ``r_v``, where its normal
is ``n``, meets the patient's wall at ``r_v - (n . o) / (n . d)`` (first order).  The log of
the estimated depth is then, per pixel,

    log z_est - log z_v = log s + g . o,    g = -n / ((n . d) r_v),

with ``s`` the estimator's unknown scale of that frame.  Each frame is rendered at the current
estimate (the roadmap moved back by it), so the fit is a Gauss-Newton step; a frame's pixels
(every ``stride``-th row and column, where the roadmap's ray hits the wall within ``max_range``
and not at a grazing angle) are fitted by least squares in ``(log s, o)``, twice, the second
time without the residuals beyond three robust standard deviations; the scale is eliminated
(Schur complement), and what the frame says about ``o`` is added to the running information
with a zero-mean prior of ``prior_sd`` per axis and an exponential memory of ``memory`` seconds
(the offset of a misregistration with a rotation changes along the airway).  The pixels'
noise is spatially correlated, so a frame's information is divided by ``correlation``.

The estimate ``o_hat`` (:attr:`CameraReregistration.offset`) corrects the navigation's use of
the roadmap: the wall the controller and the safety filter see is the roadmap's moved back by
``o_hat`` (:meth:`cwbc.geometry.GridSDF.translated`), and the route guide looks the tip up at
``tip + o_hat``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import gaussian_filter

from ..._checks import check_int, check_number
from ..airway import Airway
from ..camera import PinholeCamera, camera_pose_from_tip, render_depth, sdf_normals

__all__ = ["CameraReregistration"]


class CameraReregistration:
    """The roadmap's offset from the patient near the tip, from the camera (module docstring).

    roadmap : the airway the navigation believes in.  camera : the tip camera.  blur_px : the
    monocular estimator's blur (pixels; the rendered depth is blurred the same way).  prior_sd
    : the prior's standard deviation per axis (m, > 0).  memory : the time constant of the
    forgetting (s, > 0).  stride : every stride-th pixel row and column is used.  max_range :
    pixels whose roadmap ray meets the wall farther than this (m) are not used.  correlation :
    a frame's information is divided by it (the estimate's noise is correlated over a few
    pixels).
    """

    def __init__(
        self,
        roadmap: Airway,
        camera: PinholeCamera,
        blur_px: float = 1.5,
        prior_sd: float = 0.002,
        memory: float = 15.0,
        stride: int = 4,
        max_range: float = 0.15,
        correlation: float = 4.0,
    ) -> None:
        self.roadmap = roadmap
        self.camera = camera
        self.blur_px = check_number(blur_px, "reregistration blur_px")
        self.prior_sd = check_number(prior_sd, "reregistration prior_sd", strict=True)
        self.memory = check_number(memory, "reregistration memory", strict=True)
        self.stride = check_int(stride, "reregistration stride", 1)
        self.max_range = check_number(max_range, "reregistration max_range", strict=True)
        self.correlation = check_number(correlation, "reregistration correlation", strict=True)
        self.A = np.zeros((3, 3))  # information about the offset so far (forgotten with memory)
        self.b = np.zeros(3)
        self.t_last: float | None = None
        self.frames = 0  # frames used so far
        self.offset: np.ndarray = np.zeros(3)

    def update(self, t: float, tip: np.ndarray, tip_R: np.ndarray, estimate: np.ndarray) -> np.ndarray:
        """Fold in the monocular depth ``estimate (H, W)`` of a real frame taken at time ``t``
        (s) from the tip pose ``(tip (3,), tip_R (3, 3))`` (patient frame).  Returns the new
        :attr:`offset` (3,), m."""
        if self.t_last is not None:
            lam = math.exp(-max(t - self.t_last, 0.0) / self.memory)
            self.A *= lam
            self.b *= lam
        self.t_last = t
        frame_info = self._frame(tip, tip_R, np.asarray(estimate, dtype=float))
        if frame_info is not None:
            self.A += frame_info[0]
            self.b += frame_info[1]
            self.frames += 1
        self.offset = np.linalg.solve(self.A + np.eye(3) / self.prior_sd**2, self.b)
        return self.offset

    def _frame(self, tip: np.ndarray, tip_R: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """What one frame says about the offset: ``(information (3, 3), information @ o)``."""
        pose = camera_pose_from_tip(tip, tip_R)
        here = self.roadmap.transformed(np.eye(3), -self.offset)  # the roadmap at the current estimate
        frame = render_depth(here, self.camera, pose)
        if not frame.inside:
            return None
        z_v = gaussian_filter(frame.depth, self.blur_px, mode="nearest") if self.blur_px > 0 else frame.depth
        sl = (slice(self.stride // 2, None, self.stride),) * 2
        pts_cam = self.camera.back_project(frame.depth)[sl]  # (h, w, 3)
        r_v = np.linalg.norm(pts_cam, axis=-1)
        use = frame.hit[sl] & (r_v <= self.max_range) & (est[sl] > 0)
        if np.count_nonzero(use) < 20:
            return None
        p_cam = pts_cam[use]
        r = r_v[use]
        d = (p_cam / r[:, None]) @ pose.rotation.T  # unit ray directions, world
        n = sdf_normals(here, pose.to_world(p_cam))
        nd = np.einsum("ni,ni->n", n, d)
        ok = np.abs(nd) > 0.25  # not grazing
        if np.count_nonzero(ok) < 20:
            return None
        g = -n[ok] / (nd[ok] * r[ok])[:, None]  # (N, 3)
        e = np.log(est[sl][use][ok]) - np.log(z_v[sl][use][ok])
        e = e + g @ self.offset  # the measurement of the absolute offset
        X = np.concatenate([np.ones((len(e), 1)), g], axis=1)  # (log s, o)
        keep = np.ones(len(e), dtype=bool)
        for _ in range(2):
            theta, *_ = np.linalg.lstsq(X[keep], e[keep], rcond=None)
            res = e - X @ theta
            sd = 1.4826 * float(np.median(np.abs(res[keep] - np.median(res[keep]))))
            if not sd > 0:
                return None
            keep = np.abs(res) <= 3.0 * sd
        M = X[keep].T @ X[keep] / (sd * sd * self.correlation)
        m = X[keep].T @ e[keep] / (sd * sd * self.correlation)
        # eliminate the frame's scale: the information about o alone (Schur complement)
        A = M[1:, 1:] - np.outer(M[1:, 0], M[0, 1:]) / M[0, 0]
        b = m[1:] - M[1:, 0] * m[0] / M[0, 0]
        return A, b
