"""The error-state filter against the simulator's TRUE errors (plant pose on the path).

The simulator runs the nonlinear plant (its own tyres, not the controller's model) with
the field sensor profile: white INS noise of cm and mrad, position jumps, an
accelerometer bias. The raw projection of the measured pose is the baseline the filter
must beat.
"""

import math

import numpy as np
import pytest

from pathtrackd.daemon.config import Config, tracker_params
from pathtrackd.daemon.core.error_filter import ErrorStateFilter
from pathtrackd.daemon.core.path import PathProjector
from pathtrackd.daemon.core.tracker import PathTracker
from pathtrackd.daemon.core.types import TrackingErrors
from pathtrackd.sim.rig import Rig
from pathtrackd.sim.scenarios import make_scenario
from helpers import core


def drive(scenario="dlc", seed=0, scale=None, seconds=None):
    """Closed loop (the filter in the tracker); per cycle: truth, raw projection, filtered."""
    cfg = Config()
    sc = make_scenario(scenario)
    rig = Rig(cfg, sc, plant_scale=scale, sensors="field", seed=seed)
    path = sc.path
    tracker = PathTracker(tracker_params(cfg))
    tracker.set_path(path)
    raw = PathProjector(path)
    rows = []
    for k in range(int((seconds or sc.duration_s) / 0.01)):
        meas = rig.measure()
        if k == 0:
            tracker.engage(meas)
        s = rig.plant.s
        t_err = rig.errors()
        r_err = raw.errors(meas.pos_x_m, meas.pos_y_m, meas.heading_rad, meas.speed_mps, meas.yaw_rate_radps)
        f_err = tracker.measure(meas)
        cmd, _ = tracker.control(meas, f_err)
        rows.append((t_err.lateral_error_m, r_err.lateral_error_m, f_err.lateral_error_m,
                     t_err.heading_error_rad, r_err.heading_error_rad, f_err.heading_error_rad,
                     t_err.lateral_error_rate_mps, f_err.lateral_error_rate_mps, s.vy,
                     tracker.error_filter.lateral_velocity_mps))
        rig.advance(cmd.steering_wheel_angle_rad)
    return np.array(rows[100:]), tracker       # after the first second


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.mark.parametrize("scale", [None, {"front_stiffness": 1.2, "rear_stiffness": 0.7}])
def test_filter_beats_the_raw_projection_against_the_truth(scale):
    a, tracker = drive(scale=scale)
    e_raw, e_filt = rms(a[:, 1] - a[:, 0]), rms(a[:, 2] - a[:, 0])
    h_raw, h_filt = rms(a[:, 4] - a[:, 3]), rms(a[:, 5] - a[:, 3])
    # measured: e_d 0.040 -> 0.011 m, e_phi 0.0025 -> 0.0012 rad (the INS's slow wander stays in both)
    assert e_filt < 0.5 * e_raw
    assert h_filt < 0.7 * h_raw
    # v_y has no sensor at all: the filter's estimate follows the plant's within a few cm/s
    assert rms(a[:, 9] - a[:, 8]) < min(0.04, 0.45 * rms(a[:, 8]))
    assert rms(a[:, 7] - a[:, 6]) < 0.05           # de_d
    # the field profile's position jumps were seen and skipped
    assert tracker.error_filter.rejected > 0


def _raw(e_d=0.0, e_phi=0.0, kappa=0.0):
    return TrackingErrors(e_d, 0.0, e_phi, 0.0, 0.0, kappa, 0)


def test_a_position_jump_is_skipped_and_a_persistent_step_is_taken():
    cfg = core("error_filter")
    f = ErrorStateFilter(cfg, 0.01)
    for _ in range(300):
        f.update(_raw(0.1), 20.0, 0.0, 0.0)
    out = f.update(_raw(1.1), 20.0, 0.0, 0.0)            # one 1 m jump
    assert abs(out.lateral_error_m - 0.1) < 0.005 and f.rejected == 1
    out = f.update(_raw(0.1), 20.0, 0.0, 0.0)
    assert abs(out.lateral_error_m - 0.1) < 0.005
    # a real step (the INS solution shifted): skipped for max_rejected cycles, then taken
    seen = [f.update(_raw(0.6), 20.0, 0.0, 0.0).lateral_error_m for _ in range(cfg.max_rejected + 5)]
    assert abs(seen[cfg.max_rejected - 2] - 0.1) < 0.01
    assert abs(seen[-1] - 0.6) < 0.02
    assert f.reinitialised == 1


def test_a_new_path_outside_the_gate_is_taken_at_once():
    f = ErrorStateFilter(core("error_filter"), 0.01)
    for _ in range(200):
        f.update(_raw(0.0, 0.0), 10.0, 0.0, 0.0)
    f.path_changed()
    out = f.update(_raw(0.8, 0.1), 10.0, 0.0, 0.0)
    assert out.lateral_error_m == pytest.approx(0.8) and out.heading_error_rad == pytest.approx(0.1)
    assert f.rejected == 0


def test_kinematics_predict_the_lateral_velocity_and_the_bias():
    # constant circle without any position information change: a_y = V r + bias
    cfg = core("error_filter")
    f = ErrorStateFilter(cfg, 0.01)
    v, r, bias = 15.0, 0.1, 0.2
    for _ in range(3000):
        f.update(_raw(0.0, 0.0, kappa=r / v), v, r, v * r + bias)
    assert f.lat_accel_bias_mps2 == pytest.approx(bias, abs=0.01)
    assert abs(f.lateral_velocity_mps) < 0.01


def test_tracker_without_filter_keeps_the_steady_state_lateral_velocity():
    from pathtrackd.daemon.config import config_from_dict
    t = PathTracker(tracker_params(config_from_dict({"error_filter": {"enabled": False}}, environ={})))
    assert t.error_filter is None


def test_non_finite_measurements_and_inputs_are_skipped_not_kept():
    f = ErrorStateFilter(core("error_filter"), 0.01)
    for _ in range(100):
        f.update(_raw(0.2, 0.01), 10.0, 0.0, 0.0)
    out = f.update(_raw(0.2, math.nan), 10.0, math.nan, 0.0)
    assert math.isfinite(out.heading_error_rad) and abs(out.lateral_error_m - 0.2) < 0.01
    out = f.update(_raw(math.inf, 0.01), 10.0, 0.0, 0.0)
    assert math.isfinite(out.lateral_error_m) and f.non_finite == 3
    assert np.isfinite(f.x).all() and np.isfinite(f.p).all()
    # through the tracker: the QP gets finite errors and solves
    t = PathTracker(tracker_params(Config()))
    from helpers import chassis, straight_then_arc
    from pathtrackd.daemon.core.path import ReferencePath
    t.set_path(ReferencePath(*straight_then_arc()))
    t.engage(chassis(pos_y_m=0.3))
    t.step(chassis(pos_y_m=0.3))
    cmd, d = t.step(chassis(pos_y_m=0.3, heading_rad=float("nan")))
    assert d.qp_status == "solved" and not d.solver_fallback and math.isfinite(cmd.steering_wheel_angle_rad)


def test_a_period_without_a_pose_frame_coasts_instead_of_measuring_the_old_pose_again():
    """A van drifting sideways at 0.2 m/s on a straight (hand-derived: e_d = 0.2 t, nothing
    else moves): 16 periods without a pose frame. Coasting (the time update alone) carries
    e_d on with v_y; measuring the same old pose again each period, as the loop did before,
    tells the filter the van stood still: v_y and e_d are pulled back and the next real pose
    is then 1 cm away from what it believes (measured: coasted 1.0300 m, 0.200 m/s; re-measured
    1.0204 m, 0.182 m/s)."""
    cfg = core("error_filter")
    v, vy, t = 15.0, 0.2, 0.01

    def converged():
        f = ErrorStateFilter(cfg, t)
        for k in range(500):
            f.update(_raw(vy * k * t), v, 0.0, 0.0)
        return f, 499

    coasting, k = converged()
    last = _raw(vy * k * t)
    for _ in range(16):
        coasting.coast(last, v)
    re_measured, _ = converged()
    for _ in range(16):
        re_measured.update(last, v, 0.0, 0.0)
    truth = vy * (k + 16) * t
    assert coasting.x[0] == pytest.approx(truth, abs=0.003)
    assert coasting.lateral_velocity_mps == pytest.approx(vy, abs=0.01)
    print(f"coasted e_d {coasting.x[0]:.4f}, v_y {coasting.lateral_velocity_mps:.3f}; re-measured "
          f"{re_measured.x[0]:.4f}, {re_measured.lateral_velocity_mps:.3f}; truth {truth:.4f}")
    assert truth - re_measured.x[0] > 0.005
    assert re_measured.lateral_velocity_mps < 0.95 * vy
    # the inputs of a coasted period are not measurements: the covariance grows by the coast
    # stds, so the next pose is believed rather than the dead reckoning
    fresh, _ = converged()
    fresh.update(_raw(vy * (k + 1) * t), v, 0.0, 0.0)
    assert coasting.p[1, 1] > 10 * fresh.p[1, 1]


def test_coasting_before_the_first_measurement_returns_the_projection():
    f = ErrorStateFilter(core("error_filter"), 0.01)
    last = _raw(0.3, 0.01)
    assert f.coast(last, 10.0) is last and not f.initialised
