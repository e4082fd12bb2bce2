"""Configuration: pydantic models loaded from TOML, with environment overrides.

Every field carries its unit in its name (``_kg``, ``_m``, ``_s``, ``_rad``, ``_radps``,
``_mps``, ``_mps2``, ``_n``, ``_nm``, ``_npr`` = N/rad, ``_kgm2``) or, for dimensionless
quantities, in its description, and a validated range. Unknown keys are errors: a typo
never falls back silently to a default.

The built-in defaults describe the EV18 test vehicle of the paper (``config/ev18.toml``
states the same values with their sources), so ``Config()`` is a complete configuration.

Environment overrides: ``PATHTRACKD_<SECTION>__<KEY>=VALUE`` (case-insensitive), the value
parsed as a TOML value (``8``, ``0.5``, ``"lqr"``, ``true``); a bare word that is not valid
TOML is taken as a string.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import fields
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pathtrackd.daemon.core import params as core_params
from pathtrackd.daemon.core.params import TrackerParams

from pathtrackd.drivers.regular_file import NotRegularFile, read_regular_file

ENV_PREFIX = "PATHTRACKD_"


class ConfigError(ValueError):
    """A configuration that cannot be used. ``str()`` is one line naming key and reason."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class VehicleConfig(_Section):
    """Vehicle parameters. Sign conventions: ISO 8855 (x forward, y left, z up)."""

    id: str = Field("ev18", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-]+$",
                    description="vehicle identity, used in the Zenoh namespace and state files")
    mass_unladen_kg: float = Field(3030.0, gt=500, le=20000, description="curb mass, no payload")
    payload_max_kg: float = Field(1000.0, ge=0, le=20000, description="rated payload")
    mass_min_kg: float = Field(2700.0, gt=0, le=40000, description="lowest plausible total mass")
    mass_max_kg: float = Field(4400.0, gt=0, le=40000, description="highest plausible total mass")
    yaw_inertia_kgm2: float = Field(4245.0, gt=0, le=200000, description="I_z about the CG")
    cg_to_front_axle_m: float = Field(1.20, gt=0.1, le=10, description="l_f")
    cg_to_rear_axle_m: float = Field(2.108, gt=0.1, le=10, description="l_r")
    cornering_stiffness_front_npr: float = Field(
        170000.0, gt=1000, le=2e6, description="C_f of ONE front tyre (N/rad); the axle has 2*C_f")
    cornering_stiffness_rear_npr: float = Field(
        170000.0, gt=1000, le=2e6, description="C_r of ONE rear tyre (N/rad); the axle has 2*C_r")
    track_width_m: float = Field(1.75, gt=0.5, le=3.0, description="L_w, lateral wheel spacing")
    steering_ratio: float = Field(22.0, gt=1, le=60, description="i_s, steering wheel / road wheel (-)")
    wheel_radius_m: float = Field(0.36, gt=0.1, le=1.0, description="dynamic rolling radius r")
    rolling_resistance: float = Field(0.010, ge=0, le=0.05, description="rolling resistance coefficient f (-)")
    drag_coefficient: float = Field(0.7, ge=0, le=2.0, description="C_d (-)")
    frontal_area_m2: float = Field(6.0, gt=0, le=15, description="A, windward area")
    air_density_kgpm3: float = Field(1.206, gt=0.5, le=1.5, description="rho")
    driveline_efficiency: float = Field(0.90, gt=0.3, le=1.0, description="eta, motor shaft to wheel (-)")
    wheel_inertia_total_kgm2: float = Field(5.0, ge=0, le=200, description="sum of all wheel+tyre+hub inertias")
    motor_inertia_kgm2: float = Field(0.05, ge=0, le=10, description="motor rotor inertia (at the motor shaft)")
    unsprung_mass_kg: float = Field(450.0, ge=0, le=5000, description="total unsprung mass (axles, wheels)")
    sprung_cg_height_unladen_m: float = Field(0.85, gt=0.1, le=4, description="H_s unladen, above ground")
    sprung_cg_height_laden_m: float = Field(1.05, gt=0.1, le=4, description="H_s with the rated payload")
    roll_arm_m: float = Field(0.55, gt=0, le=3, description="h_s, sprung CG above the roll axis")

    @model_validator(mode="after")
    def _consistent(self) -> "VehicleConfig":
        if not self.mass_min_kg < self.mass_max_kg:
            raise ValueError("mass_min_kg must be below mass_max_kg")
        if not self.mass_min_kg <= self.mass_unladen_kg <= self.mass_max_kg:
            raise ValueError("mass_unladen_kg must lie within [mass_min_kg, mass_max_kg]")
        if self.unsprung_mass_kg >= self.mass_unladen_kg:
            raise ValueError("unsprung_mass_kg must be below mass_unladen_kg")
        return self

    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_axle_m + self.cg_to_rear_axle_m


class SteeringConfig(_Section):
    """Steering actuator limits (at the steering wheel) and the delay compensator."""

    max_steering_wheel_angle_rad: float = Field(8.0, gt=0, le=20, description="|angle| limit at the wheel")
    max_steering_wheel_rate_radps: float = Field(8.0, gt=0, le=50, description="|rate| limit at the wheel")
    compensator_kp: float = Field(0.2, ge=0, le=2, description="K_a, proportional gain on e_delta (-)")
    compensator_kd: float = Field(0.0, ge=0, le=5, description="K_b, gain on the change of e_delta (-)")
    compensation_max_rad: float = Field(0.03, ge=0, le=0.2, description="|u_f| bound, front-wheel angle")
    delay_propagation_s: float = Field(
        0.14, ge=0, le=0.5,
        description="delay the MPC's initial state is propagated through: the actuator's dead time "
                    "plus its lag time constant (0 = off)")
    actuator_lag_s: float = Field(
        0.08, ge=0, le=0.5, description="the actuator's lag time constant, the part of delay_propagation_s that is not "
                                        "dead time (s): the delay learner's prior")


class MpcConfig(_Section):
    """Lateral MPC on the incremental error model (paper 3.2). Weights act on SI errors."""

    prediction_horizon: int = Field(
        30, ge=1, le=100, description="N_p, steps of prediction_step_s; at most 100: the dense QP's cost grows "
                                      "with N^3 (N = 160: 2.4 ms to solve, 400: cycles of 30-400 ms)")
    control_horizon: int = Field(30, ge=1, le=100, description="N_c <= N_p; du = 0 beyond it")
    prediction_step_s: float = Field(
        0.05, ge=0, le=0.5, description="the prediction's step (s; 0 = the control period): the horizon covers "
                                       "prediction_horizon times it, the wheel angle ramping over each step; "
                                       "the weights stay per control period")
    model_rebuild_tolerance: float = Field(
        0.005, ge=0, le=0.05, description="relative change of any entry of the continuous error model (A, B, E: "
                                          "1/V, 1/m, the stiffness) since the last build beyond which the model, "
                                          "the prediction matrices and the Hessian are rebuilt; below it only the "
                                          "free response, the reference and the gradient are (0 = every cycle). "
                                          "At 0.005 a cycle's increment moves by at most 7e-5 rad of front wheel "
                                          "and 1 cycle in 4 rebuilds in sim all")
    q_lateral_error: float = Field(40.0, ge=0, le=1e6, description="weight on e_d (1/m^2); the paper's 3 was "
                                                                    "chosen on the nominal plant only")
    q_lateral_error_rate: float = Field(0.0, ge=0, le=1e6, description="weight on de_d ((s/m)^2)")
    q_heading_error: float = Field(40.0, ge=0, le=1e6, description="weight on e_phi (1/rad^2)")
    q_heading_error_rate: float = Field(0.0, ge=0, le=1e6, description="weight on de_phi ((s/rad)^2)")
    q_wheel_angle: float = Field(10.0, ge=0, le=1e6, description="weight on the front-wheel angle (1/rad^2), "
                                                                 "at q_wheel_angle_speed_mps")
    q_wheel_angle_speed_mps: float = Field(
        14.0, ge=0, le=60, description="q_wheel_angle holds at this speed and scales with (V / it)^2 (0 = constant): "
                                       "free to leave the feedforward in a roundabout, damped on a motorway")
    q_wheel_angle_min_speed_mps: float = Field(
        14.0, ge=0, le=60, description="below this speed (m/s) the scheduled q_wheel_angle holds its value at it "
                                       "(0 = it falls with V^2 to 0): at walking pace the INS's cm of noise "
                                       "otherwise swing the wheel")
    r_wheel_angle_increment: float = Field(8.0, gt=0, le=1e6, description="R on du per step (1/rad^2)")
    r_schedule_speed_mps: float = Field(
        0.0, ge=0, le=60, description="above this speed R grows with (V / it)^2 (0 = R constant): the weights "
                                      "of a low-speed tuning, gentler at high speed")
    reference: Literal["zero", "steady_state"] = Field(
        "steady_state", description="state reference: 'zero' (paper) or the steady-cornering equilibrium "
                            "(e_phi = -sideslip, wheel angle = feedforward) of the previewed curvature")
    min_speed_mps: float = Field(1.0, gt=0.05, le=10, description="speed floor of the model")
    model_front_stiffness_factor: float = Field(
        0.92, gt=0.3, le=2.0, description="the model's front axle cornering stiffness as a share of the vehicle's "
                                         "(the MPC's and LQR's model only; the limiter and the gate keep the "
                                         "vehicle's): below 1, a tyre worked in a lane change gives less than its "
                                         "small-slip stiffness")
    model_rear_stiffness_factor: float = Field(
        0.92, gt=0.3, le=2.0, description="the same for the rear axle")
    solver: Literal["piqp", "daqp"] = Field(
        "piqp", description="QP solver: piqp (interior point, the design's choice) or daqp (dual active set, the "
                            "optional daqp extra; the same answers; raw DAQP is 2.2x faster than the staged PIQP, behind the "
                            "staged seam the bench measured 0.8x-1.6x at p99)")
    max_iterations: int = Field(40, ge=5, le=500, description="QP iteration cap (PIQP's; DAQP gets 25x as many "
                                                               "active-set steps)")
    eps_abs: float = Field(1e-7, gt=0, le=1e-2, description="PIQP absolute tolerance")
    eps_rel: float = Field(1e-7, gt=0, le=1e-2, description="PIQP relative tolerance")
    preconditioner_iter: int = Field(
        10, ge=0, le=100, description="PIQP Ruiz equilibration passes; 0 was 1.8x faster on the double lane "
                                      "change but reached the iteration cap on 1 of 300 random hard QPs")
    preconditioner_reuse: bool = Field(
        True, description="PIQP keeps its equilibration across update() (the QP changes little per cycle): "
                          "8 % off the lane change's p99 solve, same iterations on 600 random QPs")

    @model_validator(mode="after")
    def _horizons(self) -> "MpcConfig":
        if self.control_horizon > self.prediction_horizon:
            raise ValueError("control_horizon must not exceed prediction_horizon")
        if 0.0 < self.prediction_step_s < 0.001:
            raise ValueError("prediction_step_s must be 0 (the control period) or at least 0.001 s")
        if self.solver == "daqp":
            import importlib.util
            if importlib.util.find_spec("daqp") is None:
                raise ValueError("solver = 'daqp' needs the daqp package: pip install 'pathtrackd[daqp]'")
        return self


class EstimatorConfig(_Section):
    """Online mass estimation (paper 3.1) with the gating the paper leaves out."""

    method: Literal["joint", "mffrls", "rls"] = Field(
        "joint", description="'joint' = mass and road load together (beyond the paper: issue 22; Huber weights); "
                              "'mffrls' = forgetting + Huber M-estimation (the paper's; the road load is the "
                              "config's); 'rls' = plain RLS baseline")
    forgetting_factor: float = Field(
        0.998, gt=0.5, le=1.0, description="lambda per 10 ms sample (-); 0.998 = 5 s memory = 0.98 per 100 ms")
    joint_forgetting_factor: float = Field(
        0.9998, gt=0.5, le=1.0, description="'joint': lambda per accepted 10 ms sample (-), mass and road load alike; "
                                             "0.9998 = 50 s memory (the samples that separate the two are rare)")
    road_load_initial_std_n: float = Field(
        400.0, gt=0, le=1e5, description="'joint': prior std of the road load beyond the config's m g f (N; "
                                         "f x2 on a 3.5 t van is 343 N)")
    road_load_confident_std_n: float = Field(
        60.0, gt=0, le=1e5, description="'joint': the road load is reported confident below this std (N)")
    road_load_range_n: float = Field(
        3000.0, gt=0, le=1e5, description="'joint': the learned extra road load is clamped to +- this (N; a 9 % "
                                          "grade on 3.5 t)")
    road_load_prefilter_hz: float = Field(
        2.0, gt=0, le=50, description="'joint': cut-off of the common low-pass on the regression's y and phi (Hz): "
                                      "the accelerometer's noise in phi would bias the mass low")
    road_load_group_mps2: float = Field(
        0.1, gt=0, le=5, description="'joint': a 0.5 s block of samples joins the group whose mean phi (m/s^2) is "
                                     "nearest its own within this, or starts one; the regression runs over the "
                                     "groups' means (20 x a block mean's noise, field sensors)")
    road_load_max_jerk_mps3: float = Field(
        1.0, gt=0, le=100, description="'joint': no sample while the filtered phi moves faster than this (m/s^3, over "
                                       "0.1 s): in a transient the drive force and the acceleration part (wheel and "
                                       "tyre dynamics, the filters' own lag)")
    learn_delay: bool = Field(True, description="learn the steering actuator's dead time and lag from the command "
                                                "and the measured angle (daemon/core/delay.py) and, once confident, "
                                                "propagate the MPC's state through them")
    delay_max_dead_time_s: float = Field(0.3, gt=0, le=1.0, description="the longest dead time the learner considers (s)")
    delay_forgetting_factor: float = Field(
        0.999, gt=0.9, le=1.0, description="lambda per accepted sample of the delay learner (-); 0.999 = 10 s of steering")
    delay_min_command_rate_radps: float = Field(
        0.05, ge=0, le=10, description="no delay sample while the steering-wheel command moves slower (rad/s)")
    delay_max_rate_share: float = Field(
        0.9, gt=0, le=1.0, description="no delay sample while the measured angle moves faster than this share of "
                                       "the rate bound (rate-limited: not the lag model)")
    delay_min_samples: int = Field(300, ge=1, le=100000, description="the delay is confident only after this many samples")
    delay_confident_std_s: float = Field(0.005, gt=0, le=1.0, description="... and with its std below this (s)")
    delay_restore_std_s: float = Field(0.01, gt=0, le=1.0, description="a restored dead time gets at least this std (s)")
    delay_prior_std_s: float = Field(
        0.03, gt=0, le=1.0, description="the configured propagation's std (s): the learned delay enters by the weight "
                                        "prior var / (prior var + its var)")
    delay_equivalent_hz: float = Field(
        1.0, gt=0, le=20, description="the learned lag enters the propagation as the delay of its phase at this "
                                      "frequency (Hz, about the lateral loop's crossover): atan(2 pi f tau) / (2 pi f)")
    road_load_min_group_s: float = Field(
        0.3, gt=0, le=10, description="'joint': a block cut short by a gap or a transient counts if it holds this "
                                      "many seconds of samples")
    huber_threshold_n: float = Field(150.0, gt=0, le=1e5, description="h, Huber residual threshold")
    initial_variance_kg2: float = Field(250000.0, gt=0, le=1e8, description="prior variance of the mass")
    residual_std_n: float = Field(300.0, gt=0, le=1e5, description="assumed std of the force residual")
    min_speed_mps: float = Field(1.5, ge=0, le=20, description="no update below this speed")
    min_drive_torque_nm: float = Field(20.0, ge=0, le=3000, description="no update below this motor torque")
    min_excitation_mps2: float = Field(0.3, ge=0, le=5, description="no update while a_x + g f is below")
    max_steering_wheel_angle_rad: float = Field(1.0, gt=0, le=20, description="no update while steering more")
    max_long_accel_mps2: float = Field(6.0, gt=0, le=15, description="no update above (implausible)")
    max_lat_accel_mps2: float = Field(
        0.5, gt=0, le=15, description="no update while |a_y| is above (cornering adds tyre drag the model lacks)")
    max_yaw_rate_radps: float = Field(0.05, gt=0, le=3, description="no update while |yaw rate| is above")
    min_excited_samples: int = Field(
        10, ge=1, le=1000, description="an update needs this many consecutive excited samples (a lone spike never enters)")
    max_step_kg: float = Field(25.0, gt=0, le=5000, description="bound on one sample's change of the estimate")
    restore_variance_kg2: float = Field(
        40000.0, gt=0, le=1e8, description="a mass restored from the state file gets at least this variance "
                                           "(std 200 kg): the load may have changed while the vehicle was off, so it "
                                           "is a starting point, used by the MPC only once re-excited")
    confident_variance_kg2: float = Field(
        2500.0, gt=0, le=1e8, description="the MPC uses the estimate once its variance is below this (std 50 kg), "
                                          "the nominal mass until then")
    learn_understeer: bool = Field(True, description="learn the understeer gradient and the yaw response "
                                                     "(both axles' stiffness) in cornering")
    understeer_forgetting_factor: float = Field(
        0.9995, gt=0.9, le=1.0, description="lambda per accepted sample of the tyre learner (-)")
    understeer_min_speed_mps: float = Field(6.0, gt=0, le=40, description="no understeer sample below this speed")
    understeer_min_lat_accel_mps2: float = Field(
        0.8, ge=0, le=15, description="no understeer sample below this |a_y|: near zero the accelerometer's noise "
                                      "is the regressor and drags K_us towards 0 (a straight road teaches nothing)")
    understeer_max_lat_accel_mps2: float = Field(
        4.0, gt=0, le=15, description="no understeer sample above this |a_y| (tyres no longer linear)")
    understeer_min_yaw_accel_radps2: float = Field(
        0.05, ge=0, le=10, description="... or |yaw acceleration| at least this (a transient): one or the other "
                                       "excites the learner")
    understeer_settle_samples: int = Field(
        50, ge=2, le=1000, description="samples in a row within the gates before the first update (the filters "
                                       "settle)")
    understeer_filter_hz: float = Field(
        2.0, gt=0, le=20, description="cut-off of the learner's low-pass on every signal (Hz): 4 Hz lets the "
                                      "yaw-acceleration noise bias J low (docs/robustness.md)")
    understeer_range_radpmps2: float = Field(
        0.01, gt=0, le=0.1, description="learned K_us clamped to the config's value +- this (rad per m/s^2)")
    understeer_residual_std_rad: float = Field(
        0.005, gt=0, le=0.1, description="assumed std of delta - L r / V about K_us a_y + J r' + offset (rad); "
                                         "above the per-sample noise (~1.5 mrad) because 100 Hz samples are "
                                         "correlated")
    understeer_initial_std_radpmps2: float = Field(
        0.003, gt=0, le=0.1, description="prior std of the learned K_us (rad per m/s^2)")
    understeer_confident_std_radpmps2: float = Field(
        0.0004, gt=0, le=0.1, description="the model is on the learned K_us once its std is below this (on its way "
                                        "there in proportion as the variance falls from the prior's)")
    understeer_restore_std_radpmps2: float = Field(
        0.0003, gt=0, le=0.1, description="a K_us restored from the state file gets at least this std (tyres and "
                                          "load may have changed while the vehicle was off)")
    steer_per_yaw_accel_initial_std_s2: float = Field(
        0.005, gt=0, le=1, description="prior std of the learned J = I_z / L (1/C_af + 1/C_ar) (s^2)")
    steer_per_yaw_accel_confident_std_s2: float = Field(
        0.002, gt=0, le=1, description="the model is on the learned J once its std is below this (on its way "
                                       "there as for K_us; 60 s of mixed driving leaves it at ~0.0015 s^2 with "
                                       "the forgetting)")
    steer_per_yaw_accel_restore_std_s2: float = Field(
        0.001, gt=0, le=1, description="a J restored from the state file gets at least this std")


class ErrorFilterConfig(_Section):
    """Kinematic Kalman filter on the tracking errors (daemon/core/error_filter.py)."""

    enabled: bool = Field(True, description="filter the errors (false: raw projection, steady-state v_y)")
    lateral_error_std_m: float = Field(0.03, gt=0, le=5, description="std of e_d as the INS position gives it")
    heading_error_std_rad: float = Field(0.003, gt=0, le=0.5, description="std of e_phi as the INS heading gives it")
    lat_accel_std_mps2: float = Field(0.15, gt=0, le=10, description="std of the lateral accelerometer")
    yaw_rate_std_radps: float = Field(0.005, gt=0, le=1, description="std of the yaw rate")
    lateral_velocity_walk_mps: float = Field(
        0.01, ge=0, le=10, description="random walk of v_y beyond the kinematics (m/s per sqrt(s)): roll, grade")
    bias_walk_mps2: float = Field(0.01, ge=0, le=10,
        description="random walk of the accelerometer bias (m/s^2 per sqrt(s))")
    initial_lateral_velocity_std_mps: float = Field(0.3, gt=0, le=10, description="prior std of v_y")
    initial_bias_std_mps2: float = Field(0.3, gt=0, le=10, description="prior std of the accelerometer bias")
    gate_sigma: float = Field(5.0, gt=1, le=100,
        description="skip a measurement beyond this many std of its innovation")
    max_rejected: int = Field(20, ge=1, le=1000,
        description="after this many skips in a row the measurement is taken")
    coast_lat_accel_std_mps2: float = Field(
        5.0, gt=0, le=20, description="std of a_y in a period no pose frame came (m/s^2; the inputs are last "
                                      "cycle's, the true a_y moves on: a van's range of a_y, not the sensor's noise)")
    coast_yaw_rate_std_radps: float = Field(
        0.5, gt=0, le=5, description="std of the yaw rate in such a period (rad/s)")


class LimiterConfig(_Section):
    """Rollover-index (load-transfer ratio) limit on the front-wheel angle (paper 3.4)."""

    enabled: bool = True
    ltr_max: float = Field(0.7, gt=0, le=1.0, description="|LTR| allowed in steady cornering (-)")


class GateConfig(_Section):
    """The last output gate before the bus (angle and rate limits come from [steering])."""

    max_lateral_accel_mps2: float = Field(6.0, gt=0, le=15, description="steady-state a_y the command may ask")


class ControlConfig(_Section):
    """Which controller runs, and its period."""

    period_s: float = Field(0.01, gt=0.001, le=0.1, description="control period T_s")
    controller: Literal["mffrls-mpc", "mpc", "lqr", "stanley"] = Field(
        "mffrls-mpc", description="'mffrls-mpc' (estimated mass), 'mpc' or 'lqr' (nominal mass), 'stanley' (the "
                                  "geometric baseline, [geometric])")
    nominal_mass_kg: float = Field(3030.0, gt=0, le=40000, description="fixed mass of the baselines")


class LqrConfig(_Section):
    """The LQR baseline's own weights (control.controller = 'lqr'); its other weights and their
    speed schedules are [mpc]'s, but for mpc.q_wheel_angle_min_speed_mps (the LQR's wheel-angle
    weight falls with V^2 all the way down, as it was tuned). The LQR acts every 10 ms with no horizon: the MPC's weights of
    the 2 s horizon (q_lateral_error 40, q_wheel_angle 10) made it diverge in the lane change
    (11 m) and chatter on the straight (2.9 rad/s), so it keeps the weights it was tuned with."""

    q_lateral_error: float = Field(20.0, ge=0, le=1e6, description="weight on e_d (1/m^2)")
    q_heading_error: float = Field(40.0, ge=0, le=1e6, description="weight on e_phi (1/rad^2)")
    q_wheel_angle: float = Field(30.0, ge=0, le=1e6, description="weight on the front-wheel angle (1/rad^2), "
                                                                 "at mpc.q_wheel_angle_speed_mps")


class GeometricConfig(_Section):
    """The geometric baseline, Stanley's law with curvature feedforward (control.controller = 'stanley')."""

    gain: float = Field(2.0, gt=0, le=50, description="k of atan(k e_front / (V + v_soft)) (1/s)")
    softening_speed_mps: float = Field(1.0, gt=0, le=20, description="v_soft: keeps the gain finite at low speed")
    yaw_rate_damping_s: float = Field(0.1, ge=0, le=2, description="wheel angle per yaw-rate error r - V kappa "
                                                                     "(rad per rad/s)")
    preview_s: float = Field(0.14, ge=0, le=2, description="the feedforward's curvature this far ahead in time "
                                                            "(the actuator's delay)")


class MonitorConfig(_Section):
    """The runtime monitor of the closed loop (daemon/core/monitor.py): on a sustained
    oscillation or a model that no longer predicts the vehicle the geometric law takes over
    (FaultFlags bit 3, telemetry ``monitor``); on divergence there, or an actuator that does
    not follow its command, it hands back."""

    enabled: bool = Field(True,
        description="watch the closed loop (false: never fall back or hand back on its findings)")
    min_speed_mps: float = Field(3.0, ge=0, le=30,
        description="the steering rate is judged above this speed (m/s): creeping, the wheel's swing moves "
                    "the van by millimetres")
    window_s: float = Field(2.0, gt=0, le=20, description="the steering rate's window (s)")
    saturation_rate_share: float = Field(0.9, gt=0, le=1,
        description="a command rate this share of the rate bound counts as saturated (-)")
    saturation_share: float = Field(0.7, gt=0, le=1,
        description="oscillation: this share of the window saturated, with a reversal (-)")
    saturation_reversals: int = Field(4, ge=1, le=100,
        description="oscillation: this many reversals of the saturated rate within the window")
    saturation_min_error_m: float = Field(0.1, ge=0, le=20,
        description="... while |e_d| reached this within the window (m); below it the command chatters but the van "
                    "tracks (a slow actuator filters it): counted 'chatter', and the MPC keeps steering")
    overshoot_arm_m: float = Field(0.5, gt=0, le=20, description="an |e_d| this large arms the swing check (m)")
    overshoot_m: float = Field(0.3, gt=0, le=20,
        description="oscillation: after an armed error, this far on the other side of the path (m)")
    prediction_ahead_s: float = Field(0.5, gt=0, le=20,
        description="the prediction compared with the realised lateral error, this far ahead (s)")
    prediction_gap_m: float = Field(0.3, gt=0, le=20,
        description="prediction_gap: realised minus predicted e_d beyond this (m) ...")
    prediction_gap_s: float = Field(0.3, gt=0, le=20, description="... for this long without a break (s)")
    divergence_m: float = Field(0.8, gt=0, le=20,
        description="divergence (on the fallback law): |e_d| beyond this (m) ...")
    divergence_s: float = Field(0.5, gt=0, le=20, description="... and growing for this long (s): hand back")
    frozen_window_s: float = Field(0.25, gt=0, le=20,
        description="actuator_unresponsive: the measured angle still over this window (s) ...")
    frozen_measured_change_rad: float = Field(0.002, ge=0, le=1,
        description="... within this (steering wheel, rad; 2 DBC steps) ...")
    frozen_command_change_rad: float = Field(0.05, gt=0, le=20,
        description="... while the command moved this much (steering wheel, rad) ...")
    actuator_response_s: float = Field(0.12, gt=0, le=20,
        description="... at least this long ago (dead time and lag of a live actuator, s)")
    handback_block_s: float = Field(2.0, ge=0, le=60,
        description="after a hand-back of the monitor, no engagement for this long (s): a frozen actuator "
                    "hands back once, not at every engagement")
    fallback_yaw_rate_damping_s: float = Field(0.2, ge=0, le=2,
        description="the fallback's Stanley yaw-rate damping (s; [geometric]'s other gains): twice the "
                    "baseline's, it takes over a loop already swinging (the baseline's 0.1 left the paper horizon's "
                    "swing at 0.40 m; 0.3 swung on an actuator twice as slow: 0.25-0.74 m in the lane change)")
    fallback_preview_s: float = Field(0.2, ge=0, le=2, description="the fallback's Stanley preview (s)")
    fallback_max_steering_wheel_rate_radps: float = Field(8.0, gt=0, le=50,
        description="the geometric fallback's rate bound (rad/s at the wheel)")


class PlausibilityConfig(_Section):
    """Plausibility of the input frames across signals (drivers/plausibility.py): a frame that
    contradicts the vehicle's own motion is rejected (``implausible``) and renews no freshness."""

    enabled: bool = Field(True, description="check INS position and heading against the vehicle's motion")
    position_tolerance_m: float = Field(0.3, gt=0, le=10,
        description="INS position off the dead-reckoned one by more than this (m) ...")
    dead_reckoning_share: float = Field(0.05, ge=0, le=1,
        description="... plus this share of the distance driven since the last accepted position (-) ...")
    timing_tolerance_s: float = Field(0.05, ge=0, le=1,
        description="... plus the distance driven in this time: the jitter of the frames' receive stamps (s)")
    heading_jump_tolerance_rad: float = Field(0.02, gt=0, le=1,
        description="INS heading change off the integrated yaw rate by more than this, frame to frame (rad)")
    course_tolerance_rad: float = Field(0.015, gt=0, le=1,
        description="on a straight, INS heading off the course over ground by more than this (rad) ...")
    course_window_s: float = Field(1.0, gt=0, le=10, description="... the course over this window of positions (s) ...")
    course_min_speed_mps: float = Field(5.0, gt=0, le=60, description="... above this speed (m/s) ...")
    course_max_yaw_rate_radps: float = Field(0.02, gt=0, le=1, description="... and below this |yaw rate| (rad/s) ...")
    drift_confirm_s: float = Field(1.0, gt=0, le=60, description="... for this long: a drifting heading (s)")
    reanchor_s: float = Field(1.0, gt=0, le=60,
        description="after this long without an accepted frame the next one is the new reference (s)")


class PathConfig(_Section):
    """Reference path geometry and projection."""

    curvature_smoothing_m: float = Field(1.0, ge=0, le=50, description="moving-average window on derived curvature")
    search_behind_m: float = Field(3.0, gt=0, le=100, description="projection window behind the last station")
    search_ahead_m: float = Field(15.0, gt=0, le=500, description="projection window ahead of the last station")
    max_heading_mismatch_rad: float = Field(
        1.57, gt=0, le=3.2, description="initial projection ignores segments heading further away than this")


class CanConfig(_Section):
    """CAN bus (any python-can interface). The DBC defines every frame (docs/interfaces.md §1)."""

    interface: str = Field("socketcan", min_length=1,
        description="python-can interface: socketcan, virtual, udp_multicast, ...")
    channel: str = Field("can0", min_length=1, description="interface channel (can0, vcan0, a multicast group, ...)")
    options: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="extra keyword arguments for can.Bus (e.g. port, bitrate)")
    dbc_file: str = Field("", description="DBC path; empty = the DBC shipped with pathtrackd")
    input_timeout_s: float = Field(0.05, gt=0, le=1.0, description="freshness timeout of every input frame")


class ZenohConfig(_Section):
    """Zenoh session: planner in, telemetry out (docs/interfaces.md §2)."""

    mode: Literal["peer", "client"] = "peer"
    connect: list[str] = Field(default_factory=list, description="endpoints to connect to, e.g. tcp/10.0.0.1:7447")
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on, e.g. tcp/127.0.0.1:7447")
    multicast_scouting: bool = Field(True, description="Zenoh multicast scouting (off for loopback-only setups)")
    namespace: str = Field("", pattern=r"^$|^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$",
                           description="key prefix; empty = pathtrack/<vehicle.id>")
    telemetry_every_n_cycles: int = Field(10, ge=1, le=1000, description="telemetry decimation (1 = every cycle)")
    path_max_bytes: int = Field(2 * 1024 * 1024, ge=1024, le=16 * 1024 * 1024, description="largest path payload")
    path_parser: Literal["process", "thread"] = Field(
        "process", description="where path messages are validated: a child process (a large path never holds the "
                               "loop's interpreter) or Zenoh's thread")
    config_file: str = Field("", description="Zenoh JSON5 file loaded first (authentication, access control, TLS); "
                                             "mode, endpoints and scouting above override it; empty = none; a "
                                             "bare name (no '/') is one of the files shipped in config/: "
                                             "zenoh-acl.json5 or zenoh-mtls-acl.json5 let only the planner put "
                                             "<ns>/plan/path")


class ModesConfig(_Section):
    """Mode machine thresholds (docs/interfaces.md §5)."""

    path_stale_s: float = Field(1.0, gt=0, le=10, description="a path older than this is stale")
    engage_max_lateral_error_m: float = Field(1.0, gt=0, le=5, description="STANDBY -> ACTIVE only this close")
    engage_max_heading_error_rad: float = Field(0.5, gt=0, le=1.6, description="STANDBY -> ACTIVE only this aligned")
    degraded_inputs_s: float = Field(0.2, gt=0, le=5, description="DEGRADED -> STANDBY after inputs stale this long")
    degraded_path_s: float = Field(3.0, gt=0, le=30, description="DEGRADED -> STANDBY after the path stale this long")
    handback_lateral_error_m: float = Field(2.0, gt=0, le=10, description="hand back at once above this |e_d|")
    engage_hold_s: float = Field(0.5, ge=0, le=10, description="after a hand-back, the engage conditions must hold "
                                                              "this long without a break before engaging again")


class DaemonConfig(_Section):
    """The loop's real-time hygiene and status output."""

    rt_priority: int = Field(50, ge=0, le=99, description="SCHED_FIFO priority (0 = leave the scheduler alone)")
    cpu_affinity: list[Annotated[int, Field(ge=0, le=1023)]] = Field(
        default_factory=list, max_length=1024, description="CPUs to pin the loop to, each 0..1023 ([] = any); a CPU "
                                                            "this machine lacks is logged and left unpinned")
    lock_memory: bool = Field(True, description="mlockall the process")
    status_period_s: float = Field(0.1, gt=0, le=5, description="CONTROLLER_STATUS period")
    cycle_start: Literal["inputs", "timer"] = Field(
        "inputs", description="'inputs': a cycle starts as soon as every input frame of the period is in (the INS "
                              "frame fresh when the MPC uses it), on a timer grid that follows the frames' phase and "
                              "starts the cycle itself cycle_start_slack_s after its tick while a frame is missing; "
                              "'timer': on the period's tick, whatever the frames' phase")
    cycle_start_slack_s: float = Field(
        0.003, ge=0, le=0.004, description="'inputs': how far from its tick a cycle may start (s, either way), and the "
                                           "most the grid moves in one period: the frames' jitter it waits for; at "
                                           "most 0.4 control.period_s")
    state_file: str = Field("", description="where the mass estimate persists across restarts ('' = not persisted)")
    state_save_period_s: float = Field(10.0, ge=1, le=3600, description="how often the state file is rewritten")


class Config(_Section):
    vehicle: VehicleConfig = VehicleConfig()
    steering: SteeringConfig = SteeringConfig()
    mpc: MpcConfig = MpcConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    error_filter: ErrorFilterConfig = ErrorFilterConfig()
    limiter: LimiterConfig = LimiterConfig()
    gate: GateConfig = GateConfig()
    control: ControlConfig = ControlConfig()
    path: PathConfig = PathConfig()
    geometric: GeometricConfig = GeometricConfig()
    lqr: LqrConfig = LqrConfig()
    monitor: MonitorConfig = MonitorConfig()
    can: CanConfig = CanConfig()
    plausibility: PlausibilityConfig = PlausibilityConfig()
    zenoh: ZenohConfig = ZenohConfig()
    modes: ModesConfig = ModesConfig()
    daemon: DaemonConfig = DaemonConfig()

    @property
    def namespace(self) -> str:
        """Zenoh key prefix: ``zenoh.namespace`` or ``pathtrack/<vehicle.id>``."""
        return self.zenoh.namespace or f"pathtrack/{self.vehicle.id}"

    @model_validator(mode="after")
    def _cross_section(self) -> "Config":
        v = self.vehicle
        if not v.mass_min_kg <= self.control.nominal_mass_kg <= v.mass_max_kg:
            raise ValueError("control.nominal_mass_kg must lie within the vehicle's mass range")
        problem = timing_problem(self)
        if problem:
            raise ValueError(problem)
        return self


# docs/interfaces.md §1: the chassis releases the actuator when no valid STEER_COMMAND has come
# for this long, and every input frame is sent at this period.
CHASSIS_COMMAND_TIMEOUT_S = 0.05
INPUT_FRAME_PERIOD_S = 0.01


def timing_problem(cfg: "Config") -> str | None:
    """The first timing setting that cannot run, as one line naming the key; None if all can.

    A command period must leave one late cycle inside the chassis's command timeout (so at
    most half of it); every timeout must span at least two periods of what it watches (the
    loop's and the input frames'), else one frame's jitter is a timeout."""
    t = cfg.control.period_s
    if t > CHASSIS_COMMAND_TIMEOUT_S / 2 + 1e-12:
        return (f"control.period_s = {t:g} s: above half the chassis's {CHASSIS_COMMAND_TIMEOUT_S * 1e3:.0f} ms "
                f"command timeout (docs/interfaces.md §1), the vehicle would release the actuator between commands; "
                f"at most {CHASSIS_COMMAND_TIMEOUT_S / 2:g} s")
    frame = max(t, INPUT_FRAME_PERIOD_S)
    checks = (
        ("can.input_timeout_s", cfg.can.input_timeout_s, 2 * frame,
         f"two periods of the loop or of the input frames ({INPUT_FRAME_PERIOD_S * 1e3:.0f} ms)"),
        ("modes.degraded_inputs_s", cfg.modes.degraded_inputs_s, 2 * t, "two control periods"),
        ("modes.path_stale_s", cfg.modes.path_stale_s, 2 * t, "two control periods"),
        ("modes.degraded_path_s", cfg.modes.degraded_path_s, 2 * t, "two control periods"),
        ("daemon.status_period_s", cfg.daemon.status_period_s, t, "one control period"),
    )
    for key, value, least, what in checks:
        if value < least - 1e-12:
            return f"{key} = {value:g} s: below {what}, {least:g} s at control.period_s = {t:g} s"
    slack = cfg.daemon.cycle_start_slack_s
    if cfg.daemon.cycle_start == "inputs" and slack > 0.4 * t + 1e-12:
        return (f"daemon.cycle_start_slack_s = {slack:g} s: above 0.4 control.period_s = {0.4 * t:g} s "
                f"(cycles could start {t - slack:g} s apart)")
    h = cfg.mpc.prediction_step_s
    if 0 < h < t - 1e-12:
        return f"mpc.prediction_step_s = {h:g} s: below control.period_s = {t:g} s (0 = the period)"
    return None


MAX_CONFIG_BYTES = 1024 * 1024




def _parse_env_value(text: str, annotation: Any = None) -> Any:
    """A TOML value, a bare word as a string; for a field typed ``str`` the text as it is
    (``PATHTRACKD_VEHICLE__ID=42`` is the id "42", not the integer 42)."""
    if annotation is str:
        return text
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _field_annotation(section: str, key: str) -> Any:
    model = Config.model_fields[section].annotation
    field = getattr(model, "model_fields", {}).get(key)
    return field.annotation if field is not None else None


def apply_env_overrides(data: dict[str, Any], environ: Mapping[str, str]) -> dict[str, Any]:
    """Return a copy of ``data`` with every ``PATHTRACKD_<SECTION>__<KEY>`` applied."""
    merged = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for name, raw in sorted(environ.items()):
        if not name.upper().startswith(ENV_PREFIX):
            continue
        rest = name[len(ENV_PREFIX):].lower()
        if "__" not in rest:
            near = next((sec for sec in Config.model_fields if rest.startswith(sec + "_")), None)
            if near is not None:     # PATHTRACKD_CAN_INTERFACE: a key override with one underscore
                raise ConfigError(f"{name}: not applied; a key override is {ENV_PREFIX}{near.upper()}__"
                                  f"{rest[len(near) + 1:].upper()} (two underscores)")
            continue  # e.g. PATHTRACKD_VCAN: not a key override
        section, key = rest.split("__", 1)
        if section not in Config.model_fields:
            raise ConfigError(f"{name}: unknown config section '{section}'")
        target = merged.setdefault(section, {})
        if not isinstance(target, dict):
            raise ConfigError(f"{name}: '{section}' is not a table")
        target[key] = _parse_env_value(raw, _field_annotation(section, key))
    return merged


def _format_validation_error(err: ValidationError) -> str:
    first = err.errors()[0]
    key = ".".join(str(p) for p in first["loc"])
    msg = first["msg"].removeprefix("Value error, ")
    if not key:                                # a cross-section check names its keys itself
        more = len(err.errors()) - 1
        return msg + (f" (and {more} more)" if more else "")
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    more = len(err.errors()) - 1
    return f"{key}: {msg}" + (f" (and {more} more)" if more else "")


def config_from_dict(data: Mapping[str, Any], environ: Mapping[str, str] | None = None) -> Config:
    """Validate a TOML-shaped dict (plus environment overrides) into a :class:`Config`."""
    merged = apply_env_overrides(dict(data), os.environ if environ is None else environ)
    try:
        return Config.model_validate(merged)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err)) from None


def load_config_text(text: str) -> Config:
    """A config from TOML text (a recording's, as :func:`dump_toml` wrote it); no environment."""
    try:
        return config_from_dict(tomllib.loads(text), environ={})
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"not valid TOML ({err})") from None


def load_config(path: str | Path | None, environ: Mapping[str, str] | None = None) -> Config:
    """Load a TOML file (None = built-in defaults) and apply environment overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(read_regular_file(p, MAX_CONFIG_BYTES).decode("utf-8"))
        except NotRegularFile as err:
            raise ConfigError(f"{p}: {err}") from None
        except FileNotFoundError:
            raise ConfigError(f"{p}: file not found") from None
        except OSError as err:
            raise ConfigError(f"{p}: cannot read ({err.strerror})") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise ConfigError(f"{p}: not valid TOML ({err})") from None
    return config_from_dict(data, environ)


def vehicle_keys_left_to_defaults(path: str | Path) -> list[str]:
    """The ``[vehicle]`` keys a file does not set, so that they come from the built-in EV18
    defaults (``id`` aside: it names the vehicle, it is not a physical parameter)."""
    data = tomllib.loads(read_regular_file(Path(path), MAX_CONFIG_BYTES).decode("utf-8"))
    given = set(data.get("vehicle", {})) if isinstance(data.get("vehicle", {}), dict) else set()
    return [k for k in VehicleConfig.model_fields if k != "id" and k not in given]


def _core_section(cls, section: BaseModel):
    """A core dataclass from its config section: the dataclass's fields, taken by name."""
    return cls(**{f.name: getattr(section, f.name) for f in fields(cls)})


# the dataclass of each TrackerParams field (its annotation is a string: postponed evaluation)
_CORE_TYPES = {f.name: getattr(core_params, f.type) for f in fields(TrackerParams)}


def tracker_params(cfg: Config) -> TrackerParams:
    """The core's parameters (plain frozen dataclasses, daemon/core/params.py) from a
    validated config: what :class:`~pathtrackd.daemon.core.tracker.PathTracker` is built from."""
    return TrackerParams(**{name: _core_section(cls, getattr(cfg, name)) for name, cls in _CORE_TYPES.items()})


def plausibility_params(cfg: Config):
    """The CAN side's plausibility tolerances (drivers/plausibility.py) from a validated config."""
    from pathtrackd.drivers.plausibility import PlausibilityParams
    return PlausibilityParams(**cfg.plausibility.model_dump())


def config_json_schema() -> dict:
    """The JSON Schema of a vehicle file (for editors and CI)."""
    return Config.model_json_schema()


def dump_toml(cfg: Config) -> str:
    """The effective configuration as TOML text (round-trips through :func:`load_config`)."""
    lines: list[str] = []
    for section, model in cfg:
        lines.append(f"[{section}]")
        for key, value in model.model_dump().items():
            lines.append(f"{key} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"cannot write {type(value).__name__} as TOML")
