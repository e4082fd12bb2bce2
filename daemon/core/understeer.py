"""Online tyre learner: the understeer gradient and the yaw response, from cornering and its
transients (beyond the paper; openpilot's paramsd learns a stiffness factor, the steer ratio
and an angle offset the same way).

The single-track model with linear tyres gives, eliminating the unmeasured v_y from the
two axles' slip angles (docs/design.md §6):

    delta - L r / V = K_us a_y + J r' + delta_0

delta the measured front-wheel angle (steering-wheel angle / i_s), r the yaw rate, r' its
derivative, V the speed, a_y the lateral acceleration, delta_0 an angle offset (sensor
zero, alignment, the accelerometer's bias times K_us), and

    K_us = m / L (l_r / C_af - l_f / C_ar)      (rad per m/s^2; understeer positive)
    J    = I_z / L (1 / C_af + 1 / C_ar)        (s^2; steer angle per yaw acceleration)

K_us alone (steady cornering) cannot tell a soft front from a stiff rear; with J both
axles' stiffness follow (:meth:`LateralParams.with_learned_tyres`). Transients are data
now, not a disturbance, so no steadiness window is needed.

Each signal (delta - L r / V, a_y, r) runs through the same second-order Butterworth
low-pass at ``understeer_filter_hz`` (noise; the same filter keeps the linear relation),
r' is the central difference of the filtered r. Recursive least squares on
theta = [K_us, J, delta_0] with forgetting, fed with samples at speed at least
``understeer_min_speed_mps``, |a_y| at most ``understeer_max_lat_accel_mps2`` (linear
tyres), |a_x| at most 1 m/s^2, after ``understeer_settle_samples`` such samples in a row
(the filters settle), and excited: |a_y| at least ``understeer_min_lat_accel_mps2`` or
|r'| at least ``understeer_min_yaw_accel_radps2`` (below both the sensors' noise is the
regressor: a straight road would drag theta towards 0 and look confident). P is bounded
by its prior (no wind-up); what the model gets is clamped (K_us to the prior +-
``understeer_range_radpmps2``, J to [1/3, 3] x its prior), not the RLS state (a clamped
state would push its error into the other parameters); a non-finite state resets to the prior.
Variances = residual_std^2 * P[i, i].

The model does not wait for confidence to move: :attr:`UndersteerEstimator.model_weights`
says how far each of K_us and J has come, by its variance, from the prior towards the
confidence bound (0 at the prior, 1 once below the bound), and the tracker moves its model
from its own tyres towards the learned ones by that much. No step in the model when the
learner turns confident, and a soft front is in the model by the middle of the first
transition, not at its end (docs/robustness.md).
"""

from __future__ import annotations

import math

from .params import EstimatorParams
from .types import ChassisState

MAX_LONG_ACCEL_MPS2 = 1.0        # little longitudinal acceleration (no load transfer, no drive slip)
J_RANGE = 3.0                    # J within [prior / J_RANGE, prior * J_RANGE]
OFFSET_PRIOR_STD_RAD = 0.02


def butterworth2(cutoff_hz: float, period_s: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of the second-order Butterworth low-pass, bilinear transform with
    the cut-off pre-warped (what ``scipy.signal.butter(2, f / (fs / 2))`` gives)."""
    k = math.tan(math.pi * cutoff_hz * period_s)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    return b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm


class _LowPass:
    """The biquad of :func:`butterworth2`, started at rest on its first input."""

    __slots__ = ("c", "x1", "x2", "y1", "y2")

    def __init__(self, coefficients):
        self.c = coefficients
        self.x1 = self.x2 = self.y1 = self.y2 = None

    def __call__(self, x: float) -> float:
        if self.x1 is None:
            self.x1 = self.x2 = self.y1 = self.y2 = x
        b0, b1, b2, a1, a2 = self.c
        y = b0 * x + b1 * self.x1 + b2 * self.x2 - a1 * self.y1 - a2 * self.y2
        self.x2, self.x1, self.y2, self.y1 = self.x1, x, self.y1, y
        return y


def _share(prior_var: float, var: float, confident_var: float) -> float:
    """(prior - var) / (prior - confident), within [0, 1]; 1 when the bound is at or above the prior."""
    if var <= confident_var or prior_var <= confident_var:
        return 1.0
    return max(0.0, (prior_var - var) / (prior_var - confident_var))


class UndersteerEstimator:
    """Learned K_us (rad per m/s^2) and J (s^2) with their variances; ``update`` once per cycle."""

    def __init__(self, cfg: EstimatorParams, prior_k_us: float, prior_j_s2: float, wheelbase_m: float,
                 steering_ratio: float, period_s: float):
        self.cfg = cfg
        self.period_s = period_s
        self.prior = float(prior_k_us)
        self.prior_j = float(prior_j_s2)
        self.wheelbase_m = wheelbase_m
        self.ratio = steering_ratio
        self._coefficients = butterworth2(cfg.understeer_filter_hz, period_s)
        self._noise_var = cfg.understeer_residual_std_rad ** 2
        self._p0 = (cfg.understeer_initial_std_radpmps2 ** 2 / self._noise_var,
                    cfg.steer_per_yaw_accel_initial_std_s2 ** 2 / self._noise_var,
                    OFFSET_PRIOR_STD_RAD ** 2 / self._noise_var)
        self._confident_var = cfg.understeer_confident_std_radpmps2 ** 2
        self._confident_var_j = cfg.steer_per_yaw_accel_confident_std_s2 ** 2
        self.updates = 0
        self.reset()
        self._restart_filters()

    def reset(self) -> None:
        """Back to the prior (the filters keep running)."""
        self._theta = [self.prior, self.prior_j, 0.0]          # K_us, J, delta_0: the RLS state, unclamped
        self.p = [[self._p0[i] if i == j else 0.0 for j in range(3)] for i in range(3)]
        self._weigh()

    def _restart_filters(self) -> None:
        self._filters = [_LowPass(self._coefficients) for _ in range(3)]   # y, a_y, r
        self._run = 0                       # samples in a row within the gates
        self._history: list[tuple[float, float, float]] = []   # the last two filtered (y, a_y, r)

    @property
    def k_us(self) -> float:
        """Learned K_us (rad per m/s^2), within the prior +- ``understeer_range_radpmps2``."""
        return self._clamp_k_us(self._theta[0])

    @property
    def j_s2(self) -> float:
        """Learned J (s^2), within [1/3, 3] x its prior."""
        return self._clamp_j(self._theta[1])

    def _clamp_k_us(self, k_us: float) -> float:
        lim = self.cfg.understeer_range_radpmps2
        return min(max(k_us, self.prior - lim), self.prior + lim)

    def _clamp_j(self, j_s2: float) -> float:
        return min(max(j_s2, self.prior_j / J_RANGE), self.prior_j * J_RANGE)

    @property
    def offset_rad(self) -> float:
        """Learned angle offset delta_0 (rad)."""
        return self._theta[2]

    @property
    def variance(self) -> float:
        """Variance of K_us, (rad per m/s^2)^2."""
        return self._noise_var * self.p[0][0]

    @property
    def variance_j(self) -> float:
        """Variance of J, s^4."""
        return self._noise_var * self.p[1][1]

    @property
    def model_weights(self) -> tuple[float, float]:
        """How far the model goes towards the learned K_us and the learned J, each in [0, 1]: the
        share of the way its variance has come down from the prior to the confidence bound
        (1 at or below the bound, so (1, 1) when :attr:`confident`). Kept from the last change of
        P (read every cycle)."""
        return self._weights

    def _weigh(self) -> None:
        self._weights = (_share(self._p0[0] * self._noise_var, self.variance, self._confident_var),
                         _share(self._p0[1] * self._noise_var, self.variance_j, self._confident_var_j))

    @property
    def confident(self) -> bool:
        """Both K_us and J are known well enough for the model."""
        return self.variance <= self._confident_var and self.variance_j <= self._confident_var_j

    def restore(self, k_us: float, variance: float, floor: float | None = None, j_s2: float | None = None,
                variance_j: float | None = None, floor_j: float | None = None) -> None:
        """Start from persisted values (clamped to the ranges, variances within [floor, prior];
        the floors default to the config's ``understeer_restore_std_radpmps2`` and
        ``steer_per_yaw_accel_restore_std_s2`` squared); without J (an older state file) J keeps
        its prior."""
        if floor is None:
            floor = self.cfg.understeer_restore_std_radpmps2 ** 2
        if floor_j is None:
            floor_j = self.cfg.steer_per_yaw_accel_restore_std_s2 ** 2
        var = min(max(float(variance), floor), self._p0[0] * self._noise_var)
        self.p = [[var / self._noise_var, 0.0, 0.0], [0.0, self._p0[1], 0.0], [0.0, 0.0, self._p0[2]]]
        self._theta = [self._clamp_k_us(float(k_us)), self.prior_j, 0.0]
        if j_s2 is not None and variance_j is not None:
            self._theta[1] = self._clamp_j(float(j_s2))
            self.p[1][1] = min(max(float(variance_j), floor_j), self._p0[1] * self._noise_var) / self._noise_var
        self._weigh()

    def update(self, s: ChassisState) -> bool:
        """Feed one cycle; True when an RLS update was made."""
        c = self.cfg
        values = (s.speed_mps, s.yaw_rate_radps, s.lat_accel_mps2, s.steering_wheel_angle_rad, s.long_accel_mps2)
        if not all(math.isfinite(v) for v in values) or (
                s.speed_mps < c.understeer_min_speed_mps
                or abs(s.lat_accel_mps2) > c.understeer_max_lat_accel_mps2
                or abs(s.long_accel_mps2) > MAX_LONG_ACCEL_MPS2):
            if self._run:
                self._restart_filters()
            return False
        fy, fa, fr = self._filters
        y = fy(s.steering_wheel_angle_rad / self.ratio - self.wheelbase_m * s.yaw_rate_radps / s.speed_mps)
        sample = (y, fa(s.lat_accel_mps2), fr(s.yaw_rate_radps))
        self._run += 1
        history = self._history
        history.append(sample)
        if len(history) < 3:
            return False
        older, mid, _ = history
        del history[0]
        if self._run <= c.understeer_settle_samples:
            return False
        yaw_accel = (sample[2] - older[2]) / (2.0 * self.period_s)     # at the middle sample
        if abs(mid[1]) < c.understeer_min_lat_accel_mps2 and abs(yaw_accel) < c.understeer_min_yaw_accel_radps2:
            return False
        self._rls(mid[0], (mid[1], yaw_accel, 1.0))
        return True

    def _rls(self, y: float, phi: tuple[float, float, float]) -> None:
        # written out in scalars: a 3x3 RLS in nested Python lists costs ~20 us a sample
        lam = self.cfg.understeer_forgetting_factor
        f0, f1, f2 = phi
        (p00, p01, p02), (_, p11, p12), (_, _, p22) = self.p
        g0 = p00 * f0 + p01 * f1 + p02 * f2                 # P phi
        g1 = p01 * f0 + p11 * f1 + p12 * f2
        g2 = p02 * f0 + p12 * f1 + p22 * f2
        inv = 1.0 / (lam + f0 * g0 + f1 * g1 + f2 * g2)
        k0, k1, k2 = g0 * inv, g1 * inv, g2 * inv
        t0, t1, t2 = self._theta
        residual = y - (t0 * f0 + t1 * f1 + t2 * f2)
        new = [t0 + k0 * residual, t1 + k1 * residual, t2 + k2 * residual]
        # P = (P - K phi' P) / lambda, phi' P = (P phi)' (P symmetric)
        il = 1.0 / lam
        n00, n01, n02 = (p00 - k0 * g0) * il, (p01 - k0 * g1) * il, (p02 - k0 * g2) * il
        n11, n12, n22 = (p11 - k1 * g1) * il, (p12 - k1 * g2) * il, (p22 - k2 * g2) * il
        if not all(math.isfinite(v) for v in (new[0], new[1], new[2], n00, n01, n02, n11, n12, n22)):
            self.reset()
            return
        self._theta = new
        # bounded by the prior (no wind-up while forgetting), kept positive semi-definite
        q0, q1, q2 = self._p0
        s0 = math.sqrt(min(max(n00, 0.0), q0) / n00) if n00 > 0.0 else 0.0
        s1 = math.sqrt(min(max(n11, 0.0), q1) / n11) if n11 > 0.0 else 0.0
        s2 = math.sqrt(min(max(n22, 0.0), q2) / n22) if n22 > 0.0 else 0.0
        n01, n02, n12 = n01 * s0 * s1, n02 * s0 * s2, n12 * s1 * s2
        self.p = [[n00 * s0 * s0, n01, n02], [n01, n11 * s1 * s1, n12], [n02, n12, n22 * s2 * s2]]
        self._weigh()
        self.updates += 1
