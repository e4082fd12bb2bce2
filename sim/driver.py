"""Longitudinal driver model: follows a speed profile with motor torque and brake (like TruckSim's driver).

PI on speed plus feedforward of the profile's acceleration, for a vehicle of the
unladen mass; the integral absorbs the payload. Negative force requests go first to the
motor as regeneration, as an electric van blends its brakes: up to
:data:`REGEN_MAX_DECEL_MPS2` of the unladen mass and above :data:`REGEN_MIN_SPEED_MPS`;
the service brake takes the rest (and then reports BrakeActive, regenerating or not).
"""

from __future__ import annotations

from dataclasses import dataclass

from .plant import G, drive_force

REGEN_MAX_DECEL_MPS2 = 1.0     # regeneration's share of a braking request, at the unladen mass (m/s^2)
REGEN_MIN_SPEED_MPS = 1.0      # below this the service brake alone (regeneration fades near standstill)


@dataclass
class SpeedProfile:
    """Ramp from ``start_mps`` at ``accel_mps2`` to ``target_mps``, then hold; or, with
    ``low_mps``, brake at ``accel_mps2`` back to ``low_mps`` and repeat (a sawtooth)."""

    start_mps: float
    target_mps: float
    accel_mps2: float
    low_mps: float | None = None

    def at(self, t: float) -> tuple[float, float]:
        """(reference speed m/s, reference acceleration m/s^2) at time t."""
        a = self.accel_mps2
        t_up = (self.target_mps - self.start_mps) / a
        if t < t_up:
            return self.start_mps + a * t, a
        if self.low_mps is None:
            return self.target_mps, 0.0
        span = (self.target_mps - self.low_mps) / a
        phase = (t - t_up) % (2.0 * span)
        if phase < span:
            return self.target_mps - a * phase, -a
        return self.low_mps + a * (phase - span), a

    def coasting(self, t: float) -> bool:
        """True while the driver lifts off (no torque, no brake); never on a ramp."""
        return False


@dataclass
class DriveCycle:
    """Ordinary driving: from ``start_mps``, ``phases`` of (duration s, acceleration m/s^2, or
    None to coast: torque 0, no brake, the speed whatever the road load leaves). A phase after
    a coast continues from the speed the coast left (the driver offsets the reference)."""

    start_mps: float
    phases: tuple

    @property
    def target_mps(self) -> float:
        """The highest reference speed (coasting counted as holding)."""
        v, top = self.start_mps, self.start_mps
        for duration, a in self.phases:
            v += (a or 0.0) * duration
            top = max(top, v)
        return top

    def _phase(self, t: float):
        t0, v = 0.0, self.start_mps
        for duration, a in self.phases:
            if t < t0 + duration:
                return t0, v, a
            t0, v = t0 + duration, v + (a or 0.0) * duration
        return t0, v, 0.0                            # after the last phase: hold

    def at(self, t: float) -> tuple[float, float]:
        t0, v, a = self._phase(t)
        if a is None:
            return v, 0.0
        return v + a * (t - t0), a

    def coasting(self, t: float) -> bool:
        return self._phase(t)[2] is None


class SpeedDriver:
    def __init__(self, params, profile: SpeedProfile, kp: float = 1.0, ki: float = 0.3):
        self.p = params
        self.profile = profile
        self.kp, self.ki = kp, ki
        self._integral = 0.0
        self._offset = 0.0                 # m/s added to the reference: where the last coast left the speed

    def command(self, t: float, speed_mps: float, period_s: float) -> tuple[float, float, bool]:
        """(motor torque Nm, brake force N, brake active) for this period."""
        p = self.p
        v_ref, a_ref = self.profile.at(t)
        if self.profile.coasting(t):
            self._offset = speed_mps - v_ref
            return 0.0, 0.0, False
        err = v_ref + self._offset - speed_mps
        self._integral = max(-6.0, min(6.0, self._integral + err * period_s))
        a_cmd = a_ref + self.kp * err + self.ki * self._integral
        resist = (0.5 * p.air_density * p.drag_area_m2 * speed_mps ** 2
                  + p.rolling_resistance * p.mass_unladen_kg * G)
        force = (p.mass_unladen_kg + p.rot_mass_kg) * a_cmd + resist
        if force >= 0.0:
            torque = min(force * p.wheel_radius_m / (p.drive_ratio * p.efficiency), p.max_motor_torque_nm)
            return torque, 0.0, False
        regen = min(-force, REGEN_MAX_DECEL_MPS2 * p.mass_unladen_kg) if speed_mps >= REGEN_MIN_SPEED_MPS else 0.0
        torque = min(regen * p.wheel_radius_m * p.efficiency / p.drive_ratio, p.max_motor_torque_nm)
        brake = -force + drive_force(p, -torque)       # drive_force(<0): the regenerating force, negative
        if brake < 1.0:                             # regeneration covers it (rounding left over)
            return -torque, 0.0, False
        return -torque, brake, True


@dataclass
class SafetyDriver:
    """The safety driver of a test vehicle: takes the wheel ``reaction_s`` after the automation
    let go and holds the lane until it engages again (a real van is never left unsteered).

    A human-paced lane keeper on the true errors, not a controller of ours: curvature
    feedforward plus heading and offset feedback placed for a natural frequency of
    ``omega_radps`` and damping ``zeta`` at any speed (e_d'' = -(v k_psi/L) e_d' - (v^2 k_e/L) e_d).
    Returns the steering-wheel angle (rad, left positive); e_d > 0 left of the path.
    """

    reaction_s: float = 1.0
    omega_radps: float = 0.5
    zeta: float = 0.8

    def steering_wheel_rad(self, lateral_error_m: float, heading_error_rad: float, curvature_1pm: float,
                           speed_mps: float, wheelbase_m: float, steering_ratio: float) -> float:
        v = max(speed_mps, 3.0)
        k_e = self.omega_radps ** 2 * wheelbase_m / v ** 2
        k_psi = 2.0 * self.zeta * self.omega_radps * wheelbase_m / v
        road_wheel = wheelbase_m * curvature_1pm - k_psi * heading_error_rad - k_e * lateral_error_m
        return steering_ratio * road_wheel
