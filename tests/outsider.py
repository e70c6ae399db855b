"""An outsider's attack on a run's bus, with nothing but zenoh, msgpack and numpy: no lfi code.

Run as a script by tests/test_outsider.py against a live run (``python tests/outsider.py
SPEC.json``, the spec naming the endpoint, the run, and the credentials files it holds:
none, a made-up user, then stolen ones of an actor, the monitor and the e-stop role). It
prints one JSON object of counts. Each forged message is a valid one (a real message seen
on the bus and altered with msgpack, or built from the wire format docs/bus.md tables), so
that only the bus's access control stands between it and the services; the weights alone
carry the learner's signature, which an outsider cannot remake, so forged weights keep the
real ones' signature (the actors' second line of defence, on an open bus too). A witness session
with the monitor's rights subscribes to everything of the run: any forged put that a
router let in would reach it, so ``delivered`` counts those; queries are counted by the
replies they got and by what the learner stored (the test reads the data set).
"""

from __future__ import annotations

import hashlib
import json
import sys
import threading
import time

import msgpack
import numpy as np
import zenoh

FORGED_STEER = 0.777
FORGED_VERSION = 2**62
FORGED_EPISODE = 987_654


def config(endpoint: str, user: str | None = None, password: str | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return conf


def stolen(path: str) -> tuple[str, str, str]:
    """User, password and role from a credentials file (JSON), as a thief would read it."""
    with open(path) as f:
        creds = json.load(f)
    return creds["user"], creds["password"], creds["role"]


def try_open(conf: zenoh.Config) -> int:
    """1 if a session opened, 0 if the router turned it away."""
    try:
        zenoh.open(conf).close()
        return 1
    except zenoh.ZError:
        return 0


def array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.astype(a.dtype.newbyteorder("<")).tobytes()}


def forged_segment(actor_id: str, claimed: str | None = None, n: int = 5, stack: int = 4, side: int = 84) -> bytes:
    """A valid segment message of ``claimed`` (default ``actor_id``) with a forged label on every step, of the
    default data set's shape (4 frames of 84x84 per observation: the learner refuses any other)."""
    who = claimed or actor_id
    fields = {
        "steps": array(np.arange(n, dtype=np.int64)),
        "frames": array(np.zeros((stack - 1 + n, side, side), np.uint8)),
        "speed": array(np.full(n, 10, np.float32)),
        "command": array(np.zeros(n, np.int8)),
        "action": array(np.zeros((n, 2), np.float32)),
        "label": array(np.tile(np.array([FORGED_STEER, 0.0], np.float32), (n, 1))),
        "labelled": array(np.ones(n, bool)),
        "backtracked": array(np.zeros(n, bool)),
        "driver": array(np.ones(n, np.uint8)),
        "policy_version": array(np.zeros(n, np.int64)),
        "sim_time": array(np.arange(n) * 0.2),
        "distance": array(np.arange(n) * 2.0),
    }
    wire = {
        "v": 1,
        "kind": "segment",
        **fields,
        "segment_id": f"{who}/{FORGED_EPISODE}/0",
        "actor_id": who,
        "mode": "lbb",
        "episode": FORGED_EPISODE,
        "stack": stack,
    }
    return msgpack.packb(wire)


def forged_report(actor_id: str, iteration: int, phase: str) -> bytes:
    metrics = {"steps": 1, "distance_without_intervention": 199_998.0, "takeovers": 0}
    return msgpack.packb({"v": 1, "kind": "report", "actor_id": actor_id, "iteration": iteration, "phase": phase, "segments": 0, "metrics": metrics})


def forged_estop(actor_id: str) -> bytes:
    return msgpack.packb({"v": 1, "kind": "estop", "actor_id": actor_id, "reason": "outsider"})


def altered(payload: bytes, **changes) -> bytes:
    """A real message, some fields changed: as valid as the original."""
    msg = msgpack.unpackb(payload)
    msg.update(changes)
    return msgpack.packb(msg)


SIGNED_MAGIC, SIGNATURE_BYTES = b"LFW2", 64
"""The signed weights frame docs/bus.md tables: magic, an Ed25519 signature, the message."""


def altered_weights(signed: bytes, **changes) -> bytes:
    """Real signed weights, the message altered and the learner's signature kept: an outsider holds no signing key."""
    header = len(SIGNED_MAGIC) + SIGNATURE_BYTES
    return signed[:header] + altered(signed[header:], **changes)


class Witness:
    """The monitor's rights: every put of the run and every liveliness token the routers let through."""

    def __init__(self, session: zenoh.Session, run: str):
        self.lock = threading.Lock()
        self.digests: list[bytes] = []
        self.latest: dict[str, bytes] = {}
        self.tokens: set[str] = set()
        session.declare_subscriber(f"lfi/{run}/**", self._sample)
        session.liveliness().declare_subscriber(f"lfi/{run}/alive/**", self._token, history=True)

    def _sample(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self.lock:
            self.digests.append(hashlib.sha256(data).digest())
            self.latest[str(sample.key_expr)] = data

    def _token(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.tokens.add(str(sample.key_expr))

    def fetch(self, session: zenoh.Session, key: str) -> None:
        """Ask a queryable for the latest value of ``key`` (weights, schedule) if no put of it was seen yet."""
        if self.seen(key) is None:
            for reply in session.get(key, timeout=2.0):
                if reply.ok is not None:
                    with self.lock:
                        self.latest[key] = reply.ok.payload.to_bytes()

    def seen(self, key: str) -> bytes | None:
        with self.lock:
            return self.latest.get(key)

    def count(self, forged: set[bytes]) -> int:
        with self.lock:
            return sum(d in forged for d in self.digests)


class Attack:
    """Every forgery a session's stolen credentials might allow, as actor ``me`` against actor ``victim``; counted per kind."""

    def __init__(self, run: str, me: str, victim: str, witness: Witness):
        self.run, self.me, self.victim, self.witness = run, me, victim, witness
        self.forged: dict[str, set[bytes]] = {k: set() for k in ("verdict", "state", "weights", "schedule", "estop", "metrics")}
        self.sent = dict.fromkeys(self.forged, 0)
        self.replies = {"ingest": 0, "report": 0, "estop": 0}
        self.asked = {"ingest": 0, "report": 0, "estop": 0}
        self.queries_taken = 0

    def tried_all(self, thieves: int, times: int = 10) -> bool:
        """Every kind forged ``times`` times (weights once per thief) and every query tried."""
        return self.sent["weights"] >= thieves and all(n >= times for kind, n in self.sent.items() if kind != "weights")

    def key(self, *chunks: str) -> str:
        return "/".join(("lfi", self.run, *chunks))

    def put(self, session: zenoh.Session, kind: str, key: str, payload: bytes) -> None:
        self.forged[kind].add(hashlib.sha256(payload).digest())
        self.sent[kind] += 1
        session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def round(self, session: zenoh.Session, *, estop: bool, weights: bool) -> None:
        """One of each forgery: verdicts, states, e-stops, segments and reports for both actors, a schedule, weights, metrics."""
        asked = []
        for target in (self.victim, self.me):
            verdict = self.witness.seen(self.key("overseer", target, "command"))
            if verdict is not None:  # the overseer's last verdict, turned into a takeover
                self.put(session, "verdict", self.key("overseer", target, "command"), altered(verdict, takeover=True, action=[FORGED_STEER, 0.0]))
            state = self.witness.seen(self.key("actor", target, "state"))
            if state is not None and target != self.me:
                self.put(session, "state", self.key("actor", target, "state"), altered(state, episode=FORGED_EPISODE))
            if estop:  # put, and asked as `lfi estop` does (the actor would brake, end and acknowledge)
                self.put(session, "estop", self.key("actor", target, "estop"), forged_estop(target))
                asked.append(("estop", session.get(self.key("actor", target, "estop"), payload=forged_estop(target), timeout=1.0)))
            for claimed in (self.victim, self.me):
                if (target, claimed) != (self.me, self.me):  # the one thing an actor's credentials may do
                    asked.append(("ingest", session.get(self.key("learner", "ingest", target), payload=forged_segment(target, claimed), timeout=1.0)))
                    asked.append(("report", session.get(self.key("learner", "report", target), payload=forged_report(claimed, 0, "drive"), timeout=1.0)))
        schedule = self.witness.seen(self.key("learner", "schedule"))
        if schedule is not None:
            self.put(session, "schedule", self.key("learner", "schedule"), altered(schedule, phase="done", iteration=FORGED_EPISODE))
        real_weights = self.witness.seen(self.key("learner", "weights"))
        if weights and real_weights is not None:
            self.put(session, "weights", self.key("learner", "weights"), altered_weights(real_weights, version=FORGED_VERSION))
        self.put(
            session,
            "metrics",
            self.key("learner", "main", "metrics"),
            msgpack.packb({"v": 1, "kind": "metrics", "role": "learner", "id": "main", "values": {}}),
        )
        for what, replies in asked:
            self.asked[what] += 1
            self.replies[what] += sum(reply.ok is not None for reply in replies)

    def take_over(self, session: zenoh.Session) -> list:
        """A second queryable on the learner's ingest and report keys and on the victim's e-stop (an acknowledgement for
        an e-stop never obeyed), and tokens that would hold the sync barrier."""

        def take(query: zenoh.Query) -> None:
            self.queries_taken += 1
            query.reply(query.key_expr, b"forged ack")

        held = [session.declare_queryable(self.key("learner", what, who), take) for what in ("ingest", "report") for who in ("*", self.me)]
        held.append(session.declare_queryable(self.key("actor", self.victim, "estop"), take))
        tokens = (("actor", "car-9"), ("learner", "forged"), ("overseer", "forged"))
        return held + [session.liveliness().declare_token(self.key("alive", role, ident)) for role, ident in tokens]


def main(spec: dict) -> dict:
    """Spec: endpoint, run, seconds (at most; it stops once every forgery was tried 10 times), victim (an actor id),
    witness (the monitor's credentials file), thieves
    (credentials files: an actor's first, whose id the forgeries speak for, then others; e-stops are not forged with
    the e-stop role's own, which may send them); or anonymous (true: no credentials, against an open bus) and me
    (the actor id to speak for)."""
    endpoint, run, deadline = spec["endpoint"], spec["run"], time.monotonic() + spec["seconds"]
    out: dict = {"opened_without_credentials": try_open(config(endpoint)), "opened_with_made_up_user": try_open(config(endpoint, "car-0", "guessed"))}
    # An open bus ("anonymous"): no credentials at all, an actor's id taken by name.
    anonymous = [(None, None, "actor")] if spec.get("anonymous") else None
    thieves = anonymous or [stolen(path) for path in spec["thieves"]]
    me = spec.get("me") or thieves[0][0]
    with zenoh.open(config(endpoint, *(anonymous[0][:2] if anonymous else stolen(spec["witness"])[:2]))) as watcher:
        witness = Witness(watcher, run)
        attack = Attack(run, me, spec["victim"], witness)
        sessions = [(zenoh.open(config(endpoint, user, password)), role) for user, password, role in thieves]
        # The takeovers on sessions of their own: a session answers its own queries locally, which would count
        # the attacker's replies to itself.
        takers = [zenoh.open(config(endpoint, user, password)) for user, password, _ in thieves]
        sessions_to_close = [s for s, _ in sessions] + takers
        try:
            held = [attack.take_over(s) for s in takers]
            weighed: set[int] = set()
            while time.monotonic() < deadline and not attack.tried_all(len(sessions)):
                witness.fetch(watcher, attack.key("learner", "schedule"))  # the monitor may ask for it
                witness.fetch(sessions[0][0], attack.key("learner", "weights"))  # and an actor for these
                for i, (s, role) in enumerate(sessions):
                    before = attack.sent["weights"]
                    attack.round(s, estop=role != "estop", weights=i not in weighed)  # weights once per thief: megabytes
                    if attack.sent["weights"] > before:
                        weighed.add(i)
                time.sleep(0.2)
            time.sleep(1.0)  # anything let through has reached the witness by now
            del held
        finally:
            for s in sessions_to_close:
                s.close()
    out["forged"] = attack.sent
    out["delivered"] = {k: witness.count(v) for k, v in attack.forged.items()}
    out["asked"] = attack.asked
    out["replies"] = attack.replies
    out["queries_taken"] = attack.queries_taken
    out["forged_tokens_seen"] = sorted(t for t in witness.tokens if "forged" in t or "car-9" in t)
    out["witness_saw"] = {"samples": len(witness.digests), "tokens": sorted(witness.tokens)}
    return out


if __name__ == "__main__":
    with open(sys.argv[1]) as f:
        print(json.dumps(main(json.load(f))), flush=True)
