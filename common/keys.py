"""The Zenoh key space of a run (tabled in docs/design.md), as functions, so no service spells a key by hand.

Every key lives under ``lfi/<run>``, role before id, the most variable chunk last.
A service builds the keys it publishes or declares on with the functions below
(``actor_state(run, "car-0")``) and subscribes to whole families with the wildcard
helpers (``all_actor_states(run)``). Run names, roles and ids become single key
chunks, so every function checks them with `validate_name` and raises `KeyNameError`
for a name that would change the key's shape (a ``/``), widen a subscription (``*``,
``$``), open a selector (``?``, ``#``), not survive a log line (whitespace) or, as a
folder, leave its parent (``.``, ``..``); every command that takes a run or sweep name
checks it with this same function, in its settings or on its argument::

    session.put(keys.actor_state(run, actor_id), encode_state(...))
    sub = session.declare_subscriber(keys.all_actor_states(run), FifoChannel(256))
    role, ident = keys.parse_alive(run, str(sample.key_expr))
"""

from __future__ import annotations

import re

ROOT = "lfi"
MAX_NAME_CHARS = 128
ROLES = ("actor", "overseer", "learner", "monitor", "router")
"""Roles the services use; `metrics` and `alive` accept any valid name, these are the usual ones."""

# The codec's id rule (common/codec.py) plus a leading "@": in Zenoh 1.x a chunk that
# starts with "@" is verbatim and is matched by no wildcard, so an actor called "@x"
# would silently drop out of every `all_*` subscription.
_NAME_RE = re.compile(rf"[^/*$?#@\s\x00-\x1f\x7f][^/*$?#\s\x00-\x1f\x7f]{{0,{MAX_NAME_CHARS - 1}}}")


class KeyNameError(ValueError):
    """A run name, role or id that cannot be one chunk of a key expression."""


def validate_name(s: str, what: str = "name") -> str:
    """Return ``s`` if it is a safe key chunk: 1..128 characters, none of ``/ * $ ? #``, whitespace or control characters, not starting with ``@``.

    Nor ``.`` or ``..``: names are folders too (``runs/<run>``, a spool's ``<actor>``),
    and those two would name the folder above, or the one holding every run."""
    if type(s) is not str:
        raise KeyNameError(f"{what}: expected a string, got {type(s).__name__}")
    if s in (".", ".."):
        raise KeyNameError(f"{what} {s!r} is not a name: as a folder it is {'this one' if s == '.' else 'the one above'}")
    if not _NAME_RE.fullmatch(s):
        raise KeyNameError(f"{what} {s[:40]!r} is not 1..{MAX_NAME_CHARS} characters without / * $ ? # @-prefix, spaces or control characters")
    return s


def _root(run: str) -> str:
    return f"{ROOT}/{validate_name(run, 'run')}"


def _actor_key(run: str, actor_id: str, what: str) -> str:
    """``lfi/<run>/actor/<id>/<what>``."""
    return f"{_root(run)}/actor/{validate_name(actor_id, 'actor id')}/{what}"


def _all_actors(run: str, what: str) -> str:
    """``lfi/<run>/actor/*/<what>``: the wildcard over every actor's `what`."""
    return f"{_root(run)}/actor/*/{what}"


# -- concrete keys ----------------------------------------------------------------------


def actor_state(run: str, actor_id: str) -> str:
    """``lfi/<run>/actor/<id>/state``: the actor's per-step telemetry (to overseer and monitor)."""
    return _actor_key(run, actor_id, "state")


def actor_camera(run: str, actor_id: str) -> str:
    """``lfi/<run>/actor/<id>/camera``: a downsampled stream of the actor's camera frames (to the monitor; dropped under load)."""
    return _actor_key(run, actor_id, "camera")


def actor_road(run: str, actor_id: str) -> str:
    """``lfi/<run>/actor/<id>/road``: the static lines of the road the actor drives (put at start; a queryable answers late monitors)."""
    return _actor_key(run, actor_id, "road")


def actor_estop(run: str, actor_id: str) -> str:
    """``lfi/<run>/actor/<id>/estop``: stop that vehicle now and keep it stopped (`lfi estop`)."""
    return _actor_key(run, actor_id, "estop")


def overseer_command(run: str, actor_id: str) -> str:
    """``lfi/<run>/overseer/<id>/command``: the overseer's verdicts for actor ``<id>``."""
    return f"{_root(run)}/overseer/{validate_name(actor_id, 'actor id')}/command"


def learner_ingest(run: str, actor_id: str) -> str:
    """``lfi/<run>/learner/ingest/<id>``: actor ``<id>``'s segments go here as query payloads; the reply is the ack.

    The sender's id is in the key so that the access-control list (common/acl.py) lets
    each actor query only its own; the learner refuses a segment of another actor."""
    return f"{_root(run)}/learner/ingest/{validate_name(actor_id, 'actor id')}"


def learner_weights(run: str) -> str:
    """``lfi/<run>/learner/weights``: each new weights version is put here; a queryable returns the latest."""
    return f"{_root(run)}/learner/weights"


def learner_schedule(run: str) -> str:
    """``lfi/<run>/learner/schedule``: what the actors drive next (sync barrier); a queryable returns the latest."""
    return f"{_root(run)}/learner/schedule"


def learner_report(run: str, actor_id: str) -> str:
    """``lfi/<run>/learner/report/<id>``: actor ``<id>``'s account of a phase, as a query payload; the reply is the ack (its id in the key as for ingest)."""
    return f"{_root(run)}/learner/report/{validate_name(actor_id, 'actor id')}"


def learner_segments(run: str) -> str:
    """``lfi/<run>/learner/segments``: a summary of each segment the learner stored (to the monitor; no frames)."""
    return f"{_root(run)}/learner/segments"


def metrics(run: str, role: str, ident: str) -> str:
    """``lfi/<run>/<role>/<id>/metrics``."""
    return f"{_root(run)}/{validate_name(role, 'role')}/{validate_name(ident, 'id')}/metrics"


def alive(run: str, role: str, ident: str) -> str:
    """``lfi/<run>/alive/<role>/<id>``: the liveliness token of one process."""
    return f"{_root(run)}/alive/{validate_name(role, 'role')}/{validate_name(ident, 'id')}"


# -- wildcards --------------------------------------------------------------------------


def all_actor_states(run: str) -> str:
    """``lfi/<run>/actor/*/state``."""
    return _all_actors(run, "state")


def all_actor_cameras(run: str) -> str:
    """``lfi/<run>/actor/*/camera``."""
    return _all_actors(run, "camera")


def all_actor_roads(run: str) -> str:
    """``lfi/<run>/actor/*/road``."""
    return _all_actors(run, "road")


def all_overseer_commands(run: str) -> str:
    """``lfi/<run>/overseer/*/command``."""
    return f"{_root(run)}/overseer/*/command"


def all_learner_ingest(run: str) -> str:
    """``lfi/<run>/learner/ingest/*``: the learner's ingest queryable."""
    return f"{_root(run)}/learner/ingest/*"


def all_learner_reports(run: str) -> str:
    """``lfi/<run>/learner/report/*``: the learner's report queryable."""
    return f"{_root(run)}/learner/report/*"


def all_alive(run: str, role: str | None = None) -> str:
    """``lfi/<run>/alive/**``; with ``role``, that role's tokens only: ``lfi/<run>/alive/<role>/*``."""
    return f"{_root(run)}/alive/**" if role is None else f"{_root(run)}/alive/{validate_name(role, 'role')}/*"


def all_metrics(run: str) -> str:
    """``lfi/<run>/*/*/metrics``: every role's and id's metrics."""
    return f"{_root(run)}/*/*/metrics"


# -- parsing received keys ----------------------------------------------------------------


def parse_alive(run: str, key: str) -> tuple[str, str]:
    """``(role, id)`` of a liveliness key of this run; KeyNameError for any other key."""
    prefix = f"{_root(run)}/alive/"
    parts = key[len(prefix) :].split("/") if key.startswith(prefix) else []
    if len(parts) != 2:
        raise KeyNameError(f"{key!r} is not a liveliness key {prefix}<role>/<id>")
    return validate_name(parts[0], "role"), validate_name(parts[1], "id")


def parse_actor_state(run: str, key: str) -> str:
    """The actor id of an ``lfi/<run>/actor/<id>/state`` key; KeyNameError for any other key."""
    return parse_actor_key(run, key, "state")


def parse_learner_key(run: str, key: str, what: str) -> str:
    """The actor id of an ``lfi/<run>/learner/<what>/<id>`` key (ingest, report); KeyNameError for any other key."""
    prefix = f"{_root(run)}/learner/{what}/"
    if not key.startswith(prefix):
        raise KeyNameError(f"{key!r} is not a learner {what} key {prefix}<id>")
    return validate_name(key[len(prefix) :], "actor id")


def parse_actor_key(run: str, key: str, what: str) -> str:
    """The actor id of an ``lfi/<run>/actor/<id>/<what>`` key; KeyNameError for any other key."""
    prefix, suffix = f"{_root(run)}/actor/", f"/{what}"
    if not (key.startswith(prefix) and key.endswith(suffix)):
        raise KeyNameError(f"{key!r} is not an actor {what} key {prefix}<id>{suffix}")
    return validate_name(key[len(prefix) : -len(suffix)], "actor id")
