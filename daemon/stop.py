"""The stop request of ``pathtrackd run``: SIGTERM, SIGINT and SIGHUP from the process's first
moment, so a stop during start-up (imports, the warm-up's measurement, opening the bus and
the session: seconds on a loaded machine) is a clean exit 0 with nothing sent, never the
signal's default death. There is no reload: SIGHUP (a closed terminal, a stray ``kill -HUP``)
stops like SIGTERM."""

from __future__ import annotations

import signal

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


class StopRequest:
    """``requested`` once a stop signal came; ``then`` (set by the loop) runs on each one."""

    def __init__(self):
        self.requested = False
        self.signum: int | None = None
        self.then = None

    def install(self) -> StopRequest:
        for sig in STOP_SIGNALS:
            signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame) -> None:
        self.requested, self.signum = True, signum
        if self.then is not None:
            self.then()
