"""Test helpers: synthetic longitudinal data and a small linear single-track plant.

Both are independent of the code under test (they integrate the equations directly)
and deliberately simple; the full nonlinear plant lives in ``sim/``.
"""

from __future__ import annotations

import math
import shutil
import socket
import subprocess
from dataclasses import dataclass

import numpy as np

from pathtrackd.daemon.core.types import ChassisState

G = 9.80665


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def netns_available() -> bool:
    """Whether this machine lets us make a private network namespace and bring its
    loopback up (``unshare -n`` and ``ip``: root, or CAP_SYS_ADMIN and CAP_NET_ADMIN).
    Tests whose traffic must stay on a private loopback skip without it."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    probe = subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up"], capture_output=True)
    return probe.returncode == 0


def chassis(**kw) -> ChassisState:
    """A ChassisState with benign defaults (moving straight, autonomy on)."""
    base = dict(speed_mps=10.0, long_accel_mps2=0.0, yaw_rate_radps=0.0, steering_wheel_angle_rad=0.0,
                steering_wheel_rate_radps=0.0, lat_accel_mps2=0.0, motor_torque_nm=0.0, gear_ratio=9.5,
                brake_active=False, driver_override=False, autonomy_enabled=True,
                pos_x_m=0.0, pos_y_m=0.0, heading_rad=0.0)
    base.update(kw)
    return ChassisState(**base)


def longitudinal_drive(vehicle, mass_kg, seconds=20.0, seed=0, accel_noise=0.05, torque_noise_nm=5.0,
                       outlier_fraction=0.0, gear=9.5, grade_pct=0.0, report_pitch=True, rolling_resistance=None,
                       accel=None, speed_mps=2.0):
    """Samples of an accelerating drive (dV/dt = 1.5 + sin(0.5 t) m/s^2, or ``accel`` m/s^2
    constant, or ``accel(t)`` m/s^2 of a callable, from ``speed_mps``), on a road of ``grade_pct`` (uphill positive: the accelerometer reads dV/dt +
    g sin(grade) and the INS pitch -grade, nose down positive; ``report_pitch`` False
    reports 0) whose rolling resistance is ``rolling_resistance`` (None: the vehicle file's).

    The true plant includes rotating inertia; measurements carry Gaussian noise and,
    with ``outlier_fraction``, gross outliers (accelerometer spikes of 1..3 m/s^2 or
    torque spikes of 200..600 Nm, either sign).
    """
    rng = np.random.default_rng(seed)
    v = vehicle
    r = v.wheel_radius_m
    m_rot = (v.wheel_inertia_total_kgm2 + v.motor_inertia_kgm2 * gear * gear) / r ** 2
    grade = math.atan(grade_pct / 100.0)
    f = v.rolling_resistance if rolling_resistance is None else rolling_resistance
    speed = speed_mps
    for k in range(int(round(seconds / 0.01))):
        a = 1.5 + math.sin(0.5 * k * 0.01) if accel is None else (accel(k * 0.01) if callable(accel) else accel)
        force = (mass_kg * (a + G * f * math.cos(grade) + G * math.sin(grade)) + m_rot * a
                 + 0.5 * v.drag_coefficient * v.frontal_area_m2 * v.air_density_kgpm3 * speed ** 2)
        if force >= 0.0:
            torque = force * r / (gear * v.driveline_efficiency)
        else:                                       # regenerating: the driveline's losses on the wheels' side
            torque = force * r * v.driveline_efficiency / gear
        a_meas = a + G * math.sin(grade) + rng.normal(0.0, accel_noise)
        t_meas = torque + rng.normal(0.0, torque_noise_nm)
        if outlier_fraction and rng.random() < outlier_fraction:
            if rng.random() < 0.5:
                a_meas += rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 3.0)
            else:
                t_meas += rng.choice([-1.0, 1.0]) * rng.uniform(200.0, 600.0)
        yield chassis(speed_mps=speed, long_accel_mps2=a_meas, motor_torque_nm=t_meas, gear_ratio=gear,
                      pitch_rad=-grade if report_pitch else 0.0)
        speed += a * 0.01


@dataclass
class LinearSingleTrack:
    """Linear-tyre single-track vehicle at constant speed, world frame, with an actuator
    of pure dead time (whole periods) and a first-order lag on the front-wheel angle."""

    params: object
    mass_kg: float
    speed_mps: float
    dead_time_steps: int = 0
    lag_s: float = 0.0
    x: float = 0.0
    y: float = 0.0
    psi: float = 0.0
    vy: float = 0.0
    r: float = 0.0
    delta: float = 0.0
    ay: float = 0.0               # lateral acceleration of the last substep (the accelerometer)

    def __post_init__(self):
        self._queue = [0.0] * self.dead_time_steps

    def state(self, ratio: float) -> ChassisState:
        return chassis(speed_mps=self.speed_mps, yaw_rate_radps=self.r, steering_wheel_angle_rad=self.delta * ratio,
                       lat_accel_mps2=self.ay, pos_x_m=self.x, pos_y_m=self.y,
                       heading_rad=math.atan2(math.sin(self.psi), math.cos(self.psi)))

    def advance(self, delta_cmd: float, period_s: float = 0.01, substeps: int = 10) -> None:
        self._queue.append(delta_cmd)
        target = self._queue.pop(0)
        p, m, v = self.params, self.mass_kg, self.speed_mps
        h = period_s / substeps
        for _ in range(substeps):
            if self.lag_s > 0:
                self.delta += h * (target - self.delta) / self.lag_s
            else:
                self.delta = target
            fyf = p.caf_npr * (self.delta - (self.vy + p.lf_m * self.r) / v)
            fyr = -p.car_npr * (self.vy - p.lr_m * self.r) / v
            self.ay = (fyf + fyr) / m
            self.vy += h * (self.ay - v * self.r)
            self.r += h * (p.lf_m * fyf - p.lr_m * fyr) / p.yaw_inertia_kgm2
            self.x += h * (v * math.cos(self.psi) - self.vy * math.sin(self.psi))
            self.y += h * (v * math.sin(self.psi) + self.vy * math.cos(self.psi))
            self.psi += h * self.r


def straight_then_arc(radius_m=30.0, straight_m=50.0, arc_m=250.0, spacing_m=0.5, left=True):
    """Points of a straight along +x followed by a constant-radius arc."""
    s = np.arange(0.0, straight_m + arc_m, spacing_m)
    sign = 1.0 if left else -1.0
    a = np.clip(s - straight_m, 0.0, None) / radius_m
    x = np.where(s < straight_m, s, straight_m + radius_m * np.sin(a))
    y = np.where(s < straight_m, 0.0, sign * radius_m * (1.0 - np.cos(a)))
    return x, y


def core(section: str, **overrides):
    """The core's parameters of one config section (a frozen dataclass of
    daemon/core/params.py), validated by the config with these overrides."""
    from pathtrackd.daemon.config import config_from_dict, tracker_params
    return getattr(tracker_params(config_from_dict({section: overrides} if overrides else {}, environ={})), section)


def notify_socket(tmp_path):
    """A datagram socket for sd_notify (NOTIFY_SOCKET), 0.2 s receive timeout: ``(sock, path)``."""
    import socket
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.2)
    return sock, path


def notify_messages(sock, done, timeout_s: float, got: list | None = None) -> list:
    """The first line of each sd_notify message on ``sock`` until ``done(got)`` or the timeout."""
    import socket
    import time
    got = [] if got is None else got
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s and not done(got):
        try:
            got.append(sock.recv(4096).decode().split("\n")[0])
        except socket.timeout:
            pass
    return got
