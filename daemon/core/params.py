"""The core's parameters: plain frozen dataclasses, built once at the edge from the config.

The core imports no pydantic and no config module: ``pathtrackd.daemon.config.tracker_params``
validates the TOML file and the environment (pydantic) and builds a :class:`TrackerParams`
from it, once at start-up. Each dataclass holds exactly the fields of its config section
(``[vehicle]`` without its ``id``), with the same names: the unit is the name's suffix
(``_kg``, ``_m``, ``_npr`` N/rad, ``_radps``, ``_mps2``, ``_kg2`` kg^2, ...) and the meaning and the
bounds are the section's field descriptions (``pathtrackd check-config --schema``,
docs/interfaces.md). tests/test_params.py holds the two side by side.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """The vehicle's physical parameters (SI; the unit is the name's suffix)."""

    mass_unladen_kg: float
    payload_max_kg: float
    mass_min_kg: float
    mass_max_kg: float
    yaw_inertia_kgm2: float
    cg_to_front_axle_m: float
    cg_to_rear_axle_m: float
    cornering_stiffness_front_npr: float
    cornering_stiffness_rear_npr: float
    track_width_m: float
    steering_ratio: float
    wheel_radius_m: float
    rolling_resistance: float
    drag_coefficient: float
    frontal_area_m2: float
    air_density_kgpm3: float
    driveline_efficiency: float
    wheel_inertia_total_kgm2: float
    motor_inertia_kgm2: float
    unsprung_mass_kg: float
    sprung_cg_height_unladen_m: float
    sprung_cg_height_laden_m: float
    roll_arm_m: float

    @property
    def wheelbase_m(self) -> float:
        """L = l_f + l_r (m)."""
        return self.cg_to_front_axle_m + self.cg_to_rear_axle_m


@dataclass(frozen=True, slots=True)
class ControlParams:
    """Which controller runs and its period."""

    period_s: float
    controller: Literal["mffrls-mpc", "mpc", "lqr", "stanley"]
    nominal_mass_kg: float


@dataclass(frozen=True, slots=True)
class MpcParams:
    """The lateral MPC's horizons, weights (on SI errors) and QP solver settings; LQR takes the weights."""

    prediction_horizon: int
    control_horizon: int
    prediction_step_s: float
    model_rebuild_tolerance: float
    q_lateral_error: float
    q_lateral_error_rate: float
    q_heading_error: float
    q_heading_error_rate: float
    q_wheel_angle: float
    q_wheel_angle_speed_mps: float
    q_wheel_angle_min_speed_mps: float
    r_wheel_angle_increment: float
    r_schedule_speed_mps: float
    reference: Literal["zero", "steady_state"]
    min_speed_mps: float
    model_front_stiffness_factor: float
    model_rear_stiffness_factor: float
    solver: Literal["piqp", "daqp"]
    max_iterations: int
    eps_abs: float
    eps_rel: float
    preconditioner_iter: int
    preconditioner_reuse: bool


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    """The mass estimator's RLS and gating, and the tyre learner's."""

    method: Literal["joint", "mffrls", "rls"]
    forgetting_factor: float
    joint_forgetting_factor: float
    road_load_initial_std_n: float
    road_load_confident_std_n: float
    road_load_range_n: float
    road_load_prefilter_hz: float
    road_load_group_mps2: float
    road_load_max_jerk_mps3: float
    road_load_min_group_s: float
    learn_delay: bool
    delay_max_dead_time_s: float
    delay_forgetting_factor: float
    delay_min_command_rate_radps: float
    delay_max_rate_share: float
    delay_min_samples: int
    delay_confident_std_s: float
    delay_restore_std_s: float
    delay_prior_std_s: float
    delay_equivalent_hz: float
    huber_threshold_n: float
    initial_variance_kg2: float
    residual_std_n: float
    min_speed_mps: float
    min_drive_torque_nm: float
    min_excitation_mps2: float
    max_steering_wheel_angle_rad: float
    max_long_accel_mps2: float
    max_lat_accel_mps2: float
    max_yaw_rate_radps: float
    min_excited_samples: int
    max_step_kg: float
    restore_variance_kg2: float
    confident_variance_kg2: float
    learn_understeer: bool
    understeer_forgetting_factor: float
    understeer_min_speed_mps: float
    understeer_min_lat_accel_mps2: float
    understeer_max_lat_accel_mps2: float
    understeer_min_yaw_accel_radps2: float
    understeer_settle_samples: int
    understeer_filter_hz: float
    understeer_range_radpmps2: float
    understeer_residual_std_rad: float
    understeer_initial_std_radpmps2: float
    understeer_confident_std_radpmps2: float
    understeer_restore_std_radpmps2: float
    steer_per_yaw_accel_initial_std_s2: float
    steer_per_yaw_accel_confident_std_s2: float
    steer_per_yaw_accel_restore_std_s2: float


@dataclass(frozen=True, slots=True)
class ErrorFilterParams:
    """The kinematic error-state filter's noise model and gate."""

    enabled: bool
    lateral_error_std_m: float
    heading_error_std_rad: float
    lat_accel_std_mps2: float
    yaw_rate_std_radps: float
    lateral_velocity_walk_mps: float
    bias_walk_mps2: float
    initial_lateral_velocity_std_mps: float
    initial_bias_std_mps2: float
    gate_sigma: float
    max_rejected: int
    coast_lat_accel_std_mps2: float
    coast_yaw_rate_std_radps: float


@dataclass(frozen=True, slots=True)
class SteeringParams:
    """Steering actuator limits (at the steering wheel) and the delay compensator."""

    max_steering_wheel_angle_rad: float
    max_steering_wheel_rate_radps: float
    compensator_kp: float
    compensator_kd: float
    compensation_max_rad: float
    delay_propagation_s: float
    actuator_lag_s: float


@dataclass(frozen=True, slots=True)
class GateParams:
    """The output gate's lateral-acceleration bound."""

    max_lateral_accel_mps2: float


@dataclass(frozen=True, slots=True)
class LimiterParams:
    """The rollover-index (load-transfer ratio) limit."""

    enabled: bool
    ltr_max: float


@dataclass(frozen=True, slots=True)
class PathParams:
    """The path's curvature smoothing and the projection's search window."""

    curvature_smoothing_m: float
    search_behind_m: float
    search_ahead_m: float
    max_heading_mismatch_rad: float


@dataclass(frozen=True, slots=True)
class GeometricParams:
    """The geometric baseline (Stanley with curvature feedforward)."""

    gain: float
    softening_speed_mps: float
    yaw_rate_damping_s: float
    preview_s: float


@dataclass(frozen=True, slots=True)
class MonitorParams:
    """The runtime monitor of the closed loop (daemon/core/monitor.py)."""

    enabled: bool
    min_speed_mps: float
    window_s: float
    saturation_rate_share: float
    saturation_share: float
    saturation_reversals: int
    saturation_min_error_m: float
    overshoot_arm_m: float
    overshoot_m: float
    prediction_ahead_s: float
    prediction_gap_m: float
    prediction_gap_s: float
    divergence_m: float
    divergence_s: float
    frozen_window_s: float
    frozen_measured_change_rad: float
    frozen_command_change_rad: float
    actuator_response_s: float
    handback_block_s: float
    fallback_yaw_rate_damping_s: float
    fallback_preview_s: float
    fallback_max_steering_wheel_rate_radps: float


@dataclass(frozen=True, slots=True)
class LqrParams:
    """The LQR baseline's own weights (the rest of its weights and schedules are the MPC's)."""

    q_lateral_error: float
    q_heading_error: float
    q_wheel_angle: float


@dataclass(frozen=True, slots=True)
class TrackerParams:
    """Everything :class:`pathtrackd.daemon.core.tracker.PathTracker` is built from."""

    vehicle: VehicleParams
    control: ControlParams
    mpc: MpcParams
    estimator: EstimatorParams
    error_filter: ErrorFilterParams
    steering: SteeringParams
    gate: GateParams
    limiter: LimiterParams
    path: PathParams
    geometric: GeometricParams
    lqr: LqrParams
    monitor: MonitorParams
