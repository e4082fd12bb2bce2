"""hypothesis fuzzing of every decoder and validator: nothing but the documented
rejection escapes, and every rejection is counted."""

import json
import random
import string
from collections import Counter
from pathlib import Path

import numpy as np

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pathtrackd.daemon.config import ConfigError, config_from_dict, load_config
from pathtrackd.drivers.can_codec import INPUT_FRAMES, REJECT_REASONS, E2ECodec, FrameRejected, FrameSyncing, load_dbc
from pathtrackd.drivers.path_message import PathRejected, parse_path, path_to_message

DB = load_dbc()
IDS = [DB.get_message_by_name(n).frame_id for n in INPUT_FRAMES] + [0x200, 0x210, 0x7FF, 0x000]
# derandomize: the same examples on every run, so the README's test command passes or fails
# the same way each time (a fresh random draw once found a bug of this file's own, a random
# frame whose CRC happened to be right). To explore further, raise max_examples locally.
FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


@FAST
@given(frames=st.lists(st.tuples(st.sampled_from(IDS), st.binary(min_size=0, max_size=12)), max_size=30))
def test_can_decoder_only_rejects_and_counts(frames):
    rx = E2ECodec(DB, rx=INPUT_FRAMES, tx=())
    accepted = 0
    for fid, data in frames:
        try:
            name, values = rx.decode(fid, data)
            accepted += 1
            assert all(v == v for v in values.values())          # decoded values are numbers, never NaN
        except FrameSyncing:
            pass                                                  # a valid frame's sync candidate, counted apart
        except FrameRejected as err:
            assert err.reason in REJECT_REASONS
    assert accepted + sum(rx.rejected.values()) + rx.syncing == len(frames)


@FAST
@given(counters=st.lists(st.integers(0, 15), min_size=1, max_size=40))
def test_valid_frames_with_any_counter_sequence(counters):
    tx = E2ECodec(DB, rx=(), tx=INPUT_FRAMES)
    rx = E2ECodec(DB, rx=INPUT_FRAMES, tx=())
    ok, nxt = 0, 0
    for c in counters:
        tx.shift_counter("INS_POSITION", c - nxt)        # the next frame carries counter c
        nxt = (c + 1) % 16
        fid, data = tx.encode("INS_POSITION", {"PosX": 1.0, "PosY": 2.0})
        try:
            rx.decode(fid, data)
            ok += 1
        except FrameRejected as err:
            assert err.reason in ("counter", "syncing")
    assert ok + rx.rejected["counter"] + rx.syncing == len(counters)


json_values = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers() | st.text(max_size=8),
                           lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
                           max_leaves=20)
point = st.fixed_dictionaries({"x": st.floats(-1e6, 1e6) | st.integers(), "y": st.floats(-1e6, 1e6) | json_values},
                              optional={"heading": json_values, "curvature": st.floats(), "speed": json_values})


# every reason a path message can be rejected with: drivers/path_message.py's docstring
# (the envelope and fields) and daemon/core/path.py's PathError tokens (the geometry)
PATH_REASONS = {"too_large", "not_json", "schema", "fields", "partial_fields", "too_few_points", "too_many_points",
                "non_finite", "spacing", "direction_change", "heading", "curvature", "shape"}
VALID_PATH = json.loads(path_to_message(np.arange(0.0, 30.0, 0.5), np.zeros(60), 3, 1.0))


def mutated_path(rng: random.Random) -> dict:
    """A valid message with one or two structured mutations, so rejections come from every
    layer (envelope, fields, geometry), not only from the first check."""
    msg = json.loads(json.dumps(VALID_PATH))
    pts = msg["points"]
    for _ in range(rng.choice((1, 1, 2))):
        k = rng.randrange(len(pts))
        kind = rng.randrange(12)
        if kind == 0:
            msg["schema"] = rng.choice(["pathtrack.path/2", "", 7])
        elif kind == 1:
            msg[rng.choice(["seq", "stamp", "frame"])] = rng.choice([None, "8", True, 7.5, -1, [1]])
        elif kind == 2:
            del msg[rng.choice(["seq", "stamp", "points", "frame"])]
            return msg
        elif kind == 3:
            pts[k][rng.choice("xy")] = rng.choice([None, "1.0", True, 1e309, [0]])
        elif kind == 4:
            pts[k]["heading"] = rng.uniform(-4, 4)                       # on one point only
        elif kind == 5:
            pts[k:k + 1] = [dict(pts[k]), dict(pts[k])]                  # a repeated point
        elif kind == 6:
            del pts[1:]                                                   # too few (the envelope says so)
        elif kind == 7 and isinstance(pts[k]["y"], float):
            pts[k]["y"] += rng.choice([0.3, 3.0, 30.0])                   # a kink
        elif kind == 8:
            pts[:] = pts[::-1][: len(pts) // 2] + pts[len(pts) // 2:]     # doubles back
        elif kind == 9:
            for p in pts:
                p["speed"] = rng.choice([-1.0, 5.0])
        elif kind == 10:
            pts[k]["x"] = pts[k]["x"] + 1e-4 if k else pts[k]["x"]
            pts.insert(k, dict(pts[k]))
        else:
            for p in pts:
                p["curvature"] = rng.choice([0.0, 5.0])
    return msg


def test_path_validator_rejects_every_mutation_with_a_documented_reason():
    """1500 mutated messages: each parses or is rejected with a documented reason, and the
    mutations reach the envelope, the fields and the geometry (not one branch)."""
    rng = random.Random(12)
    seen = Counter()
    for _ in range(1500):
        payload = json.dumps(mutated_path(rng)).encode()
        try:
            seq, path = parse_path(payload, 2 ** 21)
            assert path.x.size >= 2 and seq >= 0
            seen["ok"] += 1
        except PathRejected as err:
            assert err.reason in PATH_REASONS, err
            seen[err.reason] += 1
    assert {"schema", "fields", "partial_fields", "not_json", "ok"} <= set(seen), seen
    assert len(set(seen) & {"spacing", "direction_change", "heading", "curvature", "shape"}) >= 2, seen


@FAST
@given(body=st.fixed_dictionaries({"schema": st.sampled_from(["pathtrack.path/1", "x"]), "seq": json_values,
                                   "stamp": json_values, "frame": st.sampled_from(["map", "odom"]),
                                   "points": st.lists(point, max_size=30)}) | json_values)
def test_path_validator_only_rejects(body):
    try:
        payload = json.dumps(body).encode()
    except ValueError:
        return
    try:
        seq, path = parse_path(payload, 2 ** 21)
        assert path.x.size >= 2 and seq >= 0
    except PathRejected as err:
        assert err.reason in PATH_REASONS, err


VALID_BYTES = json.dumps(VALID_PATH).encode()


@FAST
@given(edits=st.lists(st.tuples(st.integers(0, len(VALID_BYTES) - 1), st.binary(min_size=0, max_size=3)),
                      min_size=1, max_size=4))
def test_path_validator_on_raw_bytes(edits):
    """A valid payload with a few byte ranges overwritten, cut or inserted (so most stay
    JSON-like and go past the first check): a documented reason, never another exception."""
    raw = bytearray(VALID_BYTES)
    for pos, chunk in edits:
        raw[pos:pos + len(chunk) or pos + 1] = chunk
    try:
        parse_path(bytes(raw), 2 ** 21)
    except PathRejected as err:
        assert err.reason in PATH_REASONS, err


keys = st.text(alphabet=string.ascii_lowercase + "_", min_size=1, max_size=30)
toml_values = st.integers(-10 ** 6, 10 ** 6) | st.floats(allow_nan=False, allow_infinity=False) | st.booleans() | \
    st.text(max_size=10) | st.lists(st.integers(0, 3), max_size=3)


@FAST
@given(data=st.dictionaries(st.sampled_from(["vehicle", "mpc", "estimator", "can", "zenoh", "modes", "typo"]),
                            st.dictionaries(keys, toml_values, max_size=4), max_size=3))
def test_config_validator_only_raises_config_error(data):
    try:
        config_from_dict(data, environ={})
    except ConfigError as err:
        assert "\n" not in str(err) and str(err)


SHIPPED = (Path(__file__).resolve().parents[1] / "config" / "euro_van.toml").read_text().splitlines()


@FAST
@given(edits=st.lists(st.tuples(st.integers(0, len(SHIPPED) - 1), st.sampled_from(["drop", "value", "key", "dup"]),
                                toml_values, keys), min_size=1, max_size=3))
def test_config_file_text(tmp_path_factory, edits):
    """The shipped van's file with lines dropped, duplicated, or given another value or key: it
    loads or fails with one ConfigError line, whether TOML, a key or a range is wrong."""
    lines = list(SHIPPED)
    for i, kind, value, key in edits:
        i = min(i, len(lines) - 1)
        line = lines[i]
        if kind == "drop":
            del lines[i]
        elif kind == "dup":
            lines.insert(i, line)
        elif "=" in line and not line.lstrip().startswith("#"):
            k, _, _ = line.partition("=")
            lines[i] = f"{k.strip() if kind == 'value' else key} = {json.dumps(value)}"
    f = tmp_path_factory.mktemp("cfg") / "c.toml"
    f.write_text("\n".join(lines) + "\n")
    try:
        load_config(f, environ={})
    except ConfigError as err:
        assert str(err) and "\n" not in str(err)


def test_config_file_mutations_reach_toml_keys_and_ranges(tmp_path):
    """The mutations above reach every layer: TOML syntax, unknown keys and bad values."""
    rng = random.Random(5)
    seen = Counter()
    for n in range(300):
        lines = list(SHIPPED)
        i = rng.randrange(len(lines))
        if "=" not in lines[i] or lines[i].lstrip().startswith("#"):
            continue
        k = lines[i].partition("=")[0].strip()
        lines[i] = rng.choice([f"{k} = -1e9", f"{k} = \"x\"", f"{k}x = 1", f"{k} = [", f"{k} = 0"])
        f = tmp_path / f"c{n}.toml"
        f.write_text("\n".join(lines) + "\n")
        try:
            load_config(f, environ={})
            seen["ok"] += 1
        except ConfigError as err:
            text = str(err)
            assert "\n" not in text
            seen["toml" if "not valid TOML" in text else "unknown" if "unknown key" in text else "value"] += 1
    assert {"toml", "unknown", "value"} <= set(seen), seen
