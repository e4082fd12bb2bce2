"""The CAN driver over a real AF_CAN socket (SocketCAN on vcan). Runs where PATHTRACKD_VCAN
names a vcan interface that is up: on a vehicle computer or laptop natively, and in CI
inside an emulated guest kernel (.ci/vcan-guest.sh). Emulation is ~20x slower, so the
closed loop here runs on a simulated clock, not at 100 Hz."""

import os
import subprocess
import time

import can
import pytest

from pathtrackd.daemon.config import config_from_dict
from pathtrackd.daemon.loop import ControlLoop
from pathtrackd.daemon.modes import ACTIVE
from pathtrackd.daemon.realtime import Notifier
from pathtrackd.drivers.can_codec import INPUT_FRAMES, E2ECodec, load_dbc
from pathtrackd.drivers.chassis_can import ChassisCan, open_bus
from pathtrackd.sim.virtual_vehicle import VirtualVehicle

VCAN = os.environ.get("PATHTRACKD_VCAN", "")
pytestmark = pytest.mark.skipif(not VCAN, reason="no vcan interface (set PATHTRACKD_VCAN=vcan0)")
DB = load_dbc()


def bus():
    return open_bus("socketcan", VCAN, {})


def recv_all(b, n, timeout=5.0):
    out, t0 = [], time.monotonic()
    while len(out) < n and time.monotonic() - t0 < timeout:
        m = b.recv(0.2)
        if m is not None:
            out.append(m)
    return out


def test_frames_cross_af_can_with_e2e_and_timestamps():
    tx_bus, rx_bus = bus(), bus()
    tx = E2ECodec(DB, rx=(), tx=INPUT_FRAMES)
    link = ChassisCan(rx_bus, DB, 0.05)
    try:
        for _ in range(20):
            fid, data = tx.encode("CHASSIS_MOTION", {"VehicleSpeed": 12.34, "LongAccel": 0.5, "YawRate": -0.01})
            tx_bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        time.sleep(0.5)
        # one poll with time for all (the emulated guest's kernel is slow: the default 3 ms budget
        # leaves some for the next cycle, test_chassis_can.py tests that)
        assert link.poll(now=1.0, budget_s=1.0) == 19 and link.codec.syncing == 1      # the first is the sync candidate
        assert link.inputs.values["CHASSIS_MOTION"]["VehicleSpeed"] == pytest.approx(12.34)
        assert not link.codec.rejected and link.codec.lost == 0
        # stamped with the kernel's receive time: they waited 0.5 s in the socket, so they are old
        assert 1.0 - 0.8 < link.inputs.arrival["CHASSIS_MOTION"] < 1.0 - 0.4
        # a corrupted frame and an unknown id over the real socket: counted and dropped
        fid, data = tx.encode("CHASSIS_MOTION", {"VehicleSpeed": 1.0, "LongAccel": 0.0, "YawRate": 0.0})
        tx_bus.send(can.Message(arbitration_id=fid, data=bytes([data[0] ^ 0xFF]) + data[1:], is_extended_id=False))
        tx_bus.send(can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False))
        time.sleep(0.5)
        link.poll(now=2.0)
        assert link.codec.rejected == {"crc": 1, "unknown_id": 1}
    finally:
        tx_bus.shutdown()
        link.close()


def test_kernel_filter_passes_only_the_command():
    listener = open_bus("socketcan", VCAN, {"can_filters": [{"can_id": 0x200, "can_mask": 0x7FF}]})
    sender = bus()
    try:
        sender.send(can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False))
        sender.send(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False))
        got = recv_all(listener, 2, timeout=1.5)
        assert [m.arbitration_id for m in got] == [0x200]
        assert got[0].timestamp > 0
    finally:
        listener.shutdown()
        sender.shutdown()


def test_interface_down_counts_send_errors_and_recovers():
    link = ChassisCan(bus(), DB, 0.05)
    try:
        subprocess.run(["ip", "link", "set", VCAN, "down"], check=True)
        assert link.send_command(0.1, False) is False and link.send_errors == 1
        subprocess.run(["ip", "link", "set", VCAN, "up"], check=True)
        time.sleep(0.2)
        assert link.send_command(0.1, False) is True
    finally:
        subprocess.run(["ip", "link", "set", VCAN, "up"], check=False)
        link.close()


def closed_loop():
    """The daemon's loop and the virtual vehicle, each on its own AF_CAN socket, on the DLC."""
    cfg = config_from_dict({"can": {"interface": "socketcan", "channel": VCAN},
                            "daemon": {"rt_priority": 0, "lock_memory": False}}, environ={})
    loop = ControlLoop(cfg, ChassisCan(bus(), DB, cfg.can.input_timeout_s), None, Notifier(""))
    vehicle = VirtualVehicle(cfg, bus(), "dlc", db=DB, autonomy_after_s=0.0)
    loop.tracker.set_path(vehicle.scenario.path)
    return loop, vehicle


def drive(loop, vehicle, now: float, cycles: int) -> float:
    """``cycles`` periods of 10 ms on a simulated clock, from ``now``; returns the new time."""
    for _ in range(cycles):
        loop.path_arrival = now                          # a planner that never goes stale (no Zenoh here)
        vehicle.step(now)
        time.sleep(0.003)                               # let the frames cross the socket
        now += 0.005
        loop.cycle(now)
        now += 0.005
        time.sleep(0.003)
    return now


def test_closed_loop_over_socketcan_on_a_simulated_clock():
    loop, vehicle = closed_loop()
    try:
        drive(loop, vehicle, 10.0, 300)
        assert loop.modes.mode == ACTIVE
        assert vehicle.commands_received >= 250 and vehicle.in_control_cycles > 200
        assert max(abs(e) for e in vehicle.errors) < 0.1
    finally:
        loop.can.close()
        vehicle.bus.shutdown()


def test_interface_down_and_up_mid_drive_degrades_hands_back_and_resumes():
    """Receive side: with vcan0 down no input arrives (and each send fails); the loop keeps
    its cycle, counts what failed, degrades, hands back, and re-engages once frames flow."""
    loop, vehicle = closed_loop()
    try:
        now = drive(loop, vehicle, 10.0, 150)
        assert loop.modes.mode == ACTIVE
        sent_before = vehicle.commands_received
        subprocess.run(["ip", "link", "set", VCAN, "down"], check=True)
        now = drive(loop, vehicle, now, 40)                  # 0.4 s of simulated time without a bus
        subprocess.run(["ip", "link", "set", VCAN, "up"], check=True)
        time.sleep(0.2)
        modes_while_down = [m for t, m, _ in loop.mode_log if t > now - 0.4]
        assert "DEGRADED" in modes_while_down and "STANDBY" in modes_while_down
        assert loop.can.send_errors >= 30                    # one per command cycle, counted
        assert loop.can.bus_errors >= 1                      # the kernel's ENETDOWN on the receive side
        drive(loop, vehicle, now, 200)
        assert loop.modes.mode == ACTIVE                     # re-engaged on fresh inputs
        assert vehicle.commands_received > sent_before + 150
    finally:
        subprocess.run(["ip", "link", "set", VCAN, "up"], check=False)
        loop.can.close()
        vehicle.bus.shutdown()
