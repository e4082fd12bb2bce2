"""A signal map: how a foreign vehicle's CAN log becomes our ChassisState.

A map is a TOML file (shipped ones in ``config/maps/``, found by a bare name):

```toml
[map]
description = "..."
dbc = "toyota_new_mc_pt_generated.dbc"   # the log's DBC: the name it is known by (give the file with --dbc)
dbc_strict = false                       # cantools' strict loading
frame_id_mask = 0x03FFFF00               # J1939: ignore priority and source address (optional)
j1939_not_available = true               # raw 0xFB..0xFF (and wider equivalents) = not available
checksum = "toyota"                      # verify a CHECKSUM signal by this rule (optional)
stale_s = 0.5                            # a value older than this in log time is missing

[vehicle]                                # the log's vehicle, over our config's [vehicle] (optional)
mass_unladen_kg = 1656.0

[fields.speed_mps]                       # one ChassisState field
message = "SPEED"
signal = "SPEED"
scale = 0.2777778                        # value = scale * decoded + offset (default 1, 0)

[fields.gear_ratio]                      # derived from other signals
derived = "ratio"                        # sum | ratio | rate (the time derivative of one term)
terms = [{ message = "ENGINE_RPM", signal = "RPM", scale = 0.10472 },
         { message = "SPEED", signal = "SPEED", scale = 0.5556 }]
```

``sum`` adds its terms (each with its own scale and offset: a difference is a sum with a
scale of -1), ``ratio`` divides the first by the second (0 when the second is 0: a
ratio at standstill reads as neutral),
``rate`` differentiates its one term over ``window_s`` of log time. A field the map
leaves out has a neutral constant (0, or false) and is reported as not in the log.
"""

from __future__ import annotations

import importlib.resources
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pathtrackd.daemon.core.types import ChassisState

STATE_FIELDS = tuple(ChassisState.__dataclass_fields__)
BOOL_FIELDS = ("brake_active", "driver_override", "autonomy_enabled")
# what the estimator needs to learn anything: without these the replay reports why
ESTIMATOR_FIELDS = ("speed_mps", "long_accel_mps2", "motor_torque_nm", "gear_ratio")


class MapError(ValueError):
    """A signal map that cannot be used; ``str()`` names the file and the entry."""


@dataclass(frozen=True)
class Term:
    message: str
    signal: str
    scale: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class FieldRule:
    """How one ChassisState field is computed."""

    name: str
    kind: str                      # "signal", "sum", "ratio", "rate", "constant"
    terms: tuple[Term, ...] = ()
    scale: float = 1.0
    offset: float = 0.0
    constant: float = 0.0
    window_s: float = 0.2


@dataclass(frozen=True)
class SignalMap:
    name: str
    description: str
    dbc: str
    dbc_strict: bool
    frame_id_mask: int | None
    j1939_not_available: bool
    checksum: str | None
    stale_s: float
    vehicle: dict[str, Any]
    rules: dict[str, FieldRule]
    signals: frozenset[tuple[str, str]] = field(default=frozenset())   # (message, signal) the rules read
    folder: Path | None = None          # where the map file is: its DBC may lie beside it

    @property
    def dbc_beside(self) -> Path | None:
        """The map's DBC beside the map file, if it is there."""
        if not self.dbc or self.folder is None:
            return None
        p = self.folder / self.dbc
        return p if p.is_file() else None

    @property
    def unmapped(self) -> list[str]:
        return [f for f in STATE_FIELDS if f not in self.rules]


def resolve_map(name_or_path: str) -> Path:
    """A map file: a path, or a bare name (no '/', no '.toml') among ``config/maps/``."""
    if "/" in name_or_path or name_or_path.endswith(".toml"):
        return Path(name_or_path)
    return Path(str(importlib.resources.files("pathtrackd.config").joinpath("maps", f"{name_or_path}.toml")))


def shipped_maps() -> list[str]:
    folder = importlib.resources.files("pathtrackd.config").joinpath("maps")
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml"))


def _term(where: str, spec: Any) -> Term:
    if not isinstance(spec, dict) or not isinstance(spec.get("message"), str) or not isinstance(spec.get("signal"), str):
        raise MapError(f"{where}: a term needs message and signal")
    extra = set(spec) - {"message", "signal", "scale", "offset"}
    if extra:
        raise MapError(f"{where}: unknown key {sorted(extra)[0]}")
    return Term(spec["message"], spec["signal"], float(spec.get("scale", 1.0)), float(spec.get("offset", 0.0)))


def load_map(name_or_path: str) -> SignalMap:
    path = resolve_map(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise MapError(f"{path}: no such map (shipped: {', '.join(shipped_maps())})") from None
    except tomllib.TOMLDecodeError as err:
        raise MapError(f"{path}: not valid TOML ({err})") from None
    head = data.get("map", {})
    rules = {}
    for name, spec in data.get("fields", {}).items():
        where = f"{path.name}: fields.{name}"
        if name not in STATE_FIELDS:
            raise MapError(f"{where}: not a ChassisState field ({', '.join(STATE_FIELDS)})")
        if "constant" in spec:
            rules[name] = FieldRule(name, "constant", constant=float(spec["constant"]))
            continue
        kind = spec.get("derived", "signal")
        scale, offset = float(spec.get("scale", 1.0)), float(spec.get("offset", 0.0))
        if kind == "signal":
            rules[name] = FieldRule(name, "signal", (_term(where, spec),), scale=1.0, offset=0.0)
            continue
        terms = tuple(_term(f"{where}.terms[{i}]", t) for i, t in enumerate(spec.get("terms", [])))
        need = {"sum": (1, 99), "ratio": (2, 2), "rate": (1, 1)}.get(kind)
        if need is None:
            raise MapError(f"{where}: derived {kind!r}: expected sum, ratio or rate")
        if not need[0] <= len(terms) <= need[1]:
            raise MapError(f"{where}: derived {kind} takes {need[0]}..{need[1]} terms, got {len(terms)}")
        rules[name] = FieldRule(name, kind, terms, scale, offset, window_s=float(spec.get("window_s", 0.2)))
    sigs = frozenset((t.message, t.signal) for r in rules.values() for t in r.terms)
    mask = head.get("frame_id_mask")
    return SignalMap(name=path.stem, description=str(head.get("description", "")), dbc=str(head.get("dbc", "")),
                     dbc_strict=bool(head.get("dbc_strict", True)), frame_id_mask=int(mask) if mask else None,
                     j1939_not_available=bool(head.get("j1939_not_available", False)),
                     checksum=head.get("checksum"), stale_s=float(head.get("stale_s", 0.5)),
                     vehicle=dict(data.get("vehicle", {})), rules=rules, signals=sigs, folder=path.parent)


def j1939_not_available(raw: int, length: int) -> bool:
    """J1939's 'not available' and 'error' ranges of a raw value: the top 5 of 256 per byte
    (0xFB..0xFF for 8 bits, 0xFB00..0xFFFF for 16, and so on); bit fields of 2 bits: 2 and 3."""
    if length <= 2:
        return raw >= 2
    if length < 8:
        return raw == (1 << length) - 1
    return raw >= 0xFB << (length - 8)


def toyota_checksum_ok(frame_id: int, data: bytes) -> bool:
    """Toyota's frame checksum (its last byte): the id's two bytes, the length and the other
    bytes, summed modulo 256."""
    s = (frame_id & 0xFF) + ((frame_id >> 8) & 0xFF) + len(data) + sum(data[:-1])
    return (s & 0xFF) == data[-1]


class MapState:
    """The latest value of every signal the map reads, with its log time, and the fields
    computed from them."""

    def __init__(self, smap: SignalMap):
        self.map = smap
        self.latest: dict[tuple[str, str], tuple[float, float]] = {}     # (msg, sig) -> (t, value)
        self._history: dict[str, list[tuple[float, float]]] = {}         # rate fields: (t, term value)

    def update(self, message: str, values: dict[str, float], t: float) -> None:
        for sig, v in values.items():
            key = (message, sig)
            if key in self.map.signals:
                self.latest[key] = (t, v)

    def _term(self, term: Term, t: float) -> float | None:
        got = self.latest.get((term.message, term.signal))
        if got is None or t - got[0] > self.map.stale_s:
            return None
        return term.scale * got[1] + term.offset

    def field(self, rule: FieldRule, t: float) -> float | None:
        if rule.kind == "constant":
            return rule.constant
        vals = [self._term(term, t) for term in rule.terms]
        if any(v is None for v in vals):
            return None
        if rule.kind == "signal":
            return vals[0]
        if rule.kind == "sum":
            raw = sum(vals)
        elif rule.kind == "ratio":
            if abs(vals[1]) < 1e-9:
                return 0.0                   # standing still: no ratio, read as neutral (GearRatio 0)
            raw = vals[0] / vals[1]
        else:                                # rate: a finite difference over the window
            hist = self._history.setdefault(rule.name, [])
            hist.append((t, vals[0]))
            while len(hist) > 2 and t - hist[1][0] >= rule.window_s:
                hist.pop(0)
            if t - hist[0][0] < 0.5 * rule.window_s:
                return None
            raw = (vals[0] - hist[0][1]) / (t - hist[0][0])
        return rule.scale * raw + rule.offset

    def state(self, t: float) -> tuple[ChassisState | None, list[str]]:
        """The ChassisState at log time ``t``, or None with the mapped fields that are missing."""
        out, missing = {}, []
        for name in STATE_FIELDS:
            rule = self.map.rules.get(name)
            if rule is None:
                out[name] = False if name in BOOL_FIELDS else 0.0
                continue
            v = self.field(rule, t)
            if v is None or not math.isfinite(v):
                missing.append(name)
                continue
            out[name] = bool(v >= 0.5) if name in BOOL_FIELDS else float(v)
        if missing:
            return None, missing
        return ChassisState(**out), []
