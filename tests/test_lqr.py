"""LQR baseline against scipy's Riccati solver."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from pathtrackd.daemon.config import Config
from pathtrackd.daemon.core.lqr import LqrController, lqr_gain, solve_dare
from pathtrackd.daemon.core.model import ErrorModel, LateralParams
from pathtrackd.daemon.core.types import Bounds
from helpers import core

CFG = Config()
PARAMS = LateralParams.from_vehicle(CFG.vehicle)


@pytest.mark.parametrize("speed", [1.0, 5.56, 13.89, 30.0])
def test_gain_equals_scipy(speed):
    ctrl = LqrController(PARAMS, core("mpc"), 0.01)
    m = ErrorModel(PARAMS, 0.01).build(3030.0, speed)
    # the weights at this speed, written out: q_wheel_angle x (max(V, V_min) / V_q)^2 (R is not scheduled by default)
    assert core("mpc").r_schedule_speed_mps == 0.0
    v = max(speed, core("mpc").q_wheel_angle_min_speed_mps)
    q = np.diag([core("mpc").q_lateral_error, 0.0, core("mpc").q_heading_error, 0.0,
                 core("mpc").q_wheel_angle * (v / core("mpc").q_wheel_angle_speed_mps) ** 2])
    r = np.array([[core("mpc").r_wheel_angle_increment]])
    x = solve_discrete_are(m.ak, m.bk[:, None], q, r)
    k_ref = np.linalg.solve(r + m.bk[None, :] @ x @ m.bk[:, None], m.bk[None, :] @ x @ m.ak)
    np.testing.assert_allclose(solve_dare(m.ak, m.bk[:, None], q, r), x, rtol=1e-8)
    np.testing.assert_allclose(ctrl.gain(3030.0, speed), k_ref, rtol=1e-8, atol=1e-12)
    # closed loop is stable
    assert np.abs(np.linalg.eigvals(m.ak - np.outer(m.bk, k_ref))).max() < 1.0


def test_solve_clips_to_rate_and_angle():
    ctrl = LqrController(PARAMS, core("mpc"), 0.01)
    m = ErrorModel(PARAMS, 0.01).build(3030.0, 10.0)
    big = np.array([5.0, 0.0, 0.5, 0.0, 0.0])
    res = ctrl.solve(big, m, np.zeros(41), Bounds(-0.3, 0.3, 0.002))
    assert abs(res.du) == pytest.approx(0.002)
    res = ctrl.solve(np.array([5.0, 0, 0.5, 0, 0.299]), m, np.zeros(41), Bounds(-0.3, 0.3, 0.002))
    assert 0.299 + res.du <= 0.3 + 1e-15


def test_lqr_gain_scalar_hand_case():
    # x+ = x + u, q = 1, r = 1: X^2 - X - 1 = 0 -> X = golden ratio, K = X / (1 + X)
    k = lqr_gain(np.array([[1.0]]), np.array([[1.0]]), np.eye(1), np.eye(1))
    phi = (1 + 5 ** 0.5) / 2
    assert k[0, 0] == pytest.approx(phi / (1 + phi), rel=1e-12)


def test_the_lqr_keeps_its_weight_falling_with_v2_below_the_mpcs_floor():
    """The tracker's LQR (control.controller = 'lqr') at 5 m/s: the gain of scipy's DARE with
    q_wheel_angle x (V / V_q)^2, not held at the MPC's floor (which took its roundabout from
    0.059 to 0.099 m); the MPC's own weight is floored (checked in test_mpc)."""
    from pathtrackd.daemon.config import config_from_dict, tracker_params
    from pathtrackd.daemon.core.tracker import PathTracker, lqr_weights
    cfg = tracker_params(config_from_dict({"control": {"controller": "lqr"}}, environ={}))
    assert cfg.mpc.q_wheel_angle_min_speed_mps > 5.0            # the MPC's floor lies above this speed
    tracker = PathTracker(cfg)
    w, speed, mass = lqr_weights(cfg), 5.0, cfg.control.nominal_mass_kg
    m = ErrorModel(tracker.params, 0.01).build(mass, speed)
    q = np.diag([w.q_lateral_error, w.q_lateral_error_rate, w.q_heading_error, w.q_heading_error_rate,
                 w.q_wheel_angle * (speed / w.q_wheel_angle_speed_mps) ** 2])
    r = np.array([[w.r_wheel_angle_increment]])
    x = solve_discrete_are(m.ak, m.bk[:, None], q, r)
    k_ref = np.linalg.solve(r + m.bk[None, :] @ x @ m.bk[:, None], m.bk[None, :] @ x @ m.ak)
    np.testing.assert_allclose(tracker.controller.gain(mass, speed), k_ref, rtol=1e-8, atol=1e-12)
