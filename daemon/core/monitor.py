"""Runtime monitor of the closed loop (issue 21; beyond the paper). Anchors: Autoware's
``control_validator`` (the predicted against the realised trajectory, a deviation bound)
and openpilot's steering-fault checks (an actuator that does not follow its command).

Fed once per cycle in control with what the loop already has, it raises one of:

- ``oscillation``: the steering-wheel command rate sat at its bound for most of the last
  ``window_s`` and reversed there ``saturation_reversals`` times (bang-bang steering: out,
  and so on; the MPC's own time-optimal manoeuvre to a path re-planned 1 m aside reverses three
  times) while |e_d| reached ``saturation_min_error_m`` in that window (below it the van tracks
  though the command chatters, as the MPC's does on an actuator twice as slow as its model:
  counted ``chatter`` in :attr:`LoopMonitor.findings`, no fallback; the geometric law there
  tracked the lane change 0.6-0.7 m off where the MPC kept it within 0.045 m), or the lateral error, having been
  large (``overshoot_arm_m``), swung through the path to beyond ``overshoot_m`` on the other
  side. A new path that moves the error by more than :data:`REPLAN_JUMP_M` in one cycle is a
  re-plan, not a swing: the check starts again from the error it gives (a 0.5 m step of the
  path and its step back 4 s later read as a swing, and the geometric law took over a loop
  that had settled). The controller falls back to the geometric law with a bounded rate.
- ``prediction_gap``: the lateral error realised ``prediction_ahead_s`` after a cycle lies
  farther than ``prediction_gap_m`` from what that cycle's model predicted, for
  ``prediction_gap_s`` without a break (the model no longer describes the vehicle). Fallback.
- ``divergence``: |e_d| above ``divergence_m`` and still growing over ``divergence_s`` while
  already on the fallback law: hand back (before the 2 m hand-back of the mode machine).
- ``actuator_unresponsive``: over the last ``frozen_window_s`` the measured steering-wheel
  angle stayed within ``frozen_measured_change_rad`` although the command had moved by
  ``frozen_command_change_rad`` at least ``actuator_response_s`` before now (the actuator's
  dead time and lag: a live one has moved by then) and is that far from the measured angle:
  the actuator, or its angle sensor, does not follow. Hand back.

Angles are at the steering wheel (rad), errors in m (left of the path positive). Pure: the
caller passes one cycle at a time; no clock, no I/O.
"""

from __future__ import annotations

import math
from collections import deque

from .params import MonitorParams

FALLBACK = ("oscillation", "prediction_gap")          # the geometric law takes over
HANDBACK = ("divergence", "actuator_unresponsive")    # the wheel goes back to the driver
REPLAN_JUMP_M = 0.05   # m in one cycle (5 m/s sideways) with a new path: a re-plan, not the vehicle


class _SaturationWindow(deque):
    """The last ``maxlen`` command-rate signs (+1 / -1 / 0) and how many are not 0, kept as
    they come and go (counting the window anew each cycle was a 200-entry scan)."""

    def __init__(self, maxlen: int):
        super().__init__(maxlen=maxlen)
        self.saturated = 0

    def append(self, sign: int) -> None:
        if len(self) == self.maxlen and self[0]:
            self.saturated -= 1
        super().append(sign)
        if sign:
            self.saturated += 1

    def clear(self) -> None:
        super().clear()
        self.saturated = 0


class LoopMonitor:
    """``update`` once per cycle in control; ``reason`` the first finding (None: all well). With
    ``cfg.enabled`` False it judges nothing: ``update`` and ``predict`` do nothing."""

    def __init__(self, cfg: MonitorParams, period_s: float, max_rate_radps: float):
        self.cfg = cfg
        self.period_s = period_s
        self.max_rate_radps = max_rate_radps
        n = max(int(round(cfg.window_s / period_s)), 2)
        self._sat = _SaturationWindow(n)             # +1 / -1 / 0: the command rate at its bound, by sign
        self._sat_e = deque(maxlen=n)                # |e_d| over the same window
        self._chattering = False                     # the saturation criterion holds, the error small
        m = max(int(round(cfg.frozen_window_s / period_s)), 2)
        self._cmd = deque(maxlen=m)
        self._meas = deque(maxlen=m)
        self._response = min(max(int(round(cfg.actuator_response_s / period_s)), 1), m - 1)
        self._e = deque(maxlen=max(int(round(cfg.divergence_s / period_s)), 2))
        self._predicted: deque[tuple[int, float]] = deque()    # (cycle due, e_d predicted)
        self.cycle = 0
        self._armed_side = 0.0                       # the side of the last large error (+1 / -1), 0: none
        self._last_e: float | None = None
        self._new_path = False                       # a path arrived since the last update
        self._gap_cycles = 0
        self._last_cmd: float | None = None
        self.reason: str | None = None
        self.findings: dict[str, int] = {}           # since start, by reason

    def reset(self) -> None:
        """A new engagement: forget the history and any finding."""
        self._sat.clear(), self._cmd.clear(), self._meas.clear(), self._e.clear(), self._predicted.clear()
        self._sat_e.clear()
        self._chattering = False
        self._armed_side, self._gap_cycles, self._last_cmd, self.reason = 0.0, 0, None, None
        self._last_e, self._new_path = None, False

    def path_changed(self) -> None:
        """A new path: the predictions made against the old one no longer apply."""
        self._predicted.clear()
        self._gap_cycles = 0
        self._new_path = True

    def _raise(self, reason: str) -> None:
        if self.reason is None or (reason in HANDBACK and self.reason not in HANDBACK):
            self.reason = reason
            self.findings[reason] = self.findings.get(reason, 0) + 1

    @property
    def fallback(self) -> bool:
        """True once a finding asks for the geometric law (until :meth:`reset`)."""
        return self.reason is not None

    @property
    def handback(self) -> str | None:
        """The finding that asks for a hand-back, or None."""
        return self.reason if self.reason in HANDBACK else None

    def predict(self, ahead_cycles: int, lateral_error_m: float) -> None:
        """This cycle's model predicts ``lateral_error_m`` ``ahead_cycles`` cycles from now."""
        if ahead_cycles > 0 and self.cfg.enabled:
            self._predicted.append((self.cycle + ahead_cycles, lateral_error_m))

    def update(self, lateral_error_m: float, command_rad: float, measured_rad: float,
               speed_mps: float = math.inf, inputs_fresh: bool = True) -> str | None:
        """One cycle in control: this cycle's (filtered) lateral error, its steering-wheel command,
        the measured steering-wheel angle and the speed. Returns :attr:`reason`. With
        ``inputs_fresh`` False (DEGRADED on stale inputs: the last good values stand in) nothing
        is judged, and the windows start again: a stale angle is still by definition."""
        c = self.cfg
        if not c.enabled:
            return None
        self.cycle += 1
        if not inputs_fresh:
            self._sat.clear(), self._cmd.clear(), self._meas.clear(), self._e.clear(), self._predicted.clear()
            self._sat_e.clear()
            self._last_cmd, self._gap_cycles = None, 0
            return self.reason
        e = lateral_error_m
        # -- the command rate at its bound, and its reversals there (judged above walking pace:
        # creeping away, the MPC swings the wheel over millimetres of position noise, which
        # moves the van by millimetres; docs/interfaces.md §5)
        if speed_mps < c.min_speed_mps:
            self._sat.clear()
        elif self._last_cmd is not None:
            rate = (command_rad - self._last_cmd) / self.period_s
            self._sat.append((1 if rate > 0 else -1) if abs(rate) >= c.saturation_rate_share * self.max_rate_radps else 0)
        self._last_cmd = command_rad
        self._sat_e.append(abs(e))
        chattering = False
        if len(self._sat) == self._sat.maxlen:
            if self._sat.saturated >= c.saturation_share * len(self._sat):
                signs = [s for s in self._sat if s]
                if sum(a != b for a, b in zip(signs, signs[1:])) >= self.cfg.saturation_reversals:
                    if max(self._sat_e) >= c.saturation_min_error_m:
                        self._raise("oscillation")
                    else:
                        chattering = True
                        if not self._chattering:          # once per spell
                            self.findings["chatter"] = self.findings.get("chatter", 0) + 1
        self._chattering = chattering
        # -- an error that was large and swung through the path (a re-plan starts it again)
        if self._new_path and self._last_e is not None and abs(e - self._last_e) > REPLAN_JUMP_M:
            self._armed_side = 0.0
        self._new_path, self._last_e = False, e
        if abs(e) >= c.overshoot_arm_m:
            self._armed_side = 1.0 if e > 0 else -1.0
        elif self._armed_side and e * self._armed_side <= -c.overshoot_m:
            self._raise("oscillation")
        # -- the predicted against the realised error
        while self._predicted and self._predicted[0][0] <= self.cycle:
            due, predicted = self._predicted.popleft()
            if due == self.cycle:
                self._gap_cycles = self._gap_cycles + 1 if abs(e - predicted) > c.prediction_gap_m else 0
        if self._gap_cycles * self.period_s >= c.prediction_gap_s - 1e-9:
            self._raise("prediction_gap")
        # -- divergence while on the fallback law
        self._e.append(abs(e))
        if self.fallback and len(self._e) == self._e.maxlen and self._e[-1] > c.divergence_m \
                and all(b >= a for a, b in zip(self._e, list(self._e)[1:])):
            self._raise("divergence")
        # -- the actuator does not follow the command
        self._cmd.append(command_rad)
        self._meas.append(measured_rad)
        if len(self._cmd) == self._cmd.maxlen:
            early = list(self._cmd)[: len(self._cmd) - self._response]     # commands a live actuator has answered
            moved = max(early) - min(early)
            still = max(self._meas) - min(self._meas)
            if moved >= c.frozen_command_change_rad and still <= c.frozen_measured_change_rad \
                    and abs(command_rad - measured_rad) >= c.frozen_command_change_rad:
                self._raise("actuator_unresponsive")
        return self.reason
