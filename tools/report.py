"""``pathtrackd sim all``: the paper's experiment matrix, a markdown table and figures.

Plotting (matplotlib) and the progress bar (tqdm) come from the ``[sim]`` extra.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from pathtrackd.sim.plotting import pyplot
from pathtrackd.sim.runner import CONTROLLERS, RunOptions, run

DLC_ABLATION = {
    "none": {"compensator_kp": 0.0, "compensator_kd": 0.0, "delay_propagation_s": 0.0},
    "PD only (paper)": {"delay_propagation_s": 0.0},
    "propagation only": {"compensator_kp": 0.0, "compensator_kd": 0.0},
    "PD + propagation (default)": {},
}


PAPER = {"estimator": {"learn_delay": False}}      # the paper's method: its estimator, the configured delay


def matrix(seed: int = 0) -> list[tuple[str, RunOptions]]:
    """(group, options) of every run of the paper's matrix plus the delay-compensation ablation,
    with the paper's method (MFFRLS on the file's road load, the configured delay): what the
    daemon learns beyond it is issue 22's (``sim estimators``, docs/learning.md)."""
    runs: list[tuple[str, RunOptions]] = []
    for load in (0.0, 500.0, 1000.0):
        for est in ("mffrls", "rls"):
            runs.append(("mass", RunOptions("mass", estimator=est, load_kg=load, seed=seed, overrides=PAPER)))
    for shape, group in (("iso", "dlc"), ("falcone", "dlc-falcone")):
        for ctrl in CONTROLLERS:
            runs.append((group, RunOptions("dlc", controller=ctrl, estimator="mffrls", shape=shape, seed=seed,
                                           overrides=PAPER)))
    for ctrl in CONTROLLERS:
        runs.append(("roundabout", RunOptions("roundabout", controller=ctrl, estimator="mffrls", seed=seed,
                                              overrides=PAPER)))
    for name, steering in DLC_ABLATION.items():
        runs.append((f"delay:{name}", RunOptions("dlc", estimator="mffrls", overrides={"steering": steering, **PAPER},
                                                 seed=seed)))
    return runs


def _run_one(opts: RunOptions):
    res = run(opts)
    keep = ("t", "x", "y", "e_d", "e_phi", "sw_cmd", "sw_meas", "mass")
    return res.metrics, {k: res.traces[k] for k in keep}


def _fmt(v, digits=3):
    if v is None:
        return "never"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def markdown_table(results: list[tuple[str, dict]]) -> str:
    lines = ["| experiment | controller / estimator | load kg | mu | max e_d m | rms e_d m | max e_phi rad "
             "| path a_y / mu g | max LTR | mass error % | 2 % from s | p99 step ms |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for group, m in results:
        who = m["estimator"] if group == "mass" else (group.split(":", 1)[1] if group.startswith("delay:")
                                                      else m["controller"])
        exp = "dlc, delay compensation" if group.startswith("delay:") else group
        lines.append(
            f"| {exp} | {who} | {m['load_kg']:.0f} | {m['mu']:.1f} | {_fmt(m['max_lateral_error_m'])} "
            f"| {_fmt(m['rms_lateral_error_m'])} | {_fmt(m['max_heading_error_rad'])} "
            f"| {m['path_peak_lat_accel_mps2']:.2f} / {m['friction_limit_mps2']:.2f} | {m['max_ltr']:.2f} "
            f"| {m['mass_error_pct']:+.2f} | {_fmt(m['mass_converged_s'], 2)} | {m['compute_time_p99_ms']:.2f} |")
    return "\n".join(lines) + "\n"


def plot_tracking(runs, title, path_xy, file):
    plt = pyplot()
    fig, ax = plt.subplots(4, 1, figsize=(9, 11))
    ax[0].plot(path_xy[0], path_xy[1], "k--", lw=1.0, label="reference")
    for label, tr in runs:
        ax[0].plot(tr["x"], tr["y"], lw=1.0, label=label)
        ax[1].plot(tr["t"], tr["e_d"], lw=1.0, label=label)
        ax[2].plot(tr["t"], tr["e_phi"], lw=1.0, label=label)
        ax[3].plot(tr["t"], tr["sw_meas"], lw=1.0, label=label)
    ax[0].set(title=title, xlabel="x (m)", ylabel="y (m)")
    ax[1].set(ylabel="lateral error (m)")
    ax[2].set(ylabel="heading error (rad)")
    ax[3].set(ylabel="steering-wheel angle (rad)", xlabel="time (s)")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(file, dpi=90)
    plt.close(fig)


def _plot_mass(runs, file):
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for ax, load in zip(axes, (0.0, 500.0, 1000.0)):
        for (m, tr) in runs:
            if m["load_kg"] == load:
                ax.plot(tr["t"], tr["mass"], lw=1.0, label=m["estimator"].upper())
                true = m["mass_true_kg"]
        ax.axhline(true, color="k", ls="--", lw=1.0, label="true")
        ax.set(ylabel="mass (kg)", title=f"load {load:.0f} kg", ylim=(true * 0.95, true * 1.05))
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1].set(xlabel="time (s)")
    fig.tight_layout()
    fig.savefig(file, dpi=90)
    plt.close(fig)


def run_all(out_dir: str | None, seed: int = 0, workers: int = 2, progress: bool = True) -> list[tuple[str, dict]]:
    """Run the matrix; with ``out_dir`` write results.md, results.json and the figures."""
    runs = matrix(seed)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(runs), desc="pathtrackd sim all", unit="run")
    outputs = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for out in pool.map(_run_one, [o for _, o in runs]):
            outputs.append(out)
            if bar:
                bar.update(1)
    if bar:
        bar.close()
    results = [(group, metrics) for (group, _), (metrics, _) in zip(runs, outputs)]
    if out_dir:
        from pathtrackd.sim.scenarios import make_scenario
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        (d / "results.md").write_text(markdown_table(results))
        (d / "results.json").write_text(json.dumps([m for _, m in results], indent=1))
        by_group: dict[str, list] = {}
        for (group, _), (metrics, traces) in zip(runs, outputs):
            by_group.setdefault(group, []).append((metrics, traces))
        _plot_mass(by_group["mass"], d / "mass_estimation.png")
        for group, scen, shape in (("dlc", "dlc", "iso"), ("dlc-falcone", "dlc", "falcone"),
                                   ("roundabout", "roundabout", "iso")):
            sc = make_scenario(scen, shape=shape)
            plot_tracking([(m["controller"], tr) for m, tr in by_group[group]],
                           f"{group}: {by_group[group][0][0]['load_kg']:.0f} kg payload, mu {by_group[group][0][0]['mu']}",
                           (sc.path.x, sc.path.y), d / f"{group}.png")
    return results
