"""``pathtrackd view --connect ENDPOINT``: a Foxglove live view of a running daemon.

A separate process (never the daemon's): it subscribes to ``<ns>/telemetry`` and
``<ns>/plan/path`` on Zenoh and serves them with ``foxglove-sdk``'s WebSocket server
(the ``view`` extra). Open Foxglove, connect to ``ws://HOST:PORT`` and load the shipped
layout ``config/pathtrackd.foxglove-layout.json``. Channels, frame ``map`` (ENU, x east,
y north, heading 0 = east):

- ``/path`` (``foxglove.SceneUpdate``): the planned path as a line strip, at most
  :data:`PATH_POINTS_SHOWN` points (a longer path is decimated for the view only);
- ``/vehicle`` (``foxglove.SceneUpdate``): a box at the INS pose; ``/vehicle/pose``
  (``foxglove.PoseInFrame``) and ``/tf`` (``foxglove.FrameTransform`` map -> vehicle,
  so a 3D panel can follow the van);
- ``/telemetry`` (JSON, schema from :class:`~pathtrackd.daemon.telemetry.Telemetry`):
  every record as the daemon sent it, for plots of errors, steering command against
  measured, mass, cycle time;
- ``/view`` (JSON): what the plots need that a record does not carry directly: mass ±
  one sigma (kg), the cycle's compute time (ms), the mode as a number, the view's own
  rejection counts;
- ``/mode`` (``foxglove.Log``): one line per mode change, with the faults.

A payload that is not a valid record or path is counted (``/view``'s ``rejected``) and
dropped; the last good scene stays. Zenoh's receive limit and the length check are the
daemon's (``zenoh.path_max_bytes``), so a huge put costs the view no memory either.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import threading
import time
from collections import Counter
from pathlib import Path

from pathtrackd.daemon.telemetry import Telemetry
from pathtrackd.drivers.path_message import PathRejected, parse_path
from pathtrackd.drivers.zenoh_link import ZENOH_MESSAGE_OVERHEAD_BYTES, zenoh_config

log = logging.getLogger("pathtrackd")

PATH_POINTS_SHOWN = 5000          # the most points /path draws (the view's decimation)
PATH_MAX_BYTES = 2 * 1024 * 1024  # the contract's path payload limit (docs/interfaces.md §2), zenoh.path_max_bytes's default
TELEMETRY_MAX_BYTES = 64 * 1024   # a record is ~1.5 kB
LAYOUT_FILE = Path(__file__).resolve().parent.parent / "config" / "pathtrackd.foxglove-layout.json"
MODE_CODES = {"INIT": 0, "STANDBY": 1, "ACTIVE": 2, "DEGRADED": 3, "FAULT": 4}
VEHICLE_BOX_M = (5.9, 2.0, 2.6)   # length, width, height of the drawn box (a light van)


def _foxglove():
    try:
        import foxglove
        from foxglove import channels, messages
    except ImportError:
        raise SystemExit("pathtrackd view needs the view extra: pip install 'pathtrackd[view]'") from None
    return foxglove, channels, messages


VIEW_SCHEMA = {
    "type": "object",
    "properties": {
        "mass_kg": {"type": "number"}, "mass_plus_sigma_kg": {"type": "number"},
        "mass_minus_sigma_kg": {"type": "number"}, "mass_used_kg": {"type": "number"},
        "compute_time_ms": {"type": "number"}, "mode_code": {"type": "integer",
                                                             "description": "INIT 0, STANDBY 1, ACTIVE 2, "
                                                                            "DEGRADED 3, FAULT 4"},
        "steering_wheel_angle_cmd": {"type": "number"}, "steering_wheel_angle_meas": {"type": "number"},
        "rejected": {"type": "object", "description": "payloads the view dropped, by reason"}}}


def _quaternion_z(messages, yaw: float):
    return messages.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


class LiveView:
    """Turns telemetry and path payloads into Foxglove messages on ``context``'s channels.

    Thread-safe: Zenoh calls :meth:`on_telemetry` and :meth:`on_path` from its threads.
    """

    def __init__(self, context=None, path_max_bytes: int = PATH_MAX_BYTES):
        foxglove, channels, messages = _foxglove()
        self._m = messages
        self._path_max_bytes = path_max_bytes
        kw = {"context": context} if context is not None else {}
        self.path_channel = channels.SceneUpdateChannel("/path", **kw)
        self.vehicle_channel = channels.SceneUpdateChannel("/vehicle", **kw)
        self.pose_channel = channels.PoseInFrameChannel("/vehicle/pose", **kw)
        self.tf_channel = channels.FrameTransformChannel("/tf", **kw)
        self.mode_channel = channels.LogChannel("/mode", **kw)
        self.telemetry_channel = foxglove.Channel(
            "/telemetry", schema=Telemetry.model_json_schema(by_alias=True), message_encoding="json", **kw)
        self.view_channel = foxglove.Channel("/view", schema=VIEW_SCHEMA, message_encoding="json", **kw)
        self._lock = threading.Lock()
        self.rejected: Counter[str] = Counter()
        self.records = 0
        self.paths = 0
        self._mode: str | None = None
        self._faults: list[str] = []

    def _reject(self, reason: str) -> None:
        with self._lock:
            self.rejected[reason] += 1

    # ------------------------------------------------------------------ telemetry
    def on_telemetry(self, payload: bytes, now_ns: int | None = None) -> None:
        """One ``<ns>/telemetry`` payload: validated against the model, then drawn."""
        if len(payload) > TELEMETRY_MAX_BYTES:
            self._reject("telemetry_too_large")
            return
        try:
            rec = Telemetry.model_validate_json(payload)
        except ValueError:
            self._reject("telemetry_invalid")
            return
        t = time.time_ns() if now_ns is None else now_ns
        m = self._m
        self.telemetry_channel.log(rec.model_dump(by_alias=True), log_time=t)
        stamp = m.Timestamp.from_epoch_secs(rec.stamp)
        position = m.Vector3(x=rec.pose_x, y=rec.pose_y, z=0.0)
        orientation = _quaternion_z(m, rec.pose_heading)
        self.pose_channel.log(m.PoseInFrame(timestamp=stamp, frame_id="map",
                                            pose=m.Pose(position=position, orientation=orientation)), log_time=t)
        self.tf_channel.log(m.FrameTransform(timestamp=stamp, parent_frame_id="map", child_frame_id="vehicle",
                                             translation=position, rotation=orientation), log_time=t)
        length, width, height = VEHICLE_BOX_M
        box = m.CubePrimitive(pose=m.Pose(position=m.Vector3(x=0.0, y=0.0, z=height / 2), orientation=_quaternion_z(m, 0.0)),
                              size=m.Vector3(x=length, y=width, z=height),
                              color=m.Color(r=0.1, g=0.5, b=0.9, a=0.8) if rec.steer_request
                              else m.Color(r=0.6, g=0.6, b=0.6, a=0.8))
        self.vehicle_channel.log(m.SceneUpdate(entities=[m.SceneEntity(
            timestamp=stamp, frame_id="vehicle", id="vehicle", frame_locked=True, cubes=[box])]), log_time=t)
        sigma = math.sqrt(max(rec.mass_variance, 0.0))
        with self._lock:
            self.records += 1
            rejected = dict(self.rejected)
            changed = rec.mode != self._mode or rec.faults != self._faults
            before, self._mode, self._faults = self._mode, rec.mode, list(rec.faults)
        self.view_channel.log({
            "mass_kg": rec.mass_estimate, "mass_plus_sigma_kg": rec.mass_estimate + sigma,
            "mass_minus_sigma_kg": rec.mass_estimate - sigma, "mass_used_kg": rec.mass_used,
            "compute_time_ms": rec.compute_time * 1e3, "mode_code": MODE_CODES[rec.mode],
            "steering_wheel_angle_cmd": rec.steering_wheel_angle_cmd,
            "steering_wheel_angle_meas": rec.steering_wheel_angle_meas, "rejected": rejected}, log_time=t)
        if changed:
            level = {"FAULT": m.LogLevel.Error, "DEGRADED": m.LogLevel.Warning}.get(rec.mode, m.LogLevel.Info)
            text = f"{before or '-'} -> {rec.mode}" + (f" ({', '.join(rec.faults)})" if rec.faults else "")
            self.mode_channel.log(m.Log(timestamp=stamp, level=level, message=text, name="pathtrackd"), log_time=t)

    def subscribe(self, session, namespace: str) -> list:
        """Declares the two subscribers on ``session``; keep the returned handles alive.
        A payload over its limit is refused by its length, before it is copied."""
        def telemetry(sample):
            if len(sample.payload) > TELEMETRY_MAX_BYTES:
                self._reject("telemetry_too_large")
            else:
                self.on_telemetry(sample.payload.to_bytes())

        def path(sample):
            if len(sample.payload) > self._path_max_bytes:
                self._reject("too_large")
            else:
                self.on_path(sample.payload.to_bytes())

        return [session.declare_subscriber(f"{namespace}/telemetry", telemetry),
                session.declare_subscriber(f"{namespace}/plan/path", path)]

    # ------------------------------------------------------------------ path
    def on_path(self, payload: bytes, now_ns: int | None = None) -> None:
        """One ``<ns>/plan/path`` payload: validated as the daemon does, then drawn as a line strip."""
        if len(payload) > self._path_max_bytes:
            self._reject("too_large")
            return
        try:
            seq, path = parse_path(payload, self._path_max_bytes)
        except PathRejected as err:
            self._reject(err.reason)
            return
        t = time.time_ns() if now_ns is None else now_ns
        m = self._m
        step = max(1, math.ceil(len(path.x) / PATH_POINTS_SHOWN))
        xs, ys = path.x[::step].tolist(), path.y[::step].tolist()
        if (len(path.x) - 1) % step:
            xs.append(float(path.x[-1]))
            ys.append(float(path.y[-1]))
        line = m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, thickness=0.15, scale_invariant=False,
                               points=[m.Point3(x=x, y=y, z=0.0) for x, y in zip(xs, ys)],
                               color=m.Color(r=1.0, g=0.7, b=0.0, a=1.0),
                               pose=m.Pose(position=m.Vector3(x=0.0, y=0.0, z=0.0), orientation=_quaternion_z(m, 0.0)))
        self.path_channel.log(m.SceneUpdate(entities=[m.SceneEntity(
            timestamp=m.Timestamp.from_epoch_secs(t / 1e9), frame_id="map", id="path", lines=[line],
            metadata=[m.KeyValuePair(key="seq", value=str(seq)), m.KeyValuePair(key="points", value=str(len(path.x)))])]),
            log_time=t)
        with self._lock:
            self.paths += 1


def layout():
    """The shipped Foxglove layout (``config/pathtrackd.foxglove-layout.json``), built with
    the SDK's ``foxglove.layouts``: the scene following the van, the mode, the mode log, and
    plots of the errors, steering command against measured, mass ± sigma and the cycle."""
    import foxglove.layouts as fl

    def plot(title: str, series: list[tuple[str, str]]):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=[
            fl.PlotSeries(value=value, label=label, timestamp_method="receiveTime") for value, label in series]))

    def split(direction: str, *items):
        return fl.SplitContainer(direction=direction, items=[
            fl.SplitItem(proportion=p, content=c) for p, c in items])

    scene = fl.ThreeDeePanel(title="path and van", config=fl.ThreeDeeConfig(
        follow_tf="vehicle", fixed_frame="map", follow_mode="follow-heading",
        topics={"/path": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/vehicle": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/vehicle/pose": fl.BaseRendererPoseTopicSettings(visible=False)},
        layers={"grid": fl.BaseRendererGridLayerSettings(visible=True, frame_id="map", size=400, divisions=80)}))
    colours = {"ACTIVE": "#3fb950", "STANDBY": "#58a6ff", "DEGRADED": "#d29922", "FAULT": "#f85149", "INIT": "#a0a0a0"}
    mode = fl.IndicatorPanel(title="mode", config=fl.IndicatorConfig(
        path="/telemetry.mode", style="background", fallback_color="#a0a0a0", fallback_label="no telemetry",
        rules=[fl.IndicatorRule(operator="=", raw_value=k, color=c, label=k) for k, c in colours.items()]))
    modes = fl.LogPanel(title="mode changes", config=fl.LogConfig(topic_to_render="/mode"))
    rejects = fl.RawMessagesPanel(title="rejected frames", config=fl.RawMessagesConfig(
        topic_path="/telemetry.rejected_frames", expansion="all"))
    plots = split("column",
                  (1, plot("tracking errors (m, rad)", [("/telemetry.lateral_error", "e_d (m)"),
                                                        ("/telemetry.heading_error", "e_phi (rad)")])),
                  (1, plot("steering wheel (rad)", [("/telemetry.steering_wheel_angle_cmd", "command"),
                                                    ("/telemetry.steering_wheel_angle_meas", "measured"),
                                                    ("/telemetry.compensation", "delay compensation")])),
                  (1, plot("mass (kg)", [("/view.mass_kg", "estimate"), ("/view.mass_plus_sigma_kg", "+1 sigma"),
                                         ("/view.mass_minus_sigma_kg", "-1 sigma"),
                                         ("/view.mass_used_kg", "in the model")])),
                  (1, plot("cycle", [("/view.compute_time_ms", "compute (ms)"),
                                     ("/view.mode_code", "mode (0 INIT .. 4 FAULT)"),
                                     ("/telemetry.deadline_misses", "deadline misses")])))
    return fl.Layout(content=split("row", (1, split("column", (4, scene), (1, split("row", (1, mode), (2, modes))))),
                                   (1, split("column", (5, plots), (1, rejects)))))


def view_session_settings(args, cfg) -> dict:
    """The view's Zenoh session: ``zenoh_config``'s arguments from the command line over ``cfg``.

    ``--connect`` names the daemon, so the view does not scout: with multicast scouting on,
    two views on one host found each other and, by gossip, each other's daemons, and each
    plotted both demos' telemetry under the same namespace, records of two vans interleaved
    (two test suites side by side: cycle 340 then 310). Without ``--connect`` the config's
    ``zenoh.connect`` and ``zenoh.multicast_scouting`` hold."""
    z = cfg.zenoh
    return {"mode": args.zenoh_mode or z.mode, "connect": args.connect or z.connect, "listen": [],
            "multicast_scouting": z.multicast_scouting and not args.connect, "config_file": z.config_file,
            "max_message_bytes": z.path_max_bytes + ZENOH_MESSAGE_OVERHEAD_BYTES}


def main_view(args, cfg) -> int:
    """The ``view`` command: serve until SIGTERM or SIGINT. ``cfg`` gives the namespace and
    the Zenoh settings (a config file for access control or TLS, the path size limit)."""
    foxglove, _, _ = _foxglove()
    import zenoh
    z = cfg.zenoh
    conf = zenoh_config(**view_session_settings(args, cfg))
    namespace = args.namespace or cfg.namespace
    session = zenoh.open(conf)
    view = LiveView(path_max_bytes=z.path_max_bytes)
    server = foxglove.start_server(name="pathtrackd", host=args.host, port=args.port)
    handles = view.subscribe(session, namespace)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(json.dumps({"view": f"ws://{args.host}:{server.port}", "namespace": namespace,
                      "layout": str(LAYOUT_FILE)}), flush=True)
    try:
        while not stop.wait(5.0):
            log.info("view: %d records, %d paths, rejected %s", view.records, view.paths, dict(view.rejected))
    finally:
        for h in handles:
            h.undeclare()
        server.stop()
        session.close()
    return 0
