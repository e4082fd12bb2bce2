"""Reference path geometry, projection of the vehicle onto it, and the tracking errors.

Map frame ENU (x east, y north), heading 0 = east, counter-clockwise positive.
The path is a polyline in driving order; headings and curvatures are per point and
interpolated linearly in arc length between points.
"""

from __future__ import annotations

import math

import numpy as np

from .types import TrackingErrors

# Geometric limits of a path (docs/interfaces.md §2, <ns>/plan/path).
MIN_POINTS = 2
MAX_POINTS = 20000
MIN_SPACING_M = 0.05
MAX_SPACING_M = 10.0
MAX_DIRECTION_CHANGE_RAD = 0.5
MAX_CURVATURE_1PM = 0.5


class PathError(ValueError):
    """A path that must not be followed. ``reason`` is a short token for counters."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    return -((-a + math.pi) % (2.0 * math.pi) - math.pi)


def _moving_average(values: np.ndarray, width: int) -> np.ndarray:
    """Centered moving average of odd ``width`` with edge values repeated."""
    if width <= 1 or values.size < 3:
        return values
    width = min(width, values.size if values.size % 2 else values.size - 1)
    half = width // 2
    padded = np.concatenate([np.full(half, values[0]), values, np.full(half, values[-1])])
    kernel = np.full(width, 1.0 / width)
    return np.convolve(padded, kernel, mode="valid")


class ReferencePath:
    """A validated reference path with arc length, heading and curvature per point.

    ``heading`` (rad) and ``curvature`` (1/m, left turn positive) are derived from the
    geometry when not given: heading from central differences (exact tangent of a
    uniformly sampled circle), curvature as the Menger curvature of each three
    consecutive points (the inverse radius of their circumcircle: exact for any sampled
    circle) smoothed by a centered moving average over ``curvature_smoothing_m``.
    """

    def __init__(self, x, y, heading=None, curvature=None, curvature_smoothing_m: float = 1.0):
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        if x.ndim != 1 or x.shape != y.shape:
            raise PathError("shape", "x and y must be 1-D arrays of equal length")
        n = x.size
        if n < MIN_POINTS:
            raise PathError("too_few_points", f"{n} point(s), need at least {MIN_POINTS}")
        if n > MAX_POINTS:
            raise PathError("too_many_points", f"{n} points, at most {MAX_POINTS}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise PathError("non_finite", "point coordinates must be finite")
        dx, dy = np.diff(x), np.diff(y)
        seg_len = np.hypot(dx, dy)
        if seg_len.min() < MIN_SPACING_M or seg_len.max() > MAX_SPACING_M:
            raise PathError("spacing", f"point spacing {seg_len.min():.3g}..{seg_len.max():.3g} m "
                                       f"outside {MIN_SPACING_M}..{MAX_SPACING_M} m")
        seg_heading = np.arctan2(dy, dx)
        if n > 2:
            turn = np.abs(np.angle(np.exp(1j * np.diff(seg_heading))))
            if turn.max() > MAX_DIRECTION_CHANGE_RAD:
                i = int(turn.argmax())
                raise PathError("direction_change", f"{turn[i]:.3f} rad between segments {i} and {i + 1}")

        self.x, self.y = x, y
        self.s = np.concatenate([[0.0], np.cumsum(seg_len)])
        self.length_m = float(self.s[-1])
        self._dx, self._dy = dx, dy
        self._seg_len2 = seg_len * seg_len
        self._inv_seg_len2 = 1.0 / self._seg_len2
        self._seg_heading = seg_heading

        if heading is None:
            hx = np.empty(n)
            hy = np.empty(n)
            hx[1:-1], hy[1:-1] = x[2:] - x[:-2], y[2:] - y[:-2]
            hx[0], hy[0] = dx[0], dy[0]
            hx[-1], hy[-1] = dx[-1], dy[-1]
            heading = np.arctan2(hy, hx)
        heading = np.asarray(heading, dtype=float)
        if heading.shape != x.shape or not np.all(np.isfinite(heading)):
            raise PathError("heading", "heading must be finite, one per point")
        self.heading_unwrapped = np.unwrap(heading)

        if curvature is None:
            curvature = np.empty(n)
            if n > 2:
                chord = np.hypot(x[2:] - x[:-2], y[2:] - y[:-2])
                cross = dx[:-1] * dy[1:] - dy[:-1] * dx[1:]
                curvature[1:-1] = 2.0 * cross / (seg_len[:-1] * seg_len[1:] * np.maximum(chord, 1e-12))
                curvature[0], curvature[-1] = curvature[1], curvature[-2]
            else:
                curvature[:] = 0.0
            mean_ds = self.length_m / (n - 1)
            width = int(round(curvature_smoothing_m / mean_ds)) | 1
            curvature = _moving_average(curvature, width)
        curvature = np.asarray(curvature, dtype=float)
        if curvature.shape != x.shape or not np.all(np.isfinite(curvature)):
            raise PathError("curvature", "curvature must be finite, one per point")
        if np.abs(curvature).max() > MAX_CURVATURE_1PM:
            raise PathError("curvature", f"|curvature| {np.abs(curvature).max():.3f} 1/m "
                                         f"above {MAX_CURVATURE_1PM}")
        self.curvature = curvature
        # the curvature's integral from the start (rad): exact for curvature linear between points
        self._curvature_integral = np.concatenate([[0.0], np.cumsum(0.5 * (curvature[:-1] + curvature[1:]) * seg_len)])
        self._curvature_slope = np.diff(curvature) / seg_len
        # per segment, for curvature_integral: [start station, the integral there, the curvature
        # there, half its slope]; and the interior stations that pick the segment
        self._curvature_pieces = np.column_stack((self.s[:-1], self._curvature_integral[:-1], curvature[:-1],
                                                  0.5 * self._curvature_slope))
        self._interior_stations = self.s[1:-1]

    def curvature_integral(self, stations) -> np.ndarray:
        """The integral of the curvature from the start to arc lengths ``stations`` (rad), with the
        curvature linear between points and held constant past either end."""
        st = np.asarray(stations, dtype=float)
        on_path = np.clip(st, 0.0, self.length_m)
        piece = self._curvature_pieces[np.searchsorted(self._interior_stations, on_path, side="right")]
        d = on_path - piece[..., 0]
        out = piece[..., 3] * d
        out += piece[..., 2]
        out *= d
        out += piece[..., 1]
        out += self.curvature[0] * np.minimum(st, 0.0)                   # before the start
        out += self.curvature[-1] * np.maximum(st - self.length_m, 0.0)  # beyond the end
        return out

    def mean_curvature(self, s_from, s_to) -> np.ndarray:
        """Mean curvature (1/m) over each interval [s_from, s_to] of arc length (s_to > s_from):
        what a vehicle covering the interval turns through per metre, however the curvature
        steps within it."""
        a, b = np.asarray(s_from, dtype=float), np.asarray(s_to, dtype=float)
        return (self.curvature_integral(b) - self.curvature_integral(a)) / (b - a)

    @property
    def heading(self) -> np.ndarray:
        """Per-point heading wrapped to (-pi, pi]."""
        return -((-self.heading_unwrapped + np.pi) % (2 * np.pi) - np.pi)

    def curvature_at(self, stations) -> np.ndarray:
        """Curvature (1/m) at arc lengths ``stations``; held constant past either end."""
        return np.interp(stations, self.s, self.curvature)

    def nearest_segment(self, px: float, py: float, lo: int, hi: int,
                        heading: float | None = None, max_mismatch: float = math.pi):
        """Nearest point of segments ``lo..hi-1`` to (px, py).

        With ``heading``, segments whose direction differs from it by more than
        ``max_mismatch`` are skipped (unless that skips all). Returns
        ``(segment, t, distance_m)``, t in [0, 1] along the segment; t < 0 on the first
        segment's extension before the start, t > 1 on the last one's beyond the end.
        """
        dx, dy = self._dx[lo:hi], self._dy[lo:hi]
        rx, ry = px - self.x[lo:hi], py - self.y[lo:hi]
        t = rx * dx
        t += ry * dy
        t *= self._inv_seg_len2[lo:hi]
        first, last = t[0].item(), t[-1].item()
        np.minimum(np.maximum(t, 0.0, out=t), 1.0, out=t)
        if lo == 0 and first < 0.0:                    # before the path's start: on the first
            t[0] = first                               # segment's extension, not its end point
        if hi == self._dx.size and last > 1.0:         # past its end: on the last one's
            t[-1] = last
        rx -= t * dx                                   # (rx, ry) now from the nearest point
        ry -= t * dy
        d2 = rx * rx
        d2 += ry * ry
        if heading is not None:
            mismatch = np.abs(np.angle(np.exp(1j * (self._seg_heading[lo:hi] - heading))))
            masked = np.where(mismatch <= max_mismatch, d2, np.inf)
            if np.isfinite(masked).any():
                d2 = masked
        k = int(d2.argmin())
        return lo + k, t.item(k), math.sqrt(d2.item(k))


class PathProjector:
    """Tracks the vehicle's progress along one path and computes its errors.

    After the first projection it only searches a window of arc length around the last
    station (``search_behind_m`` .. ``search_ahead_m``), so a self-crossing path never
    makes it jump to a far segment, and each call costs O(window), not O(points).
    """

    def __init__(self, path: ReferencePath, search_behind_m: float = 3.0, search_ahead_m: float = 15.0,
                 max_heading_mismatch_rad: float = 1.57):
        self.path = path
        self.search_behind_m = search_behind_m
        self.search_ahead_m = search_ahead_m
        self.max_heading_mismatch_rad = max_heading_mismatch_rad
        self.station_m: float | None = None

    def window(self) -> tuple[int, int]:
        """Segment index range [lo, hi) searched by the next projection."""
        p = self.path
        nseg = p.x.size - 1
        if self.station_m is None:
            return 0, nseg
        lo = int(p.s.searchsorted(self.station_m - self.search_behind_m, side="right")) - 1
        hi = int(p.s.searchsorted(self.station_m + self.search_ahead_m, side="left")) + 1
        lo = min(max(lo, 0), nseg - 1)            # past the end (the last segment's extension): the last one
        return lo, min(max(hi, lo + 1), nseg)

    def project(self, px: float, py: float, heading: float):
        """Project a pose; returns ``(segment, t, station_m)`` and advances the progress."""
        p = self.path
        lo, hi = self.window()
        first = self.station_m is None
        seg, t, _ = p.nearest_segment(px, py, lo, hi, heading if first else None,
                                      self.max_heading_mismatch_rad)
        s0, s1 = p.s.item(seg), p.s.item(seg + 1)
        station = s0 + t * (s1 - s0)
        self.station_m = station
        return seg, t, station

    def errors(self, px: float, py: float, heading: float, speed_mps: float,
               yaw_rate_radps: float, lateral_velocity_mps: float = 0.0) -> TrackingErrors:
        """Tracking errors of the pose (CG position, heading).

        de_d = v_y cos(e_phi) + V sin(e_phi), de_phi = r - V kappa, with v_y the CG's
        lateral velocity (body frame, left positive; it is not measured on the bus, the
        caller estimates it).
        """
        p = self.path
        seg, t, station = self.project(px, py, heading)
        dx, dy = p._dx.item(seg), p._dy.item(seg)              # Python floats: scalar arithmetic
        rx, ry = px - (p.x.item(seg) + t * dx), py - (p.y.item(seg) + t * dy)
        # heading and curvature interpolated within the segment (as np.interp at the station)
        h0, h1 = p.heading_unwrapped.item(seg), p.heading_unwrapped.item(seg + 1)
        tc = min(max(t, 0.0), 1.0)                             # an extension keeps the end's heading
        psi_path = wrap_angle(h0 + tc * (h1 - h0))
        if t != 0.0 and t != 1.0:         # within a segment, or on an end's extension (t < 0, t > 1)
            e_d = (dx * ry - dy * rx) / math.sqrt(p._seg_len2.item(seg))
        else:  # projection on a vertex: signed distance, side from the path tangent there
            side = math.cos(psi_path) * ry - math.sin(psi_path) * rx
            e_d = math.copysign(math.hypot(rx, ry), side)
        e_phi = wrap_angle(heading - psi_path)
        k0, k1 = p.curvature.item(seg), p.curvature.item(seg + 1)
        kappa = k0 + tc * (k1 - k0)
        return TrackingErrors(
            lateral_error_m=e_d,
            lateral_error_rate_mps=lateral_velocity_mps * math.cos(e_phi) + speed_mps * math.sin(e_phi),
            heading_error_rad=e_phi,
            heading_error_rate_radps=yaw_rate_radps - speed_mps * kappa,
            station_m=station,
            curvature_1pm=kappa,
            segment=seg,
        )

    def curvature_preview(self, station_m: float, speed_mps: float, period_s: float, steps: int) -> np.ndarray:
        """Curvature at the stations reached after 0..steps-1 periods at constant speed."""
        return self.path.curvature_at(station_m + speed_mps * period_s * np.arange(steps))
