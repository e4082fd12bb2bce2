"""The README's commands are the ones CI runs."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_test_command():
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    command = lines[lines.index("# README test command:") + 1]
    assert command in (ROOT / "README.md").read_text().splitlines()


def test_the_main_job_runs_to_its_end(tmp_path):
    """`pathtrackd demo` (the README's main job) end to end: both episodes driven over the bus
    and Zenoh, rc 0 (a drive past a path's end once raised in the loop and the demo hung)."""
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "pathtrackd.cli", "demo", "--quiet", "--plot",
                          str(tmp_path / "demo.png")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    summary = out.stdout[out.stdout.index("summary"):]
    assert "dlc" in summary and "roundabout" in summary and "modes: INIT -> STANDBY -> ACTIVE" in summary
    assert "Traceback" not in out.stderr
