"""Mode machine of the daemon (docs/interfaces.md §5). Pure: the caller passes the time.

INIT -> STANDBY   every input has been fresh once.
STANDBY -> ACTIVE autonomy enabled, no driver override, all inputs fresh, a path not
                  older than path_stale_s, vehicle within engage_max_lateral_error_m and
                  engage_max_heading_error_rad of it; after a hand-back these must hold
                  without a break for engage_hold_s first (the engage hold: a fault that
                  comes and goes causes one hand-back, never a toggling SteerRequest).
ACTIVE -> DEGRADED an input stale, the path stale, or a solver fallback. DEGRADED keeps
                  steering on the last good data, and returns to ACTIVE when the cause clears.
DEGRADED -> STANDBY the cause lasted degraded_inputs_s (inputs, solver) or degraded_path_s
                  (path).
ACTIVE|DEGRADED -> STANDBY at once on driver override, autonomy disabled, |e_d| above
                  handback_lateral_error_m, a foreign sender of our frame ids (no
                  engagement either while one was seen within the last second), or a
                  hand-back finding of the runtime monitor (divergence, actuator_unresponsive;
                  no engagement for monitor.handback_block_s after it).
any -> FAULT      on an internal error (e.g. the output guard caught a non-finite value);
                  stays until restart.
Leaving ACTIVE/DEGRADED hands the wheel back: SteerRequest = 0, the commanded angle
ramps to the measured one (the loop does the ramp).
"""

from __future__ import annotations

from dataclasses import dataclass

INIT, STANDBY, ACTIVE, DEGRADED, FAULT = "INIT", "STANDBY", "ACTIVE", "DEGRADED", "FAULT"
IN_CONTROL = (ACTIVE, DEGRADED)
# why STANDBY did not engage in a cycle (the first condition unmet, in this order)
ENGAGE_BLOCKERS = ("autonomy_disabled", "driver_override", "foreign_sender", "monitor_blocked", "inputs_stale",
                   "no_path", "path_stale", "no_projection", "lateral_error", "heading_error", "engage_hold")


@dataclass(frozen=True, slots=True)
class ModeInputs:
    now: float                       # s, monotonic
    inputs_fresh: bool               # every input frame within its timeout
    seen_all_inputs: bool            # every input frame has arrived at least once
    path_age_s: float | None         # None: no valid path yet
    autonomy_enabled: bool
    driver_override: bool
    lateral_error_m: float | None    # None: no path or no state
    heading_error_rad: float | None
    solver_fallback: bool = False
    foreign_sender: bool = False     # someone else sent one of our frame ids within the last second
    monitor_handback: str | None = None   # the runtime monitor asks for a hand-back (its finding)
    monitor_blocked: bool = False    # the monitor handed back within monitor.handback_block_s: no engagement


class ModeMachine:
    def __init__(self, cfg):
        self.cfg = cfg                 # a ModesConfig
        self.mode = INIT
        self.reason = "start"
        # when each degradation cause present now began (s); a cause's limit counts from its
        # own onset (INTERFACES §5: "the condition lasts 200 ms for inputs or 3 s for the
        # path"): a 10 ms input blip 0.2 s into a stale path handed back at once, as input_timeout
        self._cause_since: dict[str, float] = {}
        self._handed_back = False              # a hand-back happened: the next engagement waits for the hold
        self._engage_ok_since: float | None = None
        self.transitions = 0
        self.handbacks = 0                     # ACTIVE/DEGRADED -> STANDBY or FAULT, since start
        self.engagements = 0                   # STANDBY -> ACTIVE, since start
        # STANDBY cycles by the first engage condition unmet (the daemon's summary: why it waited)
        self.waiting: dict[str, int] = {k: 0 for k in ENGAGE_BLOCKERS}

    def _go(self, mode: str, reason: str) -> None:
        if mode != self.mode:
            if self.mode in IN_CONTROL and mode not in IN_CONTROL:
                self.handbacks += 1
                self._handed_back = True
                self._engage_ok_since = None
                self._cause_since.clear()
            elif mode == ACTIVE and self.mode == STANDBY:
                self.engagements += 1
            self.mode, self.reason = mode, reason
            self.transitions += 1

    def fault(self, reason: str = "internal_error") -> None:
        """Enter FAULT (hand back) and stay there until restart."""
        self._go(FAULT, reason)

    def update(self, i: ModeInputs) -> str:
        c = self.cfg
        if self.mode == FAULT:
            return self.mode
        path_fresh = i.path_age_s is not None and i.path_age_s <= c.path_stale_s
        if self.mode == INIT:
            if i.seen_all_inputs and i.inputs_fresh:
                self._go(STANDBY, "inputs_fresh")
            return self.mode
        if self.mode in IN_CONTROL:
            if i.driver_override:
                self._go(STANDBY, "driver_override")
            elif not i.autonomy_enabled:
                self._go(STANDBY, "autonomy_disabled")
            elif i.lateral_error_m is not None and abs(i.lateral_error_m) > c.handback_lateral_error_m:
                self._go(STANDBY, "lateral_error")
            elif i.foreign_sender:
                self._go(STANDBY, "foreign_sender")
            elif i.monitor_handback:
                self._go(STANDBY, i.monitor_handback)
        if self.mode == ACTIVE:
            causes = self._track_causes(i, path_fresh)
            if causes:
                self._go(DEGRADED, causes[0])
        elif self.mode == DEGRADED:
            causes = self._track_causes(i, path_fresh)
            if not causes:
                self._go(ACTIVE, "recovered")
            else:
                for cause in causes:
                    limit = c.degraded_path_s if cause == "path_stale" else c.degraded_inputs_s
                    if i.now - self._cause_since[cause] >= limit - 1e-9:
                        self._go(STANDBY, cause)
                        break
        elif self.mode == STANDBY:
            blocker = self._engage_blocker(i, path_fresh)
            if blocker is None:
                if self._engage_ok_since is None:
                    self._engage_ok_since = i.now
                if not self._handed_back or i.now - self._engage_ok_since >= c.engage_hold_s - 1e-9:
                    self._engage_ok_since = None
                    self._go(ACTIVE, "engaged")
                else:
                    self.waiting["engage_hold"] += 1
            else:
                self.waiting[blocker] += 1
                self._engage_ok_since = None          # a break: the hold starts again
        return self.mode

    def _engage_blocker(self, i: ModeInputs, path_fresh: bool) -> str | None:
        """The first engage condition unmet (one of ENGAGE_BLOCKERS), or None."""
        c = self.cfg
        if not i.autonomy_enabled:
            return "autonomy_disabled"
        if i.driver_override:
            return "driver_override"
        if i.foreign_sender:
            return "foreign_sender"
        if i.monitor_blocked:
            return "monitor_blocked"
        if not i.inputs_fresh:
            return "inputs_stale"
        if not path_fresh:
            return "no_path" if i.path_age_s is None else "path_stale"
        if i.lateral_error_m is None or i.heading_error_rad is None:
            return "no_projection"
        if abs(i.lateral_error_m) > c.engage_max_lateral_error_m:
            return "lateral_error"
        if abs(i.heading_error_rad) > c.engage_max_heading_error_rad:
            return "heading_error"
        return None

    def _track_causes(self, i: ModeInputs, path_fresh: bool) -> list[str]:
        """The degradation causes present this cycle, first the one a DEGRADED entry names
        (input_timeout, path_stale, solver_fallback); keeps each one's onset, forgets the absent."""
        present = [cause for cause, on in (("input_timeout", not i.inputs_fresh), ("path_stale", not path_fresh),
                                           ("solver_fallback", i.solver_fallback)) if on]
        for cause in list(self._cause_since):
            if cause not in present:
                del self._cause_since[cause]
        for cause in present:
            self._cause_since.setdefault(cause, i.now)
        return present


@dataclass(frozen=True, slots=True)
class FaultInputs:
    """What the CONTROLLER_STATUS fault flags are derived from, one cycle."""

    inputs_stale: bool
    e2e_errors_last_second: bool        # a frame was rejected in the last second
    foreign_sender: bool                # a foreign frame of our ids in the last second
    path_age_s: float | None            # None: no valid path yet
    path_stale_s: float
    solver_fallback: bool
    monitor_finding: bool               # the runtime monitor's fallback law steers, or it handed back within 1 s
    overran_last_second: bool           # a cycle's compute exceeded the period in the last second
    stalled_last_second: bool           # a cycle started later than the input timeout
    mass_kg: float
    mass_min_kg: float
    mass_max_kg: float
    driver_override: bool
    mode: str


def derive_faults(x: FaultInputs) -> set[str]:
    """The names of the FaultFlags bits set (docs/interfaces.md §1)."""
    f = set()
    if x.inputs_stale:
        f.add("input_timeout")
    if x.e2e_errors_last_second or x.foreign_sender:
        f.add("e2e_errors")                   # bit 1: E2E errors or a foreign sender
    if x.path_age_s is None or x.path_age_s > x.path_stale_s:
        f.add("path_invalid")
    if x.solver_fallback or x.monitor_finding:
        f.add("solver_fallback")              # bit 3: the solver's or the runtime monitor's fallback
    if x.overran_last_second or x.stalled_last_second:
        f.add("deadline_misses")              # bit 4, also for a second after a stall
    if not (x.mass_min_kg < x.mass_kg < x.mass_max_kg):
        f.add("estimator_invalid")
    if x.driver_override:
        f.add("driver_override")
    if x.mode == FAULT:
        f.add("internal_error")
    return f
