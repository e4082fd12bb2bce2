"""``pathtrackd run``: open the bus and the Zenoh session, then run the loop until SIGTERM/SIGINT.

Exit codes: 0 after a clean stop (SIGTERM, SIGINT or SIGHUP); 2 when the config, the DBC, the CAN interface or
Zenoh cannot be used (one line on stderr naming it, before any frame is sent).
"""

from __future__ import annotations

import json
import logging
import sys

from pathtrackd.drivers.can_codec import load_dbc
from pathtrackd.drivers.chassis_can import BusUnavailable, ChassisCan, open_bus
from pathtrackd.drivers.state_file import StateWriter, load_state
from pathtrackd.drivers.zenoh_link import (ZenohLink, ZenohUnavailable, access_controlled, exposure, open_session,
                                          zenoh_file_missing)

from . import log_sink
from .config import Config, plausibility_params
from .loop import ControlLoop
from .realtime import Notifier, apply_realtime, process_figures
from .stages import StageTimer
from .stop import StopRequest
from .warmup import check_runnable, warm_up

log = logging.getLogger("pathtrackd")


def _fail(what: str) -> int:
    _say(2, f"pathtrackd: {what}")
    return 2


def _say(fd: int, line: str, timeout_s: float = 1.0) -> None:
    """One line to stdout (1) or stderr (2), given up after ``timeout_s`` if nobody reads the pipe."""
    sys.stdout.flush()
    log_sink.say(sys.stdout if fd == 1 else sys.stderr, line, timeout_s)


def make_recorder(cfg: Config, directory: str, first_name: str | None = None, extra_schemas: dict | None = None,
                  metadata: dict[str, str] | None = None):
    """An MCAP recorder for this config: the version, the effective config and the DBC go in
    as metadata and attachments (``metadata``, ``extra_schemas``: the simulator's own, e.g.
    its truth). Raises RecorderUnavailable without the record extra."""
    from pathlib import Path

    from pathtrackd import __version__
    from pathtrackd.drivers.can_codec import shipped_dbc
    from pathtrackd.drivers.recorder import McapRecorder

    from .config import dump_toml
    from .telemetry import Telemetry
    toml = dump_toml(cfg)
    dbc = Path(cfg.can.dbc_file) if cfg.can.dbc_file else shipped_dbc()
    return McapRecorder(directory, metadata={"version": __version__, "vehicle": cfg.vehicle.id, "config_toml": toml,
                                             **(metadata or {})},
                        attachments={"config.toml": toml.encode(), dbc.name: dbc.read_bytes()},
                        extra_schemas={"/telemetry": Telemetry.model_json_schema(by_alias=True), **(extra_schemas or {})},
                        first_name=first_name)


def run_daemon(cfg: Config, warnings: list[str] = (), record_dir: str | None = None, insecure: bool = False,
               stop: StopRequest | None = None, stage_timing: bool = False) -> int:
    """Run until stopped; ``warnings`` are logged once start-up has succeeded (so a failure stays one line).
    A Zenoh session others can reach needs access control (``zenoh.config_file`` with an ACL)
    unless ``insecure``. ``stop``: the stop signals' handler, installed as early as the caller
    could (installed here when not given). ``stage_timing``: the exit summary adds the
    cycle's stages (``daemon/stages.py``)."""
    stop = stop or StopRequest().install()
    pipeline = log_sink.start(sys.stderr)     # logging never blocks the loop, nor the exit
    try:
        return _open_and_run(cfg, warnings, record_dir, pipeline, insecure, stop, stage_timing)
    finally:
        pipeline.stop()


def _close_quietly(*closers) -> None:
    """Call each; an error in one never keeps the next from closing (nor hangs the exit)."""
    for close in closers:
        try:
            close()
        except Exception:
            pass


def _stopped_in_start_up(stop: StopRequest, *closers) -> bool:
    """True (the resources closed, one line logged) when a stop came during start-up: exit 0,
    nothing was sent."""
    if not stop.requested:
        return False
    _close_quietly(*closers)
    log.info("stopped during start-up (signal %s): nothing was sent", stop.signum)
    return True


def _open_and_run(cfg: Config, warnings, record_dir, pipeline, insecure: bool, stop: StopRequest,
                  stage_timing: bool = False) -> int:
    problem = check_runnable(cfg).problem           # before anything is opened or sent
    if problem:
        return _fail(f"config error: {problem}")
    if _stopped_in_start_up(stop):
        return 0

    try:
        db = load_dbc(cfg.can.dbc_file)
    except (OSError, ValueError) as err:
        return _fail(f"can.dbc_file: {err}")
    try:
        bus = open_bus(cfg.can.interface, cfg.can.channel, cfg.can.options)
    except BusUnavailable as err:
        return _fail(str(err))
    exposed = exposure(cfg.zenoh)
    if exposed and not access_controlled(cfg.zenoh) and not zenoh_file_missing(cfg.zenoh):
        if not insecure:
            bus.shutdown()
            return _fail(f"zenoh: {exposed}, and there is no access control (zenoh.config_file with an ACL, "
                         f"e.g. zenoh-acl.json5): anyone there could publish the path; --insecure runs anyway")
        warnings = [*warnings, f"--insecure: {exposed}, without access control: anyone there can publish the path"]
    try:
        session = open_session(cfg.zenoh)
    except ZenohUnavailable as err:
        bus.shutdown()
        return _fail(str(err))
    if _stopped_in_start_up(stop, bus.shutdown, session.close):
        return 0
    recorder = None
    if record_dir:
        from pathtrackd.drivers.recorder import RecorderUnavailable
        try:
            recorder = make_recorder(cfg, record_dir)
        except (RecorderUnavailable, OSError) as err:
            bus.shutdown()
            session.close()
            return _fail(f"--record {record_dir}: {err}")
    ready = []
    try:
        return _run(cfg, db, bus, session, ready, stop, warnings, recorder, pipeline,
                    StageTimer() if stage_timing else None)
    except Exception as err:                  # past the resources: close them, never a hang
        log.exception("%s", "internal error" if ready else "start-up failed")
        _close_quietly(bus.shutdown, session.close)
        what = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
        if ready:                             # after READY: an internal error, systemd restarts it
            _say(2, f"pathtrackd: internal error: {what}")
            return 1
        return _fail(f"start-up failed: {what}")


def _run(cfg: Config, db, bus, session, ready: list, stop: StopRequest, warnings=(), recorder=None,
         pipeline=None, stage_timer: StageTimer | None = None) -> int:
    can_link = ChassisCan(bus, db, cfg.can.input_timeout_s, plausibility=plausibility_params(cfg))
    link = ZenohLink(session, cfg.namespace, cfg.zenoh.path_max_bytes, cfg.path.curvature_smoothing_m,
                     path_parser=cfg.zenoh.path_parser)
    notifier = Notifier()
    writer = StateWriter(cfg.daemon.state_file) if cfg.daemon.state_file else None
    loop = ControlLoop(cfg, can_link, link, notifier, state_writer=writer, recorder=recorder, probe=stage_timer)
    restored = None
    if cfg.daemon.state_file:
        rec, why = load_state(cfg.daemon.state_file, cfg.vehicle)
        if rec is not None:
            loop.tracker.estimator.restore(rec["mass_kg"], rec["mass_variance_kg2"])
            restored = loop.tracker.estimator.mass_kg
            log.info("state file %s: restored mass %.0f kg (variance %.0f kg^2)", cfg.daemon.state_file,
                     restored, loop.tracker.estimator.variance_kg2)
            if "understeer_gradient_radpmps2" in rec:
                us = loop.tracker.understeer
                us.restore(rec["understeer_gradient_radpmps2"], rec["understeer_variance"],
                           j_s2=rec.get("steer_per_yaw_accel_s2"), variance_j=rec.get("steer_per_yaw_accel_variance"))
                log.info("state file %s: restored understeer gradient %.5f rad/(m/s^2) (std %.5f), steer per yaw "
                         "acceleration %.5f s^2 (std %.5f)", cfg.daemon.state_file, us.k_us, us.variance ** 0.5,
                         us.j_s2, us.variance_j ** 0.5)
            if "actuator_dead_time_s" in rec:
                dl = loop.tracker.delay_learner
                dl.restore(rec["actuator_dead_time_s"], rec["actuator_dead_time_std_s"], rec["actuator_lag_s"])
                log.info("state file %s: restored actuator dead time %.3f s (std %.3f), lag %.3f s",
                         cfg.daemon.state_file, dl.dead_time_s, dl.dead_time_std_s, dl.lag_s)
        else:
            log.warning("state file %s: %s; starting from the prior %.0f kg", cfg.daemon.state_file, why,
                        loop.tracker.estimator.mass_kg)

    # from here a stop (SIGHUP too: no reload) ends the loop, which hands the wheel back and
    # saves the state, never the default death with SteerRequest = 1; one during the warm-up
    # ends it at its first cycle
    def request_stop():
        loop.stop_requested = True
    stop.then = request_stop
    if stop.requested:
        request_stop()
    warm_up(loop)
    apply_realtime(cfg.daemon.rt_priority, cfg.daemon.cpu_affinity, cfg.daemon.lock_memory)
    log.info("ready: can %s/%s, zenoh %s %s, namespace %s, zenoh config file %s", cfg.can.interface,
             cfg.can.channel, cfg.zenoh.mode, cfg.zenoh.listen or cfg.zenoh.connect or "scouting", cfg.namespace,
             cfg.zenoh.config_file or "none (no access control)")
    for text in warnings:
        log.warning("%s", text)
    notifier.ready(f"controlling {cfg.vehicle.id}")
    ready.append(True)
    at_start = process_figures()
    try:
        loop.run()
    finally:
        notifier.stopping()
        loop.shutdown()
        summary = {**loop.stats.summary(), "deadline_misses": loop.deadline_misses,
                   "starts_on_inputs": loop.starts_on_inputs, "starts_on_timer": loop.starts_on_timer,
                   "max_command_send_gap_ms": loop.max_send_gap_s * 1e3,
                   "max_command_send_gap_at": loop.max_send_gap_where,
                   "telemetry_skipped": loop.telemetry_skipped, "mode": loop.modes.mode,
                   "modes": [m for _, m, _ in loop.mode_log],
                   "mode_times_monotonic_s": [t for t, _, _ in loop.mode_log],
                   "mode_reasons": [r for _, _, r in loop.mode_log],
                   "standby_waiting_cycles": {k: n for k, n in loop.modes.waiting.items() if n},
                   "rejected_frames": can_link.rejected_counts(),
                   "rejected_paths": link.rejected_counts(), "lost_frames": can_link.lost_frames,
                   "mass_estimate_kg": loop.tracker.estimator.mass_kg, "restored_mass_kg": restored,
                   "process_start": at_start, "process_end": process_figures(),
                   "rss_kb_every_10s": loop.rss_samples,
                   "log_lines_lost": pipeline.counts() if pipeline is not None else {}}
        if stage_timer is not None:
            summary["stage_timing"] = stage_timer.summary()
        if recorder is not None:
            recorder.close()
            summary["recording"] = {"files": [str(f) for f in recorder.files], "written": recorder.written,
                                    "dropped": recorder.dropped, "errors": recorder.errors}
        _say(1, json.dumps(summary), timeout_s=2.0)
        if writer is not None:
            writer.close()
        link.close()
        can_link.close()
    return 0
