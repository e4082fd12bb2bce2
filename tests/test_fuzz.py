"""hypothesis fuzzing of every decoder and validator: nothing but the documented
rejection escapes, and every rejection is counted."""

import json
import string

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pathtrackd.daemon.config import ConfigError, config_from_dict, load_config
from pathtrackd.drivers.can_codec import INPUT_FRAMES, REJECT_REASONS, E2ECodec, FrameRejected, load_dbc
from pathtrackd.drivers.path_message import PathRejected, parse_path

DB = load_dbc()
IDS = [DB.get_message_by_name(n).frame_id for n in INPUT_FRAMES] + [0x200, 0x210, 0x7FF, 0x000]
FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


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
        except FrameRejected as err:
            assert err.reason in REJECT_REASONS
    assert accepted + sum(rx.rejected.values()) == len(frames)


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
        assert err.reason


@FAST
@given(raw=st.binary(max_size=200))
def test_path_validator_on_raw_bytes(raw):
    try:
        parse_path(raw, 2 ** 21)
    except PathRejected:
        pass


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


@FAST
@given(text=st.text(max_size=200))
def test_config_file_text(tmp_path_factory, text):
    f = tmp_path_factory.mktemp("cfg") / "c.toml"
    f.write_text(text)
    try:
        load_config(f, environ={})
    except ConfigError:
        pass
