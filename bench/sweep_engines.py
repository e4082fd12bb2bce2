"""Which engine for the sweeps (issue 23): the process pool, Dask distributed, Ray.

``python -m pathtrackd.bench.sweep_engines --samples 20 --workers 2`` runs the same Monte
Carlo cases (sim/sweep.py) on each engine installed and prints, per engine: the start-up
(cluster up, first result not included), the wall time of the sweep, its overhead per run
against the sum of the runs' own times in this process, and whether every row equals the
process pool's to the bit. Ray is measured here only (``pip install ray``); the product's
engines are the pool and Dask (``--engine``).
"""

from __future__ import annotations

import argparse
import json
import time

from pathtrackd.sim import robustness as rb
from pathtrackd.sim import sweep as sw


def _dask(cases, workers):
    from distributed import Client, LocalCluster
    t0 = time.perf_counter()
    with LocalCluster(n_workers=workers, threads_per_worker=1, dashboard_address=None, host="127.0.0.1") as cl, \
            Client(cl) as client:
        up = time.perf_counter() - t0
        t1 = time.perf_counter()
        rows = client.gather(client.map(rb.run_case, cases, pure=False))
        return up, time.perf_counter() - t1, rows


def _ray(cases, workers):
    import ray
    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(rb.run_case)
        ray.get(remote.remote(cases[0]))          # the workers exist once one task ran
        up = time.perf_counter() - t0
        t1 = time.perf_counter()
        rows = ray.get([remote.remote(c) for c in cases])
        return up, time.perf_counter() - t1, rows
    finally:
        ray.shutdown()


def _pool(cases, workers):
    t0 = time.perf_counter()
    rows = sw.sweep(rb.run_case, cases, "pool", workers)
    return 0.0, time.perf_counter() - t0, rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pathtrackd.bench.sweep_engines", description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cases = sw.monte_carlo_cases(args.samples, args.seed)
    t0 = time.perf_counter()
    for c in cases[:4]:
        rb.run_case(c)
    per_run = (time.perf_counter() - t0) / 4
    print(f"{len(cases)} runs, {per_run:.2f} s each in this process (the first 4), {args.workers} workers")
    engines = {"pool": _pool, "dask": _dask, "ray": _ray}
    reference = None
    out = {}
    for name, fn in engines.items():
        try:
            up, wall, rows = fn(cases, args.workers)
        except ImportError as exc:
            print(f"{name:5s} not installed ({exc.name})")
            continue
        reference = rows if reference is None else reference
        same = json.dumps(rows) == json.dumps(reference)
        ideal = len(cases) * per_run / args.workers
        out[name] = {"start_up_s": up, "wall_s": wall, "overhead_per_run_ms": 1e3 * (wall - ideal) * args.workers
                     / len(cases), "same_as_pool": same}
        print(f"{name:5s} start-up {up:5.2f} s, sweep {wall:6.2f} s (ideal {ideal:.2f} s), overhead "
              f"{out[name]['overhead_per_run_ms']:+.0f} ms per run, rows {'==' if same else '!='} the pool's")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
