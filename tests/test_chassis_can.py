"""The controller's CAN side on a real python-can bus (the in-process `virtual` interface).

Only 11-bit classic data frames are inputs (docs/interfaces.md §1): a 29-bit frame whose id
bits match an input id, an FD frame, a remote frame are counted as `format` and never
decoded; an error frame is counted as `bus_error`.
"""

import can
import pytest

from pathtrackd.drivers.can_codec import INPUT_FRAMES, E2ECodec, load_dbc
from pathtrackd.drivers.chassis_can import ChassisCan
from pathtrackd.sim.virtual_vehicle import chassis_frames
from helpers import chassis

DB = load_dbc()


@pytest.fixture()
def pair(request):
    chan = f"chassis-can-{request.node.name}"
    rx, tx = can.Bus(interface="virtual", channel=chan), can.Bus(interface="virtual", channel=chan)
    yield ChassisCan(rx, DB, 0.05), tx
    rx.shutdown()
    tx.shutdown()


def _powertrain(override: bool) -> tuple[int, bytes]:
    codec = E2ECodec(DB, rx=(), tx=INPUT_FRAMES)
    return codec.encode("CHASSIS_POWERTRAIN", chassis_frames(chassis(), driver_override=override)["CHASSIS_POWERTRAIN"])


def test_only_classic_11_bit_data_frames_are_decoded(pair):
    link, tx = pair
    frame_id, data = _powertrain(override=True)
    tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=True))            # 29-bit 0x112
    tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, is_fd=True))  # FD
    tx.send(can.Message(arbitration_id=frame_id, is_extended_id=False, is_remote_frame=True, dlc=8))
    tx.send(can.Message(is_error_frame=True))
    assert link.poll(0.0) == 0
    assert link.codec.rejected["format"] == 3 and link.codec.rejected["bus_error"] == 1
    assert "CHASSIS_POWERTRAIN" not in link.inputs.values
    codec = E2ECodec(DB, rx=(), tx=INPUT_FRAMES)                 # the real sender: two frames in sequence sync
    for _ in range(2):
        frame_id, data = codec.encode("CHASSIS_POWERTRAIN",
                                      chassis_frames(chassis(), driver_override=False)["CHASSIS_POWERTRAIN"])
        tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
    assert link.poll(0.0) == 1 and link.codec.syncing == 1
    assert link.inputs.values["CHASSIS_POWERTRAIN"]["DriverOverride"] == 0


def test_our_echo_is_ignored_and_anothers_frame_of_our_id_is_counted():
    chan = "chassis-can-echo"
    # udp_multicast and others deliver a sender's own frames back: the virtual bus does on request
    rx = can.Bus(interface="virtual", channel=chan, receive_own_messages=True)
    other = can.Bus(interface="virtual", channel=chan)
    try:
        link = ChassisCan(rx, DB, 0.05)
        for k in range(5):
            link.send_command(0.1 * k, True, now=10.0 + 0.01 * k)
            link.poll(10.0 + 0.01 * k + 0.005)
        assert link.codec.rejected["foreign_sender"] == 0 and not link.foreign_sender(10.1)
        forged = E2ECodec(DB, rx=(), tx=("STEER_COMMAND",)).encode(
            "STEER_COMMAND", {"SteeringWheelAngleCmd": 2.0, "SteerRequest": 1})
        other.send(can.Message(arbitration_id=forged[0], data=forged[1], is_extended_id=False))
        link.poll(10.2)
        assert link.codec.rejected["foreign_sender"] == 1
        assert link.foreign_sender(11.19) and not link.foreign_sender(11.21)
        # our own bytes, echoed after the window, are no longer ours
        link.send_command(0.5, True, now=20.0)
        link.poll(21.5)
        assert link.codec.rejected["foreign_sender"] == 2
    finally:
        rx.shutdown()
        other.shutdown()


def test_freshness_is_the_bus_timestamp_not_the_poll_time(pair):
    """Frames that waited 80 ms in the receive buffer (the loop was stalled) are stale
    against the 50 ms timeout when read, though they were only just polled."""
    import time

    link, tx = pair
    codec = E2ECodec(DB, rx=(), tx=INPUT_FRAMES)
    for _ in range(2):                                   # a sync candidate and the frame in sequence
        for name, signals in chassis_frames(chassis()).items():
            frame_id, data = codec.encode(name, signals)
            tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
    time.sleep(0.08)
    now = 500.0                                          # any clock: ages are carried over to it
    assert link.poll(now) == 5
    assert sorted(link.inputs.stale(now)) == sorted(INPUT_FRAMES)
    assert all(now - 0.2 < link.inputs.arrival[n] <= now - 0.075 for n in INPUT_FRAMES)


def test_echoes_read_late_after_a_stall_are_still_ours():
    """Issue 21: starved for a while, the loop read its own echoes more than 1 s after it sent
    them and took them for a foreign sender (a hand-back). Judged by the bus time they are ours."""
    import time
    chan = "chassis-can-echo-stall"
    rx = can.Bus(interface="virtual", channel=chan, receive_own_messages=True)
    try:
        link = ChassisCan(rx, DB, 0.05)
        link.send_command(0.3, True, now=10.0)
        link.send_status(3030.0, "ACTIVE", set(), 10.0, now=10.0)
        time.sleep(1.2)                                  # the stall: nothing polled meanwhile
        link.poll(11.2)
        assert link.codec.rejected["foreign_sender"] == 0 and not link.foreign_sender(11.2)
        for k in range(2000):                            # many sends later the old bytes are forgotten
            link.send_command(0.001 * k, True, now=11.3 + 0.01 * k)
        assert len(link._sent) <= 1024
    finally:
        rx.shutdown()


def test_one_poll_drains_for_its_budget_and_leaves_the_rest_waiting(pair):
    """Issue 21: 10,000 bad-CRC frames; draining 1000 of them per cycle held the command back
    (31.9 ms gap). A poll stops at its time budget (here a clock that advances 1 ms a read)."""
    link, tx = pair
    ticks = [0.0]

    def clock():
        ticks[0] += 0.001
        return ticks[0]
    link.drain_clock = clock
    frame_id, data = _powertrain(override=False)
    bad = bytes([data[0] ^ 0xFF]) + data[1:]
    for _ in range(500):
        tx.send(can.Message(arbitration_id=frame_id, data=bad, is_extended_id=False))
    link.poll(0.0, budget_s=0.003)
    first = link.codec.rejected["crc"]
    assert 16 <= first < 100 and link.drain_cut == 1        # stopped by the budget, not the frame cap
    while link.codec.rejected["crc"] < 500:                   # the rest on the next polls, nothing lost
        link.poll(0.0, budget_s=0.003)
    assert link.codec.rejected["crc"] == 500


def test_wait_for_inputs_returns_as_the_periods_frames_are_in_and_at_the_fallback_when_one_is_missing(pair):
    """``wait_for_inputs`` (daemon.cycle_start = "inputs") on a real bus: it returns True once
    every input frame arrived after ``since`` (not sooner than ``earliest``), takes each frame
    as ``poll`` would, and returns False at ``until``, not before, while one is missing."""
    import threading
    import time
    link, tx = pair
    codec = E2ECodec(DB, rx=(), tx=INPUT_FRAMES)
    frames = chassis_frames(chassis())

    def send(names):
        for name in names:
            frame_id, data = codec.encode(name, frames[name])
            tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
    for _ in range(2):                                   # E2E in sync, every input seen once
        send(INPUT_FRAMES)
    link.poll(time.monotonic())
    assert link.seen_all()

    sent_at = []

    def later(names, after_s):
        time.sleep(after_s)
        send(names)
        sent_at.append(time.monotonic())
    since = time.monotonic()
    threading.Thread(target=later, args=(INPUT_FRAMES, 0.03)).start()
    assert link.wait_for_inputs(since, since, since + 5.0, time.monotonic) is True
    back = time.monotonic()
    assert sent_at and back >= sent_at[0] - 1e-3 and back - since < 4.0
    assert all(link.arrived_at(n) > since for n in INPUT_FRAMES)

    since = time.monotonic()                             # all in, but not before earliest
    send(INPUT_FRAMES)
    assert link.wait_for_inputs(since - 1e-3, since + 0.05, since + 5.0, time.monotonic) is True
    assert time.monotonic() >= since + 0.05

    since = time.monotonic()                             # INS_POSITION missing: the fallback
    threading.Thread(target=later, args=([n for n in INPUT_FRAMES if n != "INS_POSITION"], 0.01)).start()
    assert link.wait_for_inputs(since, since, since + 0.2, time.monotonic) is False
    assert time.monotonic() >= since + 0.2
    assert link.arrived_at("CHASSIS_MOTION") > since and link.arrived_at("INS_POSITION") < since


def test_wait_for_inputs_on_a_failed_interface_counts_the_error_and_leaves_the_timer_to_decide():
    """The interface fails (a real virtual bus, shut down): the wait counts a bus error and
    returns False at ``until``, not at once (no busy retry burning the loop's core)."""
    import time
    rx = can.Bus(interface="virtual", channel="chassis-can-failed")
    link = ChassisCan(rx, DB, 0.05)
    rx.shutdown()
    start = time.monotonic()
    assert link.wait_for_inputs(start, start, start + 0.05, time.monotonic) is False
    assert time.monotonic() >= start + 0.05 and link.bus_errors == 1
