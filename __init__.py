"""pathtrackd: mass-estimation-based MPC path tracking for light commercial vehicles.

The repository's root is this package; its folders are the subpackages:
``pathtrackd.daemon`` (the loop and the pure control core, ``daemon/core``),
``pathtrackd.drivers`` (CAN, Zenoh, state file: the controller's I/O),
``pathtrackd.sim`` (plant, sensors, scenarios, the virtual vehicle, the planner stand-in,
the demo), ``pathtrackd.tools`` (replay, the live view, the analysis, the reports),
``pathtrackd.bench`` and ``pathtrackd.config`` (shipped vehicle files, DBC); the command
line is ``pathtrackd.cli``, the one module above them all.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("pathtrackd")
except PackageNotFoundError:        # run from a source tree that was never installed
    __version__ = "0+unknown"
