"""CAN frames through the real DBC (cantools) with the E2E receiver rules of docs/interfaces.md §1."""

import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

from pathtrackd.drivers.can_codec import FrameSyncing, INPUT_FRAMES, OUTPUT_FRAMES, E2ECodec, FrameRejected, load_dbc, profile2_crc

DB = load_dbc()


def pair(synced: bool = False):
    """A transmitting and a receiving codec; ``synced``: each input's sync candidate already
    seen (its frame with counter 15), so the sender's first frame (counter 0) is accepted."""
    tx = E2ECodec(DB, rx=(), tx=INPUT_FRAMES)
    rx = E2ECodec(DB, rx=INPUT_FRAMES, tx=OUTPUT_FRAMES)
    if synced:
        for fid in rx._candidate:
            rx._candidate[fid] = 15
    return tx, rx


MOTION = {"VehicleSpeed": 13.89, "LongAccel": -0.512, "YawRate": 0.1234}


def test_layout_matches_the_contract():
    spec = {  # id, data ID, signal: (start bit, length, signed, scale)
        "CHASSIS_MOTION": (0x110, 0x31, {"VehicleSpeed": (16, 16, False, 0.01), "LongAccel": (32, 16, True, 0.001),
                                         "YawRate": (48, 16, True, 0.0001)}),
        "CHASSIS_STEER": (0x111, 0x32, {"SteeringWheelAngle": (16, 16, True, 0.001),
                                        "SteeringWheelRate": (32, 16, True, 0.001), "LatAccel": (48, 16, True, 0.001)}),
        "CHASSIS_POWERTRAIN": (0x112, 0x33, {"MotorTorque": (16, 16, True, 0.1), "GearRatio": (32, 8, False, 0.1),
                                             "BrakeActive": (40, 1, False, 1), "DriverOverride": (41, 1, False, 1),
                                             "AutonomyEnabled": (42, 1, False, 1)}),
        "INS_POSITION": (0x120, 0x41, {"PosX": (16, 24, True, 0.01), "PosY": (40, 24, True, 0.01)}),
        "INS_ATTITUDE": (0x121, 0x42, {"Heading": (16, 16, True, 0.0001), "RollAngle": (32, 16, True, 0.0001),
                                       "PitchAngle": (48, 16, True, 0.0001)}),
        "STEER_COMMAND": (0x200, 0x51, {"SteeringWheelAngleCmd": (16, 16, True, 0.001), "SteerRequest": (32, 1, False, 1)}),
        "CONTROLLER_STATUS": (0x210, 0x52, {"MassEstimate": (16, 16, False, 1), "Mode": (32, 4, False, 1),
                                            "FaultFlags": (40, 8, False, 1), "CycleLoad": (48, 8, False, 1)}),
    }
    for name, (fid, data_id, signals) in spec.items():
        m = DB.get_message_by_name(name)
        assert (m.frame_id, m.length, m.dbc.attributes["E2EDataID"].value) == (fid, 8, data_id)
        for sig, (start, length, signed, scale) in signals.items():
            s = m.get_signal_by_name(sig)
            assert (s.start, s.length, s.is_signed, s.scale, s.byte_order) == (start, length, signed, scale, "little_endian")
        assert (m.get_signal_by_name("CRC").start, m.get_signal_by_name("AliveCounter").start,
                m.get_signal_by_name("AliveCounter").length) == (0, 8, 4)


def test_round_trip_crc_is_cantools_profile2():
    tx, rx = pair(synced=True)
    fid, data = tx.encode("CHASSIS_MOTION", MOTION)
    assert data[0] == compute_profile2_crc(data, 0x31) and data[1] & 0x0F == 0
    name, values = rx.decode(fid, data)
    assert name == "CHASSIS_MOTION"
    assert values["VehicleSpeed"] == pytest.approx(13.89) and values["YawRate"] == pytest.approx(0.1234)


def test_counter_rules():
    tx, rx = pair()
    frames = [tx.encode("CHASSIS_MOTION", MOTION) for _ in range(20)]
    fid = frames[0][0]
    with pytest.raises(FrameSyncing):
        rx.decode(fid, frames[0][1])                    # first: a sync candidate, not counted
    rx.decode(fid, frames[1][1])                        # second, in sequence: accepted
    with pytest.raises(FrameRejected, match="counter"):
        rx.decode(fid, frames[1][1])                    # repeat
    rx.decode(fid, frames[4][1])                        # delta 3: accepted, 2 lost
    assert rx.lost == 2
    with pytest.raises(FrameRejected, match="counter"):
        rx.decode(fid, frames[8][1])                    # delta 4: dropped, resync with it as candidate
    with pytest.raises(FrameSyncing):
        rx.decode(fid, frames[10][1])                   # not in sequence with it: the new candidate
    rx.decode(fid, frames[11][1])                       # in sequence: synced again
    assert rx.rejected == {"counter": 2} and rx.syncing == 2


def test_a_replayed_frame_never_becomes_the_value_in_use():
    """Issue 12: one captured frame re-sent n times per cycle between the live frames. Under
    the old rule (after a jump the next frame, whatever it was, resynced) the stale value
    was in use in 19 % (n = 1) to 81 % (n = 8) of cycles. With two frames in sequence for a
    resync it is in use only when the 4-bit counter comes round to the copy's (the live
    frame before it is the candidate the copy completes): 1 cycle in 16, whatever n. Most
    of the time the replay keeps the stream resyncing: the inputs go stale, the loop hands
    back. A 4-bit alive counter cannot tell a replay from the live frame beyond that."""
    for n in (1, 3, 8):
        tx, rx = pair()
        frames = [tx.encode("CHASSIS_MOTION", dict(MOTION, VehicleSpeed=10.0 + 0.01 * k)) for k in range(200)]
        fid = frames[0][0]
        for k in range(5):                          # synced on the live stream first
            try:
                rx.decode(fid, frames[k][1])
            except FrameRejected:
                pass
        captured = frames[2][1]
        stale_used = 0
        for k in range(5, 200):
            for _ in range(n):
                try:
                    _, values = rx.decode(fid, captured)
                    stale_used += values["VehicleSpeed"] == pytest.approx(10.02)
                except FrameRejected:
                    pass
            try:
                rx.decode(fid, frames[k][1])
            except FrameRejected:
                pass
        assert stale_used <= 195 // 16 + 1, (n, stale_used)


@pytest.mark.parametrize("mutate,reason", [
    (lambda d: d[:7], "length"),
    (lambda d: d + b"\x00", "length"),
    (lambda d: bytes([d[0] ^ 0x01]) + d[1:], "crc"),
    (lambda d: d[:3] + bytes([d[3] ^ 0x10]) + d[4:], "crc"),
])
def test_bad_frames_rejected_and_counted(mutate, reason):
    tx, rx = pair()
    fid, data = tx.encode("CHASSIS_MOTION", MOTION)
    with pytest.raises(FrameRejected) as info:
        rx.decode(fid, mutate(data))
    assert info.value.reason == reason and rx.rejected[reason] == 1


def test_out_of_range_value_rejected_with_a_valid_crc():
    _, rx = pair(synced=True)
    msg = DB.get_message_by_name("CHASSIS_MOTION")
    raw = bytearray(msg.encode({"CRC": 0, "AliveCounter": 0, "VehicleSpeed": 50.0, "LongAccel": 0, "YawRate": 0},
                               strict=False))
    raw[0] = compute_profile2_crc(bytes(raw), 0x31)
    with pytest.raises(FrameRejected, match="range"):
        rx.decode(msg.frame_id, bytes(raw))


def test_unknown_id_counted():
    _, rx = pair()
    with pytest.raises(FrameRejected, match="unknown_id"):
        rx.decode(0x7FF, bytes(8))
    assert rx.rejected["unknown_id"] == 1


def test_counter_wraps_modulo_16():
    tx, rx = pair(synced=True)
    for _ in range(40):
        fid, data = tx.encode("INS_POSITION", {"PosX": 1.0, "PosY": -2.0})
        rx.decode(fid, data)
    assert rx.lost == 0 and not rx.rejected and rx.syncing == 0


@settings(max_examples=500, deadline=None)
@given(st.binary(min_size=2, max_size=8), st.integers(0, 255))
def test_table_crc_equals_cantools_profile2(payload, data_id):
    assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)


@pytest.mark.parametrize("edit,reason", [
    (lambda t: t.replace('BA_ "E2EDataID" BO_ 272 49;\n', ""), "no E2EDataID"),
    (lambda t: t.replace("BO_ 528 CONTROLLER_STATUS", "BO_ 528 OTHER_STATUS"), "frame CONTROLLER_STATUS missing"),
    (lambda t: "this is not a DBC {{{\n" + t[:200], "not a usable DBC"),
    (lambda t: t.replace("BO_ 272 CHASSIS_MOTION: 8", "BO_ 272 CHASSIS_MOTION: 4"), "CHASSIS_MOTION"),
])
def test_a_bad_dbc_is_one_line_and_exit_2(tmp_path, edit, reason):
    from pathtrackd.cli import main
    from pathtrackd.drivers.can_codec import load_dbc, shipped_dbc
    bad = tmp_path / "bad.dbc"
    bad.write_text(edit(shipped_dbc().read_text()))
    with pytest.raises(ValueError, match=reason) as info:
        load_dbc(bad)
    assert "\n" not in str(info.value)
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f'[can]\ninterface = "virtual"\nchannel = "bad-dbc"\ndbc_file = "{bad}"\n'
                   '[daemon]\nrt_priority = 0\nlock_memory = false\n')
    assert main(["run", "--config", str(cfg)]) == 2


# --- the codec compiled from the DBC, against cantools' own ------------------------------

import os  # noqa: E402
import random  # noqa: E402
from pathlib import Path  # noqa: E402

import cantools  # noqa: E402
from cantools.database.errors import EncodeError  # noqa: E402

from pathtrackd.drivers.can_codec import compile_layout  # noqa: E402

_DATA = Path(os.environ.get("PATHTRACKD_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
_OTHER_DBCS = [_DATA / "dbc" / n for n in ("j1939_subset_pathtrack.dbc", "canmod-gps.dbc",
                                            "toyota_new_mc_pt_generated.dbc")]


def _databases():
    yield "pathtrackd.dbc", DB
    for p in _OTHER_DBCS:                       # others' DBCs (the recordings'), where they are here
        if p.exists():
            yield p.name, cantools.database.load_file(str(p), strict=False)


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k] == b[k] and type(a[k]) is type(b[k]) for k in a)


def test_the_compiled_codec_decodes_every_frame_as_cantools_does_to_the_bit_and_type():
    """Random payloads (and all-zero, all-one) of every message that compiles, in our DBC and
    in the recordings' DBCs where present: the same values and types as cantools' decode.
    A big-endian message (the Toyota DBC's) does not compile and keeps cantools' codec."""
    rng = random.Random(20261225)
    compiled = 0
    for dbc_name, db in _databases():
        for m in db.messages:
            layout = compile_layout(m)
            be = any(s.byte_order == "big_endian" for s in m.signals)
            assert (layout is None) == (be or any(s.conversion.is_float for s in m.signals) or m.is_multiplexed()), m.name
            if layout is None:
                continue
            compiled += 1
            payloads = [bytes(m.length), b"\xff" * m.length] + [rng.randbytes(m.length) for _ in range(500)]
            for data in payloads:
                ref = m.decode(data, decode_choices=False, scaling=True)
                assert _same(layout.decode(data), ref), (dbc_name, m.name, data.hex())
    assert compiled >= 7                         # at least our own seven frames


def test_the_compiled_codec_encodes_as_cantools_does_and_refuses_what_it_refuses():
    """Values in range (decoded raw values, and uniform floats between the DBC limits, which
    round): the same bytes; a value beyond a limit, a missing signal and an extra one: cantools'
    EncodeError from both."""
    rng = random.Random(7)
    for dbc_name, db in _databases():
        for m in db.messages:
            layout = compile_layout(m)
            if layout is None:
                continue
            for i in range(300):
                if i % 2:
                    values = m.decode(rng.randbytes(m.length), decode_choices=False, scaling=True)
                else:
                    values = {s.name: rng.uniform(s.minimum, s.maximum) if s.minimum is not None and s.maximum is not None
                              else m.decode(rng.randbytes(m.length), decode_choices=False)[s.name] for s in m.signals}
                try:
                    ref = m.encode(values, scaling=True, strict=True)
                except EncodeError:                 # a raw value beyond a DBC limit narrower than its bits
                    with pytest.raises(EncodeError):
                        layout.encode(values)
                    continue
                assert layout.encode(values) == ref, (dbc_name, m.name, values)
            limited = [s for s in m.signals if s.maximum is not None and s.scale > 0]
            if not limited:
                continue
            s = limited[0]
            good = m.decode(bytes(m.length), decode_choices=False, scaling=True)
            for bad in ({**good, s.name: s.maximum + 10 * abs(s.scale)},
                        {k: v for k, v in good.items() if k != s.name},
                        {**good, "NotASignal": 1}):
                with pytest.raises(EncodeError):
                    m.encode(bad, scaling=True, strict=True)
                with pytest.raises(EncodeError):
                    layout.encode(bad)


def test_the_e2e_codec_uses_the_compiled_layout_for_our_frames():
    """Our seven frames compile, and a frame sent and received through E2ECodec carries the
    values cantools encodes and decodes (the compiled path is the one taken)."""
    tx, rx = pair(synced=True)
    assert all(f.layout is not None for f in list(tx._tx.values()) + list(rx._rx.values()))
    fid, data = tx.encode("CHASSIS_MOTION", MOTION)
    m = DB.get_message_by_name("CHASSIS_MOTION")
    assert data[2:] == m.encode({**MOTION, "CRC": 0, "AliveCounter": 0}, scaling=True, strict=True)[2:]
    name, values = rx.decode(fid, data)
    assert name == "CHASSIS_MOTION" and _same(values, m.decode(data, decode_choices=False, scaling=True))
