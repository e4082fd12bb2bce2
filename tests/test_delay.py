"""The steering actuator's delay learner (daemon/core/delay.py, issue 22) against an actuator
written out here by hand: a dead time of whole periods, a first-order lag, a rate bound."""

import math
from collections import deque

import numpy as np
import pytest

from helpers import core

T = 0.01


def actuator_run(dead_s, lag_s, seconds=60.0, rate_radps=8.0, seed=0, command=None, noise=0.001):
    """(command, measured) pairs per cycle: the command (by default two sines and a random
    step every 0.5 s, as an MPC's corrections come; or ``command(t)``) through the dead time,
    the lag and the rate bound, the angle measured one period later with white noise and the
    bus's 0.001 rad resolution. Smooth sines alone do not tell a dead time from a lag (both
    are phase at low frequency): the learner then splits their sum 15 ms off."""
    rng = np.random.default_rng(seed)
    steps = rng.uniform(-0.08, 0.08, int(seconds / 0.5) + 2)
    dead = deque([0.0] * int(round(dead_s / T)))
    blend = 1.0 - math.exp(-T / lag_s)
    y = 0.0
    out = []
    for k in range(int(round(seconds / T))):
        t = k * T
        u = command(t) if command else (0.4 * math.sin(0.9 * t) + 0.15 * math.sin(3.1 * t + 1.0)
                                        + steps[int(t / 0.5)])
        meas = round((y + noise * rng.standard_normal()) / 0.001) * 0.001
        out.append((u, meas))
        dead.append(u)
        target = dead.popleft() if len(dead) > 1 or dead_s > 0 else u
        move = (target - y) * blend
        y += max(-rate_radps * T, min(rate_radps * T, move))
    return out


def learner(**overrides):
    from pathtrackd.daemon.core.delay import ActuatorDelayEstimator
    return ActuatorDelayEstimator(core("estimator", **overrides), T, 0.06, 0.08, 8.0)


@pytest.mark.parametrize("dead_s, lag_s", [(0.03, 0.08), (0.06, 0.08), (0.12, 0.08), (0.06, 0.04), (0.06, 0.16)])
def test_the_dead_time_and_the_lag_are_the_actuators(dead_s, lag_s):
    """The issue's target: within 10 ms of the dead time over x0.5..x2, confident (measured:
    within 1 ms; the lag within 5 %)."""
    est = learner()
    for u, y in actuator_run(dead_s, lag_s):
        est.update(u, y)
    assert est.confident
    assert est.dead_time_s == pytest.approx(dead_s, abs=0.01)
    assert est.lag_s == pytest.approx(lag_s, rel=0.1)
    assert est.dead_time_std_s < 0.005


def test_a_still_command_teaches_nothing_and_nothing_drifts():
    """A straight road: the command still (below delay_min_command_rate_radps) but for the
    measured angle's noise: no sample enters, the estimate stays where the manoeuvres left it."""
    est = learner()
    for u, y in actuator_run(0.09, 0.08, seconds=30.0):
        est.update(u, y)
    straight = actuator_run(0.09, 0.08, seconds=120.0, command=lambda t: 0.01, seed=3)
    for u, y in straight[:100]:                                  # the step onto the straight
        est.update(u, y)
    before = (est.dead_time_s, est.lag_s, est.samples)
    for u, y in straight[100:]:                                  # then two minutes of it
        est.update(u, y)
    assert (est.dead_time_s, est.lag_s, est.samples) == before
    assert est.dead_time_s == pytest.approx(0.09, abs=0.01)


def test_a_rate_limited_actuator_is_not_taken_for_a_longer_delay():
    """Fast commands drive the actuator into its rate bound; those samples stay out, and the
    rest still give the dead time (with them the lag model reads the rate limit as delay)."""
    fast = lambda t: 2.0 * math.sin(6.0 * t)                                    # 12 rad/s > 8 rad/s
    est = learner()
    for u, y in actuator_run(0.06, 0.08, command=fast):
        est.update(u, y)
    assert est.dead_time_s == pytest.approx(0.06, abs=0.01)
    loose = learner(delay_max_rate_share=1.0)
    for u, y in actuator_run(0.06, 0.08, command=fast):
        loose.update(u, y)
    assert abs(loose.dead_time_s - 0.06) > abs(est.dead_time_s - 0.06)


def test_restore_floors_the_std_and_stale_inputs_break_the_history():
    est = learner()
    est.restore(0.09, 0.0, 0.05)
    assert est.dead_time_s == 0.09 and est.lag_s == 0.05
    assert est.dead_time_std_s == core("estimator").delay_restore_std_s and not est.confident
    assert est.usable_std_s == est.dead_time_std_s                 # enters the propagation at once
    est.restore(5.0, 0.001, 9.0)
    assert est.dead_time_s == pytest.approx(core("estimator").delay_max_dead_time_s) and est.lag_s == 0.5
    fresh = learner()
    assert math.isinf(fresh.usable_std_s)
    for u, y in actuator_run(0.06, 0.08, seconds=2.0):
        assert not fresh.update(u, y, fresh=False)
    assert fresh.samples == 0
