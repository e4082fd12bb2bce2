"""The steering commands of every run of ``pathtrackd sim all``, saved and compared: the check
that a change meant to make the cycle faster leaves what it commands alone (issue 23: within
1e-6 rad). A benchmark's tool, not a test: it compares the code with its own earlier output,
which only says "unchanged", never "right".

    python -m pathtrackd.bench.same_commands save BEFORE.npz     # on the old commit
    python -m pathtrackd.bench.same_commands save AFTER.npz      # on the new one
    python -m pathtrackd.bench.same_commands compare BEFORE.npz AFTER.npz [--tolerance 1e-6]

``compare`` prints the largest |difference| (rad at the steering wheel) per run and exits 1
when one exceeds the tolerance or the two files do not hold the same runs.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np


def _commands(opts) -> np.ndarray:
    from pathtrackd.tools.report import _run_one
    _, traces = _run_one(opts)
    return np.asarray(traces["sw_cmd"], dtype=float)


def save(path: str, seed: int = 0, workers: int = 2) -> int:
    from pathtrackd.tools.report import matrix
    runs = matrix(seed)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        commands = list(pool.map(_commands, [opts for _, opts in runs]))
    np.savez(path, **{f"{i:03d} {group}": c for i, ((group, _), c) in enumerate(zip(runs, commands))})
    print(f"{len(runs)} runs, {sum(c.size for c in commands)} commands -> {path}")
    return 0


def compare(before: str, after: str, tolerance: float = 1e-6) -> int:
    a, b = np.load(before), np.load(after)
    if sorted(a.files) != sorted(b.files):
        print(f"not the same runs: {sorted(set(a.files) ^ set(b.files))}")
        return 1
    worst = 0.0
    for name in sorted(a.files):
        if a[name].shape != b[name].shape:
            print(f"{name}: {a[name].size} against {b[name].size} commands")
            return 1
        d = float(np.max(np.abs(a[name] - b[name]))) if a[name].size else 0.0
        worst = max(worst, d)
        print(f"{name:<45s} {d:.2e} rad")
    print(f"largest difference {worst:.2e} rad (tolerance {tolerance:.0e})")
    return 0 if worst <= tolerance else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m pathtrackd.bench.same_commands", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("save", help="run sim all's matrix and save every run's commands")
    s.add_argument("file")
    s.add_argument("--seed", type=int, default=0)
    c = sub.add_parser("compare", help="the largest difference between two saved files")
    c.add_argument("before")
    c.add_argument("after")
    c.add_argument("--tolerance", type=float, default=1e-6)
    args = p.parse_args(argv)
    if args.what == "save":
        return save(args.file, args.seed)
    return compare(args.before, args.after, args.tolerance)


if __name__ == "__main__":
    sys.exit(main())
