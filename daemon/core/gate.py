"""The last output gate before anything reaches the bus (docs/design.md §8).

Checks every steering-wheel command, in this order: finite (else the previous command
is held), angle limit, steady-state lateral-acceleration limit at the current speed,
rate limit against the previous command. Each activation is counted by name.
"""

from __future__ import annotations

import math

from .model import LateralParams
from .params import GateParams, SteeringParams, VehicleParams

CHECKS = ("non_finite", "angle", "lateral_accel", "rate")


class OutputGate:
    def __init__(self, steering_cfg: SteeringParams, gate_cfg: GateParams, vehicle: VehicleParams,
                 params: LateralParams, period_s: float):
        """``params``: the vehicle's single-track parameters (its own, not the controller's model)."""
        self.max_angle = steering_cfg.max_steering_wheel_angle_rad
        self.max_step = steering_cfg.max_steering_wheel_rate_radps * period_s
        self.max_lat_accel = gate_cfg.max_lateral_accel_mps2
        self.ratio = vehicle.steering_ratio
        self._params = params
        # the lightest plausible vehicle has the smallest understeer gradient: the strictest bound
        self._mass_kg = vehicle.mass_min_kg
        self.counts = {name: 0 for name in CHECKS}

    def lateral_accel_bound(self, speed_mps: float) -> float:
        """|steering-wheel angle| (rad) whose steady-state a_y equals the gate's limit."""
        lever = self._params.steady_state_lever_m(self._mass_kg, speed_mps)
        return self.ratio * self.max_lat_accel * lever / max(speed_mps, 0.1) ** 2

    def apply(self, request_rad: float, previous_rad: float, speed_mps: float) -> tuple[float, tuple[str, ...]]:
        """Gated steering-wheel angle (rad) and the names of the checks that acted."""
        acted: list[str] = []
        out = request_rad
        if not math.isfinite(out) or not math.isfinite(speed_mps):
            acted.append("non_finite")
            out = previous_rad
        if abs(out) > self.max_angle:
            acted.append("angle")
            out = math.copysign(self.max_angle, out)
        if math.isfinite(speed_mps):
            bound = self.lateral_accel_bound(speed_mps)
            if abs(out) > bound:
                acted.append("lateral_accel")
                out = math.copysign(bound, out)
        if abs(out - previous_rad) > self.max_step:
            acted.append("rate")
            out = previous_rad + math.copysign(self.max_step, out - previous_rad)
        for name in acted:
            self.counts[name] += 1
        return out, tuple(acted)


def ramp_towards(current_rad: float, target_rad: float, max_step_rad: float) -> float:
    """One step of the hand-back ramp: from ``current_rad`` towards ``target_rad`` by at most
    ``max_step_rad`` (rad of steering wheel; the rate limit times the period), never a jump."""
    return current_rad + max(-max_step_rad, min(max_step_rad, target_rad - current_rad))


def guard_output(angle_rad: float, request: bool, measured_rad: float) -> tuple[float, bool, bool]:
    """The last guard before the bus: ``(angle, request, tripped)``. A non-finite angle is
    replaced by the measured one (0 when that is not finite either) with SteerRequest 0,
    and ``tripped`` tells the caller to go to FAULT."""
    if math.isfinite(angle_rad):
        return angle_rad, request, False
    return (measured_rad if math.isfinite(measured_rad) else 0.0), False, True
