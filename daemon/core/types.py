"""Typed values that cross the boundary of the control core.

Units SI; ISO 8855 vehicle axes (x forward, y left, z up: yaw rate, lateral
acceleration and steering angles positive to the left); map frame ENU, heading 0 =
east, counter-clockwise positive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Protocol

if TYPE_CHECKING:
    import numpy as np

    from .model import ErrorModel

Probe = Callable[[str], None]
"""Called with a stage's name when the stage ends (benchmarks time the cycle with it)."""


def no_probe(stage: str) -> None:
    """The probe of a cycle nobody times."""


@dataclass(frozen=True, slots=True)
class LateralResult:
    """One cycle's answer of a lateral controller (front-wheel angle increment, rad)."""

    du: float
    status: str          # "solved", a QP solver's status name, or "lqr"
    iterations: int      # QP iterations, all stages of this cycle
    ok: bool             # False: must not be applied (the caller falls back)
    stage: str = ""      # MPC: the problem that gave the answer, one of MpcController.STAGES


@dataclass(frozen=True, slots=True)
class Bounds:
    """Front-wheel angle bounds (rad) and the increment bound per step (rad)."""

    u_min: float
    u_max: float
    du_max: float


class LateralController(Protocol):
    """What the tracker asks of a lateral controller (MPC and LQR implement it)."""

    def solve(self, xi0: "np.ndarray", model: "ErrorModel", curvature: "np.ndarray",
              bounds: Bounds, step_curvature: "np.ndarray | None" = None) -> LateralResult:
        """This cycle's wheel-angle increment (rad) for the augmented state ``xi0``, the model of
        this cycle, the path curvature (1/m) at the prediction's step boundaries and over its
        steps, and the bounds (per control period)."""

    def reset(self) -> None:
        """Forget solver state (after a failure or a re-engagement)."""


@dataclass(frozen=True, slots=True)
class ChassisState:
    """One cycle's decoded chassis and INS inputs (the five CAN frames of docs/interfaces.md)."""

    speed_mps: float                      # longitudinal speed, >= 0
    long_accel_mps2: float                # accelerometer, includes g*sin(grade)
    yaw_rate_radps: float
    steering_wheel_angle_rad: float       # measured, at the steering wheel
    steering_wheel_rate_radps: float
    lat_accel_mps2: float
    motor_torque_nm: float                # at the motor shaft
    gear_ratio: float                     # total motor -> wheel (i_0 i_g); 0 = neutral
    brake_active: bool
    driver_override: bool
    autonomy_enabled: bool
    pos_x_m: float                        # CG, map frame east
    pos_y_m: float                        # CG, map frame north
    heading_rad: float                    # yaw in the map frame
    roll_rad: float = 0.0                 # right side down positive
    pitch_rad: float = 0.0                # nose down positive


@dataclass(frozen=True, slots=True)
class TrackingErrors:
    """Errors of the vehicle against the reference path (Rajamani's error states).

    e_d > 0 when the vehicle is LEFT of the path; e_phi = psi - psi_path, wrapped.
    """

    lateral_error_m: float
    lateral_error_rate_mps: float
    heading_error_rad: float
    heading_error_rate_radps: float
    station_m: float                      # arc length of the projection
    curvature_1pm: float                  # path curvature at the projection, left positive
    segment: int                          # index of the path segment of the projection


@dataclass(frozen=True, slots=True)
class SteerCommand:
    """What the core asks of the actuator this cycle (the gate has already bounded it)."""

    steering_wheel_angle_rad: float
    front_wheel_angle_rad: float


@dataclass(slots=True)
class Diagnostics:
    """Per-cycle facts for telemetry (field names follow the telemetry schema where one exists)."""

    lateral_error: float = 0.0            # m
    heading_error: float = 0.0            # rad
    front_wheel_angle_cmd: float = 0.0    # rad, after compensator and gate
    compensation: float = 0.0             # rad, u_f (front wheel)
    mass_estimate: float = 0.0            # kg
    mass_variance: float = 0.0            # kg^2
    mass_used: float = 0.0                # kg, the mass the model was built with
    mass_source: str = "nominal"          # "estimate" once its variance is below the bound, else "nominal"
    understeer_gradient: float = 0.0      # rad/(m/s^2), the K_us the model was built with
    understeer_variance: float = 0.0      # (rad/(m/s^2))^2 of the learned K_us
    understeer_source: str = "config"     # "learned" once confident, "learning" on the way, else "config"
    front_wheel_angle_limit: float = 0.0  # rad, the tighter of actuator and rollover bound
    speed: float = 0.0                    # m/s
    qp_status: str = "none"
    qp_iterations: int = 0
    qp_stage: str = ""               # MPC: the problem that answered (unconstrained, rate_bounds, full)
    solver_fallback: bool = False
    estimator_updated: bool = False
    gate_activations: tuple[str, ...] = field(default_factory=tuple)
    monitor: str = ""                     # the runtime monitor's finding ("" = none; daemon/core/monitor.py)
    dead_time: float = 0.0                # s, the steering actuator's dead time (learned, or the prior)
    dead_time_std: float = math.inf       # s, its std (inf: not learned)
    actuator_lag: float = 0.0             # s, its lag time constant (learned, or the prior)
    delay_propagation: float = 0.0        # s, the propagation the MPC used this cycle (whole periods)
    delay_source: str = "config"          # "learned" once the delay learner is confident, else "config"
