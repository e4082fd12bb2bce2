"""Validation of ``<ns>/plan/path`` messages (docs/interfaces.md §2, schema pathtrack.path/1).

A message is accepted whole or rejected whole with one reason token (for the
``rejected_paths`` counters): ``too_large``, ``not_json``, ``schema``, ``fields``
(the envelope's pydantic validation, or a point field that is missing, not a number,
not finite or out of range), ``partial_fields`` (heading, curvature or speed on some
points only), or a geometry reason of :class:`pathtrackd.daemon.core.path.PathError`. Around the
validation the link counts ``superseded`` (a newer message arrived while it waited, see
drivers/path_worker.py), ``parser_crash`` (the worker died holding it) and
``repeated_seq``.
"""

from __future__ import annotations

import json
import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError, field_validator

from pathtrackd.daemon.core.path import MAX_CURVATURE_1PM, MAX_POINTS, MIN_POINTS, PathError, ReferencePath

SCHEMA = "pathtrack.path/1"


class PathRejected(ValueError):
    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be finite")
    return v


class PathMessage(BaseModel):
    """The envelope; the points are checked column-wise (numpy), not one model per point:
    a 20000-point path must not hold the interpreter for a tenth of a second."""

    model_config = ConfigDict(extra="ignore", frozen=True)
    schema_: Literal["pathtrack.path/1"] = Field(alias="schema")
    seq: StrictInt = Field(ge=0)             # strict: true, "8" or 7.0 are not a sequence number
    stamp: float
    frame: Literal["map"]
    points: list[dict] = Field(min_length=MIN_POINTS, max_length=MAX_POINTS)

    _stamp = field_validator("stamp")(lambda v: _finite(v))


_NUMBER = (int, float)


def _column(points: list[dict], name: str, required: bool) -> np.ndarray | None:
    """Finite float column of field ``name``; None when absent from every point."""
    values = [p.get(name) for p in points]
    missing = sum(v is None for v in values)
    if missing == len(values) and not required:
        return None
    if missing:
        reason = "fields" if required else "partial_fields"
        raise PathRejected(reason, f"{name} on {len(values) - missing} of {len(values)} points")
    if not all(type(v) in _NUMBER for v in values):
        raise PathRejected("fields", f"points.{name}: not a number")
    col = np.array(values, dtype=float)
    if not np.all(np.isfinite(col)):
        raise PathRejected("fields", f"points.{name}: must be finite")
    return col


def _no_constants(token: str):
    raise ValueError(f"{token} is not strict JSON")


def parse_path(payload: bytes, max_bytes: int, curvature_smoothing_m: float = 1.0) -> tuple[int, ReferencePath]:
    """``(seq, ReferencePath)`` of a valid message; raises PathRejected with a reason."""
    if len(payload) > max_bytes:
        raise PathRejected("too_large", f"{len(payload)} bytes > {max_bytes}")
    try:
        data = json.loads(payload.decode("utf-8"), parse_constant=_no_constants)
    except (UnicodeDecodeError, ValueError) as err:
        raise PathRejected("not_json", str(err)[:120]) from None
    if not isinstance(data, dict):
        raise PathRejected("not_json", "not a JSON object")
    if data.get("schema") != SCHEMA:
        raise PathRejected("schema", f"schema {str(data.get('schema'))[:40]!r}, expected {SCHEMA}")
    try:
        msg = PathMessage.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise PathRejected("fields", f"{loc}: {first['msg']}") from None
    pts = msg.points
    if not all(type(p) is dict for p in pts):
        raise PathRejected("fields", "points: every point must be an object")
    x, y = _column(pts, "x", True), _column(pts, "y", True)
    heading = _column(pts, "heading", False)
    curvature = _column(pts, "curvature", False)
    speed = _column(pts, "speed", False)
    if curvature is not None and np.abs(curvature).max() > MAX_CURVATURE_1PM:
        raise PathRejected("fields", f"points.curvature: |curvature| above {MAX_CURVATURE_1PM} 1/m")
    if speed is not None and speed.min() < 0:
        raise PathRejected("fields", "points.speed: must be >= 0")
    try:
        path = ReferencePath(x, y, heading, curvature, curvature_smoothing_m=curvature_smoothing_m)
    except PathError as err:
        raise PathRejected(err.reason, str(err)) from None
    return msg.seq, path


def points_json(path_x, path_y, speed: float | None = None, heading=None, curvature=None) -> bytes:
    """The ``points`` array of a ``pathtrack.path/1`` message, serialised (4 decimals; heading and
    curvature, when given, per point with 6)."""
    extra = {} if speed is None else {"speed": speed}
    if heading is None or curvature is None:
        pts = [{"x": round(float(x), 4), "y": round(float(y), 4)} | extra for x, y in zip(path_x, path_y)]
    else:
        pts = [{"x": round(float(x), 4), "y": round(float(y), 4), "heading": round(float(h), 6),
                "curvature": round(float(k), 6)} | extra
               for x, y, h, k in zip(path_x, path_y, heading, curvature)]
    return json.dumps(pts, allow_nan=False).encode()


def message_with_points(points: bytes, seq: int, stamp: float) -> bytes:
    """A ``pathtrack.path/1`` payload around an already serialised ``points`` array."""
    head = json.dumps({"schema": SCHEMA, "seq": seq, "stamp": stamp, "frame": "map"}, allow_nan=False)
    return head[:-1].encode() + b', "points": ' + points + b"}"


def path_to_message(path_x, path_y, seq: int, stamp: float, speed: float | None = None) -> bytes:
    """A ``pathtrack.path/1`` payload (for publishers, the demo and tests)."""
    return message_with_points(points_json(path_x, path_y, speed), seq, stamp)
