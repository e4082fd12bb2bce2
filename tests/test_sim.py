"""Simulator: plant physics checks, scenario geometry, and closed-loop smoke tests.

The smoke bounds are loose on purpose (several times the measured values in the
README) but tight enough that a broken controller fails them.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pathtrackd.sim.runner as runner
from pathtrackd.daemon.config import Config
from pathtrackd.daemon.core.types import SteerCommand
from pathtrackd.sim.plant import ActuatorParams, PlantState, VehiclePlant, plant_params
from pathtrackd.sim.runner import RunOptions, mass_converged_time, run
from pathtrackd.sim.scenarios import dlc_scenario, iso3888_offset

VEH = Config().vehicle
ROOT = Path(__file__).resolve().parents[1]


def drive(plant, seconds, sw=0.0, torque=0.0, brake=0.0):
    for _ in range(int(round(seconds / plant.period_s))):
        plant.step(sw, torque, brake)
    return plant.s


def test_halved_step_converges():
    def final(substeps):
        p = VehiclePlant(plant_params(VEH, 1000.0, 0.5), substeps=substeps, state=PlantState(vx=14.0))
        for k in range(400):
            p.step(1.5 * math.sin(2 * math.pi * 0.5 * k * 0.01), 150.0, 0.0)
        return np.array([p.s.x, p.s.y, p.s.psi, p.s.vy, p.s.r, p.s.roll])
    # first order in the step (load transfer and the actuator use the previous substep's
    # values): 1 ms -> 0.5 ms changes the state by 1.6e-4, 0.5 -> 0.25 ms by half that
    ref, half = final(10), final(20)
    assert np.abs(half - ref).max() < 1e-3
    assert np.abs(final(40) - half).max() < 0.6 * np.abs(half - ref).max()


def test_steady_circle_matches_linear_theory_at_small_lateral_accel():
    # small a_y: tyres linear, so the yaw rate gain equals V / (L + K_us V^2) with the
    # plant's own (load-scaled) stiffness; here payload 0 -> table stiffness
    pp = plant_params(VEH, 0.0, 1.0, ActuatorParams(dead_time_s=0.0, lag_s=0.0))
    plant = VehiclePlant(pp, state=PlantState(vx=10.0))
    sw = 0.4                                           # 0.018 rad at the road wheel
    s = drive(plant, 8.0, sw=sw, torque=40.0)
    from pathtrackd.daemon.core.model import LateralParams
    lp = LateralParams.from_vehicle(VEH)
    delta = sw / VEH.steering_ratio
    expected = s.vx * delta / (lp.wheelbase_m + lp.understeer_gradient(pp.mass_kg) * s.vx ** 2)
    assert s.r == pytest.approx(expected, rel=0.05)
    assert s.ltr > 0 and s.roll > 0                    # left turn loads the right side, rolls right side down


def test_coasting_energy_and_braking_hold():
    pp = plant_params(VEH, 500.0, 1.0)
    plant = VehiclePlant(pp, state=PlantState(vx=20.0))
    s = drive(plant, 2.0)
    # coasting deceleration = (drag + rolling) / (m + m_rot)
    decel_expected = (0.5 * pp.air_density * pp.drag_area_m2 * 19.5 ** 2 + pp.rolling_resistance * pp.mass_kg * 9.80665) \
        / (pp.mass_kg + pp.rot_mass_kg)
    assert (20.0 - s.vx) / 2.0 == pytest.approx(decel_expected, rel=0.03)
    s = drive(plant, 10.0, brake=8000.0)
    assert s.vx == 0.0                                 # the brake stops it, it does not reverse


def test_regeneration_decelerates_by_the_losses_on_the_wheels_side_and_the_driver_blends_the_brake():
    """A motor torque of -150 Nm decelerates the plant by T G / (eta r) + drag + rolling over
    m + m_rot (hand-derived; the motoring formula T G eta / r would be 19 % less at eta 0.9);
    the driver regenerates for a gentle request and adds the service brake, BrakeActive, beyond
    1.0 m/s^2 of the unladen mass."""
    from pathtrackd.sim.driver import DriveCycle, SpeedDriver
    pp = plant_params(VEH, 500.0, 1.0)
    plant = VehiclePlant(pp, state=PlantState(vx=20.0))
    s = drive(plant, 1.0, torque=-150.0)
    regen = 150.0 * pp.drive_ratio / (pp.efficiency * pp.wheel_radius_m)
    decel_expected = (regen + 0.5 * pp.air_density * pp.drag_area_m2 * 19.3 ** 2
                      + pp.rolling_resistance * pp.mass_kg * 9.80665) / (pp.mass_kg + pp.rot_mass_kg)
    assert (20.0 - s.vx) / 1.0 == pytest.approx(decel_expected, rel=0.02)
    gentle = SpeedDriver(pp, DriveCycle(20.0, ((5.0, -0.8),))).command(0.0, 20.0, 0.01)
    assert gentle[0] < 0.0 and gentle[1:] == (0.0, False)                     # regeneration alone
    hard = SpeedDriver(pp, DriveCycle(20.0, ((5.0, -3.0),))).command(0.0, 20.0, 0.01)
    regen_hard = -hard[0] * pp.drive_ratio / (pp.efficiency * pp.wheel_radius_m)
    assert regen_hard == pytest.approx(1.0 * pp.mass_unladen_kg, rel=1e-9) and hard[1] > 0.0 and hard[2]
    crawling = SpeedDriver(pp, DriveCycle(0.5, ((5.0, -0.3),))).command(0.0, 0.5, 0.01)
    assert crawling[0] == 0.0 and crawling[2]                                 # near standstill: the brake alone


def test_actuator_dead_time_lag_and_rate():
    act = ActuatorParams(dead_time_s=0.06, lag_s=0.08, max_rate_radps=8.0)
    plant = VehiclePlant(plant_params(VEH, 0.0, 1.0, act), state=PlantState(vx=10.0))
    seen = []
    for _ in range(60):
        plant.step(1.0, 0.0, 0.0)
        seen.append(plant.s.sw_angle)
    assert seen[5] == 0.0 and seen[6] > 0.0            # 60 ms dead time
    assert max(np.diff(seen)) <= 8.0 * 0.01 + 1e-12   # rate limit
    assert seen[-1] == pytest.approx(1.0, abs=0.01)    # first-order lag settles


def iso3888_cones(vehicle_width_m: float):
    """ISO 3888-1:2018, Table 1, written out here apart from the simulator: (from, to, right
    cone line, left cone line) in m of the three gated lanes. Section 1: 15 m long, 1.1 w +
    0.25 wide, centred on y = 0; section 2: 30 m; section 3: 25 m, w + 1 wide, its right cones
    1 m left of section 1's left cones; section 4: 25 m; section 5: 15 m, 1.3 w + 0.25 wide,
    centred on y = 0."""
    w = vehicle_width_m
    w1, w3, w5 = 1.1 * w + 0.25, w + 1.0, 1.3 * w + 0.25
    s1, s2, s3, s4, s5 = 15.0, 30.0, 25.0, 25.0, 15.0
    return [(0.0, s1, -w1 / 2, w1 / 2),
            (s1 + s2, s1 + s2 + s3, w1 / 2 + 1.0, w1 / 2 + 1.0 + w3),
            (s1 + s2 + s3 + s4, s1 + s2 + s3 + s4 + s5, -w5 / 2, w5 / 2)]


def test_dlc_reference_respects_iso_cones_and_is_trackable():
    """A vehicle of 2.18 m on the reference line passes every gate with its whole body
    (measured margin: 0.03 m at the tightest, in section 3), and the reference asks for a
    lateral acceleration the wet road (mu 0.5) can give with room to spare."""
    width = 2.18
    rel = np.arange(-10.0, 120.0, 0.05)
    y = iso3888_offset(rel)
    for x0, x1, right, left in iso3888_cones(width):
        inside = (rel >= x0) & (rel <= x1)
        assert np.all(y[inside] - width / 2 >= right) and np.all(y[inside] + width / 2 <= left), (x0, x1)
    sc = dlc_scenario()
    peak = sc.profile.target_mps ** 2 * np.abs(sc.path.curvature).max()
    assert peak < 0.8 * 0.5 * 9.80665
    # the Falcone path is the stress case: it asks for more than 90 % of mu g
    falcone = dlc_scenario(shape="falcone")
    assert falcone.profile.target_mps ** 2 * np.abs(falcone.path.curvature).max() > 0.9 * 0.5 * 9.80665


def test_mass_converged_time():
    t = np.arange(5) * 1.0
    assert mass_converged_time(t, np.array([3000, 3950, 4000, 4050, 4010.0]), 4000.0) == 1.0
    assert mass_converged_time(t, np.array([3000, 3900, 4000, 4100, 4010.0]), 4000.0) == 4.0
    assert mass_converged_time(t, np.array([3000, 4000, 3000, 4000, 4010.0]), 4000.0) == 3.0
    assert mass_converged_time(t, np.array([3000, 4000, 4000, 4000, 3000.0]), 4000.0) is None


def test_smoke_dlc_and_deterministic():
    a = run(RunOptions("dlc", seed=3)).metrics
    assert a["max_lateral_error_m"] < 0.15 and a["max_heading_error_rad"] < 0.1
    assert abs(a["mass_error_pct"]) < 2.0 and a["solver_fallbacks"] == 0
    b = run(RunOptions("dlc", seed=3)).metrics
    assert {k: v for k, v in a.items() if "time" not in k} == {k: v for k, v in b.items() if "time" not in k}


def test_smoke_roundabout():
    m = run(RunOptions("roundabout")).metrics
    assert m["max_lateral_error_m"] < 0.3


def test_zero_steering_controller_fails_the_smoke_bounds(monkeypatch):
    class ZeroSteering(runner.PathTracker):
        def step(self, state):
            _, diag = super().step(state)
            return SteerCommand(0.0, 0.0), diag
    monkeypatch.setattr(runner, "PathTracker", ZeroSteering)
    assert run(RunOptions("dlc")).metrics["max_lateral_error_m"] > 1.0
    assert run(RunOptions("roundabout")).metrics["max_lateral_error_m"] > 1.0


def test_delay_compensation_reduces_lateral_error_with_default_actuator():
    # default actuator: 60 ms dead time + 80 ms lag. Measured (seed 0): none 1.07 m,
    # PD + propagation 0.048 m (README table).
    # the runtime monitor off: it catches the uncompensated loop's swing and hands it to the
    # geometric law (0.051 m), which is not what this test measures
    none = {"steering": {"compensator_kp": 0.0, "compensator_kd": 0.0, "delay_propagation_s": 0.0},
            "monitor": {"enabled": False}}
    off = run(RunOptions("dlc", overrides=none)).metrics["max_lateral_error_m"]
    on = run(RunOptions("dlc")).metrics["max_lateral_error_m"]
    assert on < 0.25 * off
    # the paper's PD term adds on top of propagation, on average over the sensor noise: rms
    # e_d over seeds 0-4 measured 0.01177 m propagation only, 0.01142 m both (better on 4 of
    # 5 seeds; seed 1 is the exception, 0.01055 against 0.01179)
    prop_only = {"steering": {"compensator_kp": 0.0, "compensator_kd": 0.0}}
    rms_prop = np.mean([run(RunOptions("dlc", overrides=prop_only, seed=s)).metrics["rms_lateral_error_m"]
                        for s in range(5)])
    rms_both = np.mean([run(RunOptions("dlc", seed=s)).metrics["rms_lateral_error_m"] for s in range(5)])
    assert rms_both < rms_prop


def test_mass_scenario_mffrls_beats_rls_with_outliers():
    m = run(RunOptions("mass", load_kg=1000.0, estimator="mffrls", outlier_probability=0.05)).metrics
    r = run(RunOptions("mass", load_kg=1000.0, estimator="rls", outlier_probability=0.05)).metrics
    assert abs(m["mass_error_pct"]) < 1.0 and m["mass_converged_s"] is not None and m["mass_converged_s"] < 15
    assert abs(r["mass_error_pct"]) > 2 * abs(m["mass_error_pct"])


def test_cli_sim_json_prints_only_json():
    out = subprocess.run([sys.executable, "-m", "pathtrackd.cli", "sim", "roundabout", "--json", "--controller", "lqr",
                          "--load", "500", "--speed", "15"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    for key in ("scenario", "controller", "load_kg", "mu", "speed_kmh", "max_lateral_error_m", "rms_lateral_error_m",
                "max_heading_error_rad", "path_peak_lat_accel_mps2", "max_ltr", "steering_rate_rms", "mass_true_kg",
                "mass_estimate_kg", "mass_error_pct", "mass_converged_s", "compute_time_p99_ms", "wall_time_s"):
        assert key in data
    assert data["controller"] == "lqr" and data["load_kg"] == 500.0 and data["speed_kmh"] == pytest.approx(15.0)


def test_tracking_metrics_judge_only_the_metric_window():
    """Hand-made run: a 1 m spike before the window and after it is not judged; inside it
    max |e| and rms are the window's own; with no sample in range every sample counts."""
    from pathtrackd.sim.rig import tracking_metrics
    sc = dlc_scenario()
    lo, hi = sc.metric_from_m, sc.metric_to_m
    stations = [lo - 5.0, lo, lo + 1.0, hi, hi + 5.0]
    e_d = [1.0, 0.03, -0.04, 0.0, -1.0]
    e_phi = [0.5, 0.01, -0.02, 0.0, 0.5]
    m = tracking_metrics(sc, stations, e_d, e_phi)
    assert m["max_lateral_error_m"] == pytest.approx(0.04)
    assert m["rms_lateral_error_m"] == pytest.approx(((0.03 ** 2 + 0.04 ** 2 + 0.0) / 3) ** 0.5)
    assert m["max_heading_error_rad"] == pytest.approx(0.02)
    assert tracking_metrics(sc, stations, e_d, e_phi, from_station_m=lo - 10.0)["max_lateral_error_m"] == 1.0
    assert tracking_metrics(sc, [hi + 10.0], [0.2], [0.1])["max_lateral_error_m"] == pytest.approx(0.2)
    assert tracking_metrics(sc, [], [], [])["max_lateral_error_m"] is None


@pytest.mark.parametrize("plant_model", ["own", "mb"])
def test_a_graded_road_reaches_the_plant_and_the_ins_and_leaves_the_mass_alone(plant_model):
    """Issue 22: --grade on both plants; the INS pitch reports it and the estimator takes the
    grade off the accelerometer for the rotating parts: the effect on the mass at +-4 % is
    within the target's 0.3 % for the paper's estimator on its mass run (measured: own 0.011 %,
    mb 0.18 %; ignoring the pitch 0.35 / 0.54 %). For the daemon's (joint) on ordinary driving
    the bound is 0.6 %: downhill the cruises need the brake and the pulls' phi is 0.4 m/s^2
    lower, so the steps of phi that separate mass and road load are half the level road's
    (measured own 0.10 %, mb 0.49 % at -4 %: over the target on mb)."""
    if plant_model == "mb":
        pytest.importorskip("vehiclemodels", reason="the multi-body plant is in the [sim] extra")
    for scenario, estimator in (("mass", "mffrls"), ("drive", "joint")):
        level = run(RunOptions(scenario, estimator=estimator, plant_model=plant_model,
                               sensors="field")).metrics["mass_error_pct"]
        for grade in (4.0, -4.0):
            res = run(RunOptions(scenario, estimator=estimator, plant_model=plant_model, sensors="field",
                                 grade_pct=grade))
            bound = 0.3 if estimator == "mffrls" else 0.6
            assert abs(res.metrics["mass_error_pct"] - level) <= bound, (scenario, grade)
    rig = runner.rig_for(RunOptions("mass", grade_pct=4.0), runner.Config(), res.scenario)
    assert rig.measure().pitch_rad == pytest.approx(-math.atan(0.04), abs=1e-4)      # nose up uphill


def test_the_plant_road_load_scales_are_the_truths_not_the_configs():
    """rolling_resistance x2: a road load the config does not know (297 N at 3030 + 1000 kg);
    the paper's estimator takes it for mass (issue 22: +3 %), which is what the scale is for."""
    base = run(RunOptions("mass", estimator="mffrls", sensors="field")).metrics
    m = run(RunOptions("mass", estimator="mffrls", sensors="field", plant_scale={"rolling_resistance": 2.0})).metrics
    assert base["road_load_unknown_n"] == 0.0
    assert m["road_load_unknown_n"] == pytest.approx(Config().vehicle.rolling_resistance * m["mass_true_kg"] * 9.80665)
    assert m["mass_error_pct"] > base["mass_error_pct"] + 1.5
    drag = run(RunOptions("mass", estimator="mffrls", sensors="field", plant_scale={"drag": 2.0})).metrics
    assert drag["mass_error_pct"] != base["mass_error_pct"]


@pytest.mark.parametrize("plant_model", ["own", "mb"])
def test_ordinary_driving_finds_the_mass_and_the_road_load_nobody_wrote_down(plant_model):
    """Issue 22 on both plants: pulls at 0.8 m/s^2 with coasts and cruises between, the road's
    rolling resistance twice the file's, uphill 4 %, +1000 kg. The daemon's estimator (joint)
    ends within 1 % and confident, with the road load within 20 % of the plant's; the paper's,
    which takes the file's road load, is off by the unknown 395 N over phi (~10 %)."""
    if plant_model == "mb":
        pytest.importorskip("vehiclemodels", reason="the multi-body plant is in the [sim] extra")
    opts = dict(scenario="drive", load_kg=1000.0, grade_pct=4.0, accel_mps2=0.8, plant_model=plant_model,
                sensors="field", plant_scale={"rolling_resistance": 2.0}, seed=1)
    m = run(RunOptions(estimator="joint", **opts)).metrics
    assert abs(m["mass_error_pct"]) <= 1.0 and m["mass_confident"]
    assert abs(m["road_load_error_pct"]) <= 20.0 and m["road_load_confident"]
    assert m["mass_unexcited_drift_pct"] <= 1.0
    paper = run(RunOptions(estimator="mffrls", **opts)).metrics
    assert abs(paper["mass_error_pct"]) > 5.0


def test_the_learned_delay_keeps_the_lane_change_with_a_slower_actuator():
    """Issue 22: the plant's dead time x2 (120 ms). 60 s of mixed driving teach the delay
    learner the plant's dead time (within 10 ms) and lag; the lane change warm (the learned
    delay and tyres restored, as the state file does) stays within the target's 0.06 m, where
    the same with the delay learning off swings out further (measured 0.021 against 0.068 m;
    x1.5: 0.023 against 0.036 m). The propagation: 120 ms + the 80 ms lag's delay at 1 Hz."""
    mixed = run(RunOptions("winding", delay_ms=120.0, sensors="field", load_kg=1000.0, seed=0))
    m = mixed.metrics
    assert m["delay_confident"] and abs(m["delay_dead_time_s"] - 0.12) <= 0.01
    assert m["delay_lag_s"] == pytest.approx(m["delay_plant_lag_s"], rel=0.1)
    warm = run(RunOptions("dlc", delay_ms=120.0, sensors="field", seed=0, learned_delay=mixed.learned_delay,
                          learned_tyres=mixed.learned_tyres)).metrics
    off = run(RunOptions("dlc", delay_ms=120.0, sensors="field", seed=0, learned_tyres=mixed.learned_tyres,
                         overrides={"estimator": {"learn_delay": False}})).metrics
    assert warm["max_lateral_error_m"] <= 0.06 and warm["delay_propagation_s"] == pytest.approx(0.19)
    assert off["max_lateral_error_m"] > warm["max_lateral_error_m"] + 0.02
