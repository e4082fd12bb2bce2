"""Sweeps of the robustness matrix on an engine, streamed to a file that survives an interruption.

Engines (``--engine``): ``pool``, the local process pool; ``dask``, Dask distributed (the
``[sweep]`` extra), on a local cluster of one single-threaded worker process per core by
default or on an existing scheduler (``--cluster tcp://HOST:PORT``). Both submit the same
pure function of one case, so each run gives the same result to the bit on either
(``tests/test_sweep.py``): a case carries its seed, and nothing else of the process enters it.

Results stream as JSON lines (``--out FILE.jsonl``), one line per run as it completes:
``{"key": ..., "code": ..., "row": ...}``, the key the case itself in canonical JSON, the code
the fingerprint of what decides a result (:func:`code_fingerprint`). ``--resume`` reads the
file, keeps every complete line, drops a torn last line (an interrupted write), and runs only
the cases not in it; a file of other code is refused (its rows would not be this code's). Python's JSON writes a float's shortest repr, which reads back to the same
bits.

Monte Carlo (``--samples N``): plants and scenarios drawn from :data:`DISTRIBUTIONS` (uniform
on a range; ``--distribution NAME=LO:HI`` overrides one), reproducible from ``--seed``: sample
``i`` is drawn from its own generator (seed, i), so a sweep of N samples is the first N of any
longer one.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import FIRST_COMPLETED, Executor, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ENGINES = ("pool", "dask")

# name: (low, high) of a uniform draw; what each multiplies or sets is in monte_carlo_cases
DISTRIBUTIONS = {
    "front_stiffness": (0.6, 1.4),      # factor on the plant's front cornering stiffness
    "rear_stiffness": (0.6, 1.4),       # factor on the rear's
    "load_kg": (0.0, 1000.0),           # payload (kg)
    "dead_time": (0.5, 2.0),            # factor on the steering actuator's dead time
    "lag": (0.5, 2.0),                  # factor on its lag
    "mu": (0.5, 1.0),                   # road friction
}
MONTE_CARLO_KINDS = ("dlc", "roundabout", "straight")     # drawn with equal probability
MONTE_CARLO_SPEEDS_MPS = (20.0, 32.0)                     # the straight's speed, uniform on this range


def default_engine() -> str:
    """``dask`` where the ``[sweep]`` extra is installed, else ``pool``."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return "pool"
    return "dask"


@dataclass
class SweepStats:
    """What one sweep did: runs computed here, taken from the file, torn lines dropped."""

    computed: int = 0
    resumed: int = 0
    torn_lines: int = 0
    engine: str = ""
    where: str = ""


def code_fingerprint() -> str:
    """A hash of what decides a run's result: the controller, the simulator and the built-in
    vehicle files (``daemon/``, ``drivers/``, ``sim/``, ``config/``), 16 hex digits."""
    import hashlib
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for folder in ("daemon", "drivers", "sim", "config"):
        for f in sorted((root / folder).rglob("*")):
            if f.is_file() and f.suffix in (".py", ".toml", ".dbc"):
                h.update(str(f.relative_to(root)).encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:16]


def case_key(case) -> str:
    """A case as canonical JSON: the same case gives the same key in any process."""
    return json.dumps(asdict(case), sort_keys=True, separators=(",", ":"))


class StaleResults(ValueError):
    """A results file written by other code than this: its rows would not be this code's."""


def read_results(path: str | os.PathLike, stats: SweepStats | None = None, code: str | None = None) -> dict[str, dict]:
    """The complete lines of a results file, by key (a torn line is counted and dropped);
    with ``code``, a line of another code fingerprint raises :class:`StaleResults`."""
    out: dict[str, dict] = {}
    p = Path(path)
    if not p.exists():
        return out
    for line in p.read_text().splitlines():
        try:
            rec = json.loads(line)
            key, row, their = rec["key"], rec["row"], rec.get("code")
        except (ValueError, KeyError, TypeError):
            if stats is not None:
                stats.torn_lines += 1
            continue
        if code is not None and their != code:
            raise StaleResults(f"{path}: results of other code (fingerprint {their}, this code {code}); "
                               f"they would not be this code's: start a new --out file, or drop --resume")
        out[key] = row
    return out


def _resume_file(path: str | os.PathLike, stats: SweepStats, code: str) -> dict[str, dict]:
    """The results already in ``path``; a file with a torn line is first written again with its
    complete lines only (atomically), so that what is appended next starts a line of its own."""
    p = Path(path)
    torn_before = stats.torn_lines
    done = read_results(p, stats, code)
    if p.exists() and (stats.torn_lines > torn_before or not p.read_bytes().endswith(b"\n")) and p.stat().st_size:
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text("".join(json.dumps({"key": k, "code": code, "row": r}) + "\n" for k, r in done.items()))
        os.replace(tmp, p)
    return done


class _Executor:
    """The engine as a ``concurrent.futures`` executor, closed on exit."""

    def __init__(self, engine: str, workers: int, cluster: str | None):
        if engine not in ENGINES:
            raise ValueError(f"engine {engine!r}: one of {', '.join(ENGINES)}")
        if engine == "pool" and cluster:
            raise ValueError("--cluster needs the dask engine")
        self.engine, self.workers, self.cluster = engine, workers, cluster
        self._client = self._cluster = None

    def __enter__(self) -> tuple[Executor, str]:
        if self.engine == "pool":
            self._pool = ProcessPoolExecutor(self.workers)
            return self._pool, f"process pool, {self.workers} workers"
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise RuntimeError("the dask engine needs the sweep extra: pip install 'pathtrackd[sweep]'") from exc
        if self.cluster:
            self._client = Client(self.cluster)
            where = f"dask cluster {self.cluster}"
        else:
            # one single-threaded process per worker: the runs are pure Python and numpy, and
            # BLAS stays single-threaded as in the pool
            self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                         dashboard_address=None, host="127.0.0.1")
            self._client = Client(self._cluster)
            where = f"dask local cluster, {self.workers} workers"
        return self._client.get_executor(pure=False), where

    def __exit__(self, *exc) -> None:
        if self.engine == "pool":
            self._pool.shutdown(cancel_futures=True)
            return
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()


def sweep(fn, items: list, engine: str = "pool", workers: int = 2, cluster: str | None = None,
          out: str | os.PathLike | None = None, resume: bool = False, bar=None,
          stats: SweepStats | None = None) -> list:
    """``[fn(item) for item in items]`` on ``engine``, in the order of ``items``.

    With ``out`` each result is appended to that JSON-lines file as it completes (``resume``:
    the results already there are taken, not run again; without it the file starts empty).
    ``bar`` (a tqdm bar or None) advances per item. ``workers <= 1`` with the pool runs here,
    in this process."""
    stats = stats if stats is not None else SweepStats()
    stats.engine = engine
    keys = [case_key(item) for item in items]
    code = code_fingerprint() if out else None
    done = _resume_file(out, stats, code) if (out and resume) else {}
    if out and not resume:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text("")
    results: dict[str, dict] = {k: done[k] for k in keys if k in done}
    stats.resumed += len(results)
    if bar is not None and results:
        bar.update(len(results))
    todo = [(k, item) for k, item in zip(keys, items) if k not in results]
    todo = list({k: item for k, item in todo}.items())       # a case listed twice runs once
    sink = open(out, "a") if out else None

    def take(key, row):
        results[key] = row
        stats.computed += 1
        if sink is not None:
            sink.write(json.dumps({"key": key, "code": code, "row": row}) + "\n")
            sink.flush()
        if bar is not None:
            bar.update()

    try:
        if not todo:
            pass
        elif engine == "pool" and workers <= 1:
            stats.where = "this process"
            for key, item in todo:
                take(key, fn(item))
        else:
            with _Executor(engine, workers, cluster) as (ex, where):
                stats.where = where
                pending = {ex.submit(fn, item): key for key, item in todo}
                while pending:
                    finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        take(pending.pop(fut), fut.result())
    finally:
        if sink is not None:
            sink.close()
    return [results[k] for k in keys]


def parse_distributions(specs: list[str]) -> dict[str, tuple[float, float]]:
    """:data:`DISTRIBUTIONS` with ``NAME=LO:HI`` overrides; a clear error for anything else."""
    dist = dict(DISTRIBUTIONS)
    for spec in specs or []:
        name, _, rng = spec.partition("=")
        if name not in DISTRIBUTIONS:
            raise ValueError(f"--distribution {spec!r}: unknown name (one of {', '.join(DISTRIBUTIONS)})")
        try:
            lo, hi = (float(v) for v in rng.split(":"))
        except ValueError:
            raise ValueError(f"--distribution {spec!r}: expected {name}=LOW:HIGH") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
            raise ValueError(f"--distribution {spec!r}: need finite LOW <= HIGH")
        if name != "load_kg" and lo <= 0:
            raise ValueError(f"--distribution {spec!r}: a factor or friction must be > 0")
        dist[name] = (lo, hi)
    return dist


def monte_carlo_cases(n: int, seed: int = 0, controllers=("mffrls-mpc", "stanley"), plant_model: str = "own",
                      distributions: dict | None = None, kinds=MONTE_CARLO_KINDS) -> list:
    """``n`` sampled plants and scenarios, each run by every controller of ``controllers``.

    Sample ``i`` draws, from ``numpy.random.default_rng((seed, i))``: the scenario kind, the
    straight's speed, the tyre factors (one factor on the multi-body plant, which has one tyre),
    payload, the actuator's dead time and lag factors and the road friction; the sensor seed
    is ``i``. ``kinds``: the scenarios drawn from (one: every sample runs it; the draws stay
    the same, so sample i's plant is the same whatever the scenarios)."""
    from .robustness import Case
    dist = distributions or DISTRIBUTIONS
    out = []
    for i in range(n):
        rng = np.random.default_rng((seed, i))
        u = lambda name: float(rng.uniform(*dist[name]))      # noqa: E731
        kind = kinds[int(rng.integers(len(MONTE_CARLO_KINDS))) % len(kinds)]      # drawn always: the same plants
        speed = float(rng.uniform(*MONTE_CARLO_SPEEDS_MPS))
        front, rear = u("front_stiffness"), u("rear_stiffness")
        if plant_model == "mb":
            rear = front
        load, dead, lag, mu = u("load_kg"), u("dead_time"), u("lag"), u("mu")
        for c in controllers:
            out.append(Case(kind, c, front, rear, load, seed=i, speed_mps=speed if kind == "straight" else None,
                            plant_model=plant_model, actuator=(dead, lag), mu=mu, sample=i))
    return out


def monte_carlo_summary(rows: list[dict]) -> dict:
    """Per scenario kind and controller: runs, the max lateral error's median, 95th percentile
    and maximum (m), oscillations and monitor findings; and where MFFRLS+MPC lost to Stanley."""
    groups: dict[tuple, list] = {}
    for r in rows:
        groups.setdefault((r["kind"], r["controller"]), []).append(r)
    table = {}
    for (kind, ctl), rs in sorted(groups.items()):
        e = np.array([r["max_lateral_error_m"] for r in rs])
        table[f"{kind}/{ctl}"] = {"runs": len(rs), "p50_m": float(np.median(e)), "p95_m": float(np.percentile(e, 95)),
                                  "max_m": float(e.max()), "oscillations": sum(r["oscillation"] for r in rs),
                                  "monitor_findings": sum(bool(r["monitor"]) for r in rs)}
    by_sample: dict[int, dict] = {}
    for r in rows:
        by_sample.setdefault(r["sample"], {})[r["controller"]] = r
    losses = [s for s, pair in sorted(by_sample.items()) if "mffrls-mpc" in pair and "stanley" in pair
              and pair["mffrls-mpc"]["max_lateral_error_m"] > pair["stanley"]["max_lateral_error_m"]]
    return {"samples": len(by_sample), "table": table, "mpc_worse_than_stanley": losses}


def monte_carlo_markdown(summary: dict) -> str:
    lines = [f"Monte Carlo: {summary['samples']} samples (sim/sweep.py DISTRIBUTIONS)", "",
             "| scenario/controller | runs | max lateral error p50 / p95 / max (m) | oscillations | monitor findings |",
             "|---|---|---|---|---|"]
    for name, t in summary["table"].items():
        lines.append(f"| {name} | {t['runs']} | {t['p50_m']:.3f} / {t['p95_m']:.3f} / {t['max_m']:.3f} | "
                     f"{t['oscillations']} | {t['monitor_findings']} |")
    losses = summary["mpc_worse_than_stanley"]
    lines += ["", f"MFFRLS+MPC worse than Stanley on max lateral error in {len(losses)} sample(s)"
              + (f": {losses[:20]}" if losses else ""), ""]
    return "\n".join(lines)



def plot_monte_carlo(rows: list[dict], path) -> None:
    """The max lateral error's distribution per scenario, one histogram per controller."""
    from .plotting import pyplot
    plt = pyplot()
    kinds = sorted({r["kind"] for r in rows})
    fig, axes = plt.subplots(1, len(kinds), figsize=(5 * len(kinds), 3.6), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        for ctl in sorted({r["controller"] for r in rows}):
            e = [r["max_lateral_error_m"] for r in rows if r["kind"] == kind and r["controller"] == ctl]
            if e:
                ax.hist(e, bins=min(60, max(5, len(e) // 20)), histtype="step", label=f"{ctl} ({len(e)} runs)")
        ax.set_xlabel("max |e_d| (m)")
        ax.set_ylabel("runs")
        ax.set_title(f"Monte Carlo: {kind}", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
