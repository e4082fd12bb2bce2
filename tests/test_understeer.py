"""The tyre learner (K_us and J) on hand-made samples.

delta - L r / V = K_us a_y + J r' + delta_0 is built here from a chosen K_us, J and offset
with independent a_y(t) and r(t) (r' analytic), so the expected answer is known exactly;
the closed-loop check on the nonlinear plant is in tests/test_robustness.py.
"""

import math

import numpy as np
import pytest
from scipy.signal import butter

from pathtrackd.daemon.config import EstimatorConfig
from pathtrackd.daemon.core.model import LateralParams
from pathtrackd.daemon.core.understeer import UndersteerEstimator, butterworth2
from helpers import chassis, core

VEH = core("vehicle")
L = VEH.wheelbase_m
RATIO = VEH.steering_ratio
T = 0.01
PRIOR_K, PRIOR_J = 0.0025, 0.008


def learner(**cfg):
    return UndersteerEstimator(core("estimator", **cfg), PRIOR_K, PRIOR_J, L, RATIO, T)


def sample(k_us, j, a_y, r, r_dot, v=15.0, offset=0.0, noise=0.0, rng=None, a_x=0.0):
    delta = L * r / v + k_us * a_y + j * r_dot + offset + (noise * rng.standard_normal() if noise else 0.0)
    return chassis(speed_mps=v, yaw_rate_radps=r, lat_accel_mps2=a_y, steering_wheel_angle_rad=delta * RATIO,
                   long_accel_mps2=a_x)


def manoeuvres(k_us, j, seconds, offset=0.0, noise=0.0, seed=1, v=15.0):
    """Weaving and cornering: a_y and r independent sums of sines (r' analytic)."""
    rng = np.random.default_rng(seed)
    for k in range(int(seconds / T)):
        t = k * T
        a_y = 2.0 * math.sin(0.4 * t) + 0.8 * math.sin(1.3 * t + 0.5)
        r = 0.15 * math.sin(0.4 * t) + 0.06 * math.sin(2.1 * t)
        r_dot = 0.06 * math.cos(0.4 * t) + 0.126 * math.cos(2.1 * t)
        yield sample(k_us, j, a_y, r, r_dot, v, offset, noise, rng)


def test_butterworth_matches_scipy():
    for fc in (0.5, 2.0, 10.0):
        b, a = butter(2, fc / (0.5 / T))
        mine = butterworth2(fc, T)
        assert mine == pytest.approx((b[0], b[1], b[2], a[1], a[2]), rel=1e-12)


def test_recovers_gradient_yaw_term_and_offset_from_transients():
    est = learner()
    for s in manoeuvres(0.0011, 0.0125, 60.0, offset=0.004, noise=5e-4):
        est.update(s)
    assert est.k_us == pytest.approx(0.0011, abs=1e-4)
    assert est.j_s2 == pytest.approx(0.0125, rel=0.05)
    assert est.offset_rad == pytest.approx(0.004, abs=3e-4)
    assert est.confident


def test_a_straight_road_teaches_nothing():
    est = learner()
    rng = np.random.default_rng(3)
    for _ in range(3000):              # sensor noise only: |a_y| and |r'| below the excitation gates
        est.update(sample(0.0, 0.0, 0.1 * rng.standard_normal(), 0.003 * rng.standard_normal(), 0.0,
                          noise=0.002, rng=rng))
    assert est.updates == 0 and est.k_us == PRIOR_K and est.j_s2 == PRIOR_J and not est.confident


def test_needs_speed_linear_tyres_little_a_x_and_settled_filters():
    est = learner()
    for _ in range(500):
        est.update(sample(0.001, 0.01, 2.0, 0.13, 0.0, v=3.0))          # too slow
        est.update(sample(0.001, 0.01, 6.0, 0.4, 0.0))                  # beyond the linear range
        est.update(sample(0.001, 0.01, 2.0, 0.13, 0.0, a_x=2.0))        # accelerating
    assert est.updates == 0
    settle = EstimatorConfig().understeer_settle_samples
    for _ in range(settle):
        est.update(sample(0.001, 0.01, 2.0, 0.13, 0.0))
    assert est.updates == 0                         # the filters settle first
    est.update(sample(0.001, 0.01, 2.0, 0.13, 0.0))
    assert est.updates == 1


def test_clamped_to_the_ranges_and_reset_on_non_finite():
    est = learner(understeer_range_radpmps2=0.002)
    for s in manoeuvres(0.02, PRIOR_J, 30.0):
        est.update(s)
    assert est.k_us == pytest.approx(PRIOR_K + 0.002)
    est = learner()
    for s in manoeuvres(PRIOR_K, 0.2, 30.0):
        est.update(s)
    assert est.j_s2 == pytest.approx(3.0 * PRIOR_J)
    est = learner()
    for s in manoeuvres(PRIOR_K, 0.0001, 30.0):
        est.update(s)
    assert est.j_s2 == pytest.approx(PRIOR_J / 3.0)
    est._rls(math.nan, (1.0, 0.0, 1.0))
    assert est.k_us == PRIOR_K and est.j_s2 == PRIOR_J and not est.confident


def test_restore_is_clamped_and_floored():
    est = learner(understeer_range_radpmps2=0.002)
    est.restore(0.5, 0.0, floor=1e-8, j_s2=1.0, variance_j=0.0, floor_j=1e-6)
    assert est.k_us == pytest.approx(PRIOR_K + 0.002) and est.variance == pytest.approx(1e-8)
    assert est.j_s2 == pytest.approx(3.0 * PRIOR_J) and est.variance_j == pytest.approx(1e-6)
    est.restore(0.001, 1.0, floor=1e-8)             # an older state file: no J, J back to its prior
    assert est.variance == pytest.approx(EstimatorConfig().understeer_initial_std_radpmps2 ** 2)
    assert est.j_s2 == PRIOR_J
    assert est.variance_j == pytest.approx(EstimatorConfig().steer_per_yaw_accel_initial_std_s2 ** 2)
    est.restore(PRIOR_K, 0.0, j_s2=PRIOR_J, variance_j=0.0)  # without floors: the config's restore floors
    assert est.variance == pytest.approx(EstimatorConfig().understeer_restore_std_radpmps2 ** 2)
    assert est.variance_j == pytest.approx(EstimatorConfig().steer_per_yaw_accel_restore_std_s2 ** 2)


def test_steer_per_yaw_accel_hand_derived():
    p = LateralParams(4000.0, 1.2, 2.3, 100000.0, 150000.0)
    assert p.steer_per_yaw_accel_s2() == pytest.approx(4000.0 / 3.5 * (1e-5 + 1.0 / 150000.0), rel=1e-12)


def test_model_with_learned_tyres_has_that_gradient_and_yaw_term():
    p = LateralParams.from_vehicle(VEH)
    for k, j in ((-0.001, 0.006), (0.0, 0.008), (0.0015, 0.01), (0.004, 0.012)):
        q = p.with_learned_tyres(k, j, 4030.0)
        assert q.understeer_gradient(4030.0) == pytest.approx(k, abs=1e-12)
        assert q.steer_per_yaw_accel_s2() == pytest.approx(j, rel=1e-12)
    # a soft front: K_us and J both up, only the front axle's stiffness falls
    base_k, base_j = p.understeer_gradient(4030.0), p.steer_per_yaw_accel_s2()
    soft = p.with_learned_tyres(4030.0 / L * (p.lr_m / (0.6 * p.caf_npr) - p.lf_m / p.car_npr),
                                p.yaw_inertia_kgm2 / L * (1 / (0.6 * p.caf_npr) + 1 / p.car_npr), 4030.0)
    assert soft.understeer_gradient(4030.0) > base_k and soft.steer_per_yaw_accel_s2() > base_j
    assert soft.caf_npr == pytest.approx(0.6 * p.caf_npr) and soft.car_npr == pytest.approx(p.car_npr)
    # beyond what an axle can give, each is held within [1/3, 3] x the configured stiffness
    q = p.with_learned_tyres(-0.5, 0.001, 4030.0)
    assert q.caf_npr == pytest.approx(3.0 * p.caf_npr) or q.car_npr == pytest.approx(p.car_npr / 3.0)
    assert p.with_learned_tyres(0.0, 10.0, 4030.0).caf_npr == pytest.approx(p.caf_npr / 3.0)


def test_yaw_inertia_for_mass_keeps_mass_over_inertia():
    p = LateralParams.from_vehicle(VEH)
    q = p.with_yaw_inertia_for_mass(4030.0 / 3030.0)
    assert q.yaw_inertia_kgm2 / 4030.0 == pytest.approx(p.yaw_inertia_kgm2 / 3030.0)
    assert (q.caf_npr, q.car_npr, q.lf_m, q.lr_m) == (p.caf_npr, p.car_npr, p.lf_m, p.lr_m)


def test_model_weights_go_from_0_at_the_prior_to_1_at_the_confidence_bound():
    est = learner()
    c = EstimatorConfig()
    v0, vc = c.understeer_initial_std_radpmps2 ** 2, c.understeer_confident_std_radpmps2 ** 2
    w0, wc = c.steer_per_yaw_accel_initial_std_s2 ** 2, c.steer_per_yaw_accel_confident_std_s2 ** 2
    assert est.model_weights == (0.0, 0.0) and not est.confident
    # a quarter of the way down in K_us, three quarters in J (variances linear in between)
    est.restore(PRIOR_K, v0 - 0.25 * (v0 - vc), 0.0, PRIOR_J, w0 - 0.75 * (w0 - wc), 0.0)
    assert est.model_weights == pytest.approx((0.25, 0.75), abs=1e-12) and not est.confident
    est.restore(PRIOR_K, vc, 0.0, PRIOR_J, 0.5 * wc, 0.0)
    assert est.model_weights == (1.0, 1.0) and est.confident
    # learning from data: the weights rise as the variances fall, and reach 1 with confidence
    est = learner()
    weights = []
    for s in manoeuvres(0.004, 0.011, 40.0):
        est.update(s)
        weights.append(est.model_weights)
    k_w = [w[0] for w in weights]
    assert all(b >= a - 1e-3 for a, b in zip(k_w, k_w[1:]))    # the forgetting may give back a little
    assert 0.0 < k_w[len(k_w) // 20] < 1.0 and weights[-1] == (1.0, 1.0) and est.confident
