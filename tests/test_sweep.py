"""Sweeps on an engine (sim/sweep.py, issue 23): the process pool and Dask distributed give the
same rows to the bit, a results file survives an interrupted sweep, Monte Carlo is seeded.

Dask runs for real: a local cluster of worker processes, and a second cluster reached only by
its scheduler's address (what ``--cluster`` does), both on 127.0.0.1."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from pathtrackd.sim import robustness as rb
from pathtrackd.sim import sweep as sw

CASES = [rb.Case("straight", "mffrls-mpc", 1.0, 1.0, 1000.0, 0, 20.0),
         rb.Case("dlc", "stanley", 1.4, 0.6, 0.0, seed=3),
         rb.Case("roundabout", "lqr", 0.6, 1.0, 500.0, actuator=(2.0, 1.0), mu=0.8)]


def test_dask_and_the_pool_give_the_same_rows_to_the_bit(tmp_path):
    distributed = pytest.importorskip("distributed")         # the sweep extra
    here = rb.run_matrix(CASES, workers=1)
    pool = rb.run_matrix(CASES, workers=2, engine="pool", out=tmp_path / "pool.jsonl")
    stats = sw.SweepStats()
    local = rb.run_matrix(CASES, workers=2, engine="dask", out=tmp_path / "dask.jsonl", stats=stats)
    assert stats.computed == 3 and "dask local cluster" in stats.where
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None,
                                  host="127.0.0.1") as cluster:
        stats = sw.SweepStats()
        remote = rb.run_matrix(CASES, engine="dask", cluster=cluster.scheduler_address, stats=stats)
        assert stats.where == f"dask cluster {cluster.scheduler_address}"
    assert here == pool == local == remote                   # float for float, to the bit
    assert here[1]["mu"] == 0.5 and here[2]["mu"] == 0.8 and here[0]["max_lateral_error_m"] != here[1]["max_lateral_error_m"]
    for name in ("pool", "dask"):                            # the file reads back the same bits
        assert sorted(sw.read_results(tmp_path / f"{name}.jsonl").values(), key=json.dumps) == \
            sorted(here, key=json.dumps)


def _sweep(tmp_path, *extra):
    return [sys.executable, "-m", "pathtrackd.cli", "sim", "robustness", "--samples", "2", "--seed", "7",
            "--engine", "pool", "--workers", "1", *extra]


def test_an_interrupted_sweep_resumes_and_runs_only_what_is_missing(tmp_path):
    out = tmp_path / "mc.jsonl"
    full = subprocess.run(_sweep(tmp_path, "--json"), capture_output=True, text=True, timeout=300)
    assert full.returncode == 0, full.stderr
    expected = json.loads(full.stdout)["runs"]
    assert len(expected) == 4                                # 2 samples x (MFFRLS+MPC, Stanley)
    # killed once its first run is written, mid-sweep
    proc = subprocess.Popen(_sweep(tmp_path, "--out", str(out)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    while not (out.exists() and out.read_text().count("\n") >= 1) and time.monotonic() - t0 < 120:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = out.read_text().count("\n")
    assert 1 <= kept < 4, kept
    with open(out, "a") as fh:                               # and a write torn by the kill
        fh.write('{"key": "{\\"kind\\": \\"dl')
    res = subprocess.run(_sweep(tmp_path, "--out", str(out), "--resume", "--json"), capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["runs"] == expected        # the same rows, in the same order
    lines = out.read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(line)["row"] in expected for line in lines)
    note = subprocess.run(_sweep(tmp_path, "--out", str(out), "--resume"), capture_output=True, text=True,
                          timeout=300)
    assert "0 run(s) on nothing, 4 taken from" in note.stderr, note.stderr       # nothing left to run


def test_the_stats_count_what_was_resumed_and_the_torn_line(tmp_path):
    out = tmp_path / "m.jsonl"
    rows = sw.sweep(rb.run_case, CASES[:2], out=out, workers=1)
    first = out.read_text().splitlines()[0]
    out.write_text(first + "\n" + '{"key": "x", "ro')
    stats = sw.SweepStats()
    again = sw.sweep(rb.run_case, CASES[:2], out=out, resume=True, workers=1, stats=stats)
    assert (stats.computed, stats.resumed, stats.torn_lines) == (1, 1, 1)
    assert again == rows and len(out.read_text().splitlines()) == 2
    fresh = sw.SweepStats()
    sw.sweep(rb.run_case, CASES[:1], out=out, workers=1, stats=fresh)      # without --resume: starts empty
    assert fresh.computed == 1 and len(out.read_text().splitlines()) == 1


def test_monte_carlo_is_seeded_a_prefix_and_within_its_distributions():
    a = sw.monte_carlo_cases(5, seed=1)
    assert a == sw.monte_carlo_cases(5, seed=1) and a == sw.monte_carlo_cases(8, seed=1)[:10]
    assert a != sw.monte_carlo_cases(5, seed=2)
    assert [c.controller for c in a[:2]] == ["mffrls-mpc", "stanley"] and a[0].sample == a[1].sample == 0
    for c in a:
        lo, hi = sw.DISTRIBUTIONS["mu"]
        assert lo <= c.mu <= hi and 0.0 <= c.load_kg <= 1000.0 and 0.5 <= c.actuator[0] <= 2.0
        assert c.kind in sw.MONTE_CARLO_KINDS and (c.speed_mps is not None) == (c.kind == "straight")
    assert len({c.front for c in a}) == 5                    # drawn, not one value
    mb = sw.monte_carlo_cases(4, seed=1, plant_model="mb")
    assert all(c.front == c.rear and c.plant_model == "mb" for c in mb)
    narrow = sw.monte_carlo_cases(3, distributions=sw.parse_distributions(["mu=0.9:0.9"]))
    assert {c.mu for c in narrow} == {0.9}
    dlc = sw.monte_carlo_cases(5, seed=1, kinds=("dlc",))       # one scenario: the same plants
    assert {c.kind for c in dlc} == {"dlc"} and [c.front for c in dlc] == [c.front for c in a]


def test_a_results_file_of_other_code_is_refused_not_mixed_in(tmp_path):
    out = tmp_path / "old.jsonl"
    [case] = sw.monte_carlo_cases(1, seed=7, controllers=("stanley",))
    row = {"kind": case.kind, "max_lateral_error_m": 0.01}
    out.write_text(json.dumps({"key": sw.case_key(case), "code": "0123456789abcdef", "row": row}) + "\n")
    with pytest.raises(sw.StaleResults, match="other code"):
        sw.sweep(rb.run_case, [case], out=out, resume=True, workers=1)
    res = subprocess.run(_sweep(tmp_path, "--out", str(out), "--resume"), capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "results of other code" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert out.read_text().count("\n") == 1                  # the file is left as it was
    assert len(sw.code_fingerprint()) == 16 and sw.code_fingerprint() == sw.code_fingerprint()


@pytest.mark.parametrize("spec", ["grip=0.5:1", "mu=1", "mu=1:0.5", "dead_time=0:2", "mu=nan:1"])
def test_a_bad_distribution_is_a_clear_error(spec):
    with pytest.raises(ValueError, match="--distribution"):
        sw.parse_distributions([spec])


@pytest.mark.parametrize("args, says", [
    (["--resume"], "--resume needs --out"),
    (["--engine", "pool", "--cluster", "tcp://127.0.0.1:1"], "--cluster needs --engine dask"),
    (["--distribution", "mu=0.5:1"], "need --samples"),
    (["--mc-scenario", "dlc"], "need --samples"),
    (["--samples", "2", "--quick"], "--quick"),
    (["--samples", "2", "--distribution", "mu=2:1"], "LOW <= HIGH"),
])
def test_sweep_options_that_cannot_run_exit_2_with_one_line(args, says):
    res = subprocess.run([sys.executable, "-m", "pathtrackd.cli", "sim", "robustness", *args], capture_output=True,
                         text=True, timeout=120, env={**os.environ, "COLUMNS": "200"})
    assert res.returncode == 2 and says in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
