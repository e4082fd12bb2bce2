"""Plausibility across signals (issue 21): an input frame that passed E2E and its range but
contradicts the vehicle's own motion is rejected (``implausible``) and does not renew that
input's freshness.

- INS_POSITION against dead reckoning from the last accepted position: the speed of
  CHASSIS_MOTION along the INS heading turning at the measured yaw rate, within
  ``position_tolerance_m`` plus ``dead_reckoning_share`` of the distance driven plus the
  distance of ``timing_tolerance_s`` at this speed (receive stamps jitter). A jump, or a
  replayed old frame, lies outside. After ``reanchor_s`` of rejections in a row the next
  frame is taken as the new anchor (a real re-convergence of the INS is never refused
  for ever; the inputs were stale meanwhile, so the mode machine has handed back).
- INS_ATTITUDE heading against the integrated yaw rate, frame to frame, within
  ``heading_jump_tolerance_rad`` (a jump); and, on a straight (|yaw rate| below
  ``course_max_yaw_rate_radps``, speed above ``course_min_speed_mps``), against the course
  over ground of the INS positions of the last ``course_window_s``: a heading that drifts
  away from the direction the vehicle moves by more than ``course_tolerance_rad`` for
  ``drift_confirm_s`` is rejected until it comes back within half of it. The course, not the
  yaw rate, is the reference for a slow drift: an automotive yaw-rate sensor's bias (mrad/s)
  is as large as the drift to find.

Pure: the caller passes each frame's receive time (s, its clock); no clock, no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class PlausibilityParams:
    """Tolerances of the cross-signal checks (SI; the unit is the name's suffix)."""

    enabled: bool = True
    position_tolerance_m: float = 0.3
    dead_reckoning_share: float = 0.05
    timing_tolerance_s: float = 0.05
    heading_jump_tolerance_rad: float = 0.02
    course_tolerance_rad: float = 0.015
    course_window_s: float = 1.0
    course_min_speed_mps: float = 5.0
    course_max_yaw_rate_radps: float = 0.02
    drift_confirm_s: float = 1.0
    reanchor_s: float = 1.0


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


class MotionPlausibility:
    """``accept(name, values, t)`` for each decoded input frame: False = implausible."""

    def __init__(self, params: PlausibilityParams | None = None):
        self.p = params or PlausibilityParams()
        self._speed: float | None = None
        self._yaw_rate = 0.0
        self._pos: tuple[float, float, float] | None = None      # last accepted (t, x, y)
        self._heading: tuple[float, float] | None = None         # last accepted (t, heading)
        self._track: deque[tuple[float, float, float, float]] = deque()   # accepted (t, x, y, yaw rate)
        self._turning = 0             # entries of the track whose |yaw rate| > course_max_yaw_rate_radps
        self._drift_since: float | None = None
        self.heading_drifting = False
        self.course_discrepancy_rad = 0.0                         # heading - course, last evaluated
        self.rejected: dict[str, int] = {"position": 0, "heading_jump": 0, "heading_drift": 0}
        self.reanchored = 0

    def accept(self, name: str, values: dict, t: float) -> bool:
        if not self.p.enabled:
            return True
        if name == "CHASSIS_MOTION":
            self._speed, self._yaw_rate = values["VehicleSpeed"], values["YawRate"]
            return True
        if name == "INS_POSITION":
            return self._position(values["PosX"], values["PosY"], t)
        if name == "INS_ATTITUDE":
            return self._attitude(values["Heading"], t)
        return True

    # ------------------------------------------------------------------ position
    def _position(self, x: float, y: float, t: float) -> bool:
        p = self.p
        if self._pos is not None and self._speed is not None and self._heading is not None:
            t0, x0, y0 = self._pos
            dt = t - t0
            if 0.0 <= dt <= p.reanchor_s:
                psi = self._heading[1] + self._yaw_rate * (t0 - self._heading[0] + 0.5 * dt)
                dist = self._speed * dt
                px, py = x0 + dist * math.cos(psi), y0 + dist * math.sin(psi)
                tolerance = p.position_tolerance_m + p.dead_reckoning_share * dist + self._speed * p.timing_tolerance_s
                if math.hypot(x - px, y - py) > tolerance:
                    self.rejected["position"] += 1
                    return False
            elif dt > p.reanchor_s:
                self.reanchored += 1
        self._pos = (t, x, y)
        turning = abs(self._yaw_rate) > p.course_max_yaw_rate_radps
        self._track.append((t, x, y, self._yaw_rate))
        self._turning += turning
        while self._track and t - self._track[0][0] > p.course_window_s:
            self._turning -= abs(self._track.popleft()[3]) > p.course_max_yaw_rate_radps
        return True

    # ------------------------------------------------------------------ heading
    def _attitude(self, heading: float, t: float) -> bool:
        p = self.p
        if self._heading is not None:
            t0, h0 = self._heading
            dt = t - t0
            if 0.0 <= dt <= p.reanchor_s:
                if abs(_wrap(heading - h0 - self._yaw_rate * dt)) > p.heading_jump_tolerance_rad:
                    self.rejected["heading_jump"] += 1
                    return False
            elif dt > p.reanchor_s:
                self.reanchored += 1
        if self._drifting(heading, t):
            self.rejected["heading_drift"] += 1
            return False
        self._heading = (t, heading)
        return True

    def _drifting(self, heading: float, t: float) -> bool:
        """True while the heading stands off the course over ground (see the module). Judged
        only on a straight: the yaw rate small over the whole window of positions; elsewhere
        the judgement waits (a confirmation in progress starts again)."""
        p = self.p
        tr = self._track
        straight = (self._speed is not None and self._speed >= p.course_min_speed_mps and len(tr) >= 2
                    and tr[-1][0] - tr[0][0] >= 0.8 * p.course_window_s
                    and self._turning == 0              # |yaw rate| small over the whole window
                    and abs(self._yaw_rate) <= p.course_max_yaw_rate_radps)
        if not straight:
            self._drift_since = None
            return self.heading_drifting
        (ta, xa, ya, _), (tb, xb, yb, _) = tr[0], tr[-1]
        if math.hypot(xb - xa, yb - ya) < 0.5 * p.course_min_speed_mps * p.course_window_s:
            self._drift_since = None
            return self.heading_drifting
        course = math.atan2(yb - ya, xb - xa)               # the heading at the window's middle
        d = _wrap(heading - self._yaw_rate * (t - 0.5 * (ta + tb)) - course)
        self.course_discrepancy_rad = d
        if self.heading_drifting:
            if abs(d) < 0.5 * p.course_tolerance_rad:
                self.heading_drifting, self._drift_since = False, None
        elif abs(d) > p.course_tolerance_rad:
            if self._drift_since is None:
                self._drift_since = t
            if t - self._drift_since >= p.drift_confirm_s - 1e-9:
                self.heading_drifting = True
        else:
            self._drift_since = None
        return self.heading_drifting
