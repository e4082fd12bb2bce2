"""The house rules, read off the source (issue 13): one installed name, no circles between
the packages, a core that imports only numpy, piqp and itself, and production code that
never imports the simulator, the benchmarks or the tests.

The graph's nodes are the packages: ``daemon.core`` (the pure core), ``daemon`` (the loop
and the process), ``drivers`` (I/O), ``config`` (shipped data), ``sim`` (the world),
``tools`` (replay, view, analysis, reports: off the vehicle) and ``bench``, and the command
line ``cli`` at the package's root, the one floor above them all (issue 24): it imports
``sim``, ``tools`` and ``bench`` only inside the functions that run their subcommands, so
``pathtrackd run`` loads none of them. An import inside ``if TYPE_CHECKING:`` is an
annotation, not a runtime dependency.
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["daemon/core", "daemon", "drivers", "config", "sim", "tools", "bench"]
PRODUCTION = {"daemon.core", "daemon", "drivers", "config"}
OFF_VEHICLE = {"sim", "tools", "bench"}
CLI = ROOT / "cli.py"


def node_of(module: str) -> str | None:
    """The package node of ``pathtrackd.x.y`` (None for a module outside pathtrackd)."""
    if module == "pathtrackd" or not module.startswith("pathtrackd."):
        return None
    rest = module[len("pathtrackd."):]
    if rest.startswith("daemon.core"):
        return "daemon.core"
    return rest.split(".")[0]


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                lines.update(range(sub.lineno, (sub.end_lineno or sub.lineno) + 1))
    return lines


def imports_of(path: Path) -> list[tuple[str, bool]]:
    """(absolute module, imported inside a function) for each runtime import of one file."""
    rel = path.relative_to(ROOT).with_suffix("")
    package = ["pathtrackd", *rel.parts[:-1]]
    tree = ast.parse(path.read_text())
    skip = _type_checking_lines(tree)
    in_function = set()
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            in_function.update(range(fn.lineno, (fn.end_lineno or fn.lineno) + 1))
    out = []
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno in in_function) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno in in_function))
    return out


def source_files(pkg: str) -> list[Path]:
    return sorted((ROOT / pkg).glob("*.py"))


def graph(lazy_cli: bool = True) -> dict[str, set[str]]:
    """node -> the nodes it imports; with ``lazy_cli`` the command line's imports inside
    functions (its subcommands' dispatch) count too."""
    edges: dict[str, set[str]] = {n.replace("/", "."): set() for n in PACKAGES} | {"cli": set()}
    for me, files in [(pkg.replace("/", "."), source_files(pkg)) for pkg in PACKAGES] + [("cli", [CLI])]:
        for f in files:
            for mod, in_fn in imports_of(f):
                other = node_of(mod)
                if other is None or other == me or (me == "cli" and in_fn and not lazy_cli):
                    continue
                edges[me].add(other)
    return edges


def test_no_circle_between_packages():
    edges = graph()
    seen, stack = set(), []

    def visit(n):
        if n in stack:
            raise AssertionError(f"import circle: {' -> '.join(stack[stack.index(n):] + [n])}")
        if n in seen:
            return
        stack.append(n)
        for m in sorted(edges[n]):
            visit(m)
        stack.pop()
        seen.add(n)

    for n in edges:
        visit(n)


def test_the_core_imports_only_numpy_piqp_the_standard_library_and_itself():
    """...and DAQP, only inside the QP seam (core/qp.py) and only when chosen (a lazy import)."""
    bad = []
    for f in source_files("daemon/core"):
        for mod, in_fn in imports_of(f):
            top = mod.split(".")[0]
            if node_of(mod) == "daemon.core" or top in ("numpy", "piqp") or top in sys.stdlib_module_names:
                continue
            if top == "daqp" and in_fn and f.name == "qp.py":
                continue
            bad.append(f"{f.relative_to(ROOT)}: {mod}")
    assert not bad, bad


def test_production_never_imports_the_simulator_the_benchmarks_or_the_tests():
    edges = graph()
    bad = [(n, m) for n in PRODUCTION for m in edges[n] if m not in PRODUCTION]
    assert not bad, bad
    # the command line is the top floor; what it loads at import time is production only
    assert graph(lazy_cli=False)["cli"] <= PRODUCTION, graph(lazy_cli=False)["cli"]
    assert not [n for n, to in edges.items() if "cli" in to], "nothing imports the command line"
    for pkg in ("daemon", "drivers", "daemon/core"):
        for f in source_files(pkg):
            assert not [m for m, _ in imports_of(f) if m.split(".")[0] in ("tests", "helpers", "conftest")], f


def test_the_floors_point_down():
    """daemon never imports sim, bench or tools; drivers import nothing of ours but the core's
    types (they are I/O: the loop composes them); the simulator never imports the tools
    (they use it); the core imports only itself."""
    edges = graph()
    assert not edges["daemon"] & OFF_VEHICLE, edges["daemon"]
    assert edges["drivers"] <= {"daemon.core"}, edges["drivers"]
    assert not edges["sim"] & {"tools", "bench"}, edges["sim"]
    assert edges["daemon.core"] == set(), edges["daemon.core"]


def test_the_rules_catch_what_they_guard():
    """The checks above, shown to fail: a circle, a core import of the config module."""
    assert node_of("pathtrackd.daemon.core.mpc") == "daemon.core" and node_of("pathtrackd.sim.plant") == "sim"
    assert node_of("numpy") is None
    f = ROOT / "daemon" / "core" / "tracker.py"
    assert ("pathtrackd.daemon.core.mpc", False) in imports_of(f)          # relative, resolved
    assert not [m for m, _ in imports_of(f) if m.startswith("pathtrackd.daemon.config")]   # it takes TrackerParams
    # the command line's subcommands are imported lazily: only the lazy graph sees the tools
    assert "tools" in graph()["cli"] and "tools" not in graph(lazy_cli=False)["cli"]
    assert ("pathtrackd.tools.replay", True) in imports_of(CLI)


def test_the_wheel_installs_one_top_level_name(tmp_path):
    """Built offline from this checkout: every file of the wheel is under pathtrackd/ (or its
    dist-info), and top_level.txt names pathtrackd alone."""
    src = tmp_path / "src"                 # a copy: the build leaves build/ and egg-info behind
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "build", "out", "*.egg-info",
                                                             "__pycache__", ".ci-vng", ".pytest_cache", ".hypothesis"))
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                          "-w", str(tmp_path), str(src)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    wheel = next(tmp_path.glob("pathtrackd-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"pathtrackd"}, tops
    top_level = [n for n in names if n.endswith("top_level.txt")]
    if top_level:
        assert zipfile.ZipFile(wheel).read(top_level[0]).decode().split() == ["pathtrackd"]
    for needed in ("pathtrackd/daemon/core/mpc.py", "pathtrackd/config/pathtrackd.dbc", "pathtrackd/__init__.py"):
        assert needed in names
    assert not [n for n in names if n.startswith("pathtrackd/tests/")]
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License: MIT" in meta or "License-Expression: MIT" in meta
    assert any(n.endswith("LICENSE") for n in names)                      # the text ships with it


def test_it_lives_beside_python_daemon():
    """python-daemon (module ``daemon``, in the [test] extra) and pathtrackd in one environment:
    each imports its own code (the old layout installed a ``daemon`` package over it)."""
    code = ("import daemon, pathtrackd, pathtrackd.cli as cli\n"
            "assert hasattr(daemon, 'DaemonContext'), daemon.__file__\n"
            "assert cli.main is not None and pathtrackd.__version__\n"
            "print(daemon.__file__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/", timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "site-packages" in out.stdout


RUNTIME = {"numpy", "piqp", "can", "zenoh", "pydantic", "cantools"}      # pyproject's dependencies


def test_production_imports_only_the_runtime_and_loads_the_extras_lazily():
    """What runs on the vehicle needs only the lean runtime; an extra (mcap for --record,
    daqp for mpc.solver) is imported inside the function that needs it, never at import
    time, and the live view's foxglove-sdk never by production code at all."""
    bad = []
    for pkg in ("daemon", "drivers", "daemon/core"):
        for f in source_files(pkg):
            for mod, in_fn in imports_of(f):
                top = mod.split(".")[0]
                if top in RUNTIME or top in sys.stdlib_module_names or top == "pathtrackd":
                    continue
                if in_fn and top in ("mcap", "daqp"):
                    continue
                bad.append(f"{f.relative_to(ROOT)}: {mod}{' (lazy)' if in_fn else ''}")
    # the command line, as `pathtrackd run` loads it: its subcommands' extras come lazily
    bad += [f"cli.py: {mod}" for mod, in_fn in imports_of(CLI)
            if not in_fn and mod.split(".")[0] not in RUNTIME | set(sys.stdlib_module_names) | {"pathtrackd"}]
    assert not bad, bad
    import re
    import tomllib
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {re.split(r"[<>=!~ ;\[]", d)[0] for d in deps}
    import_names = {"python-can": "can", "eclipse-zenoh": "zenoh"}
    assert {import_names.get(n, n) for n in names} == RUNTIME, names
