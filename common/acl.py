"""Who may do what on a run's bus: each role's grants over the key space, as Zenoh's `access_control` block.

This module owns the access-control list every secured router of a run enforces
(`services/router.py` loads it; `services/lab/launcher/credentials.py` writes it beside the
run's credentials). Zenoh names each user at the handshake (user/password
authentication), and its ACL decides per message, per direction and per key
expression; anything not granted here is refused (``default_permission: deny``).
A grant is written from the role's side with five verbs: `publish` (put), `subscribe`,
`serve` (a queryable and its replies), `ask` (queries and their replies) and `token` /
`watch` (liveliness); every user is told of the run's subscribers and queryables. An actor is its own user, and every
key it speaks on carries its id, so the list binds it to ``lfi/<run>/actor/<id>/**``
(its e-stop it alone may answer), its own verdicts and its own ingest and report keys::

    block = access_control("r1", ["car-0", "car-1"], upstream_cn="r1 router")
    conf.insert_json5("access_control", json.dumps(block))

A mesh router that carries actors of another host logs in as `ROUTER` and may do what
any actor and any observer may; the router it connects to is known by the common name
of its TLS certificate (``upstream_cn``), made by the run's own CA, and is trusted with
everything of the run (it enforces this same list on its side).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from common import keys

LEARNER, OVERSEER, MONITOR, ESTOP, ROUTER = "learner", "overseer", "monitor", "estop", "router"
ROLES = (LEARNER, OVERSEER, MONITOR, ESTOP, ROUTER)
"""The users of a run besides its actors (each actor logs in under its own id)."""

ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)


@dataclass(frozen=True)
class Grant:
    """Some messages, in some directions (ingress: from the user to the router; egress: to the user), on some keys."""

    messages: tuple[str, ...]
    flows: tuple[str, ...]
    keys: tuple[str, ...]


def publish(*key_exprs: str) -> list[Grant]:
    """Put on these keys."""
    return [Grant(("put",), ("ingress",), key_exprs)]


def subscribe(*key_exprs: str) -> list[Grant]:
    """Subscribe to these keys and receive their samples."""
    return [Grant(("declare_subscriber",), ("ingress",), key_exprs), Grant(("put",), ("egress",), key_exprs)]


def serve(*key_exprs: str) -> list[Grant]:
    """Declare a queryable on these keys, receive its queries and answer them."""
    return [Grant(("declare_queryable",), ("ingress",), key_exprs), Grant(("query",), ("egress",), key_exprs), Grant(("reply",), ("ingress",), key_exprs)]


def ask(*key_exprs: str) -> list[Grant]:
    """Query these keys and receive the replies."""
    return [Grant(("query",), ("ingress",), key_exprs), Grant(("reply",), ("egress",), key_exprs)]


def told_of_entities(run: str) -> list[Grant]:
    """Be told of the run's subscribers and queryables (every user): a querier's matching status needs it, and a
    declaration carries a key expression, no data. The router matches an egress declaration against the grant's keys
    whole (the learner's ``ingest/*`` is not inside an actor's ``ingest/<id>``), hence the run's whole key space."""
    return [Grant(("declare_subscriber", "declare_queryable"), ("egress",), (_wild(run, "**"),))]


def token(*key_exprs: str) -> list[Grant]:
    """Declare a liveliness token on these keys."""
    return [Grant(("liveliness_token",), ("ingress",), key_exprs)]


def watch(*key_exprs: str) -> list[Grant]:
    """Follow the liveliness tokens under these keys (a subscriber with history, or a liveliness query)."""
    return [
        Grant(("declare_liveliness_subscriber", "liveliness_query"), ("ingress",), key_exprs),
        Grant(("liveliness_token", "reply"), ("egress",), key_exprs),
    ]


def _wild(run: str, *chunks: str) -> str:
    """A key expression of the run with wildcard chunks (`keys` builds concrete keys only)."""
    return "/".join((keys.ROOT, keys.validate_name(run, "run"), *chunks))


def observer_grants(run: str) -> list[Grant]:
    """See everything of the run, ask for the latest road and schedule, follow liveliness (the monitor; `lfi up` follows a run with these)."""
    return [
        *subscribe(_wild(run, "**")),
        *ask(keys.all_actor_roads(run), keys.learner_schedule(run)),
        *watch(keys.all_alive(run)),
    ]


def actor_grants(run: str, actor_id: str) -> list[Grant]:
    """One actor: its own telemetry, road, token, ingest and report keys; its own verdicts and e-stop (put, or a query
    it acknowledges); the learner's weights and schedule; the overseers' tokens (a watchdog brakes when the last goes)."""
    a = keys.validate_name(actor_id, "actor id") if actor_id != "*" else actor_id
    own = _wild(run, "actor", a)
    return [
        *publish(f"{own}/state", f"{own}/camera", f"{own}/road", f"{own}/metrics"),
        *serve(f"{own}/road", f"{own}/estop"),
        *subscribe(_wild(run, "overseer", a, "command"), f"{own}/estop", keys.learner_weights(run), keys.learner_schedule(run)),
        *ask(keys.learner_weights(run), keys.learner_schedule(run), _wild(run, "learner", "ingest", a), _wild(run, "learner", "report", a)),
        *token(_wild(run, "alive", "actor", a)),
        *watch(keys.all_alive(run, "overseer")),
    ]


def role_grants(run: str, role: str) -> list[Grant]:
    """What each role of `ROLES` may do (an actor's are `actor_grants`)."""
    if role == LEARNER:
        learner_keys = (keys.learner_weights(run), keys.learner_schedule(run))
        return [
            *publish(*learner_keys, keys.learner_segments(run), keys.metrics(run, "learner", "main")),
            *serve(*learner_keys, keys.all_learner_ingest(run), keys.all_learner_reports(run)),
            *token(keys.alive(run, "learner", "main")),
            *watch(keys.all_alive(run)),
        ]
    if role == OVERSEER:
        return [
            *subscribe(keys.all_actor_states(run)),
            *publish(keys.all_overseer_commands(run), _wild(run, "overseer", "*", "metrics")),
            *token(_wild(run, "alive", "overseer", "*")),
            *watch(keys.all_alive(run)),
        ]
    if role == MONITOR:
        return [*observer_grants(run), *publish(_wild(run, "monitor", "*", "metrics")), *token(_wild(run, "alive", "monitor", "*"))]
    if role == ESTOP:  # asks (the actor acknowledges once braked), or puts; sees which actors are there
        estops = _wild(run, "actor", "*", "estop")
        return [*ask(estops), *publish(estops), *watch(keys.all_alive(run, "actor"))]
    if role == ROUTER:
        return [*actor_grants(run, "*"), *observer_grants(run), *token(_wild(run, "alive", "monitor", "*"))]
    raise ValueError(f"unknown role {role!r}; the roles are {', '.join(ROLES)} (actors are granted by id)")


def access_control(run: str, actors: list[str] | tuple[str, ...], *, upstream_cn: str | None = None) -> dict[str, Any]:
    """The `access_control` block of a secured router of ``run``: each role, each of ``actors``, and the upstream router by its certificate."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def add(name: str, subject: dict[str, Any], grants: list[Grant]) -> None:
        grants = [*told_of_entities(run), *grants]
        ids = [f"{name}/{i}" for i in range(len(grants))]
        rules.extend(
            {"id": rid, "messages": list(g.messages), "flows": list(g.flows), "permission": "allow", "key_exprs": list(g.keys)} for rid, g in zip(ids, grants)
        )
        subjects.append({"id": name, **subject})
        policies.append({"id": name, "rules": ids, "subjects": [name]})

    for role in ROLES:
        add(role, {"usernames": [role]}, role_grants(run, role))
    for actor_id in actors:
        check_actor_user(actor_id)
        add(f"actor/{actor_id}", {"usernames": [actor_id]}, actor_grants(run, actor_id))
    if upstream_cn is not None:
        add("upstream", {"cert_common_names": [upstream_cn]}, [Grant(ALL_MESSAGES, ("ingress", "egress"), (_wild(run, "**"),))])
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def check_actor_user(actor_id: str) -> str:
    """An actor id that can be a user of its own: a valid key chunk, not a role's name, no ``:`` (the dictionary's separator)."""
    keys.validate_name(actor_id, "actor id")
    if actor_id in ROLES or ":" in actor_id:
        raise ValueError(f"actor id {actor_id!r} cannot be a user of its own: it is a role's name or holds ':'")
    return actor_id
