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
from pathtrackd.sim.replay import replay_recording
from test_loop import Harness


def test_a_recorded_drive_replays_bit_for_bit(tmp_path):
    """The lane change over a real python-can bus and Zenoh, recorded by the loop itself;
    the recording re-run through a fresh PathTracker gives the same commands and the same
    estimates in every cycle: identical floats, not close ones."""
    h = Harness()
    recorder = make_recorder(h.cfg, str(tmp_path))
    h.loop.recorder = recorder
    h.loop.can.tap = h.loop._record_frame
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
    topics = {}
    for topic, _, record in read_records(recorder.files[0]):
        topics[topic] = topics.get(topic, 0) + 1
        if topic == "/telemetry":
            Telemetry.model_validate(record)
    assert topics["/cycle"] == 800 and topics["/can/rx"] > 700 and topics["/can/tx"] > 700
    assert topics["/mode"] >= 2 and topics["/path"] >= 1 and topics["/telemetry"] >= 70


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
    from pathtrackd.daemon.cli import main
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
