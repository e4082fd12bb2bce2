"""``pathtrackd bench --json``: one JSON object of the documented shape (figures are not asserted)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bench_json_shape():
    out = subprocess.run([sys.executable, "-m", "pathtrackd.cli", "bench", "--json", "--cycles", "150", "--no-sim",
                          "--no-scaling"], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    keys = {"p50_us", "p99_us", "p999_us", "max_us"}
    assert keys <= set(r["cycle"]) and r["cycle"]["p50_us"] > 0
    # decode to encode is part of the whole cycle (which adds the telemetry record)
    assert 0 < r["decode_to_encode"]["p50_us"] < r["cycle"]["p50_us"]
    assert set(r["stages"]) == {"decode", "errors", "estimator", "model_build", "qp_setup_update", "qp_solve",
                                "compensator_limiter", "encode", "status", "record", "telemetry", "bookkeeping"}
    assert all(keys <= set(v) for v in r["stages"].values())
    assert {"piqp_staged", "piqp_dense", "piqp_sparse", "osqp_warm"} <= set(r["solvers"])
    for name, s in r["solvers"].items():
        assert {"p50_us", "p99_us", "max_abs_diff"} <= set(s) and s["failures"] == 0
        assert s["max_abs_diff"] < 1e-4, name                      # the same solution, within tolerance
    assert r["machine"]["cpus"] >= 1
    rec = r["recording"]                                 # the same cycles at 100 Hz, with and without
    assert set(rec) == {"with", "without", "with_spin"} and rec["with"]["records"] > 150
    assert rec["with_spin"]["records"] > 150 and rec["with_spin"]["paced"] == "spin"
    assert keys <= set(rec["with"]["record_stage"]) and keys <= set(rec["without"]["cycle"])
    assert keys <= set(rec["with_spin"]["record_stage"])


def test_same_commands_compare_flags_a_change_above_the_tolerance(tmp_path, capsys):
    """The no-behaviour-change check of issue 23 (bench/same_commands.py): equal files pass, a
    command moved by 2e-6 rad fails at 1e-6, a missing run fails."""
    import numpy as np
    from pathtrackd.bench.same_commands import compare
    before = {"000 dlc": np.linspace(-0.5, 0.5, 300), "001 mass": np.zeros(40)}
    np.savez(tmp_path / "a.npz", **before)
    np.savez(tmp_path / "same.npz", **{k: v + 5e-7 for k, v in before.items()})
    moved = dict(before)
    moved["000 dlc"] = before["000 dlc"].copy()
    moved["000 dlc"][123] += 2e-6
    np.savez(tmp_path / "moved.npz", **moved)
    np.savez(tmp_path / "short.npz", **{"000 dlc": before["000 dlc"]})
    assert compare(str(tmp_path / "a.npz"), str(tmp_path / "same.npz")) == 0
    assert compare(str(tmp_path / "a.npz"), str(tmp_path / "moved.npz")) == 1
    assert "000 dlc" in capsys.readouterr().out
    assert compare(str(tmp_path / "a.npz"), str(tmp_path / "short.npz")) == 1
