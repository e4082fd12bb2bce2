"""The understeer-gradient learner on hand-made steady-cornering samples.

delta - L r / V = K_us a_y + delta_0 is built here from a chosen K_us and offset, so the
expected answer is known exactly; the closed-loop check on the nonlinear plant is in
tests/test_robustness.py.
"""

import math

import numpy as np
import pytest

from pathtrackd.daemon.config import EstimatorConfig
from pathtrackd.daemon.core.model import LateralParams
from pathtrackd.daemon.core.understeer import UndersteerEstimator
from helpers import chassis, core

VEH = core("vehicle")
L = VEH.wheelbase_m
RATIO = VEH.steering_ratio


def learner(**cfg):
    return UndersteerEstimator(core("estimator", **cfg), 0.0025, L, RATIO, 0.01)


def corner(k_us, a_y, v=15.0, offset=0.0, noise=0.0, rng=None, sw_rate=0.0):
    r = a_y / v
    delta = L * r / v + k_us * a_y + offset + (noise * rng.standard_normal() if noise else 0.0)
    return chassis(speed_mps=v, yaw_rate_radps=r, lat_accel_mps2=a_y, steering_wheel_angle_rad=delta * RATIO,
                   steering_wheel_rate_radps=sw_rate)


def test_recovers_gradient_and_offset_from_steady_corners():
    est = learner()
    rng = np.random.default_rng(1)
    for a_y in (2.0, -1.5, 0.0, 3.0, -2.5, 0.0):
        for _ in range(600):
            est.update(corner(0.0011, a_y, offset=0.004, noise=5e-4, rng=rng))
    assert est.k_us == pytest.approx(0.0011, abs=1e-4)
    assert est.offset_rad == pytest.approx(0.004, abs=3e-4)
    assert est.confident


def test_a_moving_steering_wheel_is_not_steady():
    est = learner()
    sw = 0.0
    for k in range(2000):
        sw += 0.01                                  # 1 rad/s at the wheel: a transient, never steady
        s = corner(0.0011, 2.0)
        est.update(s.__class__(**{**{f: getattr(s, f) for f in s.__slots__}, "steering_wheel_angle_rad": sw}))
    assert est.updates == 0 and est.k_us == 0.0025 and not est.confident


def test_needs_speed_and_linear_tyres_and_the_steady_window():
    est = learner()
    for _ in range(500):
        est.update(corner(0.001, 2.0, v=3.0))       # too slow
        est.update(corner(0.001, 6.0))              # beyond the linear range (window restarts)
    assert est.updates == 0
    for _ in range(EstimatorConfig().understeer_steady_samples):
        est.update(corner(0.001, 2.0))
    assert est.updates == 0                         # the window is full only after N + 1 samples
    est.update(corner(0.001, 2.0))
    assert est.updates == 1


def test_clamped_to_the_range_and_reset_on_non_finite():
    est = learner(understeer_range_radpmps2=0.002)
    for a_y in (2.0, 0.0, -2.0) * 3:
        for _ in range(300):
            est.update(corner(0.02, a_y))
    assert est.k_us == pytest.approx(0.0045)
    est._rls(math.nan, 1.0)
    assert est.k_us == 0.0025 and not est.confident


def test_restore_is_clamped_and_floored():
    est = learner(understeer_range_radpmps2=0.002)
    est.restore(0.5, 0.0, floor=1e-8)
    assert est.k_us == pytest.approx(0.0045) and est.variance == pytest.approx(1e-8)
    est.restore(0.001, 1.0, floor=1e-8)
    assert est.variance == pytest.approx(EstimatorConfig().understeer_initial_std_radpmps2 ** 2)


def test_model_with_learned_gradient_has_that_gradient():
    p = LateralParams.from_vehicle(VEH)
    for k in (-0.001, 0.0, 0.0015, 0.004):
        assert p.with_understeer(k, 4030.0).understeer_gradient(4030.0) == pytest.approx(k, abs=1e-12)
    # beyond what a rear axle can give, it is held within [1/3, 3] x the configured stiffness
    assert p.with_understeer(-0.5, 4030.0).car_npr == pytest.approx(p.car_npr / 3.0)
    assert p.with_understeer(0.5, 4030.0).car_npr == pytest.approx(3.0 * p.car_npr)
