"""Mode machine: every transition of docs/interfaces.md §5."""

import pytest

from pathtrackd.daemon.config import ModesConfig
from pathtrackd.daemon.modes import ACTIVE, DEGRADED, FAULT, INIT, STANDBY, ModeInputs, ModeMachine


def good(now, **kw):
    base = dict(now=now, inputs_fresh=True, seen_all_inputs=True, path_age_s=0.1, autonomy_enabled=True,
                driver_override=False, lateral_error_m=0.1, heading_error_rad=0.05, solver_fallback=False)
    return ModeInputs(**(base | kw))


def active():
    m = ModeMachine(ModesConfig())
    assert m.update(good(0.0)) == STANDBY
    assert m.update(good(0.01)) == ACTIVE
    return m


def test_init_waits_for_every_input():
    m = ModeMachine(ModesConfig())
    assert m.update(good(0.0, seen_all_inputs=False)) == INIT
    assert m.update(good(0.0, inputs_fresh=False)) == INIT
    assert m.update(good(0.0)) == STANDBY


@pytest.mark.parametrize("bad", [dict(autonomy_enabled=False), dict(driver_override=True), dict(inputs_fresh=False),
                                 dict(path_age_s=None), dict(path_age_s=1.5), dict(lateral_error_m=1.2),
                                 dict(heading_error_rad=-0.6), dict(lateral_error_m=None)])
def test_standby_engages_only_when_all_conditions_hold(bad):
    m = ModeMachine(ModesConfig())
    m.update(good(0.0))
    assert m.update(good(0.01, **bad)) == STANDBY


@pytest.mark.parametrize("cause,limit", [(dict(inputs_fresh=False), 0.2), (dict(path_age_s=1.2), 3.0),
                                         (dict(solver_fallback=True), 0.2)])
def test_degraded_then_standby_after_its_limit(cause, limit):
    m = active()
    assert m.update(good(1.0, **cause)) == DEGRADED
    assert m.update(good(1.0 + limit - 0.01, **cause)) == DEGRADED
    assert m.update(good(1.0 + limit, **cause)) == STANDBY


def test_degraded_recovers_to_active():
    m = active()
    m.update(good(1.0, inputs_fresh=False))
    assert m.update(good(1.1)) == ACTIVE


@pytest.mark.parametrize("cause", [dict(driver_override=True), dict(autonomy_enabled=False), dict(lateral_error_m=2.5)])
@pytest.mark.parametrize("from_degraded", [False, True])
def test_immediate_handback(cause, from_degraded):
    m = active()
    if from_degraded:
        m.update(good(1.0, path_age_s=1.5))
    assert m.update(good(1.05, **cause)) == STANDBY


def test_fault_is_terminal():
    m = active()
    m.fault()
    assert m.mode == FAULT
    assert m.update(good(2.0)) == FAULT
