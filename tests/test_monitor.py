"""The runtime monitor of the closed loop (daemon/core/monitor.py), on hand-made signals, and
the MPC's predicted lateral error against a step-by-step roll-out of its model."""

import math

import numpy as np
import pytest

from pathtrackd.daemon.config import config_from_dict, tracker_params
from pathtrackd.daemon.core.model import ErrorModel, LateralParams
from pathtrackd.daemon.core.monitor import LoopMonitor
from pathtrackd.daemon.core.mpc import MpcController
from pathtrackd.daemon.core.types import Bounds
from helpers import core

T = 0.01
RATE = 8.0                                    # rad/s at the wheel, the default bound


def monitor(**over):
    return LoopMonitor(core("monitor", **over), T, RATE)


def feed(mon, errors, commands, measured=None):
    measured = commands if measured is None else measured
    out = None
    for e, c, m in zip(errors, commands, measured):
        out = mon.update(e, c, m)
    return out


def triangle(phases, seconds_per_phase, rate=RATE):
    """A command that ramps at ``rate`` up and down, ``phases`` times (reversals = phases - 1)."""
    n = int(round(seconds_per_phase / T))
    cmd, x = [], 0.0
    for p in range(phases):
        sign = 1 if p % 2 == 0 else -1
        for _ in range(n):
            x += sign * rate * T
            cmd.append(x)
    return cmd


def test_bang_bang_steering_with_four_reversals_is_an_oscillation_three_are_a_manoeuvre():
    manoeuvre = triangle(4, 0.4)              # out, back, out, back: the MPC's own re-plan manoeuvre
    assert feed(monitor(), [0.0] * len(manoeuvre), manoeuvre) is None
    chatter = triangle(12, 0.2)               # 11 reversals at the rate bound in 2.4 s
    mon = monitor()
    assert feed(mon, [0.12] * len(chatter), chatter) == "oscillation"
    assert mon.fallback and mon.handback is None
    slow = triangle(12, 0.2, rate=0.5 * RATE)  # the same shape below the rate bound: a legitimate weave
    assert feed(monitor(), [0.12] * len(slow), slow) is None


def test_a_chattering_command_while_the_van_tracks_is_counted_not_a_fallback():
    """The same bang-bang command with |e_d| below saturation_min_error_m in the window (a slow
    actuator filters it; on the geometric law the lane change went 0.6-0.7 m off): counted
    ``chatter`` once per spell, the MPC keeps steering; the error growing past the bound in
    the same spell is an oscillation."""
    chatter = triangle(12, 0.2)
    mon = monitor()
    assert feed(mon, [0.09] * len(chatter), chatter) is None
    assert mon.findings == {"chatter": 1} and not mon.fallback
    more = [chatter[-1] + c for c in triangle(6, 0.2)]        # the chatter goes on
    assert feed(mon, [0.09] * len(more), more) is None and mon.findings == {"chatter": 1}
    assert feed(mon, [0.11] * 5, more[:5]) == "oscillation"


def test_an_error_that_swings_through_the_path_is_an_oscillation():
    e = list(np.linspace(-1.0, 0.25, 100))    # a re-plan 1 m away closed, 0.25 m beyond: not yet
    mon = monitor()
    assert feed(mon, e, [0.0] * len(e)) is None
    assert feed(mon, [0.31], [0.0]) == "oscillation"
    small = list(np.linspace(-0.45, 0.4, 100))   # never armed (below 0.5 m): a lane change's wobble
    assert feed(monitor(), small, [0.0] * len(small)) is None


def test_a_path_step_and_its_step_back_are_re_plans_not_a_swing():
    """The road table's 0.5 m re-plan: the path steps aside (the error jumps to -0.5 m with the
    new path), the loop settles, the path steps back (+0.5 m). The step back used to read as a
    swing through the path from the first step's arming, and the geometric law took over (9-14
    steering reversals instead of 1). A swing that follows a re-plan is still one."""
    mon = monitor()
    e = [0.0] * 50
    mon.path_changed()
    e_step = [-0.5] + list(np.linspace(-0.5, 0.0, 200)) + [0.0] * 100
    assert feed(mon, e, [0.0] * len(e)) is None
    mon.path_changed()
    assert feed(mon, e_step, [0.0] * len(e_step)) is None
    mon.path_changed()
    back = [0.45] + list(np.linspace(0.45, -0.01, 200))      # the filtered error, a little short of the step
    assert feed(mon, back, [0.0] * len(back)) is None and not mon.fallback
    # after a re-plan, a loop that swings through the path to the other side: caught
    mon = monitor()
    feed(mon, [0.0] * 10, [0.0] * 10)
    mon.path_changed()
    swing = [-1.0] + list(np.linspace(-1.0, 0.4, 150))
    assert feed(mon, swing, [0.0] * len(swing)) == "oscillation"
    # a path message that does not move the error (the planner's 10 Hz) keeps the arming
    mon = monitor()
    feed(mon, list(np.linspace(-1.0, 0.0, 100)), [0.0] * 100)
    mon.path_changed()
    assert feed(mon, list(np.linspace(0.0, 0.35, 40)), [0.0] * 40) == "oscillation"


def test_a_prediction_that_misses_for_0_3_s_is_found_and_a_new_path_forgets_them():
    mon = monitor()
    for k in range(100):
        mon.predict(50, 0.0)                  # every cycle predicts e_d = 0 half a second ahead
        out = mon.update(0.35 if 50 <= k < 75 else 0.0, 0.0, 0.0)
    assert out is None                        # 25 cycles of misses: below the 0.3 s that make a finding
    mon = monitor()
    found = None
    for k in range(120):
        mon.predict(50, 0.0)
        if mon.update(0.0 if k < 50 else 0.35, 0.0, 0.0) and found is None:
            found = k
    assert found is not None and 50 + 28 <= found <= 50 + 31
    mon = monitor()
    for k in range(60):
        mon.predict(50, 0.0)
        mon.update(0.0, 0.0, 0.0)
    mon.path_changed()                        # the path stepped 1 m: old predictions are void
    assert feed(mon, [1.0] * 60, [0.0] * 60) is None


def test_divergence_on_the_fallback_law_asks_for_a_hand_back():
    mon = monitor()
    chatter = triangle(12, 0.2)
    feed(mon, [0.2] * len(chatter), chatter)
    assert mon.reason == "oscillation"
    grow = list(np.linspace(0.5, 1.2, 80))
    assert feed(mon, grow, [chatter[-1]] * len(grow)) == "divergence" and mon.handback == "divergence"
    mon.reset()
    assert mon.reason is None and not mon.fallback


def live_actuator(commands, dead_s=0.06, lag_s=0.08):
    """An actuator of our plant's kind written out by hand: dead time, then a first-order lag."""
    d = int(round(dead_s / T))
    out, y = [], commands[0]
    a = math.exp(-T / lag_s)
    for k in range(len(commands)):
        u = commands[max(k - d, 0)]
        y = a * y + (1 - a) * u
        out.append(round(y, 3))               # the DBC's 0.001 rad steps
    return out


@pytest.mark.parametrize("shape", ["ramp", "step", "sine"])
def test_a_live_actuator_is_never_unresponsive(shape):
    n = 400
    if shape == "ramp":
        cmd = [min(k * T, 1.5) * 1.0 for k in range(n)]                  # 1 rad/s into a curve
    elif shape == "step":
        cmd = [0.0] * 100 + [0.3] * 100 + [-0.2] * 200                   # steps, the worst case for a dead time
    else:
        cmd = [0.5 * math.sin(2 * math.pi * 1.5 * k * T) for k in range(n)]
    assert feed(monitor(), [0.0] * n, cmd, live_actuator(cmd)) is None


def test_a_frozen_angle_is_found_within_0_3_s_of_the_freeze():
    cmd = [k * T * 1.0 for k in range(300)]                               # the first curve: 1 rad/s
    meas = live_actuator(cmd)
    freeze = 100
    frozen = meas[:freeze] + [meas[freeze]] * (len(cmd) - freeze)
    mon = monitor()
    for k in range(len(cmd)):
        if mon.update(0.0, cmd[k], frozen[k]):
            break
    assert mon.reason == "actuator_unresponsive" and mon.handback == "actuator_unresponsive"
    assert (k - freeze) * T <= 0.3
    still = [0.2] * 300                                                   # nothing commanded: nothing to say
    assert feed(monitor(), [0.0] * 300, still, [0.2] * 300) is None


def test_the_mpc_predicted_lateral_error_is_a_roll_out_of_its_model():
    """The condensed prediction (free response + Theta dU, weighted rows unscaled) against the
    model's one-step recursion driven by the plan's increments, written out here."""
    cfg = tracker_params(config_from_dict({}, environ={}))
    params = LateralParams.from_vehicle(cfg.vehicle)
    model = ErrorModel(params, T, cfg.mpc.prediction_step_s).build(3500.0, 14.0)
    ctrl = MpcController(cfg.mpc)
    xi0 = np.array([0.4, -0.1, 0.03, 0.0, 0.01])
    n = cfg.mpc.prediction_horizon
    kappa = np.full(n + 1, 0.01)
    res = ctrl.solve(xi0, model, kappa, Bounds(-0.3, 0.3, 8.0 / 22.0 * T), kappa[:-1])
    assert res.ok
    x = xi0.copy()
    for j in range(n):
        du = ctrl.last_du[j] if j < cfg.mpc.control_horizon else 0.0
        x = model.pak @ x + model.pbk * du + model.pck * (model.speed_mps * kappa[j])
        assert ctrl.predicted_lateral_error(j + 1) == pytest.approx(x[0], abs=1e-9), j
    assert ctrl.predicted_lateral_error(0) is None and ctrl.predicted_lateral_error(n + 1) is None


def test_nothing_is_judged_on_stale_inputs():
    """DEGRADED on stale inputs steers on the last good values: the measured angle is still by
    definition. A vcan interface taken down mid-drive made the monitor find the actuator
    unresponsive (the vcan guest's test_interface_down_*); the windows start again after it."""
    cmd = [k * T * 1.0 for k in range(300)]
    mon = monitor()
    for k in range(300):
        mon.update(0.0, cmd[k], 0.2, inputs_fresh=False)          # frozen: the last good value
    assert mon.reason is None
    meas = live_actuator(cmd)
    assert feed(mon, [0.0] * 300, cmd, meas) is None               # fresh again, a live actuator
