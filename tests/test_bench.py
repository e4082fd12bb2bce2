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
    assert set(rec) == {"with", "without"} and rec["with"]["records"] > 150
    assert keys <= set(rec["with"]["record_stage"]) and keys <= set(rec["without"]["cycle"])
