"""The tip camera's model: pinhole intrinsics (:class:`PinholeCamera`), its pose
(:class:`CameraPose`) and the pose on a robot tip frame (:func:`camera_pose_from_tip`).

Frames and conventions (metres, radians inside, degrees in ``fov_deg``)
-----------------------------------------------------------------------
*Camera frame* (OpenCV): x right, y down, z forward along the optical axis.  Pixels are
``(u, v)`` = (column, row) with pixel centres at integer coordinates, so the principal point
``(cx, cy) = ((W - 1) / 2, (H - 1) / 2)`` is the image centre.  Square pixels: ``fx = fy =
(W / 2) / tan(fov / 2)`` with ``fov`` the *horizontal* field of view measured between the
outer pixel edges; the vertical field of view follows from the aspect ratio.  The default
100 degrees is our choice inside the 90-120 degree range of video bronchoscopes (early fibre
bronchoscopes were specified with 80 degrees).

*Pose*: :class:`CameraPose` holds the camera centre ``position`` (world) and ``rotation`` =
world_from_camera, whose columns are the camera x, y, z axes in the world frame.
:func:`camera_pose_from_tip` puts the camera on a robot tip frame: the robot's backbone runs
along its local z axis (DESIGN.md), so the optical axis is the backbone tangent.

*Depth* is **z-depth** (the distance along the optical axis, ``z`` in the camera frame), not the
range along the ray: ``range = depth / ray_z``.  :meth:`PinholeCamera.back_project` inverts
:meth:`PinholeCamera.project` with it.  ``far`` is a far *plane*: a ray that does not meet
the wall at a depth ``<= far`` has ``hit = False`` and depth ``far``; hits closer than
``near`` (the lens touching the wall) are reported at ``near``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

from ..._checks import bounded, check_finite, check_range, float_array, validate_fields

__all__ = ["PinholeCamera", "CameraPose", "camera_pose_from_tip"]

_ORTHO_TOL = 1e-6  # ||R^T R - I|| accepted for a rotation


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _finite_array(x: ArrayLike, name: str, shape_desc: str) -> np.ndarray:
    return check_finite(float_array(x, name, f"numbers with shape {shape_desc}"), name)


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics.  ``width``, ``height``: pixels (integers >= 8); ``fov_deg``:
    horizontal field of view in degrees, in (1, 170); ``near``, ``far``: depth range in metres,
    ``0 < near < far`` (``far`` is the far plane, see the module docstring)."""

    width: int = bounded(128, ge=8, integer=True, unit="pixels")
    height: int = bounded(128, ge=8, integer=True, unit="pixels")
    fov_deg: float = bounded(100.0, gt=1, lt=170, unit="degrees")
    near: float = bounded(1e-3, gt=0, unit="m (and < far)")
    far: float = 0.25

    def __post_init__(self) -> None:
        validate_fields(self, "PinholeCamera.")
        far = check_range(self.far, "PinholeCamera.far", self.near, lo_open=True, unit="m (far > near)")
        object.__setattr__(self, "far", far)

    @property
    def focal(self) -> float:
        """Focal length in pixels (``fx = fy``)."""
        return 0.5 * self.width / math.tan(0.5 * math.radians(self.fov_deg))

    @property
    def principal_point(self) -> tuple[float, float]:
        """``(cx, cy)`` in pixels: the image centre."""
        return 0.5 * (self.width - 1), 0.5 * (self.height - 1)

    @property
    def vertical_fov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.height / self.focal))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix (OpenCV convention)."""
        f = self.focal
        cx, cy = self.principal_point
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    @cached_property
    def _grid(self) -> np.ndarray:
        """(H, W, 3) ``(x/z, y/z, 1)`` of every pixel centre, read-only."""
        f = self.focal
        cx, cy = self.principal_point
        u = (np.arange(self.width) - cx) / f
        v = (np.arange(self.height) - cy) / f
        g = np.empty((self.height, self.width, 3))
        g[..., 0] = u[None, :]
        g[..., 1] = v[:, None]
        g[..., 2] = 1.0
        return _readonly(g)

    @cached_property
    def _rays(self) -> np.ndarray:
        g = self._grid
        return _readonly(g / np.linalg.norm(g, axis=-1, keepdims=True))

    def rays(self) -> np.ndarray:
        """(H, W, 3) unit ray directions through the pixel centres, camera frame (cached, read-only)."""
        return self._rays

    def project(self, points_cam: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points ``(..., 3)`` -> pixels ``(..., 2)`` as ``(u, v)`` and z-depth ``(...)``.
        Points with ``z <= 0`` (at or behind the camera) get NaN pixels."""
        p = _finite_array(points_cam, "points_cam", "(..., 3)")
        if p.ndim < 1 or p.shape[-1] != 3:
            raise ValueError(f"points_cam must have shape (..., 3), got {p.shape}")
        z = p[..., 2]
        f = self.focal
        cx, cy = self.principal_point
        with np.errstate(divide="ignore", invalid="ignore"):
            zi = np.where(z > 0, 1.0 / np.where(z > 0, z, 1.0), np.nan)
        uv = np.stack([f * p[..., 0] * zi + cx, f * p[..., 1] * zi + cy], axis=-1)
        return uv, z.copy()

    def back_project(self, depth: ArrayLike, pixels: ArrayLike | None = None) -> np.ndarray:
        """z-depth -> camera-frame points.  ``depth (H, W)`` -> ``(H, W, 3)``; or, with
        ``pixels (n, 2)`` as ``(u, v)`` (any real values), ``depth (n,)`` -> ``(n, 3)``."""
        d = _finite_array(depth, "depth", "(H, W) or (n,)")
        if pixels is None:
            if d.shape != (self.height, self.width):
                raise ValueError(f"depth must have shape (H, W) = ({self.height}, {self.width}), got {d.shape}")
            points: np.ndarray = self._grid * d[..., None]
            return points
        px = _finite_array(pixels, "pixels", "(n, 2)")
        if px.ndim != 2 or px.shape[1] != 2:
            raise ValueError(f"pixels must have shape (n, 2) as (u, v), got {px.shape}")
        if d.shape != (px.shape[0],):
            raise ValueError(f"with pixels (n, 2), depth must have shape (n,) = ({px.shape[0]},), got {d.shape}")
        f = self.focal
        cx, cy = self.principal_point
        return np.stack([(px[:, 0] - cx) / f * d, (px[:, 1] - cy) / f * d, d], axis=-1)


def _check_rotation(rotation: ArrayLike, name: str) -> np.ndarray:
    R = _finite_array(rotation, name, "(3, 3)")
    if R.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {R.shape}")
    err = float(np.linalg.norm(R.T @ R - np.eye(3)))
    if err > _ORTHO_TOL:
        raise ValueError(f"{name} must be orthonormal (||R^T R - I|| = {err:.3g} > {_ORTHO_TOL:g})")
    if np.linalg.det(R) <= 0:
        raise ValueError(f"{name} must be a proper rotation (det = +1), got det = {np.linalg.det(R):.6g}")
    U, _, Vt = np.linalg.svd(R)  # nearest rotation: removes the rounding left by the tolerance
    nearest: np.ndarray = U @ Vt
    return nearest


@dataclass(frozen=True, eq=False)
class CameraPose:
    """Camera centre ``position (3,)`` (world, metres) and ``rotation (3, 3)`` = world_from_camera
    (columns: camera x, y, z axes in the world frame; orthonormal, det +1, checked)."""

    position: np.ndarray
    rotation: np.ndarray

    def __post_init__(self) -> None:
        p = _finite_array(self.position, "CameraPose.position", "(3,)")
        if p.shape != (3,):
            raise ValueError(f"CameraPose.position must have shape (3,), got {p.shape}")
        object.__setattr__(self, "position", _readonly(p.copy()))
        object.__setattr__(self, "rotation", _readonly(_check_rotation(self.rotation, "CameraPose.rotation")))

    @property
    def axis(self) -> np.ndarray:
        """The optical axis (camera z) in the world frame."""
        return self.rotation[:, 2].copy()

    def to_camera(self, points_world: ArrayLike) -> np.ndarray:
        """World points ``(..., 3)`` -> camera frame ``(..., 3)``."""
        p = _finite_array(points_world, "points_world", "(..., 3)")
        if p.ndim < 1 or p.shape[-1] != 3:
            raise ValueError(f"points_world must have shape (..., 3), got {p.shape}")
        p_cam: np.ndarray = (p - self.position) @ self.rotation
        return p_cam

    def to_world(self, points_cam: ArrayLike) -> np.ndarray:
        """Camera-frame points ``(..., 3)`` -> world ``(..., 3)``."""
        p = _finite_array(points_cam, "points_cam", "(..., 3)")
        if p.ndim < 1 or p.shape[-1] != 3:
            raise ValueError(f"points_cam must have shape (..., 3), got {p.shape}")
        p_world: np.ndarray = p @ self.rotation.T + self.position
        return p_world

    @classmethod
    def look_at(cls, position: ArrayLike, target: ArrayLike, up: ArrayLike | None = None) -> CameraPose:
        """The camera at ``position`` looking at ``target`` (world points), with the image's up
        direction (-y) as close as possible to ``up`` (default: world +y, the phantom's anterior,
        or world -z when looking along y)."""
        p = _finite_array(position, "position", "(3,)").reshape(-1)
        t = _finite_array(target, "target", "(3,)").reshape(-1)
        if p.shape != (3,) or t.shape != (3,):
            raise ValueError("position and target must be 3 numbers each")
        z = t - p
        n = np.linalg.norm(z)
        if n < 1e-12:
            raise ValueError("target must differ from position")
        z = z / n
        if up is None:
            up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([0.0, 0.0, -1.0])
        upv = _finite_array(up, "up", "(3,)").reshape(-1)
        y = -(upv - (upv @ z) * z)
        if upv.shape != (3,) or np.linalg.norm(y) < 1e-9:
            raise ValueError(f"up must be 3 numbers not parallel to the viewing direction, got {up!r}")
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        return cls(p, np.stack([x, y, z], axis=1))


def camera_pose_from_tip(tip_position: ArrayLike, tip_rotation: ArrayLike, offset: float = 0.0) -> CameraPose:
    """Camera at the robot tip, ``offset`` metres ahead along the tip tangent.

    The optical axis is the tip frame's z axis (the backbone tangent: the third column of the
    rotations from ``cwbc.model.kinematics.backbone(spec, q, frames=True)``); camera x and y
    are the tip frame's x and y, so ``rotation = tip_rotation``.
    """
    R = _check_rotation(tip_rotation, "tip_rotation")
    p = _finite_array(tip_position, "tip_position", "(3,)")
    if p.shape != (3,):
        raise ValueError(f"tip_position must have shape (3,), got {p.shape}")
    off = check_range(offset, "offset", unit="m")
    return CameraPose(p + off * R[:, 2], R)
