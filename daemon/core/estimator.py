"""Online vehicle-mass estimation (paper 3.1, docs/design.md §5).

Longitudinal regression per sample (small grade; the accelerometer reads dV/dt + g alpha):

    y   = T_tq G eta / r - 0.5 C_d A rho V^2 - m_rot(G) a_x      (N; G = i_0 i_g from CAN)
    phi = a_x + g f                                              (m/s^2)
    y   = m phi + residual

m_rot(G) = (J_wheels + J_motor G^2) / r^2 is the apparent mass of the rotating parts;
without it the estimate converges to m + m_rot (2-3 % high). Every excited sample
(one per 10 ms cycle) is one update:

    gamma = y - phi m;  w = 1 if |gamma| <= h else h/|gamma|  (MFFRLS; w = 1 for plain RLS)
    K = P phi / (lambda + phi P phi);  m += K w gamma;  P = (1 - K w phi) P / lambda

The baseline "rls" keeps the forgetting factor and drops the M-estimation weight, so a
comparison isolates what Huber weighting does. Beyond the paper: updates only while the
data excite the model (drive torque, no brake, moving, gear engaged, small steering,
a_x + g f above a threshold), P clamped to its prior value (no wind-up), the estimate
clamped to [mass_min_kg, mass_max_kg], a non-finite sample skipped and a non-finite
state reset to the prior. Variance = residual_std_n^2 * P (kg^2).

Update rate, measured (tests/test_estimator.py, synthetic 20 s drive, 5 % gross
outliers): the paper's lambda = 0.98 is a 0.5 s memory per 10 ms sample (max error
after 10 s 1.8 %); lambda = 0.998 per sample (5 s memory, = 0.98 per 100 ms) gave
0.3 % clean and 0.14 % with outliers (plain RLS 4.4 %). Averaging 10 samples into one
update at lambda = 0.98 was as good clean but worse with outliers (0.5 %): a block
mean smears an outlier into good data before Huber can weigh it. Default: 0.998.
"""

from __future__ import annotations

import math

from .params import EstimatorParams, VehicleParams
from .types import ChassisState

GRAVITY_MPS2 = 9.80665


class MassEstimator:
    """Recursive mass estimate; ``update`` once per control cycle with that cycle's inputs."""

    def __init__(self, vehicle: VehicleParams, cfg: EstimatorParams, prior_mass_kg: float):
        self.vehicle = vehicle
        self.cfg = cfg
        self.robust = cfg.method == "mffrls"
        self.prior_mass_kg = float(prior_mass_kg)
        self._noise_var = cfg.residual_std_n ** 2
        self._p_max = cfg.initial_variance_kg2 / self._noise_var
        self.mass_kg = self.prior_mass_kg
        self.p = self._p_max
        self.updates = 0
        self.last_weight = 1.0
        self._excited_run = 0              # consecutive excited samples so far

    @property
    def variance_kg2(self) -> float:
        return self._noise_var * self.p

    @property
    def confident(self) -> bool:
        """True once the variance is below ``confident_variance_kg2``."""
        return self.variance_kg2 <= self.cfg.confident_variance_kg2

    def restore(self, mass_kg: float, variance_kg2: float) -> None:
        """Start from a persisted estimate: clamped to the physical range, its variance within
        [restore_variance_kg2, prior] (docs/interfaces.md §5: a starting point, not a certainty; a
        variance of 0 would freeze the estimator)."""
        v = self.vehicle
        self.mass_kg = min(max(float(mass_kg), v.mass_min_kg), v.mass_max_kg)
        floor = min(self.cfg.restore_variance_kg2, self._p_max * self._noise_var)
        self.p = min(max(float(variance_kg2), floor) / self._noise_var, self._p_max)

    def reset(self) -> None:
        self.mass_kg = self.prior_mass_kg
        self.p = self._p_max

    def excited(self, s: ChassisState) -> bool:
        """True when this sample may enter the regression (the model holds and is excited)."""
        c, v = self.cfg, self.vehicle
        return (not s.brake_active
                and s.gear_ratio > 0.0
                and s.speed_mps >= c.min_speed_mps
                and s.motor_torque_nm >= c.min_drive_torque_nm
                and abs(s.steering_wheel_angle_rad) <= c.max_steering_wheel_angle_rad
                and abs(s.lat_accel_mps2) <= c.max_lat_accel_mps2
                and abs(s.yaw_rate_radps) <= c.max_yaw_rate_radps
                and abs(s.long_accel_mps2) <= c.max_long_accel_mps2
                and s.long_accel_mps2 + GRAVITY_MPS2 * v.rolling_resistance >= c.min_excitation_mps2)

    def regression_sample(self, s: ChassisState) -> tuple[float, float]:
        """(y in N, phi in m/s^2) of one sample. The rotating parts take m_rot dV/dt, and the
        accelerometer reads dV/dt + g sin(grade): the grade from the INS pitch (nose down
        positive, so uphill is a negative pitch) comes off it there (at +4 % with m_rot 80 kg,
        31 N, 1 % of the force at 0.8 m/s^2)."""
        v = self.vehicle
        r = v.wheel_radius_m
        g = s.gear_ratio
        m_rot = (v.wheel_inertia_total_kgm2 + v.motor_inertia_kgm2 * g * g) / (r * r)
        pitch = s.pitch_rad if math.isfinite(s.pitch_rad) and abs(s.pitch_rad) <= 0.5 else 0.0
        dv_dt = s.long_accel_mps2 + GRAVITY_MPS2 * math.sin(pitch)
        y = (s.motor_torque_nm * g * v.driveline_efficiency / r
             - 0.5 * v.drag_coefficient * v.frontal_area_m2 * v.air_density_kgpm3 * s.speed_mps ** 2
             - m_rot * dv_dt)
        phi = s.long_accel_mps2 + GRAVITY_MPS2 * v.rolling_resistance
        return y, phi

    def update(self, s: ChassisState) -> bool:
        """Feed one cycle; returns True when an RLS update was made."""
        if not (math.isfinite(s.motor_torque_nm) and math.isfinite(s.long_accel_mps2)
                and math.isfinite(s.speed_mps) and math.isfinite(s.gear_ratio)
                and math.isfinite(s.lat_accel_mps2) and math.isfinite(s.yaw_rate_radps)):
            self._excited_run = 0
            return False
        if not self.excited(s):
            self._excited_run = 0
            return False
        self._excited_run += 1
        if self._excited_run < self.cfg.min_excited_samples:
            return False
        self._rls(*self.regression_sample(s))
        return True

    def _rls(self, y: float, phi: float) -> None:
        lam = self.cfg.forgetting_factor
        gamma = y - phi * self.mass_kg
        h = self.cfg.huber_threshold_n
        w = 1.0 if (not self.robust or abs(gamma) <= h) else h / abs(gamma)
        k = self.p * phi / (lam + phi * self.p * phi)
        step = self.cfg.max_step_kg
        mass = self.mass_kg + min(max(k * w * gamma, -step), step)
        p = (1.0 - k * w * phi) * self.p / lam
        if not (math.isfinite(mass) and math.isfinite(p)):
            self.reset()
            return
        v = self.vehicle
        self.mass_kg = min(max(mass, v.mass_min_kg), v.mass_max_kg)
        self.p = min(max(p, 0.0), self._p_max)
        self.last_weight = w
        self.updates += 1
