"""The settings of the monitor (`lfi monitor`), apart from the parts that run by them
(services/monitor/monitor.py batches by `MonitorSettings`, services/monitor/viewer.py
opens the viewer `ViewerSettings` asks for) so that the command line offers them without
loading Rerun. Each field of `MonitorServiceSettings` is one option (its docstring the
`--help` line) or, where the command line offers only part of a tree, a key of the
`--config FILE.toml`::

    settings = build(MonitorServiceSettings, given={("viewer", "mode"): "serve"})
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from common import keys
from common.bus import BusSettings
from common.roster import RosterSettings
from common.settings import flag, only

DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090


class ViewerMode(enum.StrEnum):
    """Where a live copy of the recording goes."""

    none = "none"
    """The .rrd file only."""
    spawn = "spawn"
    """A native viewer window (needs a display)."""
    connect = "connect"
    """A viewer already listening, at the viewer's URL."""
    serve = "serve"
    """A gRPC server and web viewer on 127.0.0.1, started by the monitor."""


VIEWER_MODES = tuple(mode.value for mode in ViewerMode)


@dataclass
class ViewerSettings:
    """Where a live copy of the recording goes, besides the .rrd file (which is always written)."""

    mode: ViewerMode = ViewerMode.none
    """Live viewer besides the file: none, spawn (a window; needs a display), serve (web viewer on 127.0.0.1), connect (to the viewer's URL)."""
    url: str | None = None
    """connect: the viewer's gRPC proxy, e.g. rerun+http://127.0.0.1:9876/proxy."""
    grpc_port: int = DEFAULT_GRPC_PORT
    """spawn and serve: the gRPC port of the viewer or server the monitor starts on 127.0.0.1."""
    web_port: int = DEFAULT_WEB_PORT
    """serve: the HTTP port of the web viewer on 127.0.0.1."""
    log_path: str | None = None
    """spawn and serve: where the started viewer's own output goes (default: discarded; `lfi monitor`: <runs-dir>/<run>/monitor-viewer.log)."""

    def __post_init__(self):
        if self.mode not in VIEWER_MODES:
            raise ValueError(f"viewer {self.mode!r} is not one of {VIEWER_MODES}")
        if self.mode == ViewerMode.connect and not self.url:
            raise ValueError("viewer connect needs a URL (--viewer-url), e.g. rerun+http://127.0.0.1:9876/proxy")


@dataclass
class MonitorSettings:
    """How the monitor batches and reports."""

    queue_size: int = 8192
    """Messages waiting between Zenoh's threads and the loop; past this the oldest is dropped (and counted, monitor/dropped)."""
    flush_every_s: float = 1.0
    """Write buffered per-step rows to Rerun this often, s (live viewers lag by about this). Each write is
    one chunk per entity, ~1.5 KB of file each however few rows it holds: flushing 4x as often makes
    the .rrd ~4x larger."""
    flush_rows: int = 2048
    """Also write as soon as this many state and verdict rows are buffered."""
    stats_every_s: float = 2.0
    """Log the monitor's own counters (monitor/dropped, ...) to Rerun this often."""
    report_every_s: float = 10.0
    """Write a log line with the counters this often (and whenever drops grow)."""
    history_steps: int = 2048
    """States remembered per actor to place takeover markers (a verdict names a step, not a position)."""
    verdict_wait_s: float = 2.0
    """How long a verdict may wait for its state before its scalars are written without sim_time and its marker is given up."""
    roster: RosterSettings = field(default_factory=lambda: RosterSettings(max_actors=64))
    """How many actors (with liveliness tokens) are drawn at once; each keeps ``history_steps`` states in memory."""

    def __post_init__(self):
        if self.queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {self.queue_size}")
        if self.flush_every_s <= 0 or self.stats_every_s <= 0 or self.report_every_s <= 0:
            raise ValueError("flush_every_s, stats_every_s and report_every_s must be > 0")
        if self.flush_rows < 1 or self.history_steps < 1:
            raise ValueError("flush_rows and history_steps must be >= 1")


@dataclass
class MonitorServiceSettings:
    """One monitor process."""

    run: str = "default"
    """Run name: the key space lfi/<run>; also the Rerun recording id."""
    runs_dir: str = "runs"
    """The recording goes to <runs-dir>/<run>/monitor.rrd."""
    monitor_id: str = field(default="main", metadata=flag("id"))
    """This monitor's id (its liveliness token)."""
    viewer: ViewerSettings = field(
        default_factory=ViewerSettings, metadata=only(renamed={"mode": "viewer", "url": "viewer-url", "grpc_port": "viewer-port", "web_port": "web-port"})
    )
    """The live viewer, if any."""
    monitor: MonitorSettings = field(
        default_factory=MonitorSettings, metadata=only("queue_size", "roster.max_actors", renamed={"flush_every_s": "flush-every"})
    )
    """Batching and reporting (the rest of it in a config file)."""
    bus: BusSettings = field(default_factory=BusSettings)
    """How the monitor joins the bus."""

    def __post_init__(self):
        keys.validate_name(self.run, "run")
        keys.validate_name(self.monitor_id, "monitor id")
