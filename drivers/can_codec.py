"""CAN frames through the DBC (cantools) with the E2E protection of docs/interfaces.md §1.

No I/O here: bytes in, values out, and the reverse. Both sides of the bus use it
(the daemon and the virtual vehicle), each with its own receive and transmit names.

E2E: byte 0 = CRC-8/AUTOSAR over bytes 1..7 plus the frame's data ID (the DBC's
``E2EDataID`` attribute), byte 1 bits 0..3 = alive counter. Receiver rules per id:
length != 8 -> ``length``; CRC mismatch -> ``crc``. Sync (after start and after a
resync): a frame is accepted only as the second of two consecutive frames in sequence;
the first is a candidate, dropped without counting (``syncing`` counts them). Synced:
delta 0 -> ``counter`` (repeat); delta 1..3 accepted, delta - 1 counted lost; delta >= 4
-> ``counter`` and a resync, that frame the first candidate. So one replayed old frame
between live ones never becomes the value in use: at worst the inputs go stale (and the
loop hands back). Decoded value outside the DBC range -> ``range``; an id not in the DBC
-> ``unknown_id``.
"""

from __future__ import annotations

import importlib.resources
from collections import Counter
from pathlib import Path

import cantools
from cantools.database.errors import EncodeError

FRAME_LENGTH = 8
# why a received frame was dropped; "format" = not an 11-bit classic data frame (29-bit,
# CAN FD, remote), "bus_error" = an error frame, "foreign_sender" = one of our ids sent by
# someone else (docs/interfaces.md §1)
REJECT_REASONS = ("length", "crc", "counter", "range", "unknown_id", "decode", "format", "bus_error",
                  "foreign_sender")

INPUT_FRAMES = ("CHASSIS_MOTION", "CHASSIS_STEER", "CHASSIS_POWERTRAIN", "INS_POSITION", "INS_ATTITUDE")
OUTPUT_FRAMES = ("STEER_COMMAND", "CONTROLLER_STATUS")
E2E_SIGNALS = ("CRC", "AliveCounter")


class FrameRejected(ValueError):
    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class FrameSyncing(FrameRejected):
    """A sync candidate: dropped, not counted as a rejection (docs/interfaces.md §1)."""

    def __init__(self, detail: str = ""):
        super().__init__("syncing", detail)


def shipped_dbc() -> Path:
    """The DBC installed with pathtrackd (``config/pathtrackd.dbc``)."""
    return Path(str(importlib.resources.files("pathtrackd.config").joinpath("pathtrackd.dbc")))


def load_dbc(path: str | Path | None = None):
    """Load the DBC (``None`` or empty = the shipped one) and check that it has every frame of
    docs/interfaces.md §1, each 8 bytes with its CRC and AliveCounter signals and an E2EDataID.
    Raises OSError (missing, unreadable) or ValueError (any other reason, in one line)."""
    p = Path(path) if path else shipped_dbc()
    if not p.is_file():
        raise FileNotFoundError(f"DBC not found: {p}")
    try:
        db = cantools.database.load_file(str(p), strict=True)
    except OSError:
        raise
    except Exception as err:                    # cantools raises its own parse and layout errors
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{p}: not a usable DBC ({first})") from None
    for name in INPUT_FRAMES + OUTPUT_FRAMES:
        try:
            message = db.get_message_by_name(name)
        except KeyError:
            raise ValueError(f"{p}: frame {name} missing") from None
        signals = {sig.name for sig in message.signals}
        if message.length != FRAME_LENGTH or not set(E2E_SIGNALS) <= signals:
            raise ValueError(f"{p}: frame {name} is not 8 bytes with {' and '.join(E2E_SIGNALS)}")
        attrs = message.dbc.attributes if message.dbc is not None else {}
        try:
            int(attrs["E2EDataID"].value)
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{p}: frame {name} has no E2EDataID attribute") from None
    return db


def _crc8h2f_table() -> bytes:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return bytes(table)


_CRC8H2F = _crc8h2f_table()


def profile2_crc(payload: bytes, data_id: int) -> int:
    """AUTOSAR E2E profile 2 CRC (CRC-8H2F: poly 0x2F, init and final xor 0xFF) over
    ``payload[1:]`` then the data id: the value cantools' ``compute_profile2_crc`` gives
    (tests/test_can_codec.py), by table, ~10x cheaper than its bitwise crccheck loop."""
    table = _CRC8H2F
    crc = 0xFF
    for byte in payload[1:]:
        crc = table[crc ^ byte]
    return table[crc ^ data_id] ^ 0xFF


class CompiledLayout:
    """A message's signals compiled once from the DBC into shifts and masks on one integer,
    so a frame costs one ``int.from_bytes`` and a loop over its signals instead of cantools'
    general codec (bitstruct both ways, multiplexing, choices). The arithmetic is cantools':
    decode ``raw * scale + offset`` (its LinearConversion), encode its own
    ``conversion.numeric_scaled_to_raw`` and the range check of ``assert_signals_encodable``;
    ``tests/test_can_codec.py`` checks both against cantools on every frame of the DBC.
    Only plain little-endian integer signals compile (``compile_layout`` gives None for
    anything else, and that message keeps cantools' codec)."""

    __slots__ = ("name", "length", "names", "signals")

    def __init__(self, message):
        self.name = message.name
        self.length = message.length
        self.names = frozenset(s.name for s in message.signals)
        # (name, shift, mask, sign bit or 0, 2^length, scale, offset, conversion, minimum, maximum, tolerance)
        self.signals = tuple((s.name, s.start, (1 << s.length) - 1, (1 << (s.length - 1)) if s.is_signed else 0,
                              1 << s.length, s.conversion.scale, s.conversion.offset, s.conversion,
                              s.minimum, s.maximum, abs(s.conversion.scale) * 1e-6)
                             for s in message.signals)

    def decode(self, data: bytes) -> dict:
        """Physical values of 8 (``length``) bytes: what cantools' ``decode(data,
        decode_choices=False, scaling=True)`` gives, to the bit and the type."""
        raw = int.from_bytes(data, "little")
        out = {}
        for name, shift, mask, sign, full, scale, offset, _, _, _, _ in self.signals:
            v = (raw >> shift) & mask
            if v & sign:
                v -= full
            out[name] = v * scale + offset
        return out

    def encode(self, values: dict) -> bytes:
        """The frame's bytes of physical ``values`` (exactly the message's signals, each within
        its DBC range): what cantools' ``encode(values, scaling=True, strict=True)`` gives;
        raises cantools' EncodeError where it does."""
        if values.keys() != self.names:
            missing, extra = sorted(self.names - values.keys()), sorted(values.keys() - self.names)
            raise EncodeError(f"{self.name}: signals missing {missing}, not in the message {extra}")
        raw = 0
        for name, shift, mask, sign, full, _, _, conversion, lo, hi, tol in self.signals:
            value = values[name]
            if not isinstance(value, (int, float)):
                raise EncodeError(f"{self.name}.{name}: {type(value).__name__} is not a number")
            r = conversion.numeric_scaled_to_raw(value)
            if conversion.choices and r in conversion.choices:
                pass                              # cantools: a value of the value table skips the range check
            elif lo is not None and value < lo - tol:
                raise EncodeError(f"Expected signal \"{name}\" value greater than or equal to {lo} in message "
                                  f"\"{self.name}\", but got {value}.")
            elif hi is not None and value > hi + tol:
                raise EncodeError(f"Expected signal \"{name}\" value smaller than or equal to {hi} in message "
                                  f"\"{self.name}\", but got {value}.")
            if not (-sign if sign else 0) <= r <= (sign - 1 if sign else mask):
                raise EncodeError(f"{self.name}.{name}: raw {r} does not fit {full.bit_length() - 1} bits")
            raw |= (r & mask) << shift
        return raw.to_bytes(self.length, "little")


def compile_layout(message) -> CompiledLayout | None:
    """The message's CompiledLayout, or None when a signal is not a plain little-endian
    integer one (big-endian, float, multiplexed): such a message keeps cantools' codec."""
    if message.is_container or message.is_multiplexed():
        return None
    for s in message.signals:
        if s.byte_order != "little_endian" or s.conversion.is_float or s.start + s.length > 8 * message.length:
            return None
    return CompiledLayout(message)


class _Frame:
    __slots__ = ("message", "layout", "data_id", "name", "frame_id", "ranges", "counter")

    def __init__(self, message):
        self.message = message
        self.layout = compile_layout(message)
        self.name = message.name
        self.frame_id = message.frame_id
        self.data_id = int(message.dbc.attributes["E2EDataID"].value)
        self.ranges = {s.name: (s.minimum, s.maximum) for s in message.signals
                       if s.name not in E2E_SIGNALS and s.minimum is not None}
        self.counter = 0


class E2ECodec:
    """Encode ``tx`` frames (counter and CRC filled in) and decode ``rx`` frames (checked)."""

    def __init__(self, db, rx: tuple[str, ...], tx: tuple[str, ...]):
        self.db = db
        self._rx = {f.frame_id: f for f in (_Frame(db.get_message_by_name(n)) for n in rx)}
        self._tx = {n: _Frame(db.get_message_by_name(n)) for n in tx}
        self._last_counter: dict[int, int | None] = {fid: None for fid in self._rx}
        self._candidate: dict[int, int | None] = {fid: None for fid in self._rx}   # sync candidate's counter
        self._repeat_ok: dict[int, int | None] = {}       # a counter that may come once more (allow_repeat)
        self.rejected: Counter[str] = Counter()
        self.lost = 0
        self.syncing = 0                 # sync candidates dropped, since start

    def shift_counter(self, name: str, by: int) -> None:
        """Move a transmitted frame's alive counter (fault injection: stuck = -1, jump = +8)."""
        f = self._tx[name]
        f.counter = (f.counter + by) % 16

    def resync(self, frame_id: int | None = None) -> None:
        """Sync ``frame_id`` (all ids when None) afresh: two consecutive frames in sequence."""
        for fid in ([frame_id] if frame_id is not None else list(self._last_counter)):
            self._last_counter[fid] = None
            self._candidate[fid] = None

    def allow_repeat(self, frame_id: int) -> None:
        """The frame just accepted had intact E2E but implausible content (a replayed copy sent
        just before the live frame, with the live frame's counter): the next frame may repeat
        its counter once, so that the live frame is not dropped as a repeat."""
        self._repeat_ok[frame_id] = self._last_counter.get(frame_id)

    def decode(self, frame_id: int, data: bytes) -> tuple[str, dict]:
        """Checked decode of a received frame: ``(name, physical signals)``; raises FrameRejected
        (and counts it). Any id this side does not receive counts as ``unknown_id``."""
        try:
            return self._decode(frame_id, bytes(data))
        except FrameSyncing:
            self.syncing += 1
            raise
        except FrameRejected as err:
            self.rejected[err.reason] += 1
            raise

    def _decode(self, frame_id: int, data: bytes) -> tuple[str, dict]:
        f = self._rx.get(frame_id)
        if f is None:
            raise FrameRejected("unknown_id", hex(frame_id))
        if len(data) != FRAME_LENGTH:
            raise FrameRejected("length", f"{f.name} has {len(data)} bytes")
        if profile2_crc(data, f.data_id) != data[0]:
            raise FrameRejected("crc", f.name)
        counter = data[1] & 0x0F
        last = self._last_counter[frame_id]
        if last is None:                              # syncing: two consecutive frames in sequence
            candidate = self._candidate[frame_id]
            if candidate is None or (counter - candidate) % 16 != 1:
                self._candidate[frame_id] = counter
                raise FrameSyncing(f"{f.name} counter {counter}")
            self._candidate[frame_id] = None
        else:
            delta = (counter - last) % 16
            if delta == 0:
                if self._repeat_ok.pop(frame_id, None) != counter:
                    raise FrameRejected("counter", f"{f.name} repeated {counter}")
                delta = 1                             # the live frame after an implausible copy
            if delta >= 4:                            # resync, this frame the first candidate
                self._last_counter[frame_id] = None
                self._candidate[frame_id] = counter
                raise FrameRejected("counter", f"{f.name} jumped {last} -> {counter}")
            self.lost += delta - 1
        try:
            if f.layout is not None:
                values = f.layout.decode(data)
            else:
                values = f.message.decode(data, decode_choices=False, scaling=True)
        except Exception as err:  # cantools raises several types on malformed data
            raise FrameRejected("decode", f"{f.name}: {err}") from None
        for name, (lo, hi) in f.ranges.items():
            v = values[name]
            if not lo - 1e-9 <= v <= hi + 1e-9:
                # counter consumed: the frame arrived intact, its content is implausible
                self._last_counter[frame_id] = counter
                raise FrameRejected("range", f"{f.name}.{name} = {v}")
        self._last_counter[frame_id] = counter
        self._repeat_ok.pop(frame_id, None)
        return f.name, values

    def encode(self, name: str, signals: dict, strict: bool = True) -> tuple[int, bytes]:
        """``(frame id, 8 bytes)`` of a transmitted frame; the alive counter advances.
        ``strict=False`` lets a value outside the DBC range through (fault injection only)."""
        f = self._tx[name]
        values = dict(signals)
        values["CRC"] = 0
        values["AliveCounter"] = f.counter
        if strict and f.layout is not None:
            data = bytearray(f.layout.encode(values))
        else:                                     # fault injection: cantools lets the value through
            data = bytearray(f.message.encode(values, scaling=True, strict=strict))
        data[0] = profile2_crc(data, f.data_id)
        f.counter = (f.counter + 1) % 16
        return f.frame_id, bytes(data)
