"""Logging set-up shared by every command: one line per event, tagged with role and id;
`Throttled` for events a stranger can repeat at will (refused messages), at most one line
per kind of event every few seconds."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable


def setup_logging(role: str, ident: str = "", level: str = "INFO", path: str | None = None) -> None:
    tag = f"{role}/{ident}" if ident else role
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if path:
        handlers.append(logging.FileHandler(path))
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s %(levelname)s [{tag}] %(name)s: %(message)s",
        handlers=handlers,
        force=True,
    )


class Throttled:
    """A logger that writes a line for a key at most every ``every_s`` seconds, saying how many were held back since.

    ``throttled.log(logging.WARNING, "quota", "refused a segment: %s", why)``: a flood of
    refusals costs a line per key and period, and none goes uncounted."""

    def __init__(self, logger: logging.Logger, every_s: float = 10.0, clock: Callable[[], float] = time.monotonic):
        self.logger, self.every_s, self.clock = logger, every_s, clock
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def log(self, level: int, key: str, message: str, *args) -> bool:
        """Log ``message % args`` unless ``key`` was logged less than ``every_s`` ago; True if it was written."""
        now = self.clock()
        if now - self._last.get(key, -float("inf")) < self.every_s:
            self._held[key] = self._held.get(key, 0) + 1
            return False
        held = self._held.pop(key, 0)
        suffix = f" ({held} more like it in the last {now - self._last[key]:.0f} s)" if held else ""
        self._last[key] = now
        self.logger.log(level, message + suffix, *args)
        return True
