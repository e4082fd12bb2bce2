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


@pytest.mark.parametrize("bad,blocker", [(dict(autonomy_enabled=False), "autonomy_disabled"),
                                         (dict(driver_override=True), "driver_override"),
                                         (dict(inputs_fresh=False), "inputs_stale"),
                                         (dict(path_age_s=None), "no_path"), (dict(path_age_s=1.5), "path_stale"),
                                         (dict(lateral_error_m=1.2), "lateral_error"),
                                         (dict(heading_error_rad=-0.6), "heading_error"),
                                         (dict(lateral_error_m=None), "no_projection")])
def test_standby_engages_only_when_all_conditions_hold(bad, blocker):
    m = ModeMachine(ModesConfig())
    m.update(good(0.0))
    assert m.update(good(0.01, **bad)) == STANDBY
    assert m.update(good(0.02, **bad)) == STANDBY
    # the summary says why it waited: each cycle under the first condition unmet
    assert {k: n for k, n in m.waiting.items() if n} == {blocker: 2}


@pytest.mark.parametrize("cause,limit", [(dict(inputs_fresh=False), 0.2), (dict(path_age_s=1.2), 3.0),
                                         (dict(solver_fallback=True), 0.2)])
def test_degraded_then_standby_after_its_limit(cause, limit):
    m = active()
    assert m.update(good(1.0, **cause)) == DEGRADED
    assert m.update(good(1.0 + limit - 0.01, **cause)) == DEGRADED
    assert m.update(good(1.0 + limit, **cause)) == STANDBY


def test_each_cause_counts_from_its_own_onset():
    """INTERFACES §5: the condition lasts 200 ms for inputs or 3 s for the path. Seen loaded over
    the bus: an input blip 0.2 s or more into a stale path handed back at once, as input_timeout
    (the inputs' 0.2 s counted from when the path went stale)."""
    m = active()
    stale = dict(path_age_s=1.2)
    assert m.update(good(1.0, **stale)) == DEGRADED and m.reason == "path_stale"
    t = 1.0
    for _ in range(100):                              # a 10 ms input blip each 0.1 s for 2.5 s
        t += 0.1
        assert m.update(good(t, inputs_fresh=False, **stale)) == DEGRADED, t
        assert m.update(good(t + 0.01, **stale)) == DEGRADED, t
        if t >= 3.5:
            break
    assert m.update(good(4.0, **stale)) == STANDBY and m.reason == "path_stale"    # 3 s after it went stale
    # and inputs stale for their own 0.2 s within a stale path: the hand-back names them
    m = active()
    m.update(good(1.0, **stale))
    m.update(good(2.0, inputs_fresh=False, **stale))
    assert m.update(good(2.19, inputs_fresh=False, **stale)) == DEGRADED
    assert m.update(good(2.2, inputs_fresh=False, **stale)) == STANDBY and m.reason == "input_timeout"
    # a cause that clears and comes back starts again
    m = active()
    m.update(good(1.0, inputs_fresh=False))
    m.update(good(1.15, inputs_fresh=False, solver_fallback=True))
    assert m.update(good(1.2, solver_fallback=True)) == DEGRADED          # the fallback began at 1.15
    assert m.update(good(1.34, solver_fallback=True)) == DEGRADED
    assert m.update(good(1.35, solver_fallback=True)) == STANDBY and m.reason == "solver_fallback"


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


def test_engage_hold_after_a_handback():
    """INTERFACES §5: after a hand-back the engage conditions must hold without a break for
    engage_hold_s before the controller engages again; the first engagement needs no hold."""
    m = active()                                        # engaged at once (no hand-back yet)
    assert (m.handbacks, m.engagements) == (0, 1)
    assert m.update(good(0.02, lateral_error_m=2.5)) == STANDBY     # hand-back
    assert m.handbacks == 1
    # a condition that comes and goes (every other cycle) never re-engages
    t = 0.03
    for k in range(200):
        bad = {"lateral_error_m": 1.5} if k % 2 else {}       # the last of them a break
        assert m.update(good(t, **bad)) == STANDBY, k
        t += 0.01
    # held without a break: engages once 0.5 s have passed, not before
    start = t
    while m.update(good(t)) == STANDBY:
        t += 0.01
    assert t - start == pytest.approx(ModesConfig().engage_hold_s, abs=1e-6)
    assert (m.handbacks, m.engagements) == (1, 2)


def test_a_flickering_fault_causes_one_handback():
    """The path alternates with a far one each cycle (issue 21's first row): one hand-back, no toggling."""
    m = active()
    modes = []
    t = 0.02
    for k in range(200):                                 # 2 s
        modes.append(m.update(good(t, lateral_error_m=2.5 if k % 10 == 5 else 0.1)))
        t += 0.01
    toggles = sum(1 for a, b in zip(modes, modes[1:]) if a != b)
    assert m.handbacks == 1 and toggles == 1
