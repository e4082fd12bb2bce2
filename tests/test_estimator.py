"""Mass estimator (MFFRLS) and the plain-RLS baseline on synthetic longitudinal data."""

import dataclasses

import numpy as np
import pytest

from pathtrackd.daemon.config import EstimatorConfig, tracker_params
from pathtrackd.daemon.core.estimator import MassEstimator
from helpers import chassis, longitudinal_drive, core

VEH = core("vehicle")
PRIOR = 3030.0


def run(mass, method="mffrls", **drive):
    est = MassEstimator(VEH, core("estimator", method=method), PRIOR)
    trace = np.array([(est.update(s), est.mass_kg)[1] for s in longitudinal_drive(VEH, mass, **drive)])
    return est, np.abs(trace / mass - 1.0)


@pytest.mark.parametrize("load", [0.0, 500.0, 1000.0])
def test_converges_within_one_percent_with_gaussian_noise(load):
    _, err = run(PRIOR + load, seconds=20.0, seed=int(load))
    assert err[1500:].max() < 0.01          # within 1 % from 15 s on
    assert err[-1] < 0.005


def test_rotating_inertia_is_not_mistaken_for_mass():
    # an estimator that ignores rotating inertia converges to m + m_rot (2.4 % high)
    naive_vehicle = dataclasses.replace(VEH, wheel_inertia_total_kgm2=0.0, motor_inertia_kgm2=0.0)
    est = MassEstimator(naive_vehicle, core("estimator"), PRIOR)
    for s in longitudinal_drive(VEH, 4030.0, seconds=20.0, accel_noise=0.0, torque_noise_nm=0.0):
        est.update(s)
    assert est.mass_kg / 4030.0 - 1.0 > 0.015
    _, err = run(4030.0, accel_noise=0.0, torque_noise_nm=0.0)
    assert err[-1] < 1e-3


def test_outliers_mffrls_within_two_percent_rls_not():
    worst_m, worst_r = 0.0, 0.0
    for seed in range(3):
        _, err_m = run(4030.0, "mffrls", seed=seed, outlier_fraction=0.05)
        _, err_r = run(4030.0, "rls", seed=seed, outlier_fraction=0.05)
        worst_m, worst_r = max(worst_m, err_m[1000:].max()), max(worst_r, err_r[1000:].max())
    assert worst_m < 0.02
    assert worst_r > 0.02


@pytest.mark.parametrize("sample", [
    chassis(speed_mps=10.0, long_accel_mps2=-3.0, motor_torque_nm=0.0, brake_active=True),
    chassis(speed_mps=10.0, long_accel_mps2=2.0, motor_torque_nm=400.0, brake_active=True),   # brake + torque
    chassis(speed_mps=0.0, long_accel_mps2=0.5, motor_torque_nm=300.0),                      # standing
    chassis(speed_mps=10.0, long_accel_mps2=2.0, motor_torque_nm=400.0, gear_ratio=0.0),     # neutral
    chassis(speed_mps=10.0, long_accel_mps2=2.0, motor_torque_nm=400.0, steering_wheel_angle_rad=3.0),
    chassis(speed_mps=10.0, long_accel_mps2=-0.5, motor_torque_nm=30.0),                     # coasting
    chassis(speed_mps=10.0, long_accel_mps2=float("nan"), motor_torque_nm=400.0),
    chassis(speed_mps=10.0, long_accel_mps2=2.0, motor_torque_nm=400.0, lat_accel_mps2=1.5),    # cornering
    chassis(speed_mps=10.0, long_accel_mps2=2.0, motor_torque_nm=400.0, yaw_rate_radps=0.2),
])
def test_does_not_move_without_valid_excitation(sample):
    est = MassEstimator(VEH, core("estimator"), PRIOR)
    for _ in range(1000):
        assert est.update(sample) is False
    assert est.mass_kg == PRIOR and est.updates == 0
    assert est.variance_kg2 == pytest.approx(core("estimator").initial_variance_kg2)


def test_variance_bounded_over_ten_minutes_without_excitation():
    est, _ = run(4030.0, seconds=15.0)
    var_converged = est.variance_kg2
    assert var_converged < 0.01 * core("estimator").initial_variance_kg2
    cruise = chassis(speed_mps=15.0, long_accel_mps2=0.0, motor_torque_nm=60.0)   # a_x + g f = 0.1 < 0.3
    for _ in range(60000):                                                      # 10 min at 100 Hz
        est.update(cruise)
    assert est.variance_kg2 == var_converged
    # even with gating defeated (weak excitation admitted), forgetting cannot wind P up past the prior
    loose = MassEstimator(VEH, EstimatorConfig(min_excitation_mps2=0.0), PRIOR)
    for _ in range(60000):
        loose.update(cruise)
        assert loose.variance_kg2 <= core("estimator").initial_variance_kg2
    assert np.isfinite(loose.mass_kg)


def test_clamped_to_physical_range_and_restore():
    est = MassEstimator(VEH, core("estimator"), PRIOR)
    huge = chassis(speed_mps=10.0, long_accel_mps2=0.4, motor_torque_nm=2900.0)   # implies ~14 t
    for _ in range(3000):
        est.update(huge)
    assert est.mass_kg == VEH.mass_max_kg
    est.restore(1.0e6, -5.0)
    assert est.mass_kg == VEH.mass_max_kg and est.variance_kg2 == core("estimator").restore_variance_kg2
    est.restore(3500.0, 1e12)
    assert est.mass_kg == 3500.0 and est.variance_kg2 == core("estimator").initial_variance_kg2


def test_a_lone_spike_at_constant_speed_never_enters():
    """Cruising (not excited) with one accelerometer or torque spike in every 20 samples:
    each spike is excited alone, shorter than min_excited_samples, so nothing moves."""
    est = MassEstimator(VEH, core("estimator"), PRIOR)
    cruise = chassis(speed_mps=15.0, long_accel_mps2=0.0, motor_torque_nm=60.0)
    spike = chassis(speed_mps=15.0, long_accel_mps2=2.5, motor_torque_nm=60.0)
    for k in range(5000):
        est.update(spike if k % 20 == 0 else cruise)
    assert est.updates == 0 and est.mass_kg == PRIOR
    # without the persistence condition the same spikes do move it
    loose = MassEstimator(VEH, core("estimator", min_excited_samples=1), PRIOR)
    for k in range(5000):
        loose.update(spike if k % 20 == 0 else cruise)
    assert abs(loose.mass_kg - PRIOR) > 0.05 * PRIOR


def test_one_sample_moves_the_estimate_by_at_most_max_step():
    cfg = core("estimator")
    est = MassEstimator(VEH, cfg, PRIOR)
    before = []
    for s in longitudinal_drive(VEH, 4400.0, seconds=3.0, accel_noise=0.0, torque_noise_nm=0.0):
        before.append(est.mass_kg)
        est.update(s)
    steps = np.abs(np.diff(before))
    assert steps.max() == pytest.approx(cfg.max_step_kg)     # the bound binds at the start ...
    assert est.mass_kg == pytest.approx(4400.0, rel=0.01)     # ... and it still converges


def test_confidence_and_the_mass_the_tracker_uses():
    from pathtrackd.daemon.config import config_from_dict
    from pathtrackd.daemon.core.tracker import PathTracker
    # the paper's estimator: the drive below is not one that separates mass and road load
    t = PathTracker(tracker_params(config_from_dict({"estimator": {"method": "mffrls"}}, environ={})))
    assert not t.estimator.confident and t.mass_used_kg == t.cfg.control.nominal_mass_kg
    for s in longitudinal_drive(VEH, 4030.0, seconds=0.15):
        t.observe(s)
    assert t.estimator.mass_kg != PRIOR and not t.estimator.confident
    assert t.mass_used_kg == t.cfg.control.nominal_mass_kg and not t.mass_from_estimate
    for s in longitudinal_drive(VEH, 4030.0, seconds=3.0):
        t.observe(s)
    assert t.estimator.confident and t.mass_from_estimate
    assert t.mass_used_kg == t.estimator.mass_kg == pytest.approx(4030.0, rel=0.02)
    # the baselines keep the nominal mass whatever the estimate
    mpc = PathTracker(tracker_params(config_from_dict({"control": {"controller": "mpc"},
                                                       "estimator": {"method": "mffrls"}}, environ={})))
    for s in longitudinal_drive(VEH, 4030.0, seconds=3.0):
        mpc.observe(s)
    assert mpc.estimator.confident and mpc.mass_used_kg == mpc.cfg.control.nominal_mass_kg


@pytest.mark.parametrize("grade_pct", [-4.0, 4.0])
def test_the_grade_from_the_ins_pitch_leaves_the_mass_alone(grade_pct):
    """Issue 22: the accelerometer reads dV/dt + g sin(grade); the rotating parts take only
    m_rot dV/dt. With the INS pitch the grade's effect on the mass is nil (the drive written
    out by hand, tests/helpers.py); ignoring the pitch it is m_rot g sin(grade) / force."""
    veh = core("vehicle")

    def error(**kw):
        est = MassEstimator(veh, core("estimator"), 3030.0)
        for s in longitudinal_drive(veh, 4030.0, seed=3, **kw):
            est.update(s)
        return est.mass_kg / 4030.0 - 1.0
    level = error()
    with_pitch = error(grade_pct=grade_pct)
    without = error(grade_pct=grade_pct, report_pitch=False)
    assert abs(with_pitch - level) < 0.001                        # 0.1 % (the target: 0.3 %): no trace of it
    assert abs(without - level) > 0.002                           # it did before: about m_rot g 0.04 / force


# --- mass and road load together (method "joint", issue 22) -------------------------------

def joint(**overrides):
    from pathtrackd.daemon.core.estimator import make_mass_estimator
    return make_mass_estimator(VEH, core("estimator", method="joint", **overrides), PRIOR)


def feed(est, samples):
    return np.array([(est.update(s), est.mass_kg)[1] for s in samples])


def road_load(mass_kg, rolling):
    return mass_kg * 9.80665 * rolling


@pytest.mark.parametrize("factor", [0.5, 2.0])
@pytest.mark.parametrize("load", [0.0, 1000.0])
def test_joint_finds_the_mass_under_a_road_load_the_config_does_not_know(factor, load):
    """The truth's rolling resistance is the file's x0.5 or x2 (tests/helpers.py writes the
    drive out by hand). The paper's estimator takes the file's and is off by the unknown road
    load over phi; the joint one finds the mass within 1 % and the road load within 20 % (the
    issue's target; 12-14 % here at x0.5, where it is 150-200 N)."""
    f = VEH.rolling_resistance * factor
    mass = PRIOR + load
    est = joint()
    trace = feed(est, longitudinal_drive(VEH, mass, seconds=30.0, seed=2, rolling_resistance=f))
    assert abs(trace[-1] / mass - 1.0) < 0.01
    assert est.road_load_n == pytest.approx(road_load(mass, f), rel=0.20) and est.road_load_confident
    assert est.confident
    paper = MassEstimator(VEH, core("estimator", method="mffrls"), PRIOR)
    feed(paper, longitudinal_drive(VEH, mass, seconds=30.0, seed=2, rolling_resistance=f))
    assert abs(paper.mass_kg / mass - 1.0) > 0.02          # twice the joint bound, at 1.5-2.5 m/s^2


def test_joint_at_one_acceleration_keeps_the_prior_line_and_says_it_does_not_know():
    """A constant 1.5 m/s^2 pull pins only m phi + dF: the mass's marginal variance tends to
    the prior's conditioned on that line, Pm Pf / (Pm phi^2 + Pf) (hand-derived), far from
    confident, and the estimate stays near the prior (the truth here) instead of sliding down
    the line on the accelerometer's noise (fed sample by sample it ran 8 % low in 6 s)."""
    cfg = core("estimator", method="joint")
    est = joint()
    phi = 1.5 + 9.80665 * VEH.rolling_resistance
    trace = feed(est, longitudinal_drive(VEH, PRIOR, seconds=20.0, seed=4, accel=1.5, accel_noise=0.05))
    pm, pf = cfg.initial_variance_kg2, cfg.road_load_initial_std_n ** 2
    assert est.variance_kg2 == pytest.approx(pm * pf / (pm * phi ** 2 + pf), rel=0.05)
    assert not est.confident
    assert np.abs(trace / PRIOR - 1.0).max() < 0.02 and abs(trace[-1] / PRIOR - 1.0) < 0.005


def test_a_regenerating_sample_carries_the_driveline_losses_on_the_wheels_side():
    """Hand-derived: with the motor regenerating (T < 0, no brake) the wheels carry T G / (eta r),
    not T G eta / r (19 % less at eta 0.9); the joint estimator takes the sample, the paper's does not."""
    v, gear, torque, speed, a = VEH, 9.5, -150.0, 10.0, -0.3
    s = chassis(speed_mps=speed, long_accel_mps2=a, motor_torque_nm=torque, gear_ratio=gear)
    m_rot = (v.wheel_inertia_total_kgm2 + v.motor_inertia_kgm2 * gear ** 2) / v.wheel_radius_m ** 2
    drag = 0.5 * v.drag_coefficient * v.frontal_area_m2 * v.air_density_kgpm3 * speed ** 2
    y, phi = MassEstimator(VEH, core("estimator"), PRIOR).regression_sample(s)
    assert y == pytest.approx(torque * gear / (v.driveline_efficiency * v.wheel_radius_m) - drag - m_rot * a, rel=1e-12)
    assert phi == pytest.approx(a + 9.80665 * v.rolling_resistance, rel=1e-12)
    assert joint().excited(s) and not MassEstimator(VEH, core("estimator"), PRIOR).excited(s)
    assert not joint().excited(dataclasses.replace(s, brake_active=True))      # blended with the service brake: no


def test_joint_downhill_learns_from_the_regenerating_cruise_before_the_first_pull():
    """Issue 22: -4 %, the road load the file's x2, 4030 kg. An electric van holds its speed
    down the hill on regeneration for 3 s, then pulls at 0.8 m/s^2. The cruise's samples pin one
    line of (m, dF), the pull's another: the mass is within 2 % 3 s into the pull (measured
    1.1-1.25 s over 5 seeds). Without the regenerating samples (the gate before this change) one steady pull
    cannot tell mass from road load: still more than 2 % off after 6 s of it."""
    f = 2.0 * VEH.rolling_resistance

    def drive():
        return longitudinal_drive(VEH, 4030.0, seconds=9.0, seed=5, grade_pct=-4.0, rolling_resistance=f,
                                  speed_mps=5.0, accel=lambda t: 0.0 if t < 3.0 else 0.8)
    samples = list(drive())
    assert all(s.motor_torque_nm < 0.0 for s in samples[:300])                # the cruise regenerates
    err = np.abs(feed(joint(), samples) / 4030.0 - 1.0)
    assert err[600:].max() < 0.02                                             # from 3 s into the pull on
    pulling_only = joint()
    trace = feed(pulling_only, [s for s in samples if s.motor_torque_nm >= 0.0])
    assert abs(trace[-1] / 4030.0 - 1.0) > 0.02


def test_joint_weighs_a_residual_by_what_it_knows_yet():
    """Huber's threshold is widened by the prediction's own std: 345 N off the prior line (a
    downhill cruise's unknown road load) is full weight while theta is the prior's (std of m phi +
    dF there about 400 N), and down-weighted the same 345 N off once the estimate has converged
    (the bare 150 N threshold: 0.43)."""
    def cruise_samples(est, off_n, mass_kg, extra_n):
        a = -0.2
        probe = chassis(speed_mps=5.0, long_accel_mps2=a, motor_torque_nm=0.0, gear_ratio=9.5)
        y0, phi = est.regression_sample(probe)
        torque = (mass_kg * phi + extra_n + off_n - y0) * VEH.wheel_radius_m / (9.5 * VEH.driveline_efficiency)
        assert torque > 0.0
        return [dataclasses.replace(probe, motor_torque_nm=torque)] * 40

    fresh = joint()
    feed(fresh, cruise_samples(fresh, 345.0, PRIOR, 0.0))
    assert fresh.last_weight == 1.0
    learned = joint()
    feed(learned, longitudinal_drive(VEH, PRIOR, seconds=30.0, seed=1, accel_noise=0.01, torque_noise_nm=0.5))
    feed(learned, [chassis(speed_mps=5.0, brake_active=True)] * 5)           # a gap: the filters restart
    feed(learned, cruise_samples(learned, 345.0, learned.mass_kg, learned.road_load_extra_n))
    assert learned.updates > 0 and learned.last_weight < 0.6


def test_joint_with_gross_outliers_stays_within_two_percent():
    f = 2.0 * VEH.rolling_resistance
    worst = 0.0
    for seed in range(3):
        est = joint()
        trace = feed(est, longitudinal_drive(VEH, 4030.0, seconds=30.0, seed=seed, outlier_fraction=0.05,
                                             rolling_resistance=f))
        worst = max(worst, np.abs(trace[2000:] / 4030.0 - 1.0).max())
    assert worst < 0.02


def test_joint_restore_reset_and_the_gate():
    est = joint()
    feed(est, longitudinal_drive(VEH, 4030.0, seconds=30.0, rolling_resistance=0.02))
    assert est.road_load_extra_n > 100.0
    est.restore(4000.0, 0.0)                   # the state file: the mass with its floor, the road load from its prior
    assert est.mass_kg == 4000.0 and est.variance_kg2 == pytest.approx(core("estimator").restore_variance_kg2)
    assert est.road_load_extra_n == 0.0 and not est.road_load_confident
    est.reset()
    assert est.mass_kg == PRIOR and est.variance_kg2 == pytest.approx(core("estimator").initial_variance_kg2)
    braking = chassis(speed_mps=10.0, long_accel_mps2=-3.0, motor_torque_nm=0.0, brake_active=True)
    coasting = chassis(speed_mps=10.0, long_accel_mps2=-0.3, motor_torque_nm=0.0)
    assert not est.excited(braking) and est.excited(coasting)      # a coast informs the road load, a brake does not
    before = est.updates
    for _ in range(500):
        assert not est.update(chassis(speed_mps=10.0, long_accel_mps2=float("nan"), motor_torque_nm=100.0))
    assert est.updates == before and est.mass_kg == PRIOR
