"""Plausibility across signals (drivers/plausibility.py), on hand-made frame sequences."""

import math

import pytest

from pathtrackd.drivers.plausibility import MotionPlausibility, PlausibilityParams

V, T = 14.0, 0.01


def drive(plaus, seconds, t0=0.0, x0=0.0, heading=0.0, yaw_rate=0.0, pos=lambda t, x, y: (x, y),
          head=lambda t, h: h):
    """Frames of a vehicle at V along ``heading`` turning at ``yaw_rate``; ``pos`` and ``head``
    may falsify what the INS reports. Returns (accepted positions, accepted headings)."""
    ok_pos = ok_head = 0
    x, y, h = x0, 0.0, heading
    for k in range(int(round(seconds / T))):
        t = t0 + k * T
        plaus.accept("CHASSIS_MOTION", {"VehicleSpeed": V, "YawRate": yaw_rate}, t)
        ok_head += plaus.accept("INS_ATTITUDE", {"Heading": head(t, h)}, t)
        px, py = pos(t, x, y)
        ok_pos += plaus.accept("INS_POSITION", {"PosX": px, "PosY": py}, t)
        x += V * T * math.cos(h + 0.5 * yaw_rate * T)
        y += V * T * math.sin(h + 0.5 * yaw_rate * T)
        h += yaw_rate * T
    return ok_pos, ok_head


def test_a_clean_drive_is_plausible_straight_and_in_a_curve():
    p = MotionPlausibility()
    assert drive(p, 5.0) == (500, 500)
    p = MotionPlausibility()
    assert drive(p, 5.0, yaw_rate=0.3) == (500, 500)             # R = 47 m at 14 m/s
    assert p.rejected == {"position": 0, "heading_jump": 0, "heading_drift": 0}


def test_one_position_jump_and_a_replayed_old_frame_are_implausible():
    p = MotionPlausibility()
    jump = lambda t, x, y: (x, y + 2.0) if abs(t - 2.0) < T / 2 else (x, y)
    assert drive(p, 4.0, pos=jump) == (399, 400) and p.rejected["position"] == 1
    p = MotionPlausibility()
    old = lambda t, x, y: (x - 2.0 * V, y) if abs(t - 2.0) < T / 2 else (x, y)   # the frame of 2 s ago
    assert drive(p, 4.0, pos=old)[0] == 399


def test_half_a_second_off_is_refused_and_the_true_position_taken_again_after_it():
    p = MotionPlausibility()
    off = lambda t, x, y: (x, y + 2.0) if 2.0 <= t < 2.5 else (x, y)
    assert drive(p, 4.0, pos=off)[0] == 400 - 50 and p.reanchored == 0


def test_an_offset_that_persists_becomes_the_new_reference_after_reanchor_s():
    p = MotionPlausibility()
    shifted = lambda t, x, y: (x, y + 2.0) if t >= 2.0 else (x, y)    # an INS re-convergence
    accepted, _ = drive(p, 5.0, pos=shifted)
    assert p.reanchored == 1 and abs(accepted - 400) <= 1             # refused for 1 s, then followed


def test_a_heading_jump_is_implausible():
    p = MotionPlausibility()
    jump = lambda t, h: h + 0.05 if abs(t - 2.0) < T / 2 else h
    assert drive(p, 4.0, head=jump)[1] == 399 and p.rejected["heading_jump"] == 1


def test_a_heading_drifting_1_mrad_per_s_is_found_on_a_straight():
    p = MotionPlausibility()
    drift = lambda t, h: h + 0.001 * max(t - 5.0, 0.0)
    _, heads = drive(p, 30.0, head=drift)
    # 15 mrad off the course after 15 s of drift, confirmed 1 s later: refused from t = 21 s on
    assert p.heading_drifting and p.rejected["heading_drift"] == pytest.approx(3000 - 2100, abs=30)
    assert p.rejected["heading_jump"] == 0


def test_the_drift_check_waits_in_a_curve():
    """Turning, the course of a 1 s chord is not the heading: no judgement there."""
    p = MotionPlausibility()
    drift = lambda t, h: h + 0.001 * t
    assert drive(p, 30.0, yaw_rate=0.1, head=drift)[1] == 3000 and not p.heading_drifting


def test_disabled_accepts_everything():
    p = MotionPlausibility(PlausibilityParams(enabled=False))
    assert drive(p, 2.0, pos=lambda t, x, y: (x + 50.0, y))[0] == 200


def test_the_config_section_and_the_defaults_are_the_same():
    """ChassisCan without a config uses PlausibilityParams(); the daemon the [plausibility]
    section: the two must agree, field for field."""
    from dataclasses import fields

    from pathtrackd.daemon.config import Config, PlausibilityConfig, plausibility_params
    assert plausibility_params(Config()) == PlausibilityParams()
    assert {f.name for f in fields(PlausibilityParams)} == set(PlausibilityConfig.model_fields)
