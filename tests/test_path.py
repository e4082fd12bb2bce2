"""Path geometry and projection: sampled circles, nearest-in-window, self-crossing paths."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pathtrackd.daemon.core.path import PathError, PathProjector, ReferencePath, wrap_angle
from helpers import straight_then_arc


@settings(max_examples=60, deadline=None)
@given(radius=st.floats(2.5, 500.0), spacing=st.floats(0.1, 2.0), left=st.booleans(),
       start=st.floats(-math.pi, math.pi))
def test_sampled_circle_heading_and_curvature(radius, spacing, left, start):
    spacing = min(spacing, 0.4 * radius)                    # keep the direction change per segment < 0.5 rad
    n = int(min(3000, 1.5 * math.pi * radius / spacing))
    sign = 1.0 if left else -1.0
    ang = start + sign * np.arange(n) * spacing / radius
    x, y = radius * np.sin(ang) * sign, -radius * np.cos(ang) * sign
    path = ReferencePath(x, y, curvature_smoothing_m=1.0)
    tangent = np.angle(np.exp(1j * (ang)))                   # heading of the motion = ang
    err = np.abs(np.angle(np.exp(1j * (path.heading - tangent))))
    assert err[1:-1].max() < 1e-9
    np.testing.assert_allclose(path.curvature, sign / radius, rtol=1e-6)
    assert path.length_m == pytest.approx((n - 1) * 2 * radius * math.sin(spacing / (2 * radius)), rel=1e-9)


def random_path(seed, n=400, ds=0.5):
    rng = np.random.default_rng(seed)
    turn = np.cumsum(rng.normal(0.0, 0.02, n))
    heading = np.cumsum(np.clip(turn, -0.15, 0.15)) * ds
    x = np.concatenate([[0.0], np.cumsum(ds * np.cos(heading[:-1]))])
    y = np.concatenate([[0.0], np.cumsum(ds * np.sin(heading[:-1]))])
    return ReferencePath(x, y)


def brute_nearest(path, px, py, lo, hi):
    """The nearest point of segments lo..hi-1; the path's first and last segments extend
    past its ends (a vehicle before the start is beside the first segment's line)."""
    best = math.inf
    last = path.x.size - 2
    for i in range(lo, hi):
        ax, ay, bx, by = path.x[i], path.y[i], path.x[i + 1], path.y[i + 1]
        dx, dy = bx - ax, by - ay
        t = ((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy)
        t = min(max(t, -math.inf if i == 0 else 0.0), math.inf if i == last else 1.0)
        best = min(best, math.hypot(px - ax - t * dx, py - ay - t * dy))
    return best


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 50), frac=st.floats(0.0, 1.0), offset=st.floats(-3.0, 3.0),
       steps=st.integers(0, 5))
def test_projection_is_nearest_within_window(seed, frac, offset, steps):
    path = random_path(seed)
    proj = PathProjector(path, search_behind_m=3.0, search_ahead_m=15.0)
    target = frac * path.length_m
    # drive there along the path so the projector has progress, then jitter sideways
    for s in np.linspace(0.0, target, steps + 2):
        i = min(int(np.searchsorted(path.s, s)), path.x.size - 1)
        proj.project(path.x[i], path.y[i], path.heading[i])
    i = min(int(np.searchsorted(path.s, target)), path.x.size - 1)
    h = path.heading[i]
    px, py = path.x[i] - offset * math.sin(h), path.y[i] + offset * math.cos(h)
    lo, hi = proj.window()
    seg, t, station = proj.project(px, py, h)
    assert lo <= seg < hi
    fx, fy = path.x[seg] + t * (path.x[seg + 1] - path.x[seg]), path.y[seg] + t * (path.y[seg + 1] - path.y[seg])
    assert math.hypot(px - fx, py - fy) == pytest.approx(brute_nearest(path, px, py, lo, hi), abs=1e-9)


def loop_with_crossing():
    """Approach along +x, a 300-degree loop of radius 15 m, leave crossing the approach (roundabout-like)."""
    pts = [(x, 0.0) for x in np.arange(-40.0, 0.0, 0.5)]
    r = 15.0
    for a in np.arange(0.0, math.radians(300), 0.5 / r):
        pts.append((r * math.sin(a), r - r * math.cos(a)))
    hx, hy = pts[-1]
    h = math.radians(300)
    for k in range(1, 100):
        pts.append((hx + 0.5 * k * math.cos(h), hy + 0.5 * k * math.sin(h)))
    x, y = np.array(pts).T
    return ReferencePath(x, y)


def test_self_crossing_path_never_jumps():
    path = loop_with_crossing()
    # the exit leg crosses the approach leg near the origin
    proj = PathProjector(path)
    rng = np.random.default_rng(1)
    last = -1.0
    for i in range(0, path.x.size, 2):
        h = path.heading[i]
        n = rng.normal(0.0, 0.3)
        seg, _, station = proj.project(path.x[i] - n * math.sin(h), path.y[i] + n * math.cos(h), h)
        assert station >= last - 0.5                     # progress is monotone (up to lateral jitter)
        assert abs(station - path.s[i]) < 1.5            # and at the true place, also at the crossing
        last = station


def test_initial_projection_respects_heading_on_crossing():
    path = loop_with_crossing()
    i_exit = path.x.size - 30                            # on the exit leg, heading 300 deg
    px, py = path.x[i_exit], path.y[i_exit]
    proj = PathProjector(path)
    _, _, station = proj.project(px, py, path.heading[i_exit])
    assert abs(station - path.s[i_exit]) < 0.5


def test_window_is_small_on_a_long_path():
    x = np.arange(20000) * 0.5
    path = ReferencePath(x, np.zeros_like(x))
    proj = PathProjector(path, search_behind_m=3.0, search_ahead_m=15.0)
    proj.project(5000.0, 0.2, 0.0)
    lo, hi = proj.window()
    assert hi - lo <= 40
    _, _, station = proj.project(5000.4, 0.2, 0.0)
    assert station == pytest.approx(5000.4)


def test_errors_signs_and_rates():
    x, y = straight_then_arc()
    proj = PathProjector(ReferencePath(x, y))
    e = proj.errors(10.0, 0.5, 0.1, 10.0, 0.02, lateral_velocity_mps=0.1)
    assert e.lateral_error_m == pytest.approx(0.5)                 # left of the path: positive
    assert e.heading_error_rad == pytest.approx(0.1)
    assert e.lateral_error_rate_mps == pytest.approx(0.1 * math.cos(0.1) + 10.0 * math.sin(0.1))
    assert e.heading_error_rate_radps == pytest.approx(0.02)        # straight: kappa = 0
    e = proj.errors(10.5, -0.3, -0.05, 10.0, 0.0)
    assert e.lateral_error_m == pytest.approx(-0.3) and e.heading_error_rad == pytest.approx(-0.05)


def test_curvature_preview_reaches_the_arc():
    x, y = straight_then_arc(radius_m=30.0, straight_m=50.0)
    proj = PathProjector(ReferencePath(x, y))
    prev = proj.curvature_preview(45.0, 10.0, 0.01, 101)            # 45 .. 55 m
    assert prev[0] == pytest.approx(0.0, abs=1e-9)
    assert prev[-1] == pytest.approx(1 / 30.0, rel=1e-3)


@pytest.mark.parametrize("x,y,reason", [
    ([0.0], [0.0], "too_few_points"),
    ([0.0, 1.0, float("nan")], [0.0, 0.0, 0.0], "non_finite"),
    ([0.0, 0.01], [0.0, 0.0], "spacing"),
    ([0.0, 20.0], [0.0, 0.0], "spacing"),
    ([0.0, 1.0, 0.0], [0.0, 0.0, 0.1], "direction_change"),           # reversal
    ([0.0, 1.0, 2.0, 3.0], [0.0, 0.0, 0.4, 0.0], "direction_change"),  # zig-zag
])
def test_invalid_paths_rejected_with_reason(x, y, reason):
    with pytest.raises(PathError) as info:
        ReferencePath(x, y)
    assert info.value.reason == reason


def test_wrap_angle_range():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_a_path_that_begins_ahead_is_projected_on_its_first_segments_extension():
    """Issue 21: a valid path whose first point lies 5 m ahead gave e_d = 5 m (the distance to
    that point) and an immediate hand-back. On the extension e_d is the sideways offset."""
    x = np.arange(5.0, 100.0, 0.5)
    proj = PathProjector(ReferencePath(x, np.zeros_like(x)))
    err = proj.errors(0.0, 0.3, 0.0, 10.0, 0.0)
    assert err.lateral_error_m == pytest.approx(0.3) and err.station_m == pytest.approx(-5.0)
    assert err.heading_error_rad == pytest.approx(0.0)
    err = proj.errors(0.0, -0.2, 0.1, 10.0, 0.0)
    assert err.lateral_error_m == pytest.approx(-0.2) and err.heading_error_rad == pytest.approx(0.1)
    # past the end: the last segment's extension (a projector with no progress yet)
    err = PathProjector(ReferencePath(x, np.zeros_like(x))).errors(x[-1] + 2.0, 0.4, 0.0, 10.0, 0.0)
    assert err.lateral_error_m == pytest.approx(0.4) and err.station_m == pytest.approx(x[-1] - 5.0 + 2.0)


def test_an_arc_that_begins_ahead_keeps_its_start_heading_on_the_extension():
    th = np.linspace(0.0, 1.0, 101)
    r = 30.0
    x, y = 10.0 + r * np.sin(th), r * (1 - np.cos(th))      # starts at (10, 0) heading east
    path = ReferencePath(x, y)
    err = PathProjector(path).errors(4.0, 0.5, 0.0, 10.0, 0.0)
    ux, uy = x[1] - x[0], y[1] - y[0]                          # the first segment's line, by hand
    norm = math.hypot(ux, uy)
    rx, ry = 4.0 - x[0], 0.5 - y[0]
    assert err.lateral_error_m == pytest.approx((ux * ry - uy * rx) / norm, abs=1e-9)
    assert err.station_m == pytest.approx((ux * rx + uy * ry) / norm, abs=1e-9)
    assert err.heading_error_rad == pytest.approx(-path.heading[0], abs=1e-12)   # the start's, not the arc's
    assert err.curvature_1pm == pytest.approx(path.curvature[0])


def test_driving_on_past_the_end_keeps_projecting_on_the_last_segment():
    """With the extension past the end the station exceeds the path's length; the window
    then still holds the last segment (the demo's drive past a path end raised IndexError)."""
    x = np.arange(0.0, 20.0, 0.5)
    proj = PathProjector(ReferencePath(x, np.zeros_like(x)), search_behind_m=3.0)
    for px in np.arange(0.0, 40.0, 0.25):                 # 20 m beyond the last point
        err = proj.errors(px, 0.1, 0.0, 10.0, 0.0)
    lo, hi = proj.window()
    assert (lo, hi) == (x.size - 2, x.size - 1)
    assert err.lateral_error_m == pytest.approx(0.1) and err.station_m == pytest.approx(39.75)
