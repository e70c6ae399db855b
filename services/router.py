"""The Zenoh router of one machine: every local service connects to it, and routers mesh across hosts.

`run_router` opens a Python Zenoh session in router mode (it routes
like the ``zenohd`` binary, minus its plugins) with ``deploy/zenoh/router.json5``,
logs where it listens, and serves until SIGINT/SIGTERM or until its ``stop_event``
is set; `router_command` is the ``lfi router`` command. Where ``zenohd`` (same
version) is installed it can replace this process with the same file:
``zenohd -c deploy/zenoh/router.json5``. To span hosts, see the comments in that file.

Secured (the default: `secure_config` with the run's secrets folder, common/credentials.py),
it admits only the run's users (user/password authentication against the folder's
dictionary), enforces the folder's access-control list (common/acl.py), listens on
``tls/`` endpoints with the run's router certificate and checks the routers it connects
to against the run's CA. It refuses a plain (tcp, udp, ...) endpoint off this host: every
link that leaves the machine is TLS. ``--insecure`` runs without any of it, and says so::

    lfi router --secrets runs/r1/secrets                                    # tcp/127.0.0.1:7447
    lfi router --secrets runs/r1/secrets --listen tcp/127.0.0.1:7447 --listen tls/0.0.0.0:7448
    lfi router --secrets bundle/ --connect tls/learner.lan:7448              # another host's
    lfi router --insecure                                                   # no security at all
    run_router(["tcp/127.0.0.1:0"], stop_event=stop, secrets=None)          # in a thread, from a test
"""

from __future__ import annotations

import ipaddress
import json
import logging
import signal
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common import bus
from common.acl import ROUTER
from common.credentials import Credentials, CredentialsError, Secrets, apply_credentials
from common.options import settings_command

log = logging.getLogger(__name__)

DEFAULT_CONFIG = str(Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "router.json5")
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def run_router(
    listen: list[str] | None = None,
    config_file: str | None = DEFAULT_CONFIG,
    stop_event: threading.Event | None = None,
    *,
    ready: threading.Event | None = None,
    connect: list[str] | None = None,
    secrets: Path | None,
) -> None:
    """Serve as this machine's Zenoh router until SIGINT/SIGTERM or ``stop_event``; close cleanly.

    ``listen`` overrides the config file's endpoints (without a file the default is
    tcp/127.0.0.1:7447). ``secrets``: the run's secrets folder (`secure_config`), or
    None for a router with no security at all (tests; ``lfi router --insecure``).
    ``ready`` is set once the router listens, for whoever starts
    clients next. Signal handlers are installed only when called from the main
    thread (Python allows no other); from another thread, stop it with ``stop_event``.
    """
    stop = stop_event or threading.Event()
    listen = list(listen or ([] if config_file else [DEFAULT_LISTEN]))
    conf = bus.zenoh_config(bus.ZenohOptions(mode="router", connect=list(connect or []), listen=listen, config_file=config_file))
    if secrets is not None:
        secure_config(conf, Secrets(Path(secrets)))
    endpoints = conf.get_json("listen/endpoints")
    peers = conf.get_json("connect/endpoints")

    previous = {}
    if threading.current_thread() is threading.main_thread():

        def on_signal(signum, frame):
            log.info("router: %s, stopping", signal.Signals(signum).name)
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        with bus.open_session(conf) as session:
            log.info("router %s listening on %s%s", session.zid(), endpoints, f", meshing with {peers}" if peers else "")
            if ready is not None:
                ready.set()
            # A timed wait rather than a bare wait(): signal handlers run only between
            # bytecodes of the main thread, and Event.wait() without a timeout delays them.
            while not stop.wait(0.5):
                pass
        log.info("router closed")
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def secure_config(conf: zenoh.Config, secrets: Secrets) -> None:
    """Make ``conf`` a secured router of the folder's run (see the module docstring); `CredentialsError` for what cannot be secured."""
    secrets.check()
    block = json.loads(secrets.acl.read_text())["access_control"]
    conf.insert_json5("access_control", json.dumps(block))
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(secrets.dictionary.resolve())))
    if secrets.credentials_file(ROUTER).exists():  # how this router logs in to the ones it connects to
        apply_credentials(conf, Credentials.load(secrets.credentials_file(ROUTER)))
    tls = json.loads(conf.get_json("transport/link/tls"))
    tls.update(root_ca_certificate=str(secrets.ca_cert.resolve()), root_ca_certificate_base64=None, verify_name_on_connect=True)
    listen, connect = _endpoints(conf, "listen"), _endpoints(conf, "connect")
    if any(e.startswith("tls/") for e in listen):
        if not secrets.router_cert.exists():
            raise CredentialsError(f"{secrets.root} has no router certificate for the tls/ endpoint: listen on TLS on the learner's host")
        tls.update(listen_certificate=str(secrets.router_cert.resolve()), listen_private_key=str(secrets.router_key.resolve()))
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    plain = [e for e in listen + connect if not e.startswith("tls/") and not _loopback(e)]
    if plain:
        raise CredentialsError(f"{', '.join(plain)} would carry the bus in clear off this host: use tls/ endpoints (or --insecure)")


def _endpoints(conf: zenoh.Config, what: str) -> list[str]:
    """The config's listen or connect endpoints (a list, or one list per mode), without their #/? metadata."""
    value = json.loads(conf.get_json(f"{what}/endpoints")) or []
    flat = [e for v in value.values() for e in v] if isinstance(value, dict) else list(value)
    return [str(e).split("#")[0].split("?")[0] for e in flat]


def _loopback(endpoint: str) -> bool:
    """Whether a ``proto/host:port`` endpoint stays on this machine (unix sockets and pipes do)."""
    proto, _, address = endpoint.partition("/")
    if proto in ("unixsock-stream", "unixpipe", "vsock"):
        return proto != "vsock"
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


INSECURE_BANNER = """
!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!
!!! INSECURE: no authentication, no access control, no encryption on this bus.
!!! Anyone who reaches {endpoints} can steer the vehicles,
!!! forge weights, segments and reports, and stop the run.
!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!
"""


def warn_insecure(what: str) -> None:
    """The loud line of an --insecure run, on stderr (a log line can scroll away unseen)."""
    print(INSECURE_BANNER.format(endpoints=what), file=sys.stderr, flush=True)


@dataclass
class RouterSettings:
    """This machine's Zenoh router (`lfi router`): each field one option, and a key of its `--config FILE.toml`."""

    listen: list[str] = field(default_factory=list)
    """Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable); none given: the config file's (tcp/127.0.0.1:7447)."""
    zenoh_config: str = DEFAULT_CONFIG
    """Zenoh JSON5 config file of the router (mesh endpoints, lease, security)."""
    connect: list[str] = field(default_factory=list)
    """Another host's router to mesh with, e.g. tls/10.0.0.2:7448 (repeatable)."""
    secrets: str | None = None
    """The run's secrets folder (lfi credentials makes it; lfi up its own), or the bundle handed to this host: users, access-control list, CA, certificate."""
    insecure: bool = False
    """No authentication, no access control, no encryption: anyone who reaches the router can steer the run. Only for tests on a machine of your own."""


@settings_command(RouterSettings)
def router_command(settings: RouterSettings) -> None:
    """Run this machine's Zenoh router until Ctrl-C; every local service connects to it."""
    import typer

    from common.logs import setup_logging

    if (settings.secrets is None) == (not settings.insecure):
        typer.echo("error: give the run's secrets (--secrets DIR, made by `lfi credentials --run RUN`) or, knowingly, --insecure", err=True)
        raise typer.Exit(2)
    setup_logging("router")
    if settings.insecure:
        warn_insecure(", ".join(settings.listen) or DEFAULT_LISTEN)
    try:
        run_router(
            listen=settings.listen, config_file=settings.zenoh_config, connect=settings.connect, secrets=Path(settings.secrets) if settings.secrets else None
        )
    except CredentialsError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
