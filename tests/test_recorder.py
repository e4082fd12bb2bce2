"""Recording to MCAP (the record extra's mcap): a drive recorded by the real loop and
replayed bit for bit; a full queue and a full disk cost records, counted, never the loop."""

from __future__ import annotations

import os
import signal
import time

from pathtrackd.daemon.daemon import make_recorder
from pathtrackd.daemon.telemetry import Telemetry
from pathtrackd.drivers import recorder as rec_mod
from pathtrackd.drivers.recorder import McapRecorder, read_records, recording_metadata
from pathtrackd.tools.replay import replay_recording
from test_loop import Harness


def test_a_recorded_drive_replays_bit_for_bit(tmp_path):
    """The lane change over a real python-can bus and Zenoh, recorded by the loop itself;
    the recording re-run through a fresh PathTracker gives the same commands and the same
    estimates in every cycle: identical floats, not close ones."""
    h = Harness()
    recorder = make_recorder(h.cfg, str(tmp_path))
    h.loop.recorder = recorder
    h.loop.can.tap = recorder.frame
    try:
        h.run(8.0)
    finally:
        recorder.close()
        h.close()
    assert recorder.dropped == 0 and recorder.errors == 0 and len(recorder.files) == 1
    out = replay_recording(str(recorder.files[0]))
    assert out["cycles"] == 800 and out["control_cycles"] > 500 and out["engaged"]
    assert out["identical"], out
    assert out["estimator_updates"] > 0
    meta = recording_metadata(recorder.files[0])
    assert meta["vehicle"] == h.cfg.vehicle.id and "[mpc]" in meta["config_toml"] and meta["version"]
    topics, slots = {}, 0
    for topic, _, record in read_records(recorder.files[0]):
        topics[topic] = topics.get(topic, 0) + 1
        if topic == "/telemetry":
            Telemetry.model_validate(record)
        if topic == "/cycle" and record["cycle"] % h.cfg.zenoh.telemetry_every_n_cycles == 0:
            slots += 1
    assert topics["/cycle"] == 800 and topics["/can/rx"] > 700 and topics["/can/tx"] > 700
    assert topics["/mode"] >= 2 and topics["/path"] >= 1
    # every telemetry record sent is recorded; a cycle that ran late skips its record (counted)
    assert topics["/telemetry"] == slots - h.loop.telemetry_skipped and topics["/telemetry"] >= 40


def test_a_stalled_writer_fills_the_queue_records_are_dropped_counted_never_waited_for(tmp_path):
    """The writer process stopped (SIGSTOP): the pipe fills, then the bounded buffer; every
    flush still returns at once, and what did not fit is counted."""
    r = McapRecorder(tmp_path, max_pending_bytes=100_000)
    os.kill(r.pid, signal.SIGSTOP)
    try:
        t0 = time.perf_counter()
        for k in range(5000):                   # one record per "cycle", 400 bytes each: 2 MB
            r.record("/mode", k, {"mode": "ACTIVE", "reason": os.urandom(200).hex()})
            r.flush()
        spent = time.perf_counter() - t0
    finally:
        os.kill(r.pid, signal.SIGCONT)
    assert r.dropped > 0 and spent < 2.0, (r.dropped, spent)
    r.close()
    assert r.written + r.dropped == 5000 and r.errors == 0


def test_a_full_disk_loses_records_counted_and_never_blocks(tmp_path):
    """The file the writer opens is a link to /dev/full: the kernel's real ENOSPC."""
    (tmp_path / "t-000.mcap").symlink_to("/dev/full")
    r = McapRecorder(tmp_path, prefix="t")
    t0 = time.perf_counter()
    for k in range(300):                                       # 3 MB that zstd cannot shrink: chunks flush
        r.record("/mode", k, {"mode": "ACTIVE", "reason": os.urandom(5000).hex()})
        r.flush()
    assert time.perf_counter() - t0 < 0.5
    r.close()
    assert r.errors > 0 and r.dropped == 0 and r.written < 300


def test_record_without_the_mcap_package_is_one_line_exit_2(tmp_path, monkeypatch, capsys):
    """The package's absence is stood in for (a mock, said so: it is installed here)."""
    from pathtrackd.cli import main
    from helpers import free_port

    def missing():
        raise rec_mod.RecorderUnavailable("recording needs the mcap package: pip install 'pathtrackd[record]'")
    monkeypatch.setattr(rec_mod, "check_available", missing)
    cfg = tmp_path / "v.toml"
    cfg.write_text(f'[can]\ninterface = "virtual"\nchannel = "rec-missing"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
                   f'multicast_scouting = false\n[daemon]\nrt_priority = 0\nlock_memory = false\n')
    assert main(["run", "--config", str(cfg), "--record", str(tmp_path / "rec")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("pathtrackd: --record") and "pip install 'pathtrackd[record]'" in err[-1]


def test_a_packed_cycle_reaches_the_file_exactly(tmp_path):
    """The loop packs a cycle (struct, no pickle); the writer process rebuilds its records:
    every field as it was, floats to the bit, bools as bools, None as None, frames of any
    length, and the telemetry's JSON bytes as they were sent."""
    from dataclasses import asdict

    from helpers import chassis
    r = McapRecorder(tmp_path, prefix="p")
    state = chassis(speed_mps=13.9 + 1e-13, yaw_rate_radps=-0.1, brake_active=True, heading_rad=3.0)
    r.frame("rx", 0x110, bytes(range(8)), 12.345678901234)
    r.frame("rx", 0x7FF, bytes(range(64)), 0.0)            # an FD frame, kept whole
    r.frame("tx", 0x200, b"\x01\x02", 0.0)
    r.record("/mode", 1797264959_700000000, {"mode": "DEGRADED", "reason": "path_stale"})
    r.cycle(1797264959_700000001, 42, 0.1 + 0.2, "observe", True, False, 17, state, -0.123456789, False,
            3512.25, 1e-3, "DEGRADED")
    r.flush()
    r.record_json("/telemetry", 1797264959_700000002, b'{"schema":"pathtrack.telemetry/1","cycle":42}')
    r.cycle(1797264959_710000000, 43, 1.0, "none", False, True, None, None, 0.0, True, 3000.0, 4e4, "STANDBY")
    r.flush()
    r.close()
    assert (r.written, r.dropped, r.errors) == (6, 0, 0)
    got = list(read_records(r.files[0]))
    assert [t for t, _, _ in got] == ["/mode", "/cycle", "/can/rx", "/can/tx", "/telemetry", "/cycle"]
    rec1 = got[1][2]
    assert got[1][1] == 1797264959_700000001
    assert rec1 == {"cycle": 42, "t": 0.1 + 0.2, "action": "observe", "measured": True, "engage": False,
                    "path_seq": 17, "state": asdict(state), "command_rad": -0.123456789, "request": False,
                    "mass_kg": 3512.25, "mass_variance_kg2": 1e-3, "mode": "DEGRADED"}
    assert type(rec1["state"]["brake_active"]) is bool and rec1["state"]["speed_mps"] == 13.9 + 1e-13
    assert got[2][2]["frames"] == [[0x110, bytes(range(8)).hex(), 12.345678901234],
                                   [0x7FF, bytes(range(64)).hex(), 0.0]]
    assert got[3][2]["frames"] == [[0x200, "0102", 0.0]]
    assert got[4][2] == {"schema": "pathtrack.telemetry/1", "cycle": 42}
    rec2 = got[5][2]                                       # no frames: no /can records
    assert rec2["state"] is None and rec2["path_seq"] is None and rec2["engage"] is True and rec2["mode"] == "STANDBY"


def test_a_simulated_run_recorded_replays_bit_for_bit_and_against_another_path(tmp_path, capsys):
    """`sim dlc --record FILE` writes the daemon's layout plus the plant's truth; `replay`
    re-runs it identically; with `--path` (the lane change 0.5 m to the left) the replayed
    controller sees the offset and commands differently; `--report` draws it."""
    import json

    import numpy as np

    from pathtrackd.cli import main
    from pathtrackd.drivers.path_message import path_to_message
    from pathtrackd.sim.scenarios import make_scenario
    rec = tmp_path / "dlc.mcap"
    assert main(["sim", "dlc", "--record", str(rec), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert main(["sim", "dlc", "--record", str(rec)]) == 2              # never over an existing file
    capsys.readouterr()
    truth = [r for t, _, r in read_records(rec, ("/truth",))]
    assert len(truth) == round(metrics["sim_time_s"] / 0.01)
    assert recording_metadata(rec)["source"] == "sim"
    assert max(abs(r["e_d"]) for r in truth) >= metrics["max_lateral_error_m"]   # the metric's window is a part
    assert main(["replay", str(rec), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["identical"] and out["cycles"] == len(truth) and out["control_cycles"] == len(truth)
    path = make_scenario("dlc").path
    (tmp_path / "left.json").write_bytes(path_to_message(path.x, np.asarray(path.y) + 0.5, seq=1, stamp=0.0))
    assert main(["replay", str(rec), "--path", str(tmp_path / "left.json"), "--report", str(tmp_path / "r"),
                 "--json"]) == 0
    moved = json.loads(capsys.readouterr().out)
    assert not moved["identical"] and moved["path"].endswith("left.json")
    assert 0.4 < moved["max_lateral_error_m"] < 0.6 and moved["max_command_diff_rad"] > 0.05
    assert (tmp_path / "r" / "replay.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "r" / "replay.json").read_text())["cycles"] == len(truth)
    (tmp_path / "bad.json").write_bytes(path_to_message([0.0, 1.0, 0.0], [0.0, 0.0, 0.0], seq=1, stamp=0.0))
    assert main(["replay", str(rec), "--path", str(tmp_path / "bad.json")]) == 2
    assert "direction_change" in capsys.readouterr().err
