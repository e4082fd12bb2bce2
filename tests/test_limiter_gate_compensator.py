"""Rollover limiter, output gate and steering-delay compensator."""

import numpy as np
import pytest

from pathtrackd.daemon.core.compensator import SteerCompensator
from pathtrackd.daemon.core.gate import OutputGate
from pathtrackd.daemon.core.limiter import RolloverLimiter, load_transfer_ratio, sprung_cg_height
from pathtrackd.daemon.core.model import LateralParams
from helpers import core

VEH = core("vehicle")
LIM = RolloverLimiter(VEH, LateralParams.from_vehicle(VEH), 0.7)


def test_bound_hand_computed_case():
    # m = 4030 kg (full load), V = 15 m/s: m_s = 4030 - 450 = 3580 kg, H_s = 1.05 m,
    # a_y,max = 0.7 * 4030 * 9.80665 * 1.75 / (2 * 3580 * 1.05) = 6.4396 m/s^2,
    # K_us = 4030 / 3.308 * (2.108 - 1.2) / 340000 = 3.2535e-3 rad/(m/s^2),
    # delta_L = atan(6.4396 * (3.308 + 3.2535e-3 * 225) / 225) = 0.11512 rad
    assert LIM.max_lateral_accel(4030.0) == pytest.approx(6.4396, abs=1e-4)
    assert LIM.front_wheel_bound(4030.0, 15.0) == pytest.approx(0.11512, abs=1e-5)


def test_bound_tightens_with_speed_and_payload():
    speeds = np.arange(2.0, 40.0, 0.5)
    for mass in (3030.0, 3530.0, 4030.0):
        bounds = np.array([LIM.front_wheel_bound(mass, v) for v in speeds])
        assert np.all(np.diff(bounds) < 0)
    for v in (5.0, 10.0, 13.89, 20.0, 30.0):
        b = [LIM.front_wheel_bound(m, v) for m in (3030.0, 3530.0, 4030.0)]
        assert b[0] > b[1] > b[2]


def test_ltr_at_the_bound_equals_ltr_max():
    # the steady-state a_y the bound allows loads the outer wheels to exactly LTR_max
    for mass in (3030.0, 4030.0):
        assert load_transfer_ratio(VEH, mass, LIM.max_lateral_accel(mass)) == pytest.approx(0.7)
        assert load_transfer_ratio(VEH, mass, -LIM.max_lateral_accel(mass)) == pytest.approx(-0.7)
    assert sprung_cg_height(VEH, 3030.0) == VEH.sprung_cg_height_unladen_m
    assert sprung_cg_height(VEH, 2900.0) == VEH.sprung_cg_height_unladen_m
    assert sprung_cg_height(VEH, 4030.0) == pytest.approx(VEH.sprung_cg_height_laden_m)


def make_gate(**gate):
    return OutputGate(core("steering"), core("gate", **gate), VEH, LateralParams.from_vehicle(VEH), 0.01)


def test_gate_counts_each_check():
    g = make_gate()
    out, acted = g.apply(0.05, 0.0, 10.0)
    assert out == 0.05 and acted == ()
    out, acted = g.apply(0.5, 0.0, 10.0)                     # 8 rad/s * 10 ms = 0.08 rad per cycle
    assert out == pytest.approx(0.08) and acted == ("rate",)
    out, acted = g.apply(float("nan"), 0.3, 10.0)
    assert out == 0.3 and acted == ("non_finite",)
    out, acted = g.apply(20.0, 7.99, 1.0)
    assert out == 8.0 and acted == ("angle",)
    bound = g.lateral_accel_bound(25.0)
    out, acted = g.apply(bound + 0.05, bound, 25.0)
    assert out == pytest.approx(bound) and acted == ("lateral_accel",)
    assert g.counts == {"non_finite": 1, "angle": 1, "lateral_accel": 1, "rate": 1}


def test_gate_lateral_accel_bound_hand_computed():
    # K_us at mass_min 2700 kg: 2700/3.308*0.908/340000 = 2.1797e-3; V = 20 m/s:
    # delta = 6 * (3.308 + 2.1797e-3 * 400) / 400 = 0.062697 rad front wheel, x 22 at the wheel
    assert make_gate().lateral_accel_bound(20.0) == pytest.approx(22 * 0.062697, rel=1e-4)


def test_compensator_hand_sequence_and_bound():
    c = SteerCompensator(kp=0.5, kd=0.2, limit_rad=0.03)
    assert c.update(0.02, 0.0) == pytest.approx(0.5 * 0.02)                     # first: no derivative kick
    assert c.update(0.03, 0.01) == pytest.approx(0.5 * 0.02 + 0.2 * 0.0)
    assert c.update(0.03, 0.02) == pytest.approx(0.5 * 0.01 + 0.2 * (0.01 - 0.02))
    assert c.update(0.5, 0.0) == 0.03                                           # bounded
    assert c.update(-0.5, 0.0) == -0.03
    c.reset()
    assert c.update(0.0, 0.0) == 0.0
