"""Parallel transport of the base frame to many tangents at once (the horizon's base poses)."""

from __future__ import annotations

import numpy as np

from cwbc.broncho.insertion import frame_from_tangent, transport_frame, transport_frames


def test_frames_to_many_tangents_are_each_the_single_transport(rng):
    R = frame_from_tangent(rng.normal(size=3))
    T = R[:, 2] + rng.normal(0.0, 0.1, (12, 3))
    T[4] = 3.0 * R[:, 2]  # aligned: the frame itself
    T[7] = -R[:, 2]  # reversed: rebuilt
    F = transport_frames(R, T)
    for i in range(len(T)):
        assert np.array_equal(F[i], transport_frame(R, T[i]))
    u = T / np.linalg.norm(T, axis=1, keepdims=True)
    np.testing.assert_allclose(F[:, :, 2], u, atol=1e-12)  # z along the new tangent
    np.testing.assert_allclose(F @ F.transpose(0, 2, 1), np.broadcast_to(np.eye(3), F.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-12)
    assert np.array_equal(F[4], R)
    # the minimal rotation: its axis is normal to both tangents, so that axis is fixed
    for i in (0, 5, 11):
        axis = np.cross(R[:, 2], u[i])
        Rot = F[i] @ R.T
        np.testing.assert_allclose(Rot @ axis, axis, atol=1e-12)
