"""The road, not our simulator (issue 20): the path step, the multi-body plant, the
geometric baseline. Closed-loop runs with the field sensors, judged on the true errors."""

import math

import numpy as np
import pytest

from pathtrackd.daemon.config import Config, load_config
from pathtrackd.daemon.core.geometric import StanleyController
from pathtrackd.daemon.core.model import ErrorModel, LateralParams
from pathtrackd.daemon.core.types import Bounds
from pathtrackd.sim.plant import ActuatorParams, PlantState
from pathtrackd.sim.rig import turning_points
from pathtrackd.sim.runner import RunOptions, run
from helpers import core

vehiclemodels = pytest.importorskip("vehiclemodels", reason="the multi-body plant is in the [sim] extra")


def step_run(monitor=True, sensors="field", plant_model="own", **mpc):
    overrides = ({"mpc": mpc} if mpc else {}) | ({} if monitor else {"monitor": {"enabled": False}})
    return run(RunOptions("step", sensors=sensors, constant_speed=True, seed=1, plant_model=plant_model,
                          overrides=overrides)).metrics


def test_a_one_metre_replan_settles_without_swinging():
    m = step_run()
    assert m["step_overshoot_m"] <= 0.10
    assert m["step_settle_error_m"] <= 0.05
    assert m["step_reversals"] <= 1
    assert m["monitor"] == ""                      # the manoeuvre is no finding of the runtime monitor


def test_the_paper_horizon_swings_on_the_same_replan():
    """40 steps of 10 ms (0.4 s): the loop swings past the new path by more than the step.
    This is the failure the horizon in seconds fixes (the same run, only the step changed)."""
    m = step_run(monitor=False, prediction_step_s=0.0)
    assert m["step_overshoot_m"] > 1.0


@pytest.mark.parametrize("plant_model", ["own", "mb"])
def test_the_runtime_monitor_catches_the_paper_horizons_swing(plant_model):
    """Issue 21: the robustness fix undone (40 steps of 10 ms), the monitor sees the error swing
    through the path and hands the loop to the geometric law: caught within 1.0 s of the swing's
    start (the crossing of the new path), before |e_d| reaches 1.0 m beyond it; the swing then
    stops instead of growing (RTK sensors: with the field sensors' noise this horizon chatters
    on the straight, which the monitor catches before the step)."""
    def step(monitor):
        return run(RunOptions("step", sensors="rtk", constant_speed=True, seed=1, plant_model=plant_model,
                              overrides={"mpc": {"prediction_step_s": 0.0}, "monitor": {"enabled": monitor}}))
    swing, caught = step(False), step(True)
    assert swing.metrics["monitor"] == "" and caught.metrics["monitor"] == "oscillation"
    t, e = caught.traces["t"], caught.traces["e_d"]
    t_step, t_back = (u[0] for u in caught.scenario.path_updates)
    after = t > t_step + 0.1
    crossing = t[after][np.nonzero(np.diff(np.sign(e[after])))[0][0]]
    found = caught.metrics["monitor_at_s"]
    assert t_step < crossing < found <= crossing + 1.0
    assert np.abs(e[(t >= crossing) & (t <= found)]).max() < 1.0
    before_back = np.nonzero(t < t_back)[0][-1]
    assert abs(caught.traces["e_d"][before_back]) < 0.3 < 1.0 < abs(swing.traces["e_d"][before_back])


def test_turning_points_hand_cases():
    assert turning_points([0, 1, 2, 1, 0, -1, 0, 1]) == 2
    assert turning_points([0, 0.01, 0, 0.01, 0]) == 0          # within the hysteresis
    assert turning_points(np.sin(np.linspace(0, 6 * np.pi, 600))) == 6      # 3 periods: 3 crests, 3 troughs


def test_stanley_steers_towards_the_path():
    """Vehicle 0.5 m left of a straight path, moving parallel: steer right (negative), and the
    feedforward of a left curve is (L + K_us V^2) kappa, positive."""
    params = LateralParams.from_vehicle(core("vehicle"))
    ctrl = StanleyController(core("geometric"), params, 0.01)
    model = ErrorModel(params, 0.01).build(3030.0, 10.0)
    big = Bounds(-1.0, 1.0, 1.0)
    assert ctrl.solve(np.array([0.5, 0.0, 0.0, 0.0, 0.0]), model, np.array([0.0]), big).du < 0.0
    ff = ctrl.solve(np.zeros(5), model, np.array([0.01]), big).du
    assert ff == pytest.approx(params.steady_state_lever_m(3030.0, 10.0) * 0.01)
    assert ctrl.solve(np.zeros(5), model, np.array([0.01]), Bounds(-1, 1, 0.001)).du == pytest.approx(0.001)


def test_multibody_plant_is_independent_and_iso_signed():
    """The CommonRoad model through our adapter: a left steer gives a left turn, roll to the
    right side (ISO 8855 positive) and load on the right wheels (LTR positive); its tyres'
    stiffness follows their load, so it steers near neutrally where our file understeers."""
    from pathtrackd.sim.plant_mb import multibody_plant
    cfg = load_config(None, environ={})
    pp, plant = multibody_plant(cfg.vehicle, 1000.0, 1.0, ActuatorParams(), {}, 0.01, PlantState(vx=15.0))
    for k in range(400):
        plant.step(0.8 * min(1.0, k / 100), 150.0, 0.0)
    s = plant.s
    assert s.r > 0.05 and s.ay > 1.0
    assert s.roll > 0.0 and s.ltr > 0.0
    lever = (0.8 / cfg.vehicle.steering_ratio - cfg.vehicle.wheelbase_m * s.r / s.vx) / s.ay
    own_kus = LateralParams.from_vehicle(core("vehicle")).understeer_gradient(pp.mass_kg)
    assert abs(lever) < 0.5 * own_kus
    with pytest.raises(ValueError, match="one tyre"):
        multibody_plant(cfg.vehicle, 0.0, 1.0, ActuatorParams(), {"front_stiffness": 0.6}, 0.01, PlantState(vx=5.0))


@pytest.mark.parametrize("torque_nm,brake_n", [(30.0, 0.0), (0.0, 0.0), (0.0, 500.0)])
def test_multibody_plant_rolls_straight_under_a_light_longitudinal_force(torque_nm, brake_n):
    """Wheel straight at 10 m/s, a light pull, a coast, a light brake: no lateral acceleration
    beyond a few mm/s^2. With the tyre set's ply steer and conicity, which the package's formula
    switches by sign(camber), it swung at +-0.3 m/s^2 and ~2 Hz for as long as it rolled."""
    from pathtrackd.sim.plant_mb import multibody_plant
    cfg = load_config(None, environ={})
    _, plant = multibody_plant(cfg.vehicle, 1000.0, 0.5, ActuatorParams(), {}, 0.01, PlantState(vx=10.0))
    ay = []
    for _ in range(300):
        plant.step(0.0, torque_nm, brake_n)
        ay.append(abs(plant.s.ay))
    assert max(ay[100:]) < 0.01, max(ay[100:])


def test_mpc_beats_the_geometric_baseline_on_the_multibody_lane_change():
    """The lane change on the multi-body plant, the planner's exact curvature: MFFRLS+MPC within
    the issue's box target and better than Stanley on max and rms lateral error."""
    rows = {c: run(RunOptions("dlc", controller=c, sensors="field", plant_model="mb", geometry="exact")).metrics
            for c in ("mffrls-mpc", "stanley")}
    mpc, stanley = rows["mffrls-mpc"], rows["stanley"]
    assert mpc["max_lateral_error_m"] <= 0.06
    assert mpc["max_lateral_error_m"] < stanley["max_lateral_error_m"]
    assert mpc["rms_lateral_error_m"] < stanley["rms_lateral_error_m"]


def _walking_pace_straight(plant_model, **mpc):
    """5 m/s on a straight road, field sensors: (steering-wheel rate rms after the first 2 s in
    rad/s, the largest true lateral error in m)."""
    r = run(RunOptions("straight", speed_kmh=18.0, sensors="field", constant_speed=True, plant_model=plant_model,
                       overrides={"mpc": mpc} if mpc else {}))
    t, sw = r.traces["t"], r.traces["sw_meas"]
    rate = np.diff(sw) / np.diff(t)
    return float(np.sqrt(np.mean(rate[t[1:] > 2.0] ** 2))), r.metrics["max_lateral_error_m"]


@pytest.mark.parametrize("plant_model", ["own", "mb"])
def test_at_walking_pace_the_ins_noise_does_not_swing_the_wheel(plant_model):
    """With the wheel-angle weight falling with V^2 all the way down, 2 cm of INS noise swung the
    wheel at 1.1 rad/s rms at 5 m/s (0.35 at 29 m/s); held below 14 m/s it is 0.65, the tracking
    the same (0.020-0.021 m)."""
    rate, error = _walking_pace_straight(plant_model)
    assert rate <= 0.8
    assert error <= 0.025
    if plant_model == "own":                      # the floor is what does it
        unfloored, _ = _walking_pace_straight(plant_model, q_wheel_angle_min_speed_mps=0.0)
        assert unfloored >= 1.0
