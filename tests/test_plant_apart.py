"""The simulator's truth is not the controller: its own parameters, scaled apart from the config."""

import ast
from pathlib import Path

import numpy as np
import pytest

from pathtrackd.daemon.config import Config
from pathtrackd.cli import main
from pathtrackd.sim.plant import PLANT_SCALES, ActuatorParams, linear_understeer_gradient, parse_plant_scale, plant_params
from pathtrackd.sim.runner import RunOptions, rig_for
from pathtrackd.sim.scenarios import make_scenario
from pathtrackd.sim.sensors import SENSOR_PROFILES, sensor_params

ROOT = Path(__file__).resolve().parents[1]
VEH = Config().vehicle


def test_plant_imports_nothing_of_the_controller():
    tree = ast.parse((ROOT / "sim" / "plant.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not [m for m in imported if m.startswith(("pathtrackd.daemon", "daemon", ".."))], imported


def test_each_scale_moves_its_parameter_only():
    base = plant_params(VEH, 500.0, 1.0, ActuatorParams())
    expect = {"front_stiffness": ("ca_front_npr", 1.3), "rear_stiffness": ("ca_rear_npr", 1.3),
              "steering_ratio": ("steering_ratio", 1.3), "mass": ("mass_unladen_kg", 1.3),
              "rolling_resistance": ("rolling_resistance", 2.0), "drag": ("drag_area_m2", 0.5)}
    for name, (field, factor) in expect.items():
        p = plant_params(VEH, 500.0, 1.0, ActuatorParams(), scale={name: factor})
        assert getattr(p, field) == pytest.approx(getattr(base, field) * factor), name
    p = plant_params(VEH, 500.0, 1.0, ActuatorParams(), scale={"cg_position": 1.2})
    assert p.lf_m == pytest.approx(1.2 * base.lf_m) and p.lf_m + p.lr_m == pytest.approx(base.lf_m + base.lr_m)
    p = plant_params(VEH, 500.0, 1.0, ActuatorParams(), scale={"dead_time": 2.0, "lag": 0.5, "rate": 0.5})
    assert (p.actuator.dead_time_s, p.actuator.lag_s, p.actuator.max_rate_radps) == pytest.approx(
        (2 * base.actuator.dead_time_s, 0.5 * base.actuator.lag_s, 0.5 * base.actuator.max_rate_radps))
    p = plant_params(VEH, 500.0, 1.0, ActuatorParams(), scale={"yaw_inertia": 1.5})
    assert p.yaw_inertia_kgm2 == pytest.approx(base.yaw_inertia_kgm2 + 0.5 * VEH.yaw_inertia_kgm2)
    p = plant_params(VEH, 500.0, 1.0, ActuatorParams(), scale={"tyre_stiffness": 0.7})
    assert (p.ca_front_npr, p.ca_rear_npr) == pytest.approx((0.7 * base.ca_front_npr, 0.7 * base.ca_rear_npr))
    assert set(expect) | {"cg_position", "dead_time", "lag", "rate", "yaw_inertia", "tyre_stiffness"} == set(PLANT_SCALES)


def test_understeer_of_a_scaled_plant_by_hand():
    # near neutral steer (issue 14's vehicle): front x1.2, rear x0.7, no payload
    p = plant_params(VEH, 0.0, 1.0, scale={"front_stiffness": 1.2, "rear_stiffness": 0.7})
    L = VEH.wheelbase_m
    by_hand = 3030.0 / L * (2.108 / (2 * 1.2 * 170000.0) - 1.2 / (2 * 0.7 * 170000.0))
    assert linear_understeer_gradient(p) == pytest.approx(by_hand, rel=1e-12)


@pytest.mark.parametrize("text", ["front=1.2", "front_stiffness", "front_stiffness=x", "rear_stiffness=0",
                                  "rear_stiffness=nan"])
def test_bad_scales_are_refused(text):
    with pytest.raises(ValueError):
        parse_plant_scale(text)
    assert main(["sim", "straight", "--plant-scale", text]) == 2


def test_plant_file_and_scale_reach_the_truth_not_the_controller(tmp_path):
    van = ROOT / "config" / "euro_van.toml"
    opts = RunOptions("straight", plant_file=str(van), plant_scale={"rear_stiffness": 0.5}, load_kg=0.0, mu=1.0)
    p = rig_for(opts, Config(), make_scenario("straight")).params
    from pathtrackd.daemon.config import load_config
    v = load_config(van, environ={}).vehicle
    assert p.mass_kg == v.mass_unladen_kg and p.ca_rear_npr == 0.5 * v.cornering_stiffness_rear_npr
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle]\nmass_unladen_kg = -1\n")
    assert main(["sim", "straight", "--plant", str(bad)]) == 2


def test_field_profile_is_noisier_and_jumps():
    rtk, field = sensor_params("rtk"), sensor_params("field")
    assert field.pos_white_std >= 5 * rtk.pos_white_std and field.heading_white_std >= 5 * rtk.heading_white_std
    assert field.pos_outlier_probability > 0 == rtk.pos_outlier_probability
    with pytest.raises(ValueError):
        sensor_params("gps")
    assert set(SENSOR_PROFILES) == {"rtk", "field"}


def test_virtual_vehicle_takes_the_plant_scale_and_sensor_profile():
    import can

    from pathtrackd.sim.virtual_vehicle import VirtualVehicle
    bus = can.Bus(interface="virtual", channel="plant-apart")
    try:
        vv = VirtualVehicle(Config(), bus, "straight", plant_scale={"front_stiffness": 1.2, "rear_stiffness": 0.7},
                            sensors="field")
        assert vv.params.ca_front_npr == pytest.approx(1.2 * VEH.cornering_stiffness_front_npr)
        assert vv.params.ca_rear_npr == pytest.approx(0.7 * VEH.cornering_stiffness_rear_npr)
        assert vv.rig.sensors.p == sensor_params("field", outlier_probability=0.0)
        vv.reset("dlc", seed=1)                 # a new episode keeps the plant's own parameters
        assert vv.params.ca_rear_npr == pytest.approx(0.7 * VEH.cornering_stiffness_rear_npr)
    finally:
        bus.shutdown()


@pytest.mark.parametrize("driver", [False, True])
def test_the_safety_driver_holds_the_lane_the_automation_let_go(driver):
    """Nobody steers: the vehicle, 20 mrad off the path's heading, leaves the straight; the
    safety driver (HIL's restart case) takes the wheel after its reaction time and brings it back."""
    import can

    from pathtrackd.sim.driver import SafetyDriver
    from pathtrackd.sim.virtual_vehicle import VirtualVehicle
    bus = can.Bus(interface="virtual", channel="safety-driver")
    try:
        vv = VirtualVehicle(Config(), bus, "straight", safety_driver=SafetyDriver(1.0) if driver else None)
        vv.plant.s.psi += 0.02
        for k in range(2000):                         # 20 s, no STEER_COMMAND
            vv.step(k * 0.01)
        e = np.abs(vv.errors)
        if driver:
            assert vv.driver_cycles > 1800 and e.max() < 0.8 and e[-100:].max() < 0.1, (e.max(), e[-1])
        else:
            assert vv.driver_cycles == 0 and e[-1] > 2.0, e[-1]
    finally:
        bus.shutdown()


@pytest.mark.parametrize("timing", ["step", "arrival"])
def test_the_virtual_vehicle_acts_on_a_command_from_its_arrival_when_asked(timing):
    """``command_timing = "arrival"``: the period just past is driven by each command from its
    bus arrival (the time-weighted mean, checked against the frame's own timestamp); "step":
    the command in hand, whenever it came. On a real python-can bus (the virtual interface),
    the controller's frames encoded through the DBC."""
    import time

    import can

    from pathtrackd.drivers.can_codec import E2ECodec, load_dbc
    from pathtrackd.sim.virtual_vehicle import VirtualVehicle
    chan = f"command-timing-{timing}"
    vbus, cbus = can.Bus(interface="virtual", channel=chan), can.Bus(interface="virtual", channel=chan)
    applied = []
    try:
        vv = VirtualVehicle(Config(), vbus, "straight", command_timing=timing)
        advance = vv.rig.advance
        vv.rig.advance = lambda sw: (applied.append(sw), advance(sw))[1]      # the real plant still steps
        codec = E2ECodec(load_dbc(), rx=(), tx=("STEER_COMMAND",))
        stamps = []

        def command(angle):
            frame_id, data = codec.encode("STEER_COMMAND", {"SteeringWheelAngleCmd": angle, "SteerRequest": 1})
            msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
            cbus.send(msg)
            stamps.append(time.time())
        for angle in (0.1, 0.1):                        # E2E in sync, 0.1 rad in force
            command(angle)
            time.sleep(0.002)
        start = time.monotonic()
        vv.step(start)
        time.sleep(0.004)
        command(0.5)
        time.sleep(0.006)
        end_wall, end = time.time(), time.monotonic()
        vv.step(end)
        if timing == "step":
            assert applied[-1] == pytest.approx(0.5, abs=1e-3)
        else:                                          # 0.1 until the new one came, 0.5 after
            share = (end_wall - stamps[-1]) / (end - start)
            assert share < 0.97                        # the sleeps left it a part of the period
            assert applied[-1] == pytest.approx(0.1 + 0.4 * share, abs=0.01)
    finally:
        vbus.shutdown()
        cbus.shutdown()
