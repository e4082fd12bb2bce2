"""A planner stand-in: publishes a scenario's reference path on ``<ns>/plan/path`` at a fixed rate.

``python -m pathtrackd.sim.path_publisher --scenario dlc --connect tcp/127.0.0.1:7447 --namespace pathtrack/ev18``
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from pathtrackd.sim.scenarios import make_scenario

from pathtrackd.drivers.path_message import message_with_points, points_json
from pathtrackd.drivers.zenoh_link import zenoh_config

import zenoh

RECONNECT = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}   # Zenoh's connect/retry


class PathPublisher:
    """Publishes one path repeatedly with increasing ``seq`` until stopped (the points are
    serialised once per path, not per message: in the demo it shares the loop's interpreter)."""

    def __init__(self, session, namespace: str, path_x, path_y, rate_hz: float = 10.0, speed: float | None = None,
                 heading=None, curvature=None):
        self._pub = session.declare_publisher(f"{namespace}/plan/path")
        self.set_path(path_x, path_y, speed, heading, curvature)
        self.period = 1.0 / rate_hz
        self.seq = 0
        self.stop = threading.Event()

    def set_path(self, path_x, path_y, speed=None, heading=None, curvature=None) -> None:
        """The path to publish from now on; with ``heading`` and ``curvature`` (per point) published
        as a planner does, else left for the controller to derive."""
        self.x, self.y, self.speed = path_x, path_y, speed
        self._points = points_json(path_x, path_y, speed, heading, curvature)

    def wait_for_subscriber(self, timeout_s: float) -> bool:
        """True once a subscriber of the path is matched (a put before that goes nowhere), or
        False after ``timeout_s`` (s)."""
        deadline = time.monotonic() + timeout_s
        while not self._pub.matching_status.matching:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def publish_once(self) -> None:
        self._pub.put(message_with_points(self._points, self.seq, time.time()))
        self.seq += 1

    def run(self) -> None:
        while not self.stop.is_set():
            self.publish_once()
            self.stop.wait(self.period)

    def close(self) -> None:
        self.stop.set()
        try:
            self._pub.undeclare()
        except Exception:
            pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pathtrackd.sim.path_publisher", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="dlc", choices=["dlc", "roundabout", "mass"])
    ap.add_argument("--namespace", default="pathtrack/ev18")
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--geometry", choices=["points", "exact"], default="points",
                    help="points: x, y only (the controller derives heading and curvature); exact: each point's "
                         "heading and curvature of the scenario's geometry, as a planner publishes them")
    ap.add_argument("--zenoh-config", default="", metavar="FILE",
                    help="Zenoh JSON5 file, e.g. the planner's credentials (transport/auth/usrpwd)")
    args = ap.parse_args(argv)
    sc = make_scenario(args.scenario, geometry=args.geometry)
    conf = zenoh_config("peer", args.connect, args.listen, not (args.connect or args.listen), args.zenoh_config)
    if args.connect:
        # back within 0.5 s of a restarted daemon: Zenoh's default retry backs off to 4 s, and a
        # daemon restarted mid-drive waited that long for its first path (HIL kill-restart)
        conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    session = zenoh.open(conf)
    exact = args.geometry == "exact"
    pub = PathPublisher(session, args.namespace, sc.path.x, sc.path.y, args.rate, sc.profile.target_mps,
                        sc.path.heading if exact else None, sc.path.curvature if exact else None)
    signal.signal(signal.SIGTERM, lambda *_: pub.stop.set())
    try:
        pub.run()
    except KeyboardInterrupt:
        pass
    pub.close()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
