"""The Foxglove live view (``pathtrackd view``): what reaches its channels, decoded with
Google's protobuf from the schemas the SDK ships (not with the SDK), the shipped layout,
and the real process serving a real WebSocket client over a real Zenoh session."""

from __future__ import annotations

import base64
import json
import math
import re
import shlex
import signal
import struct
import subprocess
import sys
import time

import can
import numpy as np
import pytest

foxglove = pytest.importorskip("foxglove")
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from helpers import netns_available  # noqa: E402

from pathtrackd.daemon.config import Config  # noqa: E402
from pathtrackd.daemon.loop import ControlLoop  # noqa: E402
from pathtrackd.daemon.realtime import Notifier  # noqa: E402
from pathtrackd.daemon.telemetry import Telemetry  # noqa: E402
from pathtrackd.drivers.can_codec import load_dbc  # noqa: E402
from pathtrackd.drivers.chassis_can import ChassisCan  # noqa: E402
from pathtrackd.drivers.path_message import path_to_message  # noqa: E402
from pathtrackd.tools import view as view_mod  # noqa: E402


def loop_record() -> dict:
    """A telemetry record as the real loop builds it (no inputs yet)."""
    cfg = Config()
    bus = can.Bus(interface="virtual", channel="view-telemetry")
    try:
        return ControlLoop(cfg, ChassisCan(bus, load_dbc(), cfg.can.input_timeout_s), None,
                           Notifier(address="")).telemetry(0.001, None, None)
    finally:
        bus.shutdown()


def record(base: dict, cycle: int, mode: str, faults=(), x=0.0, y=0.0, heading=0.0, mass=3500.0, var=400.0) -> bytes:
    r = dict(base, cycle=cycle, mode=mode, faults=list(faults), pose_x=x, pose_y=y, pose_heading=heading,
             mass_estimate=mass, mass_variance=var, steer_request=mode == "ACTIVE", compute_time=0.0004)
    Telemetry.model_validate(r)
    return json.dumps(r).encode()


def decoder(schema_bytes: bytes, name: str):
    """A message class for ``name`` built by protobuf from a FileDescriptorSet."""
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema_bytes).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def read_mcap(path) -> dict[str, list]:
    """topic -> decoded messages (protobuf or JSON by the channel's encoding)."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "protobuf":
                value = decoder(schema.data, schema.name).FromString(message.data)
            else:
                value = json.loads(message.data)
            out.setdefault(channel.topic, []).append(value)
    return out


def test_records_and_paths_reach_the_channels_and_bad_ones_are_counted(tmp_path):
    ctx = foxglove.Context()
    sink = foxglove.open_mcap(tmp_path / "view.mcap", context=ctx)
    v = view_mod.LiveView(context=ctx)
    base = loop_record()
    v.on_telemetry(record(base, 10, "STANDBY", x=1.0, y=2.0, heading=0.5))
    v.on_telemetry(record(base, 20, "ACTIVE", x=3.0, y=4.0, heading=-2.0, mass=3600.0, var=2500.0))
    v.on_telemetry(record(base, 30, "ACTIVE", x=5.0, y=4.5, heading=-2.0))
    v.on_telemetry(record(base, 40, "DEGRADED", faults=["path_stale"], x=6.0, y=5.0))
    v.on_telemetry(b"{not json")
    v.on_telemetry(json.dumps(dict(base, mode="FLYING")).encode())          # not the model's
    v.on_telemetry(b" " * (view_mod.TELEMETRY_MAX_BYTES + 1))
    s = np.arange(12001) * 0.5                                             # longer than the view draws
    v.on_path(path_to_message(s, 0.02 * s, seq=7, stamp=1.0))
    v.on_path(path_to_message([0.0, 1.0, 0.0], [0.0, 0.0, 0.0], seq=8, stamp=1.0))      # a reversal
    v.on_path(b"x" * (view_mod.PATH_MAX_BYTES + 1))
    sink.close()

    assert v.records == 4 and v.paths == 1
    assert dict(v.rejected) == {"telemetry_invalid": 2, "telemetry_too_large": 1, "too_large": 1, "direction_change": 1}
    got = read_mcap(tmp_path / "view.mcap")
    assert [r["cycle"] for r in got["/telemetry"]] == [10, 20, 30, 40]
    Telemetry.model_validate(got["/telemetry"][0])
    # the pose: position and yaw (quaternion about z) as sent
    poses = got["/vehicle/pose"]
    assert poses[1].frame_id == "map" and (poses[1].pose.position.x, poses[1].pose.position.y) == (3.0, 4.0)
    q = poses[1].pose.orientation
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(-2.0)
    tf = got["/tf"][2]
    assert (tf.parent_frame_id, tf.child_frame_id, tf.translation.x) == ("map", "vehicle", 5.0)
    # mass +- one sigma
    m = got["/view"][1]
    assert (m["mass_kg"], m["mass_plus_sigma_kg"], m["mass_minus_sigma_kg"]) == (3600.0, 3650.0, 3550.0)
    assert m["mode_code"] == 2 and m["compute_time_ms"] == pytest.approx(0.4)
    assert got["/view"][-1]["rejected"] == {}                              # counted before the bad ones came
    # one log line per mode change, with the faults
    assert [log.message for log in got["/mode"]] == ["- -> STANDBY", "STANDBY -> ACTIVE",
                                                      "ACTIVE -> DEGRADED (path_stale)"]
    # the path: decimated to at most PATH_POINTS_SHOWN, first and last point kept
    (scene,) = got["/path"]
    line = scene.entities[0].lines[0]
    assert len(line.points) <= view_mod.PATH_POINTS_SHOWN and len(line.points) > view_mod.PATH_POINTS_SHOWN // 2
    assert (line.points[0].x, line.points[-1].x) == (0.0, 6000.0) and line.points[-1].y == pytest.approx(120.0)
    assert {kv.key: kv.value for kv in scene.entities[0].metadata} == {"seq": "7", "points": "12001"}


def test_the_shipped_layout_is_the_built_one_and_names_only_what_the_view_sends():
    shipped = json.loads(view_mod.LAYOUT_FILE.read_text())
    assert shipped == json.loads(view_mod.layout().to_json())
    text = json.dumps(shipped)
    fields = {"/telemetry": set(Telemetry.model_json_schema(by_alias=True)["properties"]),
              "/view": set(view_mod.VIEW_SCHEMA["properties"])}
    topics = {"/path", "/vehicle", "/vehicle/pose", "/tf", "/mode", *fields}
    refs = re.findall(r'"(/[a-z/]+)(?:\.(\w+))?"', text)
    assert len(refs) >= 15
    for topic, field in refs:
        assert topic in topics, topic
        if field:
            assert field in fields[topic], f"{topic}.{field}"


def _ws_frames(ws, until, timeout_s: float, tick=lambda: None):
    """The first message ``until`` accepts; ``tick`` runs before each wait of 0.2 s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        tick()
        try:
            msg = ws.recv(timeout=0.2)
        except TimeoutError:
            continue
        if until(msg):
            return msg
    raise AssertionError("no such message from the view")


def test_the_view_of_a_live_demo_serves_every_channel_with_its_schema_and_telemetry_at_its_rate(tmp_path):
    """Real parts: `pathtrackd demo` (daemon, vehicle and publisher, Zenoh on loopback),
    the `pathtrackd view` process started with the command the demo prints, and a
    WebSocket client speaking foxglove.sdk.v1 to it."""
    from websockets.sync.client import connect

    cli = [sys.executable, "-m", "pathtrackd.cli"]
    demo = subprocess.Popen(cli + ["demo", "--quiet", "--plot", str(tmp_path / "demo.png")], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    view = None
    try:
        command = None
        for _ in range(5):
            line = demo.stdout.readline()
            if "pathtrackd view " in line:
                command = line[line.index("pathtrackd view ") + len("pathtrackd "):].split()
                break
        assert command and command[0] == "view", "the demo prints the view's command"
        view = subprocess.Popen(cli + command + ["--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                text=True)
        url = json.loads(view.stdout.readline())["view"]
        with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=20) as ws:
            channels: dict[str, dict] = {}

            def advertised(msg):
                if isinstance(msg, str) and json.loads(msg).get("op") == "advertise":
                    channels.update({c["topic"]: c for c in json.loads(msg)["channels"]})
                return len(channels) >= 7
            _ws_frames(ws, advertised, 30)
            assert set(channels) == {"/path", "/vehicle", "/vehicle/pose", "/tf", "/telemetry", "/view", "/mode"}
            for c in channels.values():                   # each with its schema
                assert c["schema"] and c["schemaName"], c["topic"]
                if c["encoding"] == "protobuf":
                    assert c["schemaEncoding"] == "protobuf" and c["schemaName"].startswith("foxglove.")
                    decoder(base64.b64decode(c["schema"]), c["schemaName"])
                else:
                    assert c["encoding"] == "json" and "properties" in json.loads(c["schema"])
            by_id = {c["id"]: c for c in channels.values()}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": cid} for i, cid in enumerate(by_id)]}))
            sub_topic = {i: by_id[cid]["topic"] for i, cid in enumerate(by_id)}
            got: dict[str, list] = {}
            telemetry: list[dict] = []

            def collect(msg):
                if isinstance(msg, bytes) and msg[0] == 0x01:
                    (sub_id,) = struct.unpack_from("<I", msg, 1)
                    topic = sub_topic[sub_id]
                    got.setdefault(topic, []).append(msg[13:])
                    if topic == "/telemetry":
                        telemetry.append(json.loads(msg[13:]))
                # a mode line comes with the first record the view sees; the path at 10 Hz
                return len(telemetry) >= 30 and set(got) >= set(channels) - {"/mode"}
            _ws_frames(ws, collect, 60)
    finally:
        for p in (view, demo):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in (view, demo):
            if p is not None:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    assert view.returncode == 0
    # telemetry at its rate: every record the demo sent in the window arrived, 10 cycles
    # apart (the demo's telemetry_every_n_cycles), unless the demo skipped one (counted)
    step = Config().zenoh.telemetry_every_n_cycles
    for a, b in zip(telemetry, telemetry[1:]):
        assert b["cycle"] - a["cycle"] == step * (1 + b["telemetry_skipped"] - a["telemetry_skipped"]), (a["cycle"],
                                                                                                       b["cycle"])
    scene = decoder(base64_schema(channels["/path"]), "foxglove.SceneUpdate").FromString(got["/path"][-1])
    assert len(scene.entities[0].lines[0].points) > 100
    pose_type = decoder(base64_schema(channels["/vehicle/pose"]), "foxglove.PoseInFrame")
    matched = 0
    for raw in got["/vehicle/pose"]:
        pose = pose_type.FromString(raw)
        t = pose.timestamp.seconds + pose.timestamp.nanos * 1e-9
        rec = min(telemetry, key=lambda r: abs(r["stamp"] - t))           # the record it shows (0.1 s apart)
        if abs(rec["stamp"] - t) > 1e-5:  # a pose whose record came just before or after the window
            continue
        matched += 1
        assert pose.frame_id == "map" and (pose.pose.position.x, pose.pose.position.y) == (rec["pose_x"], rec["pose_y"])
        assert 2 * math.atan2(pose.pose.orientation.z, pose.pose.orientation.w) == pytest.approx(rec["pose_heading"])
    assert matched >= len(telemetry) - 2 and any(r["pose_x"] != 0.0 for r in telemetry)


def base64_schema(channel: dict) -> bytes:
    return base64.b64decode(channel["schema"])


_TWO_VANS = r"""
import argparse, json, time
import zenoh
from pathtrackd.daemon.config import Config
from pathtrackd.drivers.zenoh_link import zenoh_config
from pathtrackd.tools.view import view_session_settings

def peer(connect=(), listen=(), scouting=False):
    return zenoh.open(zenoh_config("peer", list(connect), list(listen), scouting))

van_a = peer(listen=["tcp/127.0.0.1:17501"])
van_b = peer(listen=["tcp/127.0.0.1:17502"])
view_of_b = peer(connect=["tcp/127.0.0.1:17502"], scouting=True)   # somebody's view of B, scouting (the default)
args = argparse.Namespace(connect=["tcp/127.0.0.1:17501"], zenoh_mode=None)
ours = zenoh.open(zenoh_config(**view_session_settings(args, Config())))    # the view's own session, of A
got = []
sub = ours.declare_subscriber("pathtrack/van/telemetry", lambda s: got.append(s.payload.to_bytes().decode()))
end = time.monotonic() + 5.0                 # scouting finds a peer within about a second here
while time.monotonic() < end:
    van_a.put("pathtrack/van/telemetry", "A")
    van_b.put("pathtrack/van/telemetry", "B")
    time.sleep(0.05)
time.sleep(0.5)
sub.undeclare()
for s in (ours, view_of_b, van_b, van_a):
    s.close()
print(json.dumps(sorted(set(got))))
"""


@pytest.mark.skipif(not netns_available(), reason="no network namespaces (unshare -n)")
def test_a_view_told_where_the_daemon_is_shows_that_daemon_only():
    """Real Zenoh sessions in a private network namespace (multicast scouting stays on its lo):
    two vans under one namespace, somebody's scouting view of van B, and the view's own session
    of van A as `pathtrackd view --connect A` opens it. It must get A's records only: with
    multicast scouting on, two views found each other and plotted both vans interleaved (two
    test suites side by side: telemetry cycle 340, then 310)."""
    setup = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec "
    out = subprocess.run(["unshare", "-n", "sh", "-c", setup + shlex.quote(sys.executable) + " -c " + shlex.quote(_TWO_VANS)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) == ["A"]
