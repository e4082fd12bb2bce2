"""Validation of <ns>/plan/path messages: accepted whole or rejected whole with a reason."""

import json

import numpy as np
import pytest

from pathtrackd.drivers.path_message import PathRejected, parse_path, path_to_message

MAX = 2 * 1024 * 1024


def msg(points, **top):
    body = {"schema": "pathtrack.path/1", "seq": 1, "stamp": 1.0, "frame": "map", "points": points} | top
    return json.dumps(body).encode()


def line(n=50, ds=0.5):
    return [{"x": i * ds, "y": 0.0} for i in range(n)]


def test_valid_message_round_trip():
    x = np.arange(100) * 0.5
    seq, path = parse_path(path_to_message(x, np.zeros_like(x), 7, 123.0, 13.9), MAX)
    assert seq == 7 and path.length_m == pytest.approx(49.5)


def test_given_heading_and_curvature_are_used():
    pts = [{"x": i * 0.5, "y": 0.0, "heading": 0.1, "curvature": 0.01} for i in range(10)]
    _, path = parse_path(msg(pts), MAX)
    assert np.allclose(path.heading, 0.1) and np.allclose(path.curvature, 0.01)


@pytest.mark.parametrize("payload,reason", [
    (b"\xff\xfe", "not_json"),
    (b"{not json", "not_json"),
    (b"[1, 2]", "not_json"),
    (msg(line()).replace(b'"x": 0.0', b'"x": NaN'), "not_json"),
    (msg(line()).replace(b'"x": 0.0', b'"x": Infinity'), "not_json"),
    (msg(line(), schema="pathtrack.path/2"), "schema"),
    (msg(line(), frame="odom"), "fields"),
    (msg(line(), seq=-1), "fields"),
    (msg(line(1)), "fields"),
    (msg([{"x": 0.0}] + line(3)[1:]), "fields"),
    (msg([{"x": i * 0.5, "y": 0.0, "curvature": 0.9} for i in range(5)]), "fields"),
    (msg([{"x": 0.0, "y": 0.0, "heading": 0.0}] + line(5)[1:]), "partial_fields"),
    (msg([{"x": 0.0, "y": 0.0}, {"x": 0.0, "y": 0.0}, {"x": 1.0, "y": 0.0}]), "spacing"),
    (msg([{"x": 0.0, "y": 0.0}, {"x": 1.0, "y": 0.0}, {"x": 0.2, "y": 0.0}]), "direction_change"),
    (msg([{"x": 0.0, "y": 0.0}, {"x": 1.0, "y": 0.0}, {"x": 2.0, "y": 1.0}, {"x": 3.0, "y": 0.0}]), "direction_change"),
])
def test_rejections_name_their_reason(payload, reason):
    with pytest.raises(PathRejected) as info:
        parse_path(payload, MAX)
    assert info.value.reason == reason


def test_too_many_points_and_too_large():
    with pytest.raises(PathRejected, match="fields"):
        parse_path(msg(line(20001, 0.1)), 16 * MAX)
    with pytest.raises(PathRejected, match="too_large"):
        parse_path(msg(line(100)) + b" " * MAX, MAX)


@pytest.mark.parametrize("seq", ["true", '"8"', "7.0", "-1"])
def test_seq_must_be_a_json_integer(seq):
    import re
    good = path_to_message(np.arange(10) * 0.5, np.zeros(10), 3, 0.0)
    bad = re.sub(rb'"seq": 3', b'"seq": ' + seq.encode(), good)
    assert bad != good
    with pytest.raises(PathRejected, match="fields|schema"):
        parse_path(bad, 2 * 1024 * 1024)
