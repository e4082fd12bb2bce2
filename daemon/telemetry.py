"""The telemetry record (``<ns>/telemetry``, schema ``pathtrack.telemetry/1``,
docs/interfaces.md §2): its model, with units, and how a cycle fills it.

The model gives the JSON Schema (``pathtrackd check-config`` style tools, recorders) and
the test's check of every record; the loop builds a plain dict per record (no
validation on the 100 Hz path) with :func:`telemetry_record`.
"""

from __future__ import annotations

import json
import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA = "pathtrack.telemetry/1"


class Telemetry(BaseModel):
    """One telemetry record. Non-finite numbers are sent as 0 (strict JSON)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    schema_: Literal["pathtrack.telemetry/1"] = Field(alias="schema")
    stamp: float = Field(description="wall clock (s)")
    cycle: int = Field(ge=0, description="loop cycle index")
    mode: Literal["INIT", "STANDBY", "ACTIVE", "DEGRADED", "FAULT"]
    lateral_error: float = Field(description="e_d (m), left of the path positive")
    heading_error: float = Field(description="e_phi (rad)")
    front_wheel_angle_cmd: float = Field(description="commanded front-wheel angle (rad)")
    steering_wheel_angle_cmd: float = Field(description="steering-wheel angle sent (rad)")
    steering_wheel_angle_meas: float = Field(description="steering-wheel angle measured (rad)")
    compensation: float = Field(description="the delay compensator's part (rad, front wheel)")
    mass_estimate: float = Field(description="estimator state (kg)")
    mass_variance: float = Field(description="its variance (kg^2)")
    road_load: float = Field(description="the rolling-type road load at the estimated mass, m g f plus what the "
                                         "'joint' estimator learned beyond the config (N)")
    road_load_variance: float = Field(description="its variance (N^2; 0: the config's, not learned)")
    dead_time: float = Field(description="the steering actuator's dead time, learned or the prior (s)")
    dead_time_std: float = Field(description="its std (s; 0: not learned yet)")
    actuator_lag: float = Field(description="the actuator's lag time constant, learned or the prior (s)")
    delay_propagation: float = Field(description="the delay the MPC's state was propagated through (s)")
    delay_source: Literal["learned", "config"]
    mass_used: float = Field(description="the mass in the model (kg)")
    mass_source: Literal["estimate", "nominal"]
    understeer_gradient: float = Field(description="learned K_us (rad per m/s^2)")
    understeer_variance: float = Field(description="its variance")
    understeer_source: Literal["learned", "learning", "config"]
    steer_per_yaw_accel: float = Field(description="learned J = I_z / L (1/C_af + 1/C_ar) (s^2): with K_us, both "
                                                   "axles' stiffness")
    steer_per_yaw_accel_variance: float = Field(description="its variance (s^4)")
    error_filter_rejected: int = Field(ge=0, description="measurements the error filter's gate refused")
    front_wheel_angle_limit: float = Field(description="the rollover bound this cycle (rad)")
    speed: float = Field(description="measured speed (m/s)")
    pose_x: float = Field(description="INS position of the CG, map frame east (m)")
    pose_y: float = Field(description="INS position of the CG, map frame north (m)")
    pose_heading: float = Field(description="INS yaw in the map frame (rad, counter-clockwise from east)")
    compute_time: float = Field(description="this cycle's compute time (s)")
    ins_age: float = Field(ge=0, description="age of the INS position frame in use when the cycle computed (s, its "
                                             "bus receive time to the cycle's start; 0 before one arrived)")
    qp_status: str
    qp_iterations: int = Field(ge=0)
    qp_stage: str
    faults: list[str]
    rejected_frames: dict[str, int]
    rejected_paths: dict[str, int]
    lost_frames: int = Field(ge=0)
    deadline_misses: int = Field(ge=0)
    steer_request: bool
    path_seq: int | None
    telemetry_skipped: int = Field(ge=0)
    solver_fallbacks: int = Field(ge=0)
    handbacks: int = Field(ge=0, description="hand-backs (ACTIVE/DEGRADED -> STANDBY or FAULT) since start")
    engagements: int = Field(ge=0, description="engagements (STANDBY -> ACTIVE) since start")
    monitor: str = Field(description="the runtime monitor's finding of this engagement ('' = none): oscillation, "
                                     "prediction_gap (the geometric law steers), divergence, actuator_unresponsive "
                                     "(handed back)")
    monitor_findings: dict[str, int] = Field(description="the runtime monitor's findings since start, by reason")


def telemetry_json(record: dict) -> bytes:
    """A record as the bytes put on ``<ns>/telemetry`` (strict JSON, compact)."""
    return json.dumps(record, allow_nan=False, separators=(",", ":")).encode()


def _finite(v) -> float:
    return float(v) if v is not None and math.isfinite(v) else 0.0


def telemetry_record(*, stamp: float, cycle: int, mode: str, tracker, diag, err, state, steering_wheel_cmd: float,
                     steer_request: bool, faults, compute_s: float, rejected_frames: dict, rejected_paths: dict,
                     lost_frames: int, deadline_misses: int, path_seq, telemetry_skipped: int,
                     steering_ratio: float, ins_age_s: float = 0.0, handbacks: int = 0,
                     engagements: int = 0, monitor: str = "", monitor_findings: dict | None = None) -> dict:
    """One record as a dict of JSON types (``diag``, ``err``, ``state`` may be None)."""
    d, est, us = diag, tracker.estimator, tracker.understeer
    return {
        "schema": SCHEMA, "stamp": stamp, "cycle": cycle, "mode": mode,
        "lateral_error": _finite(err.lateral_error_m if err else None),
        "heading_error": _finite(err.heading_error_rad if err else None),
        "front_wheel_angle_cmd": _finite(steering_wheel_cmd / steering_ratio),
        "steering_wheel_angle_cmd": _finite(steering_wheel_cmd),
        "steering_wheel_angle_meas": _finite(state.steering_wheel_angle_rad if state else None),
        "compensation": _finite(d.compensation if d else 0.0),
        "mass_estimate": _finite(est.mass_kg), "mass_variance": _finite(est.variance_kg2),
        "road_load": _finite(est.road_load_n), "road_load_variance": _finite(est.road_load_variance_n2),
        "dead_time": _finite(tracker.delay_learner.dead_time_s),
        "dead_time_std": _finite(tracker.delay_learner.dead_time_std_s),
        "actuator_lag": _finite(tracker.delay_learner.lag_s),
        "delay_propagation": _finite(tracker.delay_steps * tracker.period_s), "delay_source": tracker.delay_source,
        "mass_used": _finite(tracker.mass_used_kg), "mass_source": tracker.mass_source,
        "understeer_gradient": _finite(us.k_us), "understeer_variance": _finite(us.variance),
        "understeer_source": tracker.understeer_source,
        "steer_per_yaw_accel": _finite(us.j_s2), "steer_per_yaw_accel_variance": _finite(us.variance_j),
        "error_filter_rejected": tracker.error_filter.rejected if tracker.error_filter else 0,
        "front_wheel_angle_limit": _finite(d.front_wheel_angle_limit if d else None),
        "speed": _finite(state.speed_mps if state else None),
        "pose_x": _finite(state.pos_x_m if state else None), "pose_y": _finite(state.pos_y_m if state else None),
        "pose_heading": _finite(state.heading_rad if state else None),
        "compute_time": compute_s, "ins_age": max(_finite(ins_age_s), 0.0),
        "qp_status": d.qp_status if d else "idle", "qp_iterations": d.qp_iterations if d else 0,
        "qp_stage": d.qp_stage if d else "",
        "faults": sorted(faults), "rejected_frames": rejected_frames, "rejected_paths": rejected_paths,
        "lost_frames": lost_frames, "deadline_misses": deadline_misses, "steer_request": steer_request,
        "path_seq": path_seq, "telemetry_skipped": telemetry_skipped, "solver_fallbacks": tracker.fallbacks,
        "handbacks": handbacks, "engagements": engagements,
        "monitor": monitor, "monitor_findings": monitor_findings or {},
    }
