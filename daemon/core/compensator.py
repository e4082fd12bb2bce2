"""Steering-delay compensator (paper 3.3, docs/design.md §3).

    e_delta(k) = delta_des(k-1) - delta_meas(k)        front-wheel angles (rad)
    u_f        = K_a e_delta(k) + K_b (e_delta(k) - e_delta(k-1)),  |u_f| <= compensation_max_rad

delta_des(k-1) is the controller's own previous wheel-angle decision u(k-1) (without
u_f), so the compensator acts on how far the actuator lags what was asked and does not
feed back on its own output. The command is delta_s = u(k-1) + du*(k) + u_f.
"""

from __future__ import annotations


class SteerCompensator:
    def __init__(self, kp: float, kd: float, limit_rad: float):
        self.kp = kp
        self.kd = kd
        self.limit_rad = limit_rad
        self._prev_error: float | None = None

    def reset(self) -> None:
        self._prev_error = None

    def update(self, desired_prev_rad: float, measured_rad: float) -> float:
        """Compensation u_f (front wheel, rad) for this cycle."""
        error = desired_prev_rad - measured_rad
        prev = error if self._prev_error is None else self._prev_error
        self._prev_error = error
        u_f = self.kp * error + self.kd * (error - prev)
        return min(max(u_f, -self.limit_rad), self.limit_rad)
