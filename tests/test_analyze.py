"""`pathtrackd analyze`: the linear closed loop, checked against scipy and against the nonlinear simulator."""


import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from pathtrackd.daemon.config import Config, config_from_dict
from pathtrackd.tools.analyze import ClosedLoop, discretise, expm, plant_matrices
from pathtrackd.sim.plant import ActuatorParams, linear_understeer_gradient, plant_params
from pathtrackd.sim.runner import RunOptions, run

CFG = Config()


def test_expm_matches_scipy():
    rng = np.random.default_rng(3)
    for scale in (0.01, 1.0, 30.0):
        a = rng.normal(size=(7, 7)) * scale
        ref = scipy.linalg.expm(a)
        assert np.abs(expm(a) - ref).max() <= 1e-10 * max(1.0, np.abs(ref).max())


def test_zero_order_hold_matches_scipy():
    pp = plant_params(CFG.vehicle, 1000.0, 1.0, ActuatorParams())
    a, b, _ = plant_matrices(pp, 25.0)
    ad, bd = discretise(a, b, 0.01)
    ref = scipy.signal.cont2discrete((a, b.reshape(-1, 1), np.eye(5), np.zeros((5, 1))), 0.01, method="zoh")
    assert np.allclose(ad, ref[0], atol=1e-12) and np.allclose(bd, ref[1][:, 0], atol=1e-12)


@pytest.mark.parametrize("scale", [{}, {"front_stiffness": 1.4, "rear_stiffness": 0.6}])
def test_linear_plant_has_the_steady_yaw_gain_of_its_understeer_gradient(scale):
    # hand-derived: steady cornering r / delta = V / (L + K_us V^2)
    pp = plant_params(CFG.vehicle, 500.0, 1.0, ActuatorParams(), scale=scale)
    v = 20.0
    a, b, _ = plant_matrices(pp, v)
    sub = np.ix_([1, 3], [1, 3])                     # v_y, r with delta held
    x = np.linalg.solve(a[sub], -a[[1, 3], 4])       # per unit delta
    L = pp.lf_m + pp.lr_m
    assert x[1] == pytest.approx(v / (L + linear_understeer_gradient(pp) * v * v), rel=1e-9)


def _sim_straight(overrides):
    return run(RunOptions("straight", speed_kmh=29.0 * 3.6, sensors="field", overrides=overrides)).metrics


def test_an_unstable_linear_loop_oscillates_in_the_simulator_and_a_stable_one_does_not():
    """No delay propagation (the paper's PD compensator alone): analyze finds a growing mode
    near 2 Hz at 29 m/s, and the nonlinear plant with field sensors grows into a limit
    cycle (held by the gate's lateral-acceleration bound, at a lower frequency than the
    linear mode's); the default loop is stable in both."""
    plant = plant_params(CFG.vehicle, 1000.0, 1.0, ActuatorParams())
    bad = config_from_dict({"steering": {"delay_propagation_s": 0.0}}, environ={})
    lin_bad = ClosedLoop(bad, plant).analyse(29.0)
    lin_good = ClosedLoop(CFG, plant).analyse(29.0)
    assert lin_bad.spectral_radius > 1.0 and lin_bad.mode_damping < 0
    assert lin_good.spectral_radius < 1.0 and lin_good.mode_damping > 0.03
    m_bad = _sim_straight({"steering": {"delay_propagation_s": 0.0}, "monitor": {"enabled": False}})
    m_good = _sim_straight({})
    assert m_bad["oscillation"] and m_bad["max_lateral_error_m"] > 0.1
    assert not m_good["oscillation"] and m_good["max_lateral_error_m"] < 0.05 and m_good["monitor"] == ""
    # with the runtime monitor on, the unstable loop is caught and handed to the geometric law
    m_caught = _sim_straight({"steering": {"delay_propagation_s": 0.0}})
    assert m_caught["monitor"] in ("oscillation", "prediction_gap") and not m_caught["oscillation"]


def test_critical_speed_falls_towards_oversteer():
    crit = {}
    for name, scale in (("nominal", {}), ("oversteer", {"front_stiffness": 1.4, "rear_stiffness": 0.6})):
        pp = plant_params(CFG.vehicle, 1000.0, 1.0, ActuatorParams(), scale=scale)
        crit[name] = ClosedLoop(CFG, pp).critical_speed(hi=70.0)
    # the oversteering plant has a critical speed (at or above the 36 m/s); the
    # nominal one is stable higher up, or throughout the search
    assert crit["oversteer"] is not None and crit["oversteer"] >= 36.0
    assert crit["nominal"] is None or crit["nominal"] > crit["oversteer"]


def test_analyze_command_prints_one_json_object(capsys):
    import json

    from pathtrackd.cli import main
    assert main(["analyze", "--json", "--speed", "29", "--plant-scale", "front_stiffness=1.2,rear_stiffness=0.7",
                 "--max-speed", "50"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["spectral_radius"] < 1.0 and out["least_damped_mode_damping"] > 0
    assert out["critical_speed_mps"] is None or out["critical_speed_mps"] > 36.0
    assert out["plant_scale"] == {"front_stiffness": 1.2, "rear_stiffness": 0.7}
    assert main(["analyze", "--plant-scale", "rear=2"]) == 2
