"""Sensors as the chassis and INS report them: noise, bias, CAN quantisation, gross outliers.

Quantisation steps are the CAN scalings of docs/interfaces.md §1 (the DBC in ``config/``
encodes the same). Seeded: the same seed gives the same measurement sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pathtrackd.daemon.core.types import ChassisState

from .plant import G

# CAN resolution per signal (docs/interfaces.md §1)
QUANT = {
    "speed": 0.01, "long_accel": 0.001, "yaw_rate": 0.0001, "sw_angle": 0.001, "sw_rate": 0.001,
    "lat_accel": 0.001, "torque": 0.1, "pos": 0.01, "heading": 0.0001, "roll": 0.0001, "pitch": 0.0001,
}


@dataclass(frozen=True)
class SensorParams:
    """Standard deviations (SI) and biases of each measurement; outlier probability per sample."""

    speed_std: float = 0.02
    long_accel_std: float = 0.05
    long_accel_bias: float = 0.0
    yaw_rate_std: float = 0.002
    yaw_rate_bias: float = 0.0
    sw_angle_std: float = 0.002
    lat_accel_std: float = 0.05
    torque_std: float = 2.0
    pos_std: float = 0.01              # RTK-grade INS: slowly varying error (Gauss-Markov) ...
    pos_white_std: float = 0.002       # ... plus white noise
    heading_std: float = 0.001
    heading_white_std: float = 0.0002
    ins_error_time_constant_s: float = 2.0
    roll_std: float = 0.001
    outlier_probability: float = 0.01  # per sample, on the longitudinal accelerometer and the torque
    accel_outlier_mps2: float = 2.0    # magnitude range: 1x..2x this
    torque_outlier_nm: float = 300.0
    pos_outlier_probability: float = 0.0   # per sample: the INS position jumps for one sample
    pos_outlier_m: float = 0.5             # jump magnitude range: 1x..2x this, random direction
    lat_accel_bias: float = 0.0


# Sensor profiles (``--sensors``): today's smooth RTK-grade INS, and a field-grade one as
# a van's INS reports it: a few cm and mrad of white noise on top of the slow wander, the
# odd position jump, a lateral accelerometer with a bias (mounting, roll).
SENSOR_PROFILES = {
    "rtk": {},
    "field": {"pos_white_std": 0.02, "heading_white_std": 0.002, "pos_outlier_probability": 0.002,
              "pos_outlier_m": 0.5, "lat_accel_std": 0.1, "lat_accel_bias": 0.1, "yaw_rate_std": 0.003},
}


def sensor_params(profile: str = "rtk", **overrides) -> SensorParams:
    """The :class:`SensorParams` of a named profile (:data:`SENSOR_PROFILES`), with overrides."""
    if profile not in SENSOR_PROFILES:
        raise ValueError(f"unknown sensor profile {profile!r} ({', '.join(SENSOR_PROFILES)})")
    return SensorParams(**{**SENSOR_PROFILES[profile], **overrides})


def _q(value: float, step: float) -> float:
    return round(value / step) * step


class Sensors:
    """INS position and heading errors are first-order Gauss-Markov processes (an INS
    output is smooth: its error wanders, it does not jump every 10 ms) plus a small
    white part; the other signals carry white noise."""

    def __init__(self, params: SensorParams, seed: int, period_s: float = 0.01):
        self.p = params
        self.rng = np.random.default_rng(seed)
        self._a = math.exp(-period_s / params.ins_error_time_constant_s)
        self._b = math.sqrt(1.0 - self._a ** 2)
        self._ins = (0.0, 0.0, 0.0)        # x, y, heading wander

    def measure(self, plant, motor_torque_nm: float, brake_active: bool, gear_ratio: float) -> ChassisState:
        """One ChassisState from the plant's true state and the powertrain's commands."""
        p, s, rng = self.p, plant.s, self.rng
        n = rng.standard_normal(14).tolist()           # Python floats: cheaper arithmetic, same values
        a, b = self._a, self._b
        ins = self._ins = (a * self._ins[0] + b * p.pos_std * n[11], a * self._ins[1] + b * p.pos_std * n[12],
                           a * self._ins[2] + b * p.heading_std * n[13])
        grade = plant.p.grade_rad
        long_accel = s.ax + G * math.sin(grade) + p.long_accel_bias + p.long_accel_std * n[1]
        torque = motor_torque_nm + p.torque_std * n[6]
        if p.outlier_probability > 0.0 and rng.random() < p.outlier_probability:
            sign = 1.0 if rng.random() < 0.5 else -1.0
            if rng.random() < 0.5:
                long_accel += sign * p.accel_outlier_mps2 * (1.0 + rng.random())
            else:
                torque += sign * p.torque_outlier_nm * (1.0 + rng.random())
        pos_x = s.x + ins[0] + p.pos_white_std * n[7]
        pos_y = s.y + ins[1] + p.pos_white_std * n[8]
        if p.pos_outlier_probability > 0.0 and rng.random() < p.pos_outlier_probability:
            jump, bearing = p.pos_outlier_m * (1.0 + rng.random()), 2.0 * math.pi * rng.random()
            pos_x += jump * math.cos(bearing)
            pos_y += jump * math.sin(bearing)
        psi = s.psi + ins[2] + p.heading_white_std * n[9]
        heading = math.atan2(math.sin(psi), math.cos(psi))
        return ChassisState(
            speed_mps=max(0.0, _q(s.vx + p.speed_std * n[0], QUANT["speed"])),
            long_accel_mps2=_q(long_accel, QUANT["long_accel"]),
            yaw_rate_radps=_q(s.r + p.yaw_rate_bias + p.yaw_rate_std * n[2], QUANT["yaw_rate"]),
            steering_wheel_angle_rad=_q(s.sw_angle + p.sw_angle_std * n[3], QUANT["sw_angle"]),
            steering_wheel_rate_radps=_q(s.sw_rate, QUANT["sw_rate"]),
            lat_accel_mps2=_q(s.ay + p.lat_accel_bias + p.lat_accel_std * n[4], QUANT["lat_accel"]),
            motor_torque_nm=_q(torque, QUANT["torque"]),
            gear_ratio=gear_ratio,
            brake_active=brake_active,
            driver_override=False,
            autonomy_enabled=True,
            pos_x_m=_q(pos_x, QUANT["pos"]),
            pos_y_m=_q(pos_y, QUANT["pos"]),
            heading_rad=_q(heading, QUANT["heading"]),
            roll_rad=_q(s.roll + p.roll_std * n[10], QUANT["roll"]),
            pitch_rad=_q(-grade, QUANT["pitch"]),     # the road's grade (nose down positive: uphill < 0)
        )
