"""Before READY: pay the first-use costs of a cycle (lazy imports, caches, solver set-up)
on synthetic data, so the first real cycles do not. A process-layer step: it knows the
DBC's signal names, which the loop does not need to."""

from __future__ import annotations

import json

import numpy as np

from pathtrackd.daemon.config import tracker_params
from pathtrackd.daemon.core.tracker import PathTracker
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
    x = np.arange(0.0, 50.0, 0.5)
    _, path = parse_path(path_to_message(x, np.zeros_like(x), 0, 0.0), loop.cfg.zenoh.path_max_bytes)
    tracker = PathTracker(tracker_params(loop.cfg))
    tracker.set_path(path)
    state = inputs.state()
    tracker.engage(state)
    for _ in range(3):
        err = tracker.measure(state)
        tracker.control(state, err)
    rx.encode("STEER_COMMAND", {"SteeringWheelAngleCmd": 0.0, "SteerRequest": 0})
    json.dumps(loop.telemetry(0.0, err, state), allow_nan=False)
