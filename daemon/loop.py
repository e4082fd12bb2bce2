"""The 100 Hz control loop: CAN in, mode machine, control step, CAN out, telemetry.

One thread. Absolute deadlines on the monotonic clock (``next += period``, no drift);
a cycle that ends after its deadline is a deadline miss and the schedule skips the
lost periods. Per cycle it measures its compute time and its wake-up lateness.
Telemetry is the first thing dropped when a cycle runs late; control never is.
"""

from __future__ import annotations

import gc
import logging
import math
import time
from collections import deque

import numpy as np

from .config import Config, tracker_params
from .core.gate import guard_output, ramp_towards
from .core.monitor import HANDBACK
from .core.tracker import PathTracker
from .core.types import no_probe
from .modes import ACTIVE, FAULT, IN_CONTROL, STANDBY, FaultInputs, ModeInputs, ModeMachine, derive_faults
from .realtime import process_figures
from .telemetry import telemetry_json, telemetry_record
from pathtrackd.drivers.can_codec import INPUT_FRAMES
from pathtrackd.drivers.state_file import state_record

log = logging.getLogger("pathtrackd")

STATS_WINDOW = 6000            # cycles kept for percentiles (60 s at 100 Hz)


class CycleStats:
    """Compute time, lateness, the INS frame's age at the cycle's start and STEER_COMMAND send
    interval of the recent cycles, in seconds (preallocated rings), and a count of every send
    interval over the thresholds since start."""

    GAP_THRESHOLDS_MS = (20, 50, 100)

    def __init__(self, size: int = STATS_WINDOW):
        self.compute = np.zeros(size)
        self.lateness = np.zeros(size)
        self.ins_age = np.zeros(size)
        self.send_interval = np.zeros(size)
        self.n = 0
        self.n_intervals = 0
        self.gaps_over = {ms: 0 for ms in self.GAP_THRESHOLDS_MS}
        self.recent_max = deque(maxlen=100)   # last second, for CycleLoad

    def add(self, compute_s: float, lateness_s: float, ins_age_s: float = 0.0) -> None:
        i = self.n % self.compute.size
        self.compute[i] = compute_s
        self.lateness[i] = lateness_s
        self.ins_age[i] = ins_age_s
        self.n += 1
        self.recent_max.append(compute_s)

    def add_send_interval(self, interval_s: float) -> None:
        self.send_interval[self.n_intervals % self.send_interval.size] = interval_s
        self.n_intervals += 1
        for ms in self.GAP_THRESHOLDS_MS:
            if interval_s * 1e3 > ms:
                self.gaps_over[ms] += 1

    def summary(self) -> dict:
        k = min(self.n, self.compute.size)
        if k == 0:
            return {}
        c, l = self.compute[:k], self.lateness[:k]
        out = {"cycles": self.n, "compute_p50_ms": float(np.percentile(c, 50) * 1e3),
               "compute_p99_ms": float(np.percentile(c, 99) * 1e3), "compute_max_ms": float(c.max() * 1e3),
               "lateness_p99_ms": float(np.percentile(l, 99) * 1e3), "lateness_max_ms": float(l.max() * 1e3),
               "ins_age_p50_ms": float(np.percentile(self.ins_age[:k], 50) * 1e3),
               "ins_age_p99_ms": float(np.percentile(self.ins_age[:k], 99) * 1e3),
               "compute_max_at_cycle": int(np.argmax(c)) + (self.n - k),
               "compute_top5_ms": [round(float(v) * 1e3, 2) for v in np.sort(c)[-5:]],
               "send_intervals": self.n_intervals,
               "send_gaps_over_ms": {str(ms): n for ms, n in self.gaps_over.items()}}
        m = min(self.n_intervals, self.send_interval.size)
        if m:
            p99, p999 = np.percentile(self.send_interval[:m], [99.0, 99.9]) * 1e3
            out["send_interval_p99_ms"], out["send_interval_p999_ms"] = float(p99), float(p999)
        return out


class InputPhaseLock:
    """The schedule of ``daemon.cycle_start = "inputs"`` (times in s, the loop's clock; no
    clock or I/O of its own): a timer grid, one tick per period, that follows the phase of
    the input frames, so that a cycle starts as the period's frames come in.

    The cycle of tick T starts once every input frame has arrived since ``max(last start,
    T - period/2)`` (a frame of the period before, late, is not this period's), but not
    before ``max(T - slack, last start + period - slack)`` (a burst cannot run the loop
    faster), and at the latest at ``T + slack`` (the timer's fallback; while a frame is
    missing, every period exactly). Then the grid moves towards where the latest complete
    set of frames came in: half the phase error, at most ``slack`` per period, so one
    jittered frame moves it little and a sender clock's drift is followed."""

    GAIN = 0.5

    def __init__(self, period_s: float, slack_s: float):
        self.period = period_s
        self.slack = slack_s

    def window(self, tick: float, last_start: float) -> tuple[float, float, float]:
        """(since, earliest, fallback) for the cycle of ``tick``."""
        p, sl = self.period, self.slack
        return max(last_start, tick - 0.5 * p), max(tick - sl, last_start + p - sl), tick + sl

    def follow(self, tick: float, completed_at: float | None) -> float:
        """``tick`` moved towards ``completed_at``, when the last input frame of the latest
        complete set came in (None: no set within the last period; the tick stays)."""
        if completed_at is None:
            return tick
        p = self.period
        error = (completed_at - tick + 0.5 * p) % p - 0.5 * p
        return tick + min(max(self.GAIN * error, -self.slack), self.slack)


class ControlLoop:
    def __init__(self, cfg: Config, can_link, zenoh_link, notifier, clock=time.monotonic, wall=time.time,
                 state_writer=None, probe=None, recorder=None):
        """``probe(stage)``, when given, is told as a cycle starts (``start``) and as each of its
        stages ends (the bench's timer, ``daemon/stages.py``): ``decode`` (inputs polled),
        ``errors``, the tracker's stages, ``encode`` (command sent), ``status`` (faults
        derived, CONTROLLER_STATUS when due), ``record``, ``telemetry``, ``bookkeeping``
        (watchdog, state file); ``recorder`` (drivers/recorder.py), when
        given, gets what each cycle saw and did."""
        self.cfg = cfg
        self.can = can_link
        self.zenoh = zenoh_link
        self.notifier = notifier
        self.clock = clock
        self.wall = wall
        self.period = cfg.control.period_s
        self._probe = probe or no_probe
        self.tracker = PathTracker(tracker_params(cfg), self._probe)
        self.modes = ModeMachine(cfg.modes)
        self.stats = CycleStats()
        self._last_send_at: float | None = None
        self.max_send_gap_s = 0.0            # longest interval between two STEER_COMMAND sends
        self.max_send_gap_where: dict = {}   # the cycle, the mode and the lateness where it happened
        self.cycle_index = 0
        self.deadline_misses = 0
        self.starts_on_inputs = 0            # cycles started as the period's input frames came in
        self.starts_on_timer = 0             # cycles started by the timer's fallback (a frame missing)
        self.telemetry_skipped = 0
        self._last_full_gc = 0
        self.rss_samples: list[int] = []        # resident memory (kB) every 10 s, for soak figures
        self.path_arrival: float | None = None
        self.path_seq: int | None = None
        self.sw_out = 0.0                 # last steering-wheel angle sent (rad)
        self.request = False
        self.diag = None
        self.errors = None                # the tracking errors of the last cycle (None: no state or path)
        self.ins_age_s = 0.0              # the INS position frame's age when the last cycle computed (s)
        self.faults: set[str] = set()
        self.mode_log: list[tuple[float, str, str]] = []
        self._status_every = max(1, int(round(cfg.daemon.status_period_s / self.period)))
        # the status frame half a period out of phase with telemetry (sent on cycle % n == 0), so
        # that no one cycle builds both (the HIL's compute p99 is those cycles')
        self._status_phase = self._status_every // 2
        self._watchdog_every = 10
        self._last_e2e = 0
        self._recent_rejects = deque(maxlen=100)
        self.stop_requested = False
        self.state_writer = state_writer
        self._save_every = max(1, int(round(cfg.daemon.state_save_period_s / self.period)))
        self._saved_updates: tuple[int, int] | None = None
        self._monitor_handback_at: float | None = None   # when the runtime monitor last handed back
        self._monitor_reported: str | None = None
        self.stalls = 0                       # cycles that started later than the input timeout
        self._stalled_at: float | None = None
        self._pose_measured: float | None = None    # receive time (s) of the pose frame last measured
        self.recorder = recorder
        self._recorded_path = None             # (seq, ReferencePath) whose points were recorded last
        if recorder is not None:
            can_link.tap = recorder.frame

    # ------------------------------------------------------------------ one cycle
    def cycle(self, now: float, lateness_s: float = 0.0) -> None:
        """One cycle at time ``now`` (s, the schedule's clock; inputs are stamped with it)."""
        t_start = self.clock()
        cfg = self.cfg
        mark = self._probe
        mark("start")
        self.can.poll(now)
        item = self.zenoh.take_path() if self.zenoh is not None else None
        if item is not None:
            self.path_seq, path, self.path_arrival = item
            self.tracker.set_path(path)
            if self.recorder is not None:
                self._record_path(self._log_time_ns(), self.path_seq, path)
        mark("decode")
        stalled = lateness_s > cfg.can.input_timeout_s      # the loop itself was frozen or starved
        if stalled:
            self.stalls += 1
            self._stalled_at = now
            log.warning("cycle started %.0f ms late: inputs treated as stale", lateness_s * 1e3)
        stale = self.can.stale(now) or (list(INPUT_FRAMES) if stalled else [])
        state = self.can.state()
        pose_at = self.can.arrived_at("INS_POSITION")
        state_is_new = pose_at != self._pose_measured       # a pose frame came since the last cycle
        self._pose_measured = pose_at
        path_age = None if self.path_arrival is None else now - self.path_arrival
        self.ins_age_s = self.can.input_age(now, "INS_POSITION")
        err = None
        if state is not None and self.tracker.projector is not None:
            err = self.tracker.measure(state, state_is_new)
        self.errors = err
        mark("errors")
        prev = self.modes.mode
        mode = self.modes.update(ModeInputs(
            now=now, inputs_fresh=not stale, seen_all_inputs=self.can.seen_all(), path_age_s=path_age,
            autonomy_enabled=bool(state and state.autonomy_enabled), driver_override=bool(state and state.driver_override),
            lateral_error_m=err.lateral_error_m if err else None,
            heading_error_rad=err.heading_error_rad if err else None,
            solver_fallback=bool(self.diag and self.diag.solver_fallback and prev in IN_CONTROL),
            foreign_sender=self.can.foreign_sender(now),
            monitor_handback=self.tracker.monitor.handback if prev in IN_CONTROL and cfg.monitor.enabled else None,
            monitor_blocked=self._monitor_handback_at is not None
            and now - self._monitor_handback_at < cfg.monitor.handback_block_s))
        engaged = False
        if mode != prev and prev in IN_CONTROL and self.modes.reason in HANDBACK:
            self._monitor_handback_at = now
            log.warning("runtime monitor: %s, handed back", self.modes.reason)
        if mode != prev:
            self.mode_log.append((now, mode, self.modes.reason))
            log.info("mode %s -> %s (%s)", prev, mode, self.modes.reason)
            if self.recorder is not None:
                self.recorder.record("/mode", self._log_time_ns(), {"mode": mode, "reason": self.modes.reason})
            if mode == ACTIVE and prev == STANDBY:
                self.tracker.engage(state)
                self._monitor_reported = None
                engaged = True

        measured = state.steering_wheel_angle_rad if state is not None else self.sw_out
        action = "none"
        if mode in IN_CONTROL and state is not None and err is not None:
            cmd, self.diag = self.tracker.control(state, err, inputs_fresh=not stale, state_is_new=state_is_new)
            if self.diag.monitor and self.diag.monitor != self._monitor_reported:
                self._monitor_reported = self.diag.monitor
                if self.tracker.on_fallback_law and self.diag.monitor not in HANDBACK:
                    log.warning("runtime monitor: %s, the geometric law steers", self.diag.monitor)
            angle, request = cmd.steering_wheel_angle_rad, True
            action = "control"
        else:
            if state is not None and not stale:
                self.tracker.observe(state)
                action = "observe"
            self.diag = None
            # not in control: SteerRequest = 0 and the angle ramps to the measured one (no step)
            angle = ramp_towards(self.sw_out, measured, cfg.steering.max_steering_wheel_rate_radps * self.period)
            request = False
        angle, request, tripped = guard_output(angle, request, measured)
        if tripped:
            self.modes.fault("internal_error")
            self.mode_log.append((now, FAULT, "internal_error"))
            log.error("output guard: non-finite command, FAULT")
        self.sw_out, self.request = angle, request
        sent_at = self.clock()
        self.can.send_command(angle, request, now)
        mark("encode")
        if self._last_send_at is not None:
            self.stats.add_send_interval(sent_at - self._last_send_at)
        if self._last_send_at is not None and sent_at - self._last_send_at > self.max_send_gap_s:
            self.max_send_gap_s = sent_at - self._last_send_at
            self.max_send_gap_where = {"cycle": self.cycle_index, "mode": mode, "previous_mode": prev,
                                       "lateness_ms": round(lateness_s * 1e3, 2),
                                       "before_send_ms": round((sent_at - t_start) * 1e3, 2)}
        self._last_send_at = sent_at

        self.faults = self._faults(stale, path_age, state, now)
        if self.cycle_index % self._status_every == self._status_phase:
            load = 100.0 * max(self.stats.recent_max, default=0.0) / self.period
            self.can.send_status(self.tracker.estimator.mass_kg, self.modes.mode, self.faults, load, now)
        mark("status")
        if self.recorder is not None:                 # after the send: its frame is in the record
            est = self.tracker.estimator
            self.recorder.cycle(self._log_time_ns(), self.cycle_index, now, action, err is not None, engaged,
                                self.path_seq if item is not None else None, state, angle, request,
                                est.mass_kg, est.variance_kg2, mode)
            self.recorder.flush()
        mark("record")
        compute = self.clock() - t_start
        if self.zenoh is not None and self.cycle_index % cfg.zenoh.telemetry_every_n_cycles == 0:
            if compute > 0.5 * self.period:       # late already: drop telemetry, keep control
                self.telemetry_skipped += 1
                if self.telemetry_skipped in (1, 10, 100) or self.telemetry_skipped % 1000 == 0:
                    log.warning("overload: cycle took %.1f ms, telemetry dropped (%d so far); control continues",
                                compute * 1e3, self.telemetry_skipped)
            else:
                payload = telemetry_json(self.telemetry(compute, err, state))
                self.zenoh.publish_telemetry(payload)
                if self.recorder is not None:             # the same bytes, not encoded twice
                    self.recorder.record_json("/telemetry", self._log_time_ns(), payload)
        mark("telemetry")
        if self.cycle_index % self._watchdog_every == 0:
            self.notifier.watchdog()
        if self.state_writer is not None and self.cycle_index % self._save_every == 0:
            self.save_state()
        mark("bookkeeping")
        self.stats.add(self.clock() - t_start, lateness_s, self.ins_age_s)
        self.cycle_index += 1

    def _log_time_ns(self) -> int:
        """A log time for the recorder: the wall clock now, in ns (MCAP's convention)."""
        return int(self.wall() * 1e9)

    def _record_path(self, t_ns: int, seq: int, path) -> None:
        """A path the loop took. A planner re-sends the same geometry with a new seq at 10 Hz:
        that is recorded as ``same_as`` the last one (its points are pickled, sent and
        written once, not ten times a second)."""
        last = self._recorded_path
        if last is not None and last[1].x.size == path.x.size and np.array_equal(last[1].x, path.x) \
                and np.array_equal(last[1].y, path.y) and np.array_equal(last[1].curvature, path.curvature):
            self.recorder.record("/path", t_ns, {"seq": seq, "same_as": last[0]})
            return
        self._recorded_path = (seq, path)
        self.recorder.record("/path", t_ns, {"seq": seq, "x": path.x, "y": path.y,
                                             "heading": path.heading_unwrapped, "curvature": path.curvature})

    def _faults(self, stale, path_age, state, now: float) -> set[str]:
        e2e = self.can.rejected_total()
        self._recent_rejects.append(e2e - self._last_e2e)
        self._last_e2e = e2e
        v = self.cfg.vehicle
        return derive_faults(FaultInputs(
            inputs_stale=bool(stale), e2e_errors_last_second=any(self._recent_rejects),
            foreign_sender=self.can.foreign_sender(now), path_age_s=path_age,
            path_stale_s=self.cfg.modes.path_stale_s,
            solver_fallback=self.diag is not None and self.diag.solver_fallback,
            monitor_finding=(self.modes.mode in IN_CONTROL and self.tracker.on_fallback_law)
            or (self._monitor_handback_at is not None and now - self._monitor_handback_at <= 1.0),
            overran_last_second=bool(self.deadline_misses and self.stats.n
                                     and any(c > self.period for c in self.stats.recent_max)),
            stalled_last_second=self._stalled_at is not None and now - self._stalled_at <= 1.0,
            mass_kg=self.tracker.estimator.mass_kg, mass_min_kg=v.mass_min_kg, mass_max_kg=v.mass_max_kg,
            driver_override=state is not None and state.driver_override, mode=self.modes.mode))

    def telemetry(self, compute_s: float, err, st) -> dict:
        """The telemetry record of this cycle (``st`` its ChassisState or None)."""
        return telemetry_record(
            stamp=self.wall(), cycle=self.cycle_index, mode=self.modes.mode, tracker=self.tracker, diag=self.diag,
            err=err, state=st, steering_wheel_cmd=self.sw_out, steer_request=self.request, faults=self.faults,
            compute_s=compute_s, rejected_frames=self.can.rejected_counts(),
            rejected_paths=self.zenoh.rejected_counts() if self.zenoh is not None else {},
            lost_frames=self.can.lost_frames, deadline_misses=self.deadline_misses, path_seq=self.path_seq,
            telemetry_skipped=self.telemetry_skipped, steering_ratio=self.cfg.vehicle.steering_ratio,
            ins_age_s=self.ins_age_s, handbacks=self.modes.handbacks, engagements=self.modes.engagements,
            monitor=self.tracker.monitor.reason or "", monitor_findings=dict(self.tracker.monitor.findings))

    # ------------------------------------------------------------------ the loop
    def run(self, max_cycles: int | None = None) -> None:
        """Cycle at the fixed rate until ``stop_requested`` (or ``max_cycles``):
        ``daemon.cycle_start = "inputs"`` as the period's input frames come in, the timer the
        fallback (:class:`InputPhaseLock`); ``"timer"`` on the period's tick."""
        period = self.period
        lock = InputPhaseLock(period, self.cfg.daemon.cycle_start_slack_s) \
            if self.cfg.daemon.cycle_start == "inputs" else None
        grace = lock.slack if lock is not None else 0.0      # a start at the fallback is on time
        next_t = self.clock()
        n = 0
        while not self.stop_requested and (max_cycles is None or n < max_cycles):
            now = self.clock()
            lateness = max(0.0, now - next_t - grace)
            self.cycle(now, lateness)
            n += 1
            if lateness > period:                # woke up late (stopped, starved): the missed
                self.deadline_misses += int(lateness / period)   # cycles are not made up as a burst
                next_t = now
            next_t += period
            done = self.clock()
            if done > next_t:                    # this cycle overran its deadline
                missed = int((done - next_t) / period) + 1
                self.deadline_misses += missed
                next_t += missed * period
                continue
            if next_t - done > 0.004:
                self._collect_in_slack()
            if lock is not None:
                since, earliest, fallback = lock.window(next_t, now)
                if self.can.wait_for_inputs(since, earliest, fallback, self.clock):
                    self.starts_on_inputs += 1
                else:
                    self.starts_on_timer += 1
                next_t = lock.follow(next_t, self.can.inputs_complete_at(self.clock() - period))
                continue
            delay = next_t - self.clock()
            if delay > 0:
                time.sleep(delay)

    def save_state(self) -> None:
        """Hand the estimates to the state writer when they have learned something since the last save."""
        est, us = self.tracker.estimator, self.tracker.understeer
        dl = self.tracker.delay_learner
        learned = (est.updates, us.updates, dl.samples)
        if learned != self._saved_updates and self.state_writer is not None:
            self.state_writer.submit(state_record(self.cfg.vehicle.id, est.mass_kg, est.variance_kg2, est.updates,
                                                  (us.k_us, us.variance), (us.j_s2, us.variance_j),
                                                  (dl.dead_time_s, dl.usable_std_s, dl.lag_s)))
            self._saved_updates = learned

    def _collect_in_slack(self) -> None:
        """Garbage collection, by generation, only in a cycle's slack time (gc is disabled).

        Start-up objects are frozen, so even a full collection only scans what the run
        allocated since; without the older generations, cyclic garbage that survived one
        young collection would never be freed.
        """
        young, middle, _ = gc.get_count()
        if young > 500:
            gc.collect(0)
        elif middle > 10:
            gc.collect(1)
        elif self.cycle_index - self._last_full_gc >= 1000:      # every 10 s
            gc.collect(2)
            self._last_full_gc = self.cycle_index
            self.rss_samples.append(process_figures()["rss_kb"])

    def shutdown(self) -> None:
        """Final STEER_COMMAND with SteerRequest = 0 at the measured angle; the estimate saved."""
        self.save_state()
        st = self.can.state()
        angle = st.steering_wheel_angle_rad if st is not None else self.sw_out
        self.can.send_command(angle if math.isfinite(angle) else 0.0, False)
