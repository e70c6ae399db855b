"""Process plumbing shared by the service commands: a stop event that SIGINT and SIGTERM set, and the
exit status of a service that gave up (which a supervisor does not restart)."""

from __future__ import annotations

import logging
import signal
import threading

log = logging.getLogger(__name__)

EXIT_GAVE_UP = 3
"""A service that gave up waiting for the others (the learner's barrier, with no report phase after phase):
restarting it would not help, so `lfi up` ends the run instead."""


def stop_on_signals() -> threading.Event:
    """An event set by the first SIGINT or SIGTERM; a second one exits at once."""
    stop = threading.Event()

    def handler(signum, _frame):
        if stop.is_set():
            raise SystemExit(128 + signum)
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop
