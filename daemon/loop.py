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

from .config import Config
from .core.tracker import PathTracker
from .modes import ACTIVE, FAULT, IN_CONTROL, STANDBY, ModeInputs, ModeMachine
from .realtime import process_figures
from pathtrackd.drivers.can_codec import INPUT_FRAMES
from pathtrackd.drivers.state_file import state_record

log = logging.getLogger("pathtrackd")

STATS_WINDOW = 6000            # cycles kept for percentiles (60 s at 100 Hz)


class CycleStats:
    """Compute time, lateness and STEER_COMMAND send interval of the recent cycles, in seconds
    (preallocated rings), and a count of every send interval over the thresholds since start."""

    GAP_THRESHOLDS_MS = (20, 50, 100)

    def __init__(self, size: int = STATS_WINDOW):
        self.compute = np.zeros(size)
        self.lateness = np.zeros(size)
        self.send_interval = np.zeros(size)
        self.n = 0
        self.n_intervals = 0
        self.gaps_over = {ms: 0 for ms in self.GAP_THRESHOLDS_MS}
        self.recent_max = deque(maxlen=100)   # last second, for CycleLoad

    def add(self, compute_s: float, lateness_s: float) -> None:
        i = self.n % self.compute.size
        self.compute[i] = compute_s
        self.lateness[i] = lateness_s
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
               "compute_max_at_cycle": int(np.argmax(c)) + (self.n - k),
               "compute_top5_ms": [round(float(v) * 1e3, 2) for v in np.sort(c)[-5:]],
               "send_gaps_over_ms": {str(ms): n for ms, n in self.gaps_over.items()}}
        m = min(self.n_intervals, self.send_interval.size)
        if m:
            p99, p999 = np.percentile(self.send_interval[:m], [99.0, 99.9]) * 1e3
            out["send_interval_p99_ms"], out["send_interval_p999_ms"] = float(p99), float(p999)
        return out


class ControlLoop:
    def __init__(self, cfg: Config, can_link, zenoh_link, notifier, clock=time.monotonic, wall=time.time,
                 state_writer=None, probe=None):
        """``probe(stage)``, when given, is told as each stage of the tracker's cycle ends."""
        self.cfg = cfg
        self.can = can_link
        self.zenoh = zenoh_link
        self.notifier = notifier
        self.clock = clock
        self.wall = wall
        self.period = cfg.control.period_s
        self.tracker = PathTracker(cfg, probe) if probe is not None else PathTracker(cfg)
        self.modes = ModeMachine(cfg.modes)
        self.stats = CycleStats()
        self._last_send_at: float | None = None
        self.max_send_gap_s = 0.0            # longest interval between two STEER_COMMAND sends
        self.max_send_gap_where: dict = {}   # the cycle, the mode and the lateness where it happened
        self.cycle_index = 0
        self.deadline_misses = 0
        self.telemetry_skipped = 0
        self._last_full_gc = 0
        self.rss_samples: list[int] = []        # resident memory (kB) every 10 s, for soak figures
        self.path_arrival: float | None = None
        self.path_seq: int | None = None
        self.sw_out = 0.0                 # last steering-wheel angle sent (rad)
        self.request = False
        self.diag = None
        self.faults: set[str] = set()
        self.mode_log: list[tuple[float, str, str]] = []
        self._status_every = max(1, int(round(cfg.daemon.status_period_s / self.period)))
        self._watchdog_every = 10
        self._last_e2e = 0
        self._recent_rejects = deque(maxlen=100)
        self.stop_requested = False
        self.state_writer = state_writer
        self._save_every = max(1, int(round(cfg.daemon.state_save_period_s / self.period)))
        self._saved_updates: tuple[int, int] | None = None
        self.stalls = 0                       # cycles that started later than the input timeout
        self._stalled_at: float | None = None

    # ------------------------------------------------------------------ one cycle
    def cycle(self, now: float, lateness_s: float = 0.0) -> None:
        """One cycle at time ``now`` (s, the schedule's clock; inputs are stamped with it)."""
        t_start = self.clock()
        cfg = self.cfg
        self.can.poll(now)
        item = self.zenoh.take_path() if self.zenoh is not None else None
        if item is not None:
            self.path_seq, path, self.path_arrival = item
            self.tracker.set_path(path)
        inputs = self.can.inputs
        stalled = lateness_s > cfg.can.input_timeout_s      # the loop itself was frozen or starved
        if stalled:
            self.stalls += 1
            self._stalled_at = now
            log.warning("cycle started %.0f ms late: inputs treated as stale", lateness_s * 1e3)
        stale = inputs.stale(now) or (list(INPUT_FRAMES) if stalled else [])
        state = inputs.state()
        path_age = None if self.path_arrival is None else now - self.path_arrival
        err = None
        if state is not None and self.tracker.projector is not None:
            err = self.tracker.measure(state)
        prev = self.modes.mode
        mode = self.modes.update(ModeInputs(
            now=now, inputs_fresh=not stale, seen_all_inputs=inputs.seen_all(), path_age_s=path_age,
            autonomy_enabled=bool(state and state.autonomy_enabled), driver_override=bool(state and state.driver_override),
            lateral_error_m=err.lateral_error_m if err else None,
            heading_error_rad=err.heading_error_rad if err else None,
            solver_fallback=bool(self.diag and self.diag.solver_fallback and prev in IN_CONTROL),
            foreign_sender=self.can.foreign_sender(now)))
        if mode != prev:
            self.mode_log.append((now, mode, self.modes.reason))
            log.info("mode %s -> %s (%s)", prev, mode, self.modes.reason)
            if mode == ACTIVE and prev == STANDBY:
                self.tracker.engage(state)

        measured = state.steering_wheel_angle_rad if state is not None else self.sw_out
        if mode in IN_CONTROL and state is not None and err is not None:
            cmd, self.diag = self.tracker.control(state, err)
            angle, request = cmd.steering_wheel_angle_rad, True
        else:
            if state is not None and not stale:
                self.tracker.observe(state)
            self.diag = None
            # not in control: SteerRequest = 0 and the angle ramps to the measured one (no step)
            step = cfg.steering.max_steering_wheel_rate_radps * self.period
            angle = self.sw_out + max(-step, min(step, measured - self.sw_out))
            request = False
        if not math.isfinite(angle):                # the last guard before the bus
            angle, request = (measured if math.isfinite(measured) else 0.0), False
            self.modes.fault("internal_error")
            self.mode_log.append((now, FAULT, "internal_error"))
            log.error("output guard: non-finite command, FAULT")
        self.sw_out, self.request = angle, request
        sent_at = self.clock()
        self.can.send_command(angle, request, now)
        if self._last_send_at is not None:
            self.stats.add_send_interval(sent_at - self._last_send_at)
        if self._last_send_at is not None and sent_at - self._last_send_at > self.max_send_gap_s:
            self.max_send_gap_s = sent_at - self._last_send_at
            self.max_send_gap_where = {"cycle": self.cycle_index, "mode": mode, "previous_mode": prev,
                                       "lateness_ms": round(lateness_s * 1e3, 2),
                                       "before_send_ms": round((sent_at - t_start) * 1e3, 2)}
        self._last_send_at = sent_at

        self.faults = self._faults(stale, path_age, state, now)
        if self.cycle_index % self._status_every == 0:
            load = 100.0 * max(self.stats.recent_max, default=0.0) / self.period
            self.can.send_status(self.tracker.estimator.mass_kg, self.modes.mode, self.faults, load, now)
        compute = self.clock() - t_start
        if self.zenoh is not None and self.cycle_index % cfg.zenoh.telemetry_every_n_cycles == 0:
            if compute > 0.5 * self.period:       # late already: drop telemetry, keep control
                self.telemetry_skipped += 1
                if self.telemetry_skipped in (1, 10, 100) or self.telemetry_skipped % 1000 == 0:
                    log.warning("overload: cycle took %.1f ms, telemetry dropped (%d so far); control continues",
                                compute * 1e3, self.telemetry_skipped)
            else:
                self.zenoh.publish_telemetry(self.telemetry(compute, err, state))
        if self.cycle_index % self._watchdog_every == 0:
            self.notifier.watchdog()
        if self.state_writer is not None and self.cycle_index % self._save_every == 0:
            self.save_state()
        self.stats.add(self.clock() - t_start, lateness_s)
        self.cycle_index += 1

    def _faults(self, stale, path_age, state, now: float) -> set[str]:
        f = set()
        if stale:
            f.add("input_timeout")
        e2e = sum(self.can.codec.rejected.values())
        self._recent_rejects.append(e2e - self._last_e2e)
        self._last_e2e = e2e
        if any(self._recent_rejects) or self.can.foreign_sender(now):
            f.add("e2e_errors")                   # FaultFlags bit 1: E2E errors or a foreign sender
        if path_age is None or path_age > self.cfg.modes.path_stale_s:
            f.add("path_invalid")
        if self.diag is not None and self.diag.solver_fallback:
            f.add("solver_fallback")
        if self.deadline_misses and self.stats.n and any(c > self.period for c in self.stats.recent_max):
            f.add("deadline_misses")
        if self._stalled_at is not None and now - self._stalled_at <= 1.0:
            f.add("deadline_misses")              # FaultFlags bit 4 for a second after a stall
        est = self.tracker.estimator
        v = self.cfg.vehicle
        if not (v.mass_min_kg < est.mass_kg < v.mass_max_kg):
            f.add("estimator_invalid")
        if state is not None and state.driver_override:
            f.add("driver_override")
        if self.modes.mode == FAULT:
            f.add("internal_error")
        return f

    def telemetry(self, compute_s: float, err, st) -> dict:
        """The telemetry record of this cycle (``st`` its ChassisState or None)."""
        d = self.diag
        est = self.tracker.estimator
        zero = lambda v: float(v) if v is not None and math.isfinite(v) else 0.0
        return {
            "schema": "pathtrack.telemetry/1",
            "stamp": self.wall(),
            "cycle": self.cycle_index,
            "mode": self.modes.mode,
            "lateral_error": zero(err.lateral_error_m if err else None),
            "heading_error": zero(err.heading_error_rad if err else None),
            "front_wheel_angle_cmd": zero(self.sw_out / self.cfg.vehicle.steering_ratio),
            "steering_wheel_angle_cmd": zero(self.sw_out),
            "steering_wheel_angle_meas": zero(st.steering_wheel_angle_rad if st else None),
            "compensation": zero(d.compensation if d else 0.0),
            "mass_estimate": zero(est.mass_kg),
            "mass_variance": zero(est.variance_kg2),
            "mass_used": zero(self.tracker.mass_used_kg),
            "mass_source": "estimate" if self.tracker.mass_from_estimate else "nominal",
            "understeer_gradient": zero(self.tracker.understeer.k_us),
            "understeer_variance": zero(self.tracker.understeer.variance),
            "understeer_source": "learned" if self.tracker.understeer_learned else "config",
            "error_filter_rejected": self.tracker.error_filter.rejected if self.tracker.error_filter else 0,
            "front_wheel_angle_limit": zero(d.front_wheel_angle_limit if d else None),
            "speed": zero(st.speed_mps if st else None),
            "compute_time": compute_s,
            "qp_status": d.qp_status if d else "idle",
            "qp_iterations": d.qp_iterations if d else 0,
            "qp_stage": d.qp_stage if d else "",
            "faults": sorted(self.faults),
            "rejected_frames": dict(self.can.codec.rejected),
            "rejected_paths": self.zenoh.rejected_counts() if self.zenoh is not None else {},
            "lost_frames": self.can.codec.lost,
            "deadline_misses": self.deadline_misses,
            "steer_request": self.request,
            "path_seq": self.path_seq,
            "telemetry_skipped": self.telemetry_skipped,
            "solver_fallbacks": self.tracker.fallbacks,
        }

    # ------------------------------------------------------------------ the loop
    def run(self, max_cycles: int | None = None) -> None:
        """Cycle at the fixed rate until ``stop_requested`` (or ``max_cycles``)."""
        period = self.period
        next_t = self.clock()
        n = 0
        while not self.stop_requested and (max_cycles is None or n < max_cycles):
            now = self.clock()
            lateness = max(0.0, now - next_t)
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
            delay = next_t - self.clock()
            if delay > 0:
                time.sleep(delay)

    def warm_up(self) -> None:
        """Run every code path of a cycle once on synthetic data before READY, so first-use
        costs (lazy imports, caches, solver set-up) are not paid in the first real cycles.
        Uses throwaway objects: counters, estimate and mode are untouched."""
        import json
        from pathtrackd.drivers.can_codec import INPUT_FRAMES as names, E2ECodec, FrameSyncing
        from pathtrackd.drivers.chassis_can import ChassisInputs
        from pathtrackd.drivers.path_message import parse_path, path_to_message
        db = self.can.codec.db
        tx, rx = E2ECodec(db, rx=(), tx=names), E2ECodec(db, rx=names, tx=("STEER_COMMAND",))
        inputs = ChassisInputs(1.0)
        signals = {m.name: {s.name: 0 for s in m.signals if s.name not in ("CRC", "AliveCounter")}
                   for m in (db.get_message_by_name(n) for n in names)}
        signals["CHASSIS_MOTION"]["VehicleSpeed"] = 10.0
        for name in names:
            frame = tx.encode(name, signals[name])            # the sync candidate ...
            try:
                rx.decode(*frame)
            except FrameSyncing:
                pass
            inputs.update(*rx.decode(*tx.encode(name, signals[name])), 0.0)   # ... and the frame in sequence
        x = np.arange(0.0, 50.0, 0.5)
        _, path = parse_path(path_to_message(x, np.zeros_like(x), 0, 0.0), self.cfg.zenoh.path_max_bytes)
        tracker = PathTracker(self.cfg)
        tracker.set_path(path)
        state = inputs.state()
        tracker.engage(state)
        for _ in range(3):
            err = tracker.measure(state)
            tracker.control(state, err)
        rx.encode("STEER_COMMAND", {"SteeringWheelAngleCmd": 0.0, "SteerRequest": 0})
        json.dumps(self.telemetry(0.0, err, state), allow_nan=False)

    def save_state(self) -> None:
        """Hand the estimates to the state writer when they have learned something since the last save."""
        est, us = self.tracker.estimator, self.tracker.understeer
        learned = (est.updates, us.updates)
        if learned != self._saved_updates and self.state_writer is not None:
            self.state_writer.submit(state_record(self.cfg.vehicle.id, est.mass_kg, est.variance_kg2, est.updates,
                                                  (us.k_us, us.variance)))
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
        st = self.can.inputs.state()
        angle = st.steering_wheel_angle_rad if st is not None else self.sw_out
        self.can.send_command(angle if math.isfinite(angle) else 0.0, False)
