"""Rollover-index (load-transfer ratio) limit on the front-wheel angle (paper 3.4, docs/design.md §4).

    LTR = 2 m_s / (m g L_w) [H_s (a_y - h_s d2beta/dt2) + g h_s beta]

L_w is the TRACK width (the paper says wheelbase; the formula is the track's). Steady
state (d2beta = 0, small beta) gives a_y,max = LTR_max m g L_w / (2 m_s H_s) and, with
a_y = V^2 delta / (L + K_us V^2), the bound delta_L = atan(a_y,max (L + K_us V^2) / V^2).
m_s = m - unsprung mass; H_s rises linearly with payload from the unladen to the laden
height (extrapolated above the rated payload, never below unladen).
"""

from __future__ import annotations

import math

from .estimator import GRAVITY_MPS2
from .model import LateralParams
from .params import VehicleParams


def sprung_cg_height(vehicle, mass_kg: float) -> float:
    """H_s (m) at total mass ``mass_kg``."""
    v = vehicle
    frac = max(mass_kg - v.mass_unladen_kg, 0.0) / max(v.payload_max_kg, 1e-9) if v.payload_max_kg > 0 else 0.0
    return v.sprung_cg_height_unladen_m + frac * (v.sprung_cg_height_laden_m - v.sprung_cg_height_unladen_m)


def load_transfer_ratio(vehicle, mass_kg: float, lat_accel_mps2: float, roll_rad: float = 0.0,
                        roll_accel_radps2: float = 0.0) -> float:
    """LTR (-) of the roll model; +1/-1 = one side's wheels unloaded. Sign follows a_y."""
    v = vehicle
    m_s = mass_kg - v.unsprung_mass_kg
    h_big = sprung_cg_height(v, mass_kg)
    h_s = v.roll_arm_m
    return (2.0 * m_s / (mass_kg * GRAVITY_MPS2 * v.track_width_m)
            * (h_big * (lat_accel_mps2 - h_s * roll_accel_radps2) + GRAVITY_MPS2 * h_s * roll_rad))


class RolloverLimiter:
    """Front-wheel angle bound (rad, symmetric) from LTR_max at the given mass and speed."""

    def __init__(self, vehicle: VehicleParams, params: LateralParams, ltr_max: float):
        """``params``: the vehicle's single-track parameters (its own, not the controller's model)."""
        self.vehicle = vehicle
        self.params = params
        self.ltr_max = ltr_max

    def max_lateral_accel(self, mass_kg: float) -> float:
        """a_y,max (m/s^2) at which the steady-state LTR reaches LTR_max."""
        v = self.vehicle
        m_s = mass_kg - v.unsprung_mass_kg
        return self.ltr_max * mass_kg * GRAVITY_MPS2 * v.track_width_m / (2.0 * m_s * sprung_cg_height(v, mass_kg))

    def front_wheel_bound(self, mass_kg: float, speed_mps: float) -> float:
        lever = self.params.steady_state_lever_m(mass_kg, speed_mps)
        return math.atan(self.max_lateral_accel(mass_kg) * lever / max(speed_mps, 0.1) ** 2)
