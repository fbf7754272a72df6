"""The insertion stage (follow-the-leader base on the tip's trail) and the wall-contact monitor,
against geometry: straight and circular trails, a straight tube of known radius."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cwbc.broncho import Airway, Branch
from cwbc.broncho.insertion import (
    ContactEpisodes,
    ContactMonitor,
    InsertionStage,
    Trail,
    contact_episodes,
    frame_from_tangent,
    transport_frame,
)
from cwbc.model import backbone

from ..conftest import TOL


def _arc(radius: float, angle: float, n: int = 2001) -> np.ndarray:
    """A circular arc in the x-z plane starting at the origin along +z, bending toward +x."""
    th = np.linspace(0.0, angle, n)
    return np.stack([radius * (1 - np.cos(th)), np.zeros_like(th), radius * np.sin(th)], axis=1)


def test_trail_arc_length_interpolation_and_spacing():
    tr = Trail([[0, 0, 0], [0, 0, 0.1]], spacing=1e-3)
    assert tr.length == pytest.approx(0.1, abs=1e-15)
    np.testing.assert_allclose(
        tr.at([0.0, 0.025, 0.2, -1.0]), [[0, 0, 0], [0, 0, 0.025], [0, 0, 0.1], [0, 0, 0]], atol=1e-15
    )
    assert not tr.extend([0, 0, 0.1005])  # closer than the spacing: ignored
    assert tr.extend([0.003, 0, 0.104])
    assert tr.length == pytest.approx(0.105, abs=1e-12)
    with pytest.raises(ValueError, match="trail point"):
        tr.extend([0, float("nan"), 0])
    with pytest.raises(ValueError, match="distinct"):
        Trail([[0, 0, 0], [0, 0, 0]])


def test_trail_only_grows_ahead():
    """A tip that swings sideways or pulls back does not extend the path the shaft follows."""
    tr = Trail([[0, 0, 0], [0, 0, 0.1]], spacing=1e-3, max_turn_deg=45.0)
    assert not tr.extend([0.003, 0, 0.1])  # sideways (90 degrees)
    assert not tr.extend([0, 0, 0.097])  # backward
    assert not tr.extend([0.0021, 0, 0.102])  # 46 degrees
    assert tr.extend([0.0019, 0, 0.102])  # 43.5 degrees
    L = tr.length
    for k in range(1, 60):  # a steady turn of 2 degrees per millimetre is followed
        a = math.radians(43.5 + 2 * k)
        assert tr.extend(tr.points[-1] + 1.5e-3 * np.array([math.sin(a), 0, math.cos(a)]))
    assert tr.length > L + 0.08


def test_trail_truncated_behind_a_retracted_leader_grows_from_the_cut():
    """Forgetting the path ahead of a leader that pulled back: the trail ends on its old path at
    the cut, and a tip ahead of the cut (but behind the old end) extends it again."""
    tr = Trail(_arc(0.2, 1.0))
    P0 = tr.points.copy()
    tr.truncate(0.1234)
    assert tr.length == pytest.approx(0.1234, abs=1e-12)
    np.testing.assert_allclose(tr.at(0.05), Trail(P0).at(0.05), atol=1e-15)  # the kept part is unchanged
    np.testing.assert_allclose(np.linalg.norm(tr.points[-1] - [0.2, 0, 0]), 0.2, atol=1e-6)  # on the arc (chord sag)
    tr.truncate(0.5)  # beyond the end: nothing to forget
    assert tr.length == pytest.approx(0.1234, abs=1e-12)
    t_end = tr.tangent(tr.length, 0.0025)
    assert tr.extend(tr.points[-1] + 2e-3 * t_end)  # ahead of the cut, behind the old end (0.2 m)
    assert tr.length == pytest.approx(0.1254, abs=1e-9)
    with pytest.raises(ValueError, match="length"):
        tr.truncate(float("nan"))


def test_trail_follows_the_leaders_heading():
    """With the tip's heading given, a step along it is taken even where the trail ended pointing
    elsewhere (a tip that turned in place), and a step against it never is."""
    tr = Trail([[0, 0, 0], [0, 0, 0.1]], spacing=1e-3, max_turn_deg=45.0)
    side = np.array([1.0, 0.0, 0.0])
    assert not tr.extend([0.002, 0, 0.1])  # sideways relative to the trail's end ...
    assert tr.extend([0.002, 0, 0.1], heading=side)  # ... but along a tip that now points sideways
    assert not tr.extend([0.0, 0, 0.1], heading=side)  # back against the heading
    with pytest.raises(ValueError, match="heading"):
        tr.extend([0.01, 0, 0.1], heading=[np.nan, 0, 0])


def test_transport_frame_is_the_minimal_rotation(rng):
    R = frame_from_tangent([0, 0, 1])
    for _ in range(20):
        t = rng.normal(size=3)
        t /= np.linalg.norm(t)
        if t @ R[:, 2] < -0.9:
            continue
        R2 = transport_frame(R, t)
        np.testing.assert_allclose(R2.T @ R2, np.eye(3), atol=TOL["rotation_orthonormal"])
        assert np.linalg.det(R2) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(R2[:, 2], t, atol=1e-12)
        # the rotation R2 R^T has its axis perpendicular to both tangents (no twist about them)
        Q = R2 @ R.T
        w = np.array([Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]])
        if np.linalg.norm(w) > 1e-9:
            assert abs(w @ t) < 1e-9 and abs(w @ R[:, 2]) < 1e-9


def test_stage_starts_straight_and_never_overtakes_its_tip(spec):
    st = InsertionStage(spec)
    p, R = st.pose()
    np.testing.assert_allclose(p, 0.0, atol=0)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-15)
    # the straight robot's tip is the trail's end
    tip = st.backbone_world(spec.zero(), 5)[-1]
    np.testing.assert_allclose(tip, [0, 0, spec.rest_length], atol=1e-12)
    assert st.trail.length == pytest.approx(spec.rest_length, abs=1e-12)
    # advancing without a moving tip stops min_lead behind the trail's end
    moved = st.advance(1.0)
    assert moved == pytest.approx(spec.rest_length - st.min_lead, abs=1e-12)
    assert st.advance(0.01) == 0.0
    # retracting stops at the entrance
    assert st.advance(-1.0) == pytest.approx(-(spec.rest_length - st.min_lead), abs=1e-12)
    assert st.s_base == 0.0
    with pytest.raises(ValueError, match="finite"):
        st.advance(float("inf"))


def test_base_follows_a_circular_trail(spec):
    """On a circular trail of radius rho the base sits on the circle with the circle's tangent
    (the chord tangent over +-w is exact for a circle at the chord's midpoint)."""
    rho = 0.2
    st = InsertionStage(spec, min_lead=0.0, tangent_window=0.005)
    st.trail = Trail(_arc(rho, 1.0))  # a tip that went along the arc
    st.advance(0.01)  # one window from the trail's start (there the chord is one-sided)
    for _ in range(50):
        st.advance(0.002)
        p, R = st.pose()
        th = st.s_base / rho
        want_p = [rho * (1 - math.cos(th)), 0.0, rho * math.sin(th)]
        want_t = [math.sin(th), 0.0, math.cos(th)]
        np.testing.assert_allclose(p, want_p, atol=2e-7)  # polyline of 2000 chords: sagitta 1e-7 m
        np.testing.assert_allclose(R[:, 2], want_t, atol=1e-5)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert abs(R[1, 1] - 1.0) < 1e-9  # planar trail: the frame's y axis stays the plane normal


def test_world_backbone_is_the_base_pose_applied(spec, rng):
    st = InsertionStage(spec)
    st.trail = Trail(_arc(0.3, 0.8))
    st.advance(0.1)
    q = rng.uniform(spec.q_min, spec.q_max)
    x = backbone(spec, q, 7)
    p, R = st.pose()
    np.testing.assert_allclose(st.backbone_world(q, 7), p + x @ R.T, atol=1e-15)
    np.testing.assert_allclose(st.to_base(st.to_world(x)), x, atol=1e-15)
    Xw, Rw = st.backbone_world(q, 7, frames=True)
    np.testing.assert_allclose(np.einsum("mij,mkj->mik", Rw, Rw), np.broadcast_to(np.eye(3), Rw.shape), atol=1e-12)


def test_contact_monitor_counts_rising_edges_with_hysteresis():
    R, r_body = 0.015, 0.0085
    air = Airway((Branch("tube", None, [[0, 0, -0.05], [0, 0, 0.3]], [R, R]),), (), 1.0)
    mon = ContactMonitor(air, r_body, release=5e-4)
    line = np.stack([np.zeros(10), np.zeros(10), np.linspace(0, 0.1, 10)], axis=1)

    def at(offset):  # the backbone moved sideways by offset: clearance = R - offset - r_body
        return mon.update(line + [offset, 0, 0])

    free = R - r_body
    assert at(0.0) == pytest.approx(free, abs=1e-8)
    offsets = [0.0, free + 1e-4, free - 1e-4, free + 2e-4, free - 3e-4, free - 6e-4, free + 1e-4, 0.0, free + 1e-3]
    clear = [at(o) for o in offsets]
    np.testing.assert_allclose(clear, [free - o for o in offsets], atol=1e-8)
    # contacts: the first dip below 0 (grazing at -0.1..+0.3 mm stays one contact), released
    # at clearance 0.6 mm > 0.5 mm, a second dip, released at full clearance, a third
    assert mon.contacts == 3
    assert mon.in_contact
    assert mon.min_clearance == pytest.approx(-1e-3, abs=1e-8)
    mon.reset()
    assert mon.contacts == 0 and mon.min_clearance == math.inf
    with pytest.raises(ValueError, match="body_radius"):
        ContactMonitor(air, 0.0)


def test_trail_behind_the_base_lies_on_the_trail(spec):
    """The points behind the base are the trail's (on the arc it was drawn along), evenly spaced
    up to the base, and there are none at the entrance."""
    rho = 0.2
    st = InsertionStage(spec, min_lead=0.0)
    st.trail = Trail(_arc(rho, 1.0))
    assert st.trail_behind(0.01).shape == (0, 3)  # base at the entrance: nothing behind it
    st.advance(0.05)
    P = st.trail_behind(0.012, spacing=0.002)
    assert P.shape == (6, 3)
    th = np.linspace(0.05 - 0.012, 0.05, 7)[:-1] / rho
    want = np.stack([rho * (1 - np.cos(th)), np.zeros_like(th), rho * np.sin(th)], axis=1)
    np.testing.assert_allclose(P, want, atol=2e-7)  # the trail is a polyline of 1 mm chords
    # never farther back than the entrance
    P = st.trail_behind(1.0, spacing=0.01)
    np.testing.assert_allclose(P[0], [0.0, 0.0, 0.0], atol=1e-15)
    assert len(P) == 5
    with pytest.raises(ValueError, match="spacing"):
        st.trail_behind(0.01, spacing=0.0)
    with pytest.raises(ValueError, match="length"):
        st.trail_behind(float("nan"))


def test_contact_episodes_join_chatter_and_split_touches_apart():
    """A touch, 0.1 s clear, a touch again is one episode (chatter); two touches 2 s apart are
    two; an episode ends only after ``gap`` seconds clear, counted from the first clear sample."""
    dt = 0.05
    t = np.arange(0.0, 6.0, dt)

    def series(touch_windows):
        c = np.full(t.shape, 2e-3)
        for lo, hi in touch_windows:
            c[(t >= lo - 1e-9) & (t < hi - 1e-9)] = -3e-4
        return c

    chatter = series([(1.0, 1.2), (1.3, 1.5)])  # 0.1 s clear between the touches
    assert contact_episodes(t, chatter, gap=1.0) == 1
    apart = series([(1.0, 1.2), (3.2, 3.4)])  # 2 s clear between them
    assert contact_episodes(t, apart, gap=1.0) == 2
    # the boundary: clear from 1.2 s; a touch at 2.2 s (1.0 s later) is a new episode, at 2.15 s not
    assert contact_episodes(t, series([(1.0, 1.2), (2.2, 2.3)]), gap=1.0) == 2
    assert contact_episodes(t, series([(1.0, 1.2), (2.15, 2.3)]), gap=1.0) == 1
    # gap 0: every touch after a clear sample is its own episode, as the rising edges are
    assert contact_episodes(t, chatter, gap=0.0) == 2
    # the hysteresis count of the same chatter is two as well: the release (0.5 mm) is passed
    ep = ContactEpisodes(1.0)
    assert [ep.update(ti, ci) for ti, ci in zip(t[:4], [1e-3, -1e-4, 0.0, 1e-3])] == [False, True, True, True]
    assert ep.count == 1 and ep.starts == [pytest.approx(0.05)]
    with pytest.raises(ValueError, match="time order"):
        ep.update(0.0, -1.0)
    with pytest.raises(ValueError, match="episode_gap"):
        ContactEpisodes(-1.0)
    with pytest.raises(ValueError, match="same length"):
        contact_episodes([0.0, 1.0], [0.0])


def test_contact_monitor_counts_episodes_and_the_penetration_depth():
    """The monitor's episodes come from its own clearances; a body pushed 0.7 mm into the wall
    has penetrated 0.7 mm whatever its contacts."""
    R, r_body = 0.015, 0.0085
    air = Airway((Branch("tube", None, [[0, 0, -0.05], [0, 0, 0.3]], [R, R]),), (), 1.0)
    mon = ContactMonitor(air, r_body, episode_gap=1.0)
    line = np.stack([np.zeros(10), np.zeros(10), np.linspace(0, 0.1, 10)], axis=1)
    free = R - r_body
    # touch (0.3 mm in), out to 0.6 mm for 0.1 s (past the release: a second rising edge), 0.7 mm in,
    # then clear for 2 s and a last touch
    offsets = [free + 3e-4, free - 6e-4, free - 6e-4, free + 7e-4] + [0.0] * 40 + [free + 1e-4]
    for k, o in enumerate(offsets):
        mon.update(line + [o, 0, 0], 0.05 * k)
    assert mon.contacts == 3 and mon.episodes.count == 2
    assert mon.max_penetration == pytest.approx(7e-4, abs=1e-9)
    assert mon.min_clearance == pytest.approx(-7e-4, abs=1e-9)
    mon.reset()
    assert mon.episodes.count == 0 and mon.max_penetration == 0.0
