"""Logging set-up shared by every command: one line per event, tagged with role and id."""

from __future__ import annotations

import logging
import sys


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
