"""The actor's weight subscriber (Acme's variable client): the learner's newest signed weights, checked, swapped in between steps.

`WeightSubscriber` keeps the newest payload that arrived on ``learner/weights`` (a ring
of one: only the newest matters) and asks the learner's queryable for the latest at
start. Its own thread opens each newest arrival off the actor's loop: checks the
signature over every byte, decodes the message (views of the received bytes, no
copy) and, given the ``policy`` it feeds, checks the tensors and runs them on the probe
inputs in the policy's spare network (`LearnedPolicy.try_out`), and leaves the result,
or why it was refused, pending. The actor's loop calls `update(policy)` between steps,
never inside one, which takes what is pending (all that is left on the loop is a copy of
the checked values into the model, about a millisecond for 6.5 MB) and refuses it,
in this order:

1. not signed by the run's key (`common.signing`): forged, unsigned, or changed by as
   much as one bit; checked before a byte of it is decoded;
2. not a valid weights message (`common.codec`), or one for another policy kind or
   architecture (its fingerprint);
3. a version more than ``max_version_jump`` ahead of the one driving, unless the
   learner confirms it: the next version heard lies beyond the refused one and within
   the jump of it (a learner that really is far ahead keeps counting; a stray huge
   version, the 2⁶² that once masked every later version, is not followed by its successor);
4. tensors that do not fit the model or are out of range, or outputs on the probe
   inputs that are not finite (`LearnedPolicy.update`, which copies the tensors into
   the model's parameters in place).

A version no newer than the one driving, or than one refused before, is ignored
without a word (the learner re-announces its latest). Each refusal is counted by its
reason in `refusals`, logged (once per reason every `LOG_EVERY_S`, with the count
since), and reported to `on_refused` (`Vehicle.fault`: a real truck brakes); the policy
drives on with the version it had. The public key is read from ``key_path`` when the
first weights arrive and held from then on, so an actor may start before the learner
has made the run's key::

    sub = WeightSubscriber(session, run, "subgoal", key_path=public_key_path(run_dir), policy=policy)
    sub.fetch_latest()
    while driving:
        sub.update(policy)         # between steps
        ...
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import Counter
from pathlib import Path
from typing import NamedTuple, cast

import zenoh

from common import keys
from common.codec import CodecError, WeightsMessage, decode_weights
from common.logs import Throttled
from common.signing import SignatureError, SigningKeyError, WeightsVerifier
from common.weights import WeightsError
from services.actor.policies import LearnedPolicy, TriedWeights

log = logging.getLogger(__name__)

DEFAULT_MAX_VERSION_JUMP = 100
"""The default of `ActorServiceSettings.max_version_jump`, which says why."""
LOG_EVERY_S = 10.0
"""A refusal of the same reason is logged at most this often (a flood of forged weights is one line, with its count)."""


class Refused(NamedTuple):
    """Weights the opener thread refused: the reason `refusals` counts them under, and why."""

    reason: str
    why: str


class Opened(NamedTuple):
    """Weights the opener thread verified and decoded, and what trying them on the policy's spare network gave (None:
    not tried there, the loop tries them)."""

    message: WeightsMessage
    tried: TriedWeights | WeightsError | None


class WeightSubscriber:
    """See the module docstring."""

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        policy_kind: str,
        *,
        key_path: str | os.PathLike,
        max_version_jump: int = DEFAULT_MAX_VERSION_JUMP,
        policy: LearnedPolicy | None = None,
    ):
        if max_version_jump < 1:
            raise ValueError(f"max_version_jump must be at least 1, got {max_version_jump}")
        self.session, self.run, self.key, self.policy_kind = session, run, keys.learner_weights(run), policy_kind
        self.key_path, self.max_version_jump = Path(key_path), max_version_jump
        self._verifier: WeightsVerifier | None = None
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._arrival: zenoh.ZBytes | None = None
        """The newest payload heard, not yet opened."""
        self.policy = policy
        """The policy whose spare network the opener tries weights on (None: `update` tries them on the loop)."""
        self._pending: Opened | Refused | None = None
        """The newest weights opened (signature checked, decoded, tried), or why they were refused: what `update` takes."""
        self.open_cpu_s = 0.0
        """CPU seconds spent opening payloads (copy out of Zenoh, signature, decode, tensor checks and probe), any thread."""
        self.update_cpu_s = 0.0
        """CPU seconds `update` spent on the loop taking weights."""
        self.opened = 0
        """Payloads opened."""
        self._closed = False
        self.unconfirmed: int | None = None
        """The version last refused as a jump, until a version is taken: what a confirming successor must lie beyond."""
        self.refused = 0
        """Payloads refused, whatever the reason."""
        self.refusals: Counter[str] = Counter()
        """Payloads refused by reason: signature, message, policy, fingerprint, jump, tensors."""
        self._log = Throttled(log, LOG_EVERY_S)
        self.on_refused = None
        """Called with the reason when weights are refused (`Vehicle.fault`: a real truck brakes)."""
        self._opener = threading.Thread(target=self._open_arrivals, name="weights-opener", daemon=True)
        self._opener.start()
        self._subscriber = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._arrived:  # only the newest matters: a ring of one
            self._arrival = sample.payload
            self._arrived.notify()

    def _open_arrivals(self) -> None:
        """The opener thread: open the newest arrival, leave it pending, wait for the next."""
        while True:
            with self._arrived:
                self._arrived.wait_for(lambda: self._arrival is not None or self._closed)
                payload, self._arrival = self._arrival, None
                if self._closed or payload is None:
                    return
            opened = self._open(payload)
            with self._lock:
                self._pending = opened

    def _open(self, payload: zenoh.ZBytes) -> Opened | Refused:
        """The weights message in a signed payload, tried on the policy's spare network, or why it is refused (the
        signature first, before a byte is decoded)."""
        start = time.thread_time()
        try:
            return self._open_bytes(payload.to_bytes())
        finally:
            self.open_cpu_s += time.thread_time() - start
            self.opened += 1

    def _open_bytes(self, data: bytes) -> Opened | Refused:
        try:
            msg = decode_weights(cast(bytes, self._verified(data)))  # the codec's decoders take any bytes-like view
        except (SignatureError, SigningKeyError) as e:
            return Refused("signature", str(e))
        except CodecError as e:
            return Refused("message", str(e))
        return Opened(msg, self._try(msg))

    def _try(self, msg: WeightsMessage) -> TriedWeights | WeightsError | None:
        """``msg``'s tensors checked and probed on the policy's spare network, if they are for its kind and architecture."""
        policy = self.policy
        if policy is None or msg.policy != self.policy_kind or msg.fingerprint != policy.fingerprint:
            return None  # refused whole by `update`, or tried there
        try:
            return policy.try_out(msg.payload)
        except WeightsError as e:
            return e

    def fetch_latest(self, timeout: float = 2.0) -> bool:
        """Ask the learner for the current weights (late joiners); True if a signed answer came.

        Every reply is verified here, so a stranger's queryable answering junk on the
        same key cannot displace the learner's answer."""
        got = False
        for reply in self.session.get(self.key, timeout=timeout):
            if reply.ok is None:
                continue
            opened = self._open(reply.ok.payload)
            if isinstance(opened, Refused) and opened.reason == "signature":
                self._refuse("signature", opened.why, None)
                continue
            with self._lock:
                self._pending = opened
            got = True
        return got

    def update(self, policy: LearnedPolicy) -> bool:
        """Load the pending weights if they pass every check and are newer; True if the policy changed."""
        with self._lock:
            opened, self._pending = self._pending, None
        if opened is None:
            return False
        start = time.thread_time()
        try:
            return self._take(opened, policy)
        finally:
            self.update_cpu_s += time.thread_time() - start

    def _take(self, opened: Opened | Refused, policy: LearnedPolicy) -> bool:
        if isinstance(opened, Refused):
            return self._refuse(opened.reason, opened.why, policy)
        msg = opened.message
        if msg.policy != self.policy_kind:
            return self._refuse("policy", f"weights are for a {msg.policy} policy, this actor drives {self.policy_kind}", policy)
        if msg.fingerprint != policy.fingerprint:
            # Refused whole, before a tensor is looked at: the learner trains another architecture.
            why = (
                f"weights are for another architecture (fingerprint {msg.fingerprint[:12]}, this actor's model {policy.fingerprint[:12]}): "
                "the learner's and this actor's model settings differ"
            )
            return self._refuse("fingerprint", why, policy)
        if msg.version <= max(policy.version, policy.refused_up_to) or msg.version == self.unconfirmed:
            return False  # not newer, or the refused jump announced again (still unconfirmed)
        if not self._jump_allowed(msg, policy):
            why = f"version {msg.version} is more than {self.max_version_jump} ahead of version {policy.version}; taken once the next version confirms it"
            return self._refuse("jump", why, policy)
        try:
            tried = opened.tried if opened.tried is not None and policy is self.policy else policy.try_out(msg.payload)
            if isinstance(tried, WeightsError):
                raise tried
            policy.take(tried)
        except WeightsError as e:
            policy.refused_up_to = max(policy.refused_up_to, msg.version)  # never taken again: re-announced, it is ignored
            return self._refuse("tensors", str(e), policy)
        self.unconfirmed = None
        log.info("now driving version %d", policy.version)
        return True

    def _verified(self, data: bytes) -> memoryview:
        if self._verifier is None:  # the opener thread and fetch_latest may both read it first: either copy serves
            # Read once, then held: the run's key does not change while an actor drives.
            self._verifier = WeightsVerifier.from_file(self.key_path, self.run)
            log.info("verifying weights with the learner's public key %s", self.key_path)
        return self._verifier.verify(data)

    def _jump_allowed(self, msg: WeightsMessage, policy: LearnedPolicy) -> bool:
        if policy.version < 0 or msg.version - policy.version <= self.max_version_jump:
            return True  # a fresh actor takes the learner's current version, whatever its number
        confirmed = self.unconfirmed is not None and self.unconfirmed < msg.version <= self.unconfirmed + self.max_version_jump
        self.unconfirmed = msg.version
        return confirmed

    def _refuse(self, reason: str, why: str, policy: LearnedPolicy | None) -> bool:
        self.refused += 1
        self.refusals[reason] += 1
        version = "none" if policy is None else str(policy.version)
        self._log.log(logging.ERROR, reason, "refused weights (%s): %s; driving on with version %s", reason, why, version)
        if self.on_refused is not None and policy is not None:
            self.on_refused(f"weights refused: {why}")
        return False

    def close(self) -> None:
        self._subscriber.undeclare()
        with self._arrived:
            self._closed = True
            self._arrived.notify()
        self._opener.join()
