"""Validation of ``<ns>/plan/path`` messages (INTERFACES.md §2, schema pathtrack.path/1).

A message is accepted whole or rejected whole with one reason token (for the
``rejected_paths`` counters): ``too_large``, ``not_json``, ``schema``, ``fields``
(pydantic validation), ``partial_fields`` (heading or curvature on some points only),
or a geometry reason of :class:`daemon.core.path.PathError`.
"""

from __future__ import annotations

import json
import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from daemon.core.path import MAX_CURVATURE_1PM, MAX_POINTS, MIN_POINTS, PathError, ReferencePath

SCHEMA = "pathtrack.path/1"


class PathRejected(ValueError):
    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be finite")
    return v


class PathPoint(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)
    x: float
    y: float
    speed: float | None = Field(None, ge=0)
    heading: float | None = None
    curvature: float | None = Field(None, ge=-MAX_CURVATURE_1PM, le=MAX_CURVATURE_1PM)

    _check = field_validator("x", "y", "speed", "heading", "curvature")(
        lambda v: v if v is None else _finite(v))


class PathMessage(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)
    schema_: Literal["pathtrack.path/1"] = Field(alias="schema")
    seq: int = Field(ge=0)
    stamp: float
    frame: Literal["map"]
    points: list[PathPoint] = Field(min_length=MIN_POINTS, max_length=MAX_POINTS)

    _stamp = field_validator("stamp")(lambda v: _finite(v))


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
    heading = [p.heading for p in pts]
    curvature = [p.curvature for p in pts]
    for name, col in (("heading", heading), ("curvature", curvature)):
        present = sum(v is not None for v in col)
        if 0 < present < len(pts):
            raise PathRejected("partial_fields", f"{name} on {present} of {len(pts)} points")
    try:
        path = ReferencePath([p.x for p in pts], [p.y for p in pts],
                             heading if heading[0] is not None else None,
                             curvature if curvature[0] is not None else None,
                             curvature_smoothing_m=curvature_smoothing_m)
    except PathError as err:
        raise PathRejected(err.reason, str(err)) from None
    return msg.seq, path


def path_to_message(path_x, path_y, seq: int, stamp: float, speed: float | None = None) -> bytes:
    """A ``pathtrack.path/1`` payload (for publishers, the demo and tests)."""
    pts = [{"x": round(float(x), 4), "y": round(float(y), 4)} | ({"speed": speed} if speed is not None else {})
           for x, y in zip(path_x, path_y)]
    return json.dumps({"schema": SCHEMA, "seq": seq, "stamp": stamp, "frame": "map", "points": pts},
                      allow_nan=False).encode()
