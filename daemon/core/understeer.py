"""Online understeer gradient from steady cornering (beyond the paper; openpilot's paramsd learns
a stiffness factor, the steer ratio and an angle offset the same way).

In steady cornering the single-track model gives (docs/design.md §7)

    delta - L r / V = K_us a_y + delta_0

delta the measured front-wheel angle (steering-wheel angle / i_s), r the yaw rate, V the
speed, a_y the lateral acceleration, delta_0 an angle offset (sensor zero, alignment).
Recursive least squares on theta = [K_us (rad per m/s^2), delta_0 (rad)] with forgetting,
fed only with steady samples: speed at least ``understeer_min_speed_mps``, |a_y| within
``understeer_min_lat_accel_mps2`` (below it the accelerometer's noise is the regressor: a
straight road would drag K_us to 0 and look confident) .. ``understeer_max_lat_accel_mps2``
(linear tyres); the offset is told apart from K_us by left and right turns and by
different a_y, |a_x| at most 1 m/s^2, all of it for
``understeer_steady_samples`` samples in a row, over which the steering wheel has moved
at a mean rate below ``understeer_max_steering_wheel_rate_radps`` (the mean over the
window, not the sample's rate: an actuator's jitter is not a transient). P is bounded by its prior (no wind-up),
K_us is clamped to the config's value +- ``understeer_range_radpmps2``, a non-finite
state resets to the prior. Variance = residual_std^2 * P[0, 0].
"""

from __future__ import annotations

import math
from collections import deque

from .params import EstimatorParams
from .types import ChassisState

MAX_LONG_ACCEL_MPS2 = 1.0        # steady means little longitudinal acceleration too


class UndersteerEstimator:
    """Learned K_us (rad per m/s^2) and its variance; ``update`` once per cycle."""

    def __init__(self, cfg: EstimatorParams, prior_k_us: float, wheelbase_m: float, steering_ratio: float, period_s: float):
        self.cfg = cfg
        self.period_s = period_s
        self._window: deque[float] = deque(maxlen=cfg.understeer_steady_samples + 1)   # steering-wheel angles
        self.prior = float(prior_k_us)
        self.wheelbase_m = wheelbase_m
        self.ratio = steering_ratio
        self._noise_var = cfg.understeer_residual_std_rad ** 2
        self._p0 = cfg.understeer_initial_std_radpmps2 ** 2 / self._noise_var
        self._p0_offset = (0.02) ** 2 / self._noise_var          # prior std of the angle offset: 0.02 rad
        self._confident_var = cfg.understeer_confident_std_radpmps2 ** 2
        self.updates = 0
        self.reset()

    def reset(self) -> None:
        self.k_us = self.prior
        self.offset_rad = 0.0
        self.p = [[self._p0, 0.0], [0.0, self._p0_offset]]

    @property
    def variance(self) -> float:
        """Variance of K_us, (rad per m/s^2)^2."""
        return self._noise_var * self.p[0][0]

    @property
    def confident(self) -> bool:
        return self.variance <= self._confident_var

    def restore(self, k_us: float, variance: float, floor: float) -> None:
        """Start from a persisted value (clamped to the range, variance within [floor, prior])."""
        lim = self.cfg.understeer_range_radpmps2
        self.k_us = min(max(float(k_us), self.prior - lim), self.prior + lim)
        var = min(max(float(variance), floor), self._p0 * self._noise_var)
        self.p = [[var / self._noise_var, 0.0], [0.0, self._p0_offset]]

    def update(self, s: ChassisState) -> bool:
        """Feed one cycle; True when an RLS update was made."""
        c = self.cfg
        values = (s.speed_mps, s.yaw_rate_radps, s.lat_accel_mps2, s.steering_wheel_angle_rad,
                  s.steering_wheel_rate_radps, s.long_accel_mps2)
        if not all(math.isfinite(v) for v in values) or (
                s.speed_mps < c.understeer_min_speed_mps
                or not c.understeer_min_lat_accel_mps2 <= abs(s.lat_accel_mps2) <= c.understeer_max_lat_accel_mps2
                or abs(s.long_accel_mps2) > MAX_LONG_ACCEL_MPS2):
            self._window.clear()
            return False
        window = self._window
        window.append(s.steering_wheel_angle_rad)
        if len(window) < window.maxlen:
            return False
        mean_rate = (window[-1] - window[0]) / ((window.maxlen - 1) * self.period_s)
        if abs(mean_rate) > c.understeer_max_steering_wheel_rate_radps:
            return False
        y = s.steering_wheel_angle_rad / self.ratio - self.wheelbase_m * s.yaw_rate_radps / s.speed_mps
        self._rls(y, s.lat_accel_mps2)
        return True

    def _rls(self, y: float, a_y: float) -> None:
        lam = self.cfg.understeer_forgetting_factor
        (p00, p01), (p10, p11) = self.p
        pf0, pf1 = p00 * a_y + p01, p10 * a_y + p11                 # P phi, phi = [a_y, 1]
        denom = lam + a_y * pf0 + pf1
        k0, k1 = pf0 / denom, pf1 / denom
        residual = y - (self.k_us * a_y + self.offset_rad)
        k_us = self.k_us + k0 * residual
        offset = self.offset_rad + k1 * residual
        # P = (P - K phi' P) / lambda, phi' P = [pf0, pf1] (P symmetric)
        n00, n01 = (p00 - k0 * pf0) / lam, (p01 - k0 * pf1) / lam
        n11 = (p11 - k1 * pf1) / lam
        if not all(math.isfinite(v) for v in (k_us, offset, n00, n01, n11)):
            self.reset()
            return
        lim = self.cfg.understeer_range_radpmps2
        self.k_us = min(max(k_us, self.prior - lim), self.prior + lim)
        self.offset_rad = offset
        # bounded by the prior (no wind-up while forgetting), kept positive semi-definite
        s0, s1 = min(max(n00, 0.0), self._p0) / max(n00, 1e-300), min(max(n11, 0.0), self._p0_offset) / max(n11, 1e-300)
        n00, n11 = n00 * s0, n11 * s1
        n01 *= math.sqrt(s0 * s1)
        self.p = [[n00, n01], [n01, n11]]
        self.updates += 1
