"""The composed control step, closed loop on a linear single-track plant (tests/helpers.py)."""

import math

import numpy as np
import pytest

from pathtrackd.daemon.config import config_from_dict, tracker_params
from pathtrackd.daemon.core.model import LateralParams
from pathtrackd.daemon.core.path import ReferencePath
from pathtrackd.daemon.core.tracker import PathTracker
from helpers import LinearSingleTrack, chassis, straight_then_arc


def closed_loop(overrides=None, seconds=25.0, speed=8.0, mass=3030.0, y0=0.3, dead_time_steps=0, lag_s=0.0, radius=30.0,
                steer=True):
    # The plant here is the linear model of the config's vehicle, so the controller's model is
    # made exact (stiffness factors 1): these tests isolate the reference, the preview and the
    # delay handling from model error (sim/robustness.py judges the factors on plants apart).
    # The tyre learner is off for the same reason: this plant holds the wheel angle through each
    # 10 ms period and integrates with Euler, which reads as J 13-20 % low (the learner is judged
    # on hand-made samples in tests/test_understeer.py and on the nonlinear plant in
    # tests/test_robustness.py).
    exact = {"model_front_stiffness_factor": 1.0, "model_rear_stiffness_factor": 1.0}
    over = dict(overrides or {})
    over["mpc"] = {**exact, **over.get("mpc", {})}
    over["estimator"] = {"learn_understeer": False, **over.get("estimator", {})}
    cfg = config_from_dict(over, environ={})
    tracker = PathTracker(tracker_params(cfg))
    tracker.set_path(ReferencePath(*straight_then_arc(radius_m=radius, straight_m=50.0, arc_m=300.0)))
    plant = LinearSingleTrack(LateralParams.from_vehicle(cfg.vehicle), mass, speed,
                              dead_time_steps=dead_time_steps, lag_s=lag_s, y=y0)
    ratio = cfg.vehicle.steering_ratio
    tracker.engage(plant.state(ratio))
    e_d, diags = [], []
    for _ in range(int(seconds / 0.01)):
        cmd, d = tracker.step(plant.state(ratio))
        plant.advance(cmd.front_wheel_angle_rad if steer else 0.0)
        e_d.append(d.lateral_error)
        diags.append(d)
    return np.array(e_d), diags, tracker


def test_mpc_tracks_a_curve_and_zero_steering_does_not():
    e_d, diags, _ = closed_loop()
    assert all(d.qp_status == "solved" for d in diags)
    assert np.abs(e_d[1000:]).max() < 0.06          # through the curve entry at t = 6.25 s and on the arc
    assert np.abs(e_d[-500:]).max() < 0.01          # steady on the arc
    e_free, _, _ = closed_loop(steer=False, seconds=12.0)
    assert np.abs(e_free).max() > 1.0               # the same harness does fail an inert controller


def test_reference_choice_on_a_steady_curve():
    # docs/design.md §2 note, measured with the paper's weights: the absolute-angle weight with a
    # zero reference leaves a steady offset on the arc; the steady-cornering reference removes it.
    paper = {"q_lateral_error": 3.0, "q_heading_error": 40.0, "q_wheel_angle": 10.0, "q_wheel_angle_speed_mps": 0.0,
             "prediction_step_s": 0.0}                  # and the paper's 40 steps of 10 ms
    e_zero, _, _ = closed_loop({"mpc": {"reference": "zero", **paper}})
    e_ss, _, _ = closed_loop({"mpc": {"reference": "steady_state", **paper}})
    assert abs(e_zero[-500:].mean()) > 0.1
    assert abs(e_ss[-500:].mean()) < 0.01


def test_lqr_baseline_stabilises_and_keeps_offset_in_the_curve():
    # measured at 13.89 m/s on R = 60 m: LQR offset 0.041 m on the arc, MPC 0.0007 m
    e_d, diags, _ = closed_loop({"control": {"controller": "lqr"}}, speed=13.89, radius=60.0)
    assert all(d.qp_status == "lqr" for d in diags)
    assert np.abs(e_d[250:360]).max() < 0.02        # converged on the straight
    e_mpc, _, _ = closed_loop({"control": {"controller": "mpc"}}, speed=13.89, radius=60.0)
    assert abs(e_d[-500:].mean()) > 0.02            # no curvature preview: steady offset on the arc
    assert abs(e_mpc[-500:].mean()) < 0.005


def test_delay_propagation_against_actuator_dead_time():
    # plant actuator: 60 ms dead time + 80 ms lag; measured max |e_d| after 3 s with the
    # default weights: PD compensator alone 11.8 m (diverges), propagation through the dead
    # time only (0.06 s) 1.65 m, through dead time + lag (the default 0.14 s) 0.009 m
    kw = dict(speed=13.89, radius=60.0, dead_time_steps=6, lag_s=0.08)
    e_pd, _, _ = closed_loop({"steering": {"delay_propagation_s": 0.0}}, **kw)
    e_prop, _, _ = closed_loop({"steering": {"delay_propagation_s": 0.14}}, **kw)
    assert np.abs(e_prop[300:]).max() < 0.5 * np.abs(e_pd[300:]).max()
    assert np.abs(e_prop[-500:]).max() < 0.02


def test_mass_source_per_controller():
    for controller, uses_estimate in (("mffrls-mpc", True), ("mpc", False), ("lqr", False)):
        # a confident estimate (variance 100 kg^2, below the 2500 bound; the restore floor lowered to allow it)
        cfg = config_from_dict({"control": {"controller": controller, "nominal_mass_kg": 3030.0},
                                "estimator": {"restore_variance_kg2": 100.0}}, environ={})
        t = PathTracker(tracker_params(cfg))
        t.estimator.restore(4000.0, 100.0)
        t.set_path(ReferencePath(*straight_then_arc()))
        t.engage(chassis())
        _, d = t.step(chassis())
        assert d.mass_used == (4000.0 if uses_estimate else 3030.0)
        assert d.mass_estimate == 4000.0


def test_engage_without_step_and_output_within_rate():
    cfg = config_from_dict({}, environ={})
    t = PathTracker(tracker_params(cfg))
    t.set_path(ReferencePath(*straight_then_arc()))
    s = chassis(steering_wheel_angle_rad=1.0, pos_y_m=0.5)
    t.engage(s)
    cmd, _ = t.step(s)
    assert abs(cmd.steering_wheel_angle_rad - 1.0) <= 8.0 * 0.01 + 1e-12


def test_solver_failure_holds_previous_command_flagged_and_counted():
    # without the error filter a non-finite heading reaches the QP (with it, it is skipped:
    # tests/test_error_filter.py)
    cfg = config_from_dict({"error_filter": {"enabled": False}}, environ={})
    t = PathTracker(tracker_params(cfg))
    t.set_path(ReferencePath(*straight_then_arc()))
    t.engage(chassis(pos_y_m=0.3))
    prev, _ = t.step(chassis(pos_y_m=0.3))
    bad = chassis(pos_y_m=0.3, heading_rad=float("nan"))        # a non-finite input poisons the QP
    cmd, d = t.step(bad)
    assert d.solver_fallback and t.fallbacks == 1 and d.qp_status != "solved"
    assert math.isfinite(cmd.steering_wheel_angle_rad)
    assert abs(cmd.steering_wheel_angle_rad - prev.steering_wheel_angle_rad) <= 8.0 * 0.01 + 1e-12
    cmd, d = t.step(chassis(pos_y_m=0.3))                       # recovers on good data
    assert not d.solver_fallback and d.qp_status == "solved"


def test_rollover_bound_follows_estimated_mass():
    # confident estimates; the output gate's lateral-acceleration bound (part of the controller's bound, at the
    # lightest mass) set out of the way: this is the rollover bound's test
    cfg = config_from_dict({"estimator": {"restore_variance_kg2": 100.0}, "gate": {"max_lateral_accel_mps2": 15.0}},
                           environ={})
    t = PathTracker(tracker_params(cfg))
    t.set_path(ReferencePath(*straight_then_arc()))
    s = chassis(speed_mps=20.0)
    t.engage(s)
    t.estimator.restore(3030.0, 100.0)
    _, light = t.step(s)
    t.estimator.restore(4030.0, 100.0)
    _, heavy = t.step(s)
    assert heavy.front_wheel_angle_limit < light.front_wheel_angle_limit < 8.0 / 22.0


@pytest.mark.parametrize("speed", [0.0, 0.3, 40.0, 44.9])
@pytest.mark.parametrize("mass", [2700.0, 4400.0])
def test_pathological_speeds_and_mass_bounds_give_bounded_finite_commands(speed, mass):
    cfg = config_from_dict({"estimator": {"restore_variance_kg2": 100.0}}, environ={})   # the model at that mass
    t = PathTracker(tracker_params(cfg))
    t.set_path(ReferencePath(*straight_then_arc()))
    t.estimator.restore(mass, 100.0)
    s = chassis(speed_mps=speed, pos_y_m=0.8, heading_rad=0.3)
    t.engage(s)
    for _ in range(50):
        cmd, d = t.step(s)
        assert math.isfinite(cmd.steering_wheel_angle_rad) and abs(cmd.steering_wheel_angle_rad) <= 8.0
        assert d.qp_status == "solved"
    # at 40 m/s the gate's lateral-acceleration bound is the tighter one
    if speed >= 40.0:
        assert abs(cmd.steering_wheel_angle_rad) <= t.gate.lateral_accel_bound(speed) + 1e-9


def test_negative_speed_in_the_core_is_floored_not_trusted():
    # the bus cannot carry a negative speed (unsigned), the core must still not break on one
    cfg = config_from_dict({}, environ={})
    t = PathTracker(tracker_params(cfg))
    t.set_path(ReferencePath(*straight_then_arc()))
    s = chassis(speed_mps=-3.0, pos_y_m=0.2)
    t.engage(s)
    cmd, d = t.step(s)
    assert math.isfinite(cmd.steering_wheel_angle_rad) and d.qp_status == "solved"


def test_the_probe_hears_every_stage_of_a_cycle_in_order():
    """The injected probe (what `pathtrackd bench` times with) is told each stage's end, in
    the order of the cycle; the LQR has no QP stages."""
    x = np.arange(0.0, 200.0, 0.5)
    for controller, qp in (("mffrls-mpc", True), ("lqr", False)):
        heard = []
        tr = PathTracker(tracker_params(config_from_dict({"control": {"controller": controller}}, environ={})), heard.append)
        tr.set_path(ReferencePath(x, np.zeros_like(x)))
        st = chassis(pos_x_m=5.0, pos_y_m=0.2)
        tr.engage(st)
        heard.clear()
        tr.step(st)
        stages = ["estimator", "model_build", "compensator_limiter"]
        if qp:
            stages += ["qp_setup_update", "qp_solve"]
        assert heard == stages + ["compensator_limiter"], (controller, heard)


def test_mpc_and_lqr_answer_the_same_controller_interface():
    """Both implement types.LateralController: the same solve(xi0, model, curvature, bounds)
    giving a LateralResult, and reset(); the tracker holds either behind it."""
    import inspect

    from pathtrackd.daemon.core.lqr import LqrController
    from pathtrackd.daemon.core.mpc import MpcController
    from pathtrackd.daemon.core.types import LateralController, LateralResult
    want = inspect.signature(LateralController.solve)
    for cls in (MpcController, LqrController):
        assert list(inspect.signature(cls.solve).parameters) == list(want.parameters), cls
        assert callable(getattr(cls, "reset"))
    cfg = config_from_dict({}, environ={})
    tr = PathTracker(tracker_params(cfg))
    x = np.arange(0.0, 200.0, 0.5)
    tr.set_path(ReferencePath(x, np.zeros_like(x)))
    st = chassis(pos_x_m=5.0, pos_y_m=0.2)
    tr.engage(st)
    tr.step(st)
    xi = tr.controller_state
    from pathtrackd.daemon.core.types import Bounds
    model = tr.model
    curvature = np.zeros(cfg.mpc.prediction_horizon + 1)
    answers = [c.solve(xi, model, curvature, Bounds(-0.5, 0.5, 0.01))
               for c in (MpcController(tr.cfg.mpc), LqrController(tr.params, tr.cfg.mpc, cfg.control.period_s))]
    assert all(isinstance(a, LateralResult) and a.ok for a in answers)
    assert all(np.sign(a.du) == -1 for a in answers)              # both steer back towards the path (left of it)


def test_the_models_stiffness_factors_reach_the_controller_and_not_the_limiter_or_the_gate():
    cfg = config_from_dict({"mpc": {"model_front_stiffness_factor": 0.5, "model_rear_stiffness_factor": 1.5}},
                           environ={})
    v = cfg.vehicle
    tr = PathTracker(tracker_params(cfg))
    assert tr.params.caf_npr == pytest.approx(0.5 * 2.0 * v.cornering_stiffness_front_npr)
    assert tr.params.car_npr == pytest.approx(1.5 * 2.0 * v.cornering_stiffness_rear_npr)
    assert tr.model.params is tr.params
    physical = LateralParams.from_vehicle(v)
    assert tr.limiter.params == physical and tr.gate._params == physical


def test_the_model_moves_from_the_configs_tyres_to_the_learned_ones_with_the_learners_weights():
    cfg = config_from_dict({"control": {"controller": "mffrls-mpc", "nominal_mass_kg": 3030.0},
                            "estimator": {"restore_variance_kg2": 100.0}}, environ={})
    t = PathTracker(tracker_params(cfg))
    t.estimator.restore(4030.0, 100.0)
    m, f = t.mass_used_kg, cfg.mpc.model_front_stiffness_factor
    assert m == 4030.0 and f == cfg.mpc.model_rear_stiffness_factor
    own = t.model_params(m)                        # the config's tyres at this mass, / f in the model
    k_own, j_own = own.understeer_gradient(m) * f, own.steer_per_yaw_accel_s2() * f
    e = cfg.estimator
    v0, vc = e.understeer_initial_std_radpmps2 ** 2, e.understeer_confident_std_radpmps2 ** 2
    w0, wc = e.steer_per_yaw_accel_initial_std_s2 ** 2, e.steer_per_yaw_accel_confident_std_s2 ** 2
    k_us, j = 0.006, 0.0105
    steps = []
    for share in (1e-9, 0.5, 1.0):
        if share == 1.0:                           # at the bounds (v0 - (v0 - vc) may round above vc)
            t.understeer.restore(k_us, vc, 0.0, j, wc, 0.0)
        else:
            t.understeer.restore(k_us, v0 - share * (v0 - vc), 0.0, j, w0 - share * (w0 - wc), 0.0)
        p = t.model_params(m)
        assert t.understeer_source == ("learned" if share == 1.0 else "learning")
        assert p.understeer_gradient(m) * f == pytest.approx(k_own + share * (k_us - k_own), rel=1e-6)
        assert p.steer_per_yaw_accel_s2() * f == pytest.approx(j_own + share * (j - j_own), rel=1e-6)
        steps.append(p)
    # no step at the first sample: a share of 1e-9 is the config's model to 1e-6
    assert steps[0].caf_npr == pytest.approx(own.caf_npr, rel=1e-6)
    assert steps[0].car_npr == pytest.approx(own.car_npr, rel=1e-6)
    assert steps[0].yaw_inertia_kgm2 == own.yaw_inertia_kgm2


def test_the_mpcs_model_takes_the_learned_tyres_and_lqr_keeps_the_config():
    k_us, j = 0.006, 0.0105                       # a soft front axle, learned
    models = {}
    for controller in ("mffrls-mpc", "mpc", "lqr"):
        cfg = config_from_dict({"control": {"controller": controller, "nominal_mass_kg": 3030.0},
                                "estimator": {"restore_variance_kg2": 100.0}}, environ={})
        t = PathTracker(tracker_params(cfg))
        t.estimator.restore(4030.0, 100.0)
        before = t.model_params(t.mass_used_kg)
        assert t.understeer_source == "config"
        if controller == "mffrls-mpc":            # the config's tyres, the yaw inertia scaled with the mass
            assert (before.caf_npr, before.car_npr) == (t.params.caf_npr, t.params.car_npr)
            assert before.yaw_inertia_kgm2 == pytest.approx(t.params.yaw_inertia_kgm2 * 4030.0 / 3030.0, rel=1e-12)
        else:
            assert before is t.params
        t.understeer.restore(k_us, 1e-10, 1e-10, j, 1e-8, 1e-8)
        p = t.model_params(t.mass_used_kg)
        if controller == "lqr":                   # the paper's fixed baseline
            assert t.understeer_source == "config" and p is t.params
            continue
        assert t.understeer_source == "learned"
        f = cfg.mpc.model_front_stiffness_factor
        assert f == cfg.mpc.model_rear_stiffness_factor
        # the model's tyres are the learned ones times the model factor: K_us and J both / f
        assert p.understeer_gradient(t.mass_used_kg) == pytest.approx(k_us / f, rel=1e-9)
        assert p.steer_per_yaw_accel_s2() == pytest.approx(j / f, rel=1e-9)
        models[controller] = (p, t.mass_used_kg)
    # MFFRLS+MPC at the estimate (4030 kg) and MPC at the nominal mass: the same C/m and C/I_z
    (p1, m1), (p2, m2) = models["mffrls-mpc"], models["mpc"]
    assert (m1, m2) == (4030.0, 3030.0)
    for a, b in ((p1.caf_npr / m1, p2.caf_npr / m2), (p1.car_npr / m1, p2.car_npr / m2),
                 (p1.caf_npr / p1.yaw_inertia_kgm2, p2.caf_npr / p2.yaw_inertia_kgm2)):
        assert a == pytest.approx(b, rel=1e-9)


def _drive_with_an_input_stall(t0_s: float, periods: int, coast: bool) -> float:
    """The lane change on our plant (field sensors) with no pose or chassis frame for
    ``periods`` from ``t0_s``: the loop hands the tracker the last state again. ``coast``:
    as the loop does (``state_is_new=False``); else that old state as if it were new, as
    before. Returns the largest true lateral error after the first second (m)."""
    from pathtrackd.daemon.config import Config
    from pathtrackd.sim.rig import Rig
    from pathtrackd.sim.scenarios import make_scenario
    cfg = Config()
    sc = make_scenario("dlc")
    rig = Rig(cfg, sc, sensors="field", seed=0)
    tracker = PathTracker(tracker_params(cfg))
    tracker.set_path(sc.path)
    k0, errors, held = int(round(t0_s / 0.01)), [], None
    for k in range(int(sc.duration_s / 0.01)):
        meas = rig.measure()
        if k == 0:
            tracker.engage(meas)
        stalled = k0 <= k < k0 + periods
        held = (held or last) if stalled else None
        state = held or meas
        new = not (stalled and coast)
        cmd, _ = tracker.control(state, tracker.measure(state, new), inputs_fresh=not stalled, state_is_new=new)
        errors.append(abs(rig.errors().lateral_error_m))
        last = state
        rig.advance(cmd.steering_wheel_angle_rad)
    return max(errors[100:])


@pytest.mark.parametrize("t0", [16.0, 17.5])
def test_an_input_stall_mid_lane_change_costs_next_to_nothing(t0):
    """160 ms without an input frame in the lane change (the stall the HIL's flood case and
    a loaded machine make). Re-solving from the frozen state applied the plan's first
    increment again and again (the wheel wound up) and the filter re-measured the old pose:
    measured 0.081 / 0.120 m against 0.027 m without the stall. Following the last plan and
    coasting the filter: within 3 mm of the run without a stall (measured 0.027 / 0.028)."""
    undisturbed = _drive_with_an_input_stall(t0, 0, True)
    as_before = _drive_with_an_input_stall(t0, 16, False)
    now = _drive_with_an_input_stall(t0, 16, True)
    print(f"stall at {t0} s: none {undisturbed:.4f}, re-solved {as_before:.4f}, plan followed {now:.4f} m")
    assert as_before > undisturbed + 0.03            # the case is a hard one
    assert now < undisturbed + 0.005


def test_a_state_that_is_not_new_follows_the_plan_and_is_not_solved_again():
    cfg = config_from_dict({}, environ={})
    t = PathTracker(tracker_params(cfg))
    t.set_path(ReferencePath(*straight_then_arc()))
    s = chassis(speed_mps=15.0, pos_y_m=0.3)
    t.engage(s)
    _, d0 = t.control(s, t.measure(s))
    assert d0.qp_stage != "plan"
    stages = [t.control(s, t.measure(s, False), state_is_new=False)[1].qp_stage for _ in range(3)]
    assert stages == ["plan"] * 3
    _, d1 = t.control(s, t.measure(s, True), state_is_new=True)
    assert d1.qp_stage != "plan"
