"""Persisted mass estimate: atomic writes, strict restore, prior on anything doubtful."""

import json
import os

import pytest

from pathtrackd.drivers.state_file import StateWriter, load_state, state_record, write_atomic
from pathtrackd.daemon.config import Config
from helpers import core

VEH = Config().vehicle                  # the state file is the daemon's: it reads the config's vehicle


def test_round_trip_and_atomic_replace(tmp_path):
    f = tmp_path / "state.json"
    w = StateWriter(f)
    w.submit(state_record("ev18", 4012.5, 81.0, 900))
    w.close()
    rec, why = load_state(f, VEH)
    assert why == "ok" and rec["mass_kg"] == 4012.5 and rec["mass_variance_kg2"] == 81.0
    assert w.writes == 1 and not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
    assert (f.stat().st_mode & 0o777) == 0o600


@pytest.mark.parametrize("content,reason", [
    (None, "missing"),
    (b"{\"schema\": \"pathtrack.state/1\", \"mass", "corrupt"),
    (b"\xff\xfe\x00", "corrupt"),
    (json.dumps({"schema": "other/1"}).encode(), "wrong schema"),
    (json.dumps(state_record("euro_van", 4000.0, 10.0, 1)).encode(), "vehicle mismatch"),
    (json.dumps(state_record("ev18", 9000.0, 10.0, 1)).encode(), "implausible"),
    (json.dumps(state_record("ev18", 4000.0, -1.0, 1)).encode(), "implausible"),
    (json.dumps(state_record("ev18", 4000.0, 1.0, 1)).replace("4000.0", "NaN").encode(), "non-finite"),
    (json.dumps(state_record("ev18", True, 1.0, 1)).encode(), "non-finite"),
])
def test_bad_state_files_fall_back_with_a_reason(tmp_path, content, reason):
    f = tmp_path / "state.json"
    if content is not None:
        f.write_bytes(content)
    rec, why = load_state(f, VEH)
    assert rec is None and why.startswith(reason)


def test_unwritable_location_is_counted_not_fatal(tmp_path):
    w = StateWriter(tmp_path / "missing-dir" / "state.json")
    w.submit(state_record("ev18", 4000.0, 1.0, 1))
    w.close()
    assert w.errors == 1 and w.writes == 0


WRITER = r"""
import sys
from pathlib import Path
from pathtrackd.drivers.state_file import write_atomic
f, n = Path(sys.argv[1]), int(sys.argv[2])
a, b = b"A" * 262144, b"B" * 262144
for i in range(n):
    write_atomic(f, a if i % 2 else b)
"""


def test_write_atomic_leaves_old_or_new(tmp_path):
    """A reader beside a writer process sees the whole old file or the whole new one, never a
    truncated or half-written one (what a plain ``write_bytes`` shows within a few reads)."""
    import subprocess
    import sys
    f = tmp_path / "s.json"
    write_atomic(f, b"B" * 262144)
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(f), "400"])
    seen, reads = set(), 0
    while writer.poll() is None or reads == 0:
        data = f.read_bytes()
        reads += 1
        seen.add((len(data), data[:1], data[-1:]))
    assert writer.wait() == 0
    assert seen <= {(262144, b"A", b"A"), (262144, b"B", b"B")}, (reads, sorted(seen)[:5])
    assert reads > 10


def test_write_atomic_that_fails_before_the_rename_keeps_the_old_file(tmp_path, monkeypatch):
    f = tmp_path / "s.json"
    write_atomic(f, b"old")

    def no_rename(src, dst):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "replace", no_rename)
    with pytest.raises(OSError):
        write_atomic(f, b"new")
    assert f.read_bytes() == b"old"


def test_understeer_gradient_round_trips_and_is_checked(tmp_path):
    f = tmp_path / "state.json"
    f.write_text(json.dumps(state_record("ev18", 4000.0, 10.0, 5, (0.0021, 1e-8))))
    rec, why = load_state(f, VEH)
    assert why == "ok" and rec["understeer_gradient_radpmps2"] == 0.0021 and rec["understeer_variance"] == 1e-8
    for k_us, var, reason in ((float("nan"), 1e-8, "non-finite"), (0.5, 1e-8, "implausible"),
                              (0.002, -1.0, "implausible"), ("0.002", 1e-8, "non-finite")):
        text = json.dumps(state_record("ev18", 4000.0, 10.0, 5, (k_us, var)))
        f.write_text(text)
        rec, why = load_state(f, VEH)
        assert rec is None and why.startswith(reason), (k_us, var, why)
    # an older file without the gradient still restores the mass
    f.write_text(json.dumps(state_record("ev18", 4000.0, 10.0, 5)))
    rec, why = load_state(f, VEH)
    assert why == "ok" and "understeer_gradient_radpmps2" not in rec


def test_yaw_term_round_trips_and_is_checked(tmp_path):
    f = tmp_path / "state.json"
    f.write_text(json.dumps(state_record("ev18", 4000.0, 10.0, 5, (0.0021, 1e-8), (0.0104, 2e-6))))
    rec, why = load_state(f, VEH)
    assert why == "ok" and rec["steer_per_yaw_accel_s2"] == 0.0104 and rec["steer_per_yaw_accel_variance"] == 2e-6
    for j, var, reason in ((float("nan"), 1e-6, "non-finite"), (0.0, 1e-6, "implausible"), (-0.01, 1e-6, "implausible"),
                           (5.0, 1e-6, "implausible"), (0.01, -1.0, "implausible"), (0.01, None, "non-finite")):
        f.write_text(json.dumps(state_record("ev18", 4000.0, 10.0, 5, (0.0021, 1e-8), (j, var))))
        rec, why = load_state(f, VEH)
        assert rec is None and why.startswith(reason), (j, var, why)


def test_actuator_delay_round_trips_is_checked_and_only_written_once_learned(tmp_path):
    """Issue 22: the learned dead time (s), its std and the lag persist beside the mass; a
    delay never learned (std inf) is not written; a bad one refuses the whole file."""
    f = tmp_path / "state.json"
    f.write_text(json.dumps(state_record("ev18", 4000.0, 10.0, 5, actuator=(0.09, 0.002, 0.08))))
    rec, why = load_state(f, VEH)
    assert why == "ok" and (rec["actuator_dead_time_s"], rec["actuator_dead_time_std_s"], rec["actuator_lag_s"]) == \
        (0.09, 0.002, 0.08)
    assert "actuator_dead_time_s" not in state_record("ev18", 4000.0, 10.0, 5, actuator=(0.06, float("inf"), 0.08))
    for d, std, lag, reason in ((-0.01, 0.002, 0.08, "implausible"), (2.0, 0.002, 0.08, "implausible"),
                                (0.09, -1.0, 0.08, "implausible"), (0.09, None, 0.08, "non-finite")):
        rec = state_record("ev18", 4000.0, 10.0, 5)
        rec.update(actuator_dead_time_s=d, actuator_dead_time_std_s=std, actuator_lag_s=lag)
        f.write_text(json.dumps(rec))
        got, why = load_state(f, VEH)
        assert got is None and why.startswith(reason), (d, std, lag, why)


@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_state_file_that_is_not_a_regular_file_falls_back_at_once(tmp_path, kind):
    if kind == "fifo":
        path = tmp_path / "state.json"
        os.mkfifo(path)
    else:
        path = "/dev/zero"
    rec, why = load_state(path, VEH)
    assert rec is None and why.startswith("unusable")


def test_restored_variance_is_floored_so_the_estimator_is_not_frozen():
    from pathtrackd.daemon.core.estimator import MassEstimator
    import sys
    sys.path.insert(0, os.path.dirname(__file__))
    from helpers import longitudinal_drive
    cfg = core("estimator")
    est = MassEstimator(core("vehicle"), cfg, 3030.0)
    est.restore(2700.0, 0.0)                        # a file that claims certainty
    assert est.variance_kg2 == pytest.approx(cfg.restore_variance_kg2) and not est.confident
    within_2pct = None
    for k, s in enumerate(longitudinal_drive(VEH, 4030.0, seconds=5.0)):
        est.update(s)
        if within_2pct is None and abs(est.mass_kg / 4030.0 - 1.0) < 0.02:
            within_2pct = k * 0.01
    assert est.mass_kg == pytest.approx(4030.0, rel=0.01)     # re-converged (issue 12: 2700 stayed 2700)
    # loaded while parked: within 2 % after ~0.7 s of excitation (issue 12: 15.1 s; from the prior 0.56 s)
    assert within_2pct is not None and within_2pct < 1.5
    est.restore(3500.0, 1e12)
    assert est.variance_kg2 == pytest.approx(cfg.initial_variance_kg2)


def test_temporaries_left_by_killed_writers_are_removed_at_start(tmp_path):
    """Issue 12: 300 SIGKILLs during writes left 134 orphaned .tmp files (the state file itself
    always parsed). A writer starting up removes its own kind, nothing else."""
    f = tmp_path / "state.json"
    write_atomic(f, json.dumps(state_record("ev18", 4000.0, 10.0, 1)).encode())
    for pid in (101, 202, 303):
        (tmp_path / f".state.json.{pid}.tmp").write_bytes(b"half a rec")
    other = tmp_path / ".other.json.5.tmp"
    other.write_bytes(b"x")
    w = StateWriter(f)
    w.close()
    assert w.removed_temporaries == 3 and other.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.json.5.tmp", "state.json"]
    assert load_state(f, VEH)[1] == "ok"
