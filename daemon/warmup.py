"""Before READY: pay the first-use costs of a cycle (lazy imports, caches, solver set-up)
on synthetic data, so the first real cycles do not; and, before anything is opened, refuse
a config that cannot run on this machine (:func:`check_runnable`: the warm-up path must
fit ``zenoh.path_max_bytes``, the measured cycle must fit half the period). A process-layer
step: it knows the DBC's signal names, which the loop does not need to."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

import numpy as np

from pathtrackd.daemon.config import tracker_params
from pathtrackd.daemon.core.tracker import PathTracker
from pathtrackd.daemon.core.types import ChassisState
from pathtrackd.drivers.can_codec import INPUT_FRAMES, E2ECodec, FrameSyncing
from pathtrackd.drivers.chassis_can import ChassisInputs
from pathtrackd.drivers.path_message import parse_path, path_to_message


def warm_up(loop) -> None:
    """Run every code path of ``loop``'s cycle once on synthetic data. Uses throwaway
    objects: the loop's counters, estimate and mode are untouched."""
    names = INPUT_FRAMES
    db = loop.can.dbc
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
    _, path = parse_path(warmup_path_message(), loop.cfg.zenoh.path_max_bytes)
    tracker = PathTracker(tracker_params(loop.cfg))
    tracker.set_path(path)
    state = inputs.state()
    tracker.engage(state)
    for _ in range(3):
        err = tracker.measure(state)
        tracker.control(state, err)
    rx.encode("STEER_COMMAND", {"SteeringWheelAngleCmd": 0.0, "SteerRequest": 0})
    json.dumps(loop.telemetry(0.0, err, state), allow_nan=False)


def warmup_path_message() -> bytes:
    """The warm-up's path: 100 points, 0.5 m apart, straight (the smallest useful planner path
    is of this order: 50 m of road)."""
    x = np.arange(0.0, 50.0, 0.5)
    return path_to_message(x, np.zeros_like(x), 0, 0.0)


BUDGET_SHARE = 0.5          # the control step's p99 may take at most this share of the period


def measure_cycle(cfg, cycles: int = 300) -> dict[str, float]:
    """CPU time of the control step (projection, estimator, MPC, limiter) per cycle, in ms
    (p50, p99, max), on a synthetic 3.5 m lane change at 50 km/h tracked with a wandering
    offset, so that the QP's bounds come into play. CPU time of the calling thread, not wall
    time: what the config costs, not how loaded this machine happens to be (the RT priority is
    for that). Not the process's CPU time either: that counts every other thread of the process
    (a logging or Zenoh thread, a test's), and one busy thread beside the measurement raised
    the default config's p99 from 0.8 to 4.8 ms. The solver runs on the calling thread."""
    v = 13.9
    x = np.arange(0.0, 400.0, 0.5)
    y = np.where(x < 60.0, 0.0, np.where(x > 90.0, 3.5, 1.75 * (1.0 - np.cos(np.pi * (x - 60.0) / 30.0))))
    _, path = parse_path(path_to_message(x, y, 0, 0.0), 1 << 30, cfg.path.curvature_smoothing_m)
    tracker = PathTracker(tracker_params(cfg))
    tracker.set_path(path)
    times = np.empty(cycles)
    state = None
    for i in range(cycles):
        px = 5.0 + 200.0 * i / cycles                  # faster than v: the whole lane change within the run
        py = float(np.interp(px, x, y)) + 0.3 * math.sin(i / 25.0)
        state = ChassisState(speed_mps=v, long_accel_mps2=0.5, yaw_rate_radps=0.02 * math.sin(i / 30.0),
                             steering_wheel_angle_rad=0.3 * math.sin(i / 40.0), steering_wheel_rate_radps=0.0,
                             lat_accel_mps2=0.3, motor_torque_nm=100.0, gear_ratio=9.0, brake_active=False,
                             driver_override=False, autonomy_enabled=True, pos_x_m=px, pos_y_m=py,
                             heading_rad=0.05 * math.cos(i / 20.0), roll_rad=0.0, pitch_rad=0.0)
        if i == 0:
            tracker.engage(state)
        t0 = time.thread_time_ns()
        tracker.control(state, tracker.measure(state))
        times[i] = (time.thread_time_ns() - t0) * 1e-6
    return {"p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99)),
            "max_ms": float(times.max())}


MEASUREMENTS = 3            # a config is refused only when every one of these measurements is over budget


@dataclass(frozen=True)
class Runnability:
    """What :func:`check_runnable` found: ``problem`` is one line naming the key (None: the config
    can run here); ``cycle`` is the best measurement taken (ms, see :func:`measure_cycle`), None
    when a check before the measurement already failed; ``budget_ms`` is the p99 allowed."""
    problem: str | None
    cycle: dict[str, float] | None
    budget_ms: float


def check_runnable(cfg) -> Runnability:
    """The checks pydantic cannot make: they need the path codec and a measurement. A
    measurement over budget is repeated (up to :data:`MEASUREMENTS` in all) and the best kept:
    a second job on the machine (cache and core sharing raise CPU time too) may inflate one
    measurement's p99, a horizon too long for the period inflates every one."""
    budget = BUDGET_SHARE * cfg.control.period_s * 1e3
    need = len(warmup_path_message())
    if cfg.zenoh.path_max_bytes < need:
        return Runnability(f"zenoh.path_max_bytes = {cfg.zenoh.path_max_bytes}: below the warm-up path's {need} "
                           f"bytes (100 points, 50 m); a planner's path would be refused as too_large", None, budget)
    best = None
    for _ in range(MEASUREMENTS):
        m = measure_cycle(cfg)
        if best is None or m["p99_ms"] < best["p99_ms"]:
            best = m
        if best["p99_ms"] <= budget:
            return Runnability(None, best, budget)
    return Runnability(f"mpc.prediction_horizon = {cfg.mpc.prediction_horizon}, control.period_s = "
                       f"{cfg.control.period_s:g}: the control step's measured p99 is {best['p99_ms']:.2f} ms "
                       f"(best of {MEASUREMENTS}), above {BUDGET_SHARE:.0%} of the period ({budget:.2f} ms); "
                       f"shorten the horizon or lengthen the step", best, budget)
