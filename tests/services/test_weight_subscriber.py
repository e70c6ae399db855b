"""The actor's weight subscriber over a real router: it swaps in signed weights built for its model and
refuses, each counted by reason, weights built for another architecture (by their fingerprint, before a
tensor is read), weights not signed by the run's key or altered by one bit, versions too far ahead, and
tensors out of range; after every refusal the policy drives the version it had. Weights sent as bfloat16
drive within its rounding, loaded into the policy's own parameters."""

import numpy as np
import pytest
import torch

from common import keys
from common.bus import open_session, put_reliable
from common.codec import WeightsMessage, decode_weights, encode_weights
from common.models import ModelSettings, build_model
from common.signing import HEADER_BYTES, WeightsSigner, public_key_path
from common.weights import fingerprint, to_named_tensors
from services.actor.policies import LearnedPolicy, TriedWeights
from services.actor.weight_subscriber import WeightSubscriber
from services.learner.learner import LearnerSettings
from services.learner.service import LearnerService
from services.learner.settings import ExperimentSettings, LearnerServiceSettings
from zenoh_helpers import RouterThread, wait_until

RUN = "weights-test"
SMALL = ModelSettings(policy="branched", frame_size=36, feature_dim=16, goal_dim=8, hidden=16)


@pytest.fixture(scope="module")
def router():
    with RouterThread() as r:
        yield r


@pytest.fixture
def run_dir(tmp_path):
    return tmp_path / RUN


@pytest.fixture
def signer(run_dir):
    return WeightsSigner.for_run(run_dir, RUN)


def _deliver(router, subscriber: WeightSubscriber, policy: LearnedPolicy, data: bytes) -> bool:
    """Put ``data`` on the weights key and let the subscriber take it, as the actor's loop does between steps."""
    with open_session(router.client_options()) as learner:
        put_reliable(learner, keys.learner_weights(RUN), data)
        assert wait_until(lambda: subscriber._pending is not None, timeout=5)
    return subscriber.update(policy)


def _weights(model, version: int, scale: float = 1.0, bf16: bool = False) -> bytes:
    """The unsigned weights message of ``model``'s parameters times ``scale``, as ``version`` (float32 as bfloat16 if ``bf16``)."""
    copy = build_model(model.settings)
    copy.load_state_dict(model.state_dict())
    with torch.no_grad():
        for p in copy.parameters():
            p.mul_(scale)
    return encode_weights(to_named_tensors(copy, version, bf16=bf16), copy.settings.policy, fingerprint(copy))


def _same_weights(policy: LearnedPolicy, model) -> bool:
    return all(torch.equal(a, b) for a, b in zip(policy.model.state_dict().values(), model.state_dict().values()))


def test_weights_for_the_model_load_and_other_architectures_are_refused_by_fingerprint(router, run_dir, signer):
    policy = LearnedPolicy(SMALL)
    refusals = []
    with open_session(router.client_options()) as actor:
        sub = WeightSubscriber(actor, RUN, "branched", key_path=public_key_path(run_dir))
        sub.on_refused = refusals.append
        same = build_model(SMALL)
        assert fingerprint(same) == policy.fingerprint
        assert _deliver(router, sub, policy, signer.sign(_weights(same, 3)))
        assert policy.version == 3 and sub.refused == 0

        wider = build_model(ModelSettings(**{**SMALL.__dict__, "hidden": 32}))
        assert not _deliver(router, sub, policy, signer.sign(_weights(wider, 4)))
        assert policy.version == 3 and sub.refused == 1
        assert "another architecture" in refusals[-1] and fingerprint(wider)[:12] in refusals[-1]

        # The right tensors under a fingerprint that does not describe them: refused too.
        bad = signer.sign(encode_weights(to_named_tensors(same, 5), "branched", "0" * 64))
        assert not _deliver(router, sub, policy, bad)
        assert policy.version == 3 and sub.refusals == {"fingerprint": 2}
        sub.close()


OFF_LOOP = pytest.mark.parametrize("off_loop", [False, True], ids=["tried-on-the-loop", "tried-by-the-opener"])
"""Either way the subscriber may be made: without the policy (`update` checks and probes the tensors on the loop) or
with it (the opener thread does, on the policy's spare network, and the loop only copies the values in)."""


@OFF_LOOP
def test_forged_unsigned_and_one_bit_altered_weights_are_refused_and_the_last_good_version_drives(router, run_dir, tmp_path, signer, off_loop, caplog):
    policy = LearnedPolicy(SMALL)
    good, other = build_model(SMALL), build_model(SMALL)
    stranger = WeightsSigner.for_run(tmp_path / "stranger", RUN)  # a key pair of its own, same run name
    with open_session(router.client_options()) as actor:
        sub = WeightSubscriber(actor, RUN, "branched", key_path=public_key_path(run_dir), policy=policy if off_loop else None)
        assert _deliver(router, sub, policy, signer.sign(_weights(good, 1)))
        rng = np.random.default_rng(0)
        attempts = [stranger.sign(_weights(other, 2)), _weights(other, 2)]  # forged, unsigned
        for _ in range(8):  # one flipped bit anywhere: header, signature, version, a tensor
            signed = bytearray(signer.sign(_weights(other, 2)))
            bit = int(rng.integers(len(signed) * 8))
            signed[bit // 8] ^= 1 << (bit % 8)
            attempts.append(bytes(signed))
        for data in attempts:
            assert not _deliver(router, sub, policy, data)
        assert sub.refusals == {"signature": 10} and sub.refused == 10
        assert policy.version == 1 and _same_weights(policy, good)
        said = [r.getMessage() for r in caplog.records if r.name == "services.actor.weight_subscriber" and r.levelname == "ERROR"]
        assert said and said[0].startswith("refused weights (signature): ") and said[0].endswith("driving on with version 1")
        # Weights of another run, signed with this run's own key: refused as well.
        elsewhere = WeightsSigner.for_run(run_dir, "another-run")
        assert not _deliver(router, sub, policy, elsewhere.sign(_weights(other, 2)))
        assert sub.refusals["signature"] == 11 and policy.version == 1
        # The genuine next version still goes through.
        assert _deliver(router, sub, policy, signer.sign(_weights(other, 2)))
        assert policy.version == 2 and _same_weights(policy, other)
        sub.close()


def test_a_stray_huge_version_is_refused_and_a_learner_really_ahead_is_followed(router, run_dir, signer):
    policy = LearnedPolicy(SMALL)
    model = build_model(SMALL)
    with open_session(router.client_options()) as actor:
        sub = WeightSubscriber(actor, RUN, "branched", key_path=public_key_path(run_dir), max_version_jump=100)
        assert _deliver(router, sub, policy, signer.sign(_weights(model, 0)))  # a fresh actor takes any first version
        assert not _deliver(router, sub, policy, signer.sign(_weights(model, 2**62)))
        assert sub.refusals == {"jump": 1} and policy.version == 0
        assert _deliver(router, sub, policy, signer.sign(_weights(model, 1)))  # not masked by it
        assert _deliver(router, sub, policy, signer.sign(_weights(model, 101)))  # 100 ahead: within the bound
        # After a long partition the learner is 500 versions on: refused once, then confirmed by its successor.
        assert not _deliver(router, sub, policy, signer.sign(_weights(model, 601)))
        assert not _deliver(router, sub, policy, signer.sign(_weights(model, 601)))  # announced again: ignored, not counted
        assert sub.refusals == {"jump": 2} and policy.version == 101 and sub.unconfirmed == 601
        assert _deliver(router, sub, policy, signer.sign(_weights(model, 602)))
        assert policy.version == 602 and sub.unconfirmed is None
        sub.close()


@OFF_LOOP
def test_weights_out_of_range_are_refused_at_load_and_not_taken_again(router, run_dir, signer, off_loop):
    full = ModelSettings(policy="subgoal")  # the size actors drive: 84x84 frames, 256-wide layers
    policy = LearnedPolicy(full)
    model = build_model(full)
    params = [(p, p.data_ptr()) for p in policy.model.parameters()]
    with open_session(router.client_options()) as actor:
        sub = WeightSubscriber(actor, RUN, "subgoal", key_path=public_key_path(run_dir), policy=policy if off_loop else None)
        assert _deliver(router, sub, policy, signer.sign(_weights(model, 0)))
        # ×10⁶ (finite): the weights that once turned the policy's output NaN; past the 1e3 a weight may have.
        assert not _deliver(router, sub, policy, signer.sign(_weights(model, 1, scale=1e6)))
        assert sub.refusals == {"tensors": 1} and policy.version == 0 and _same_weights(policy, model)
        assert policy.refused_up_to == 1
        assert not _deliver(router, sub, policy, signer.sign(_weights(model, 1)))  # the refused version is never taken
        assert sub.refused == 1 and policy.version == 0
        # Within the cap, every weight 1e3: the network's outputs overflow on the probe frames.
        flat = build_model(full)
        with torch.no_grad():
            for p in flat.parameters():
                p.fill_(1e3)
        assert not _deliver(router, sub, policy, signer.sign(_weights(flat, 2)))
        assert sub.refusals == {"tensors": 2} and policy.version == 0 and _same_weights(policy, model)
        assert _deliver(router, sub, policy, signer.sign(_weights(model, 3)))
        assert [(p, p.data_ptr()) for p in policy.model.parameters()] == params  # the model driving is the same, values copied in
        assert sub.opened == 5 and sub.open_cpu_s > 0 and sub.update_cpu_s > 0
        sub.close()


def test_given_the_policy_the_opener_checks_and_probes_weights_off_the_loop(router, run_dir, signer):
    full = ModelSettings(policy="subgoal")
    policy = LearnedPolicy(full)
    model = build_model(full)
    with open_session(router.client_options()) as actor, open_session(router.client_options()) as learner:
        sub = WeightSubscriber(actor, RUN, "subgoal", key_path=public_key_path(run_dir), policy=policy)
        put_reliable(learner, keys.learner_weights(RUN), signer.sign(_weights(model, 0)))
        assert wait_until(lambda: sub._pending is not None, timeout=5)
        tried = sub._pending.tried
        assert isinstance(tried, TriedWeights) and tried.problem is None and tried.weights.version == 0
        assert policy.version == -1  # nothing of the model driving touched yet
        flat = build_model(full)
        with torch.no_grad():
            for p in flat.parameters():
                p.fill_(1e3)  # within the cap; the outputs overflow on the probe frames
        put_reliable(learner, keys.learner_weights(RUN), signer.sign(_weights(flat, 1)))
        assert wait_until(lambda: sub._pending is not None and sub._pending.message.version == 1, timeout=5)
        tried = sub._pending.tried
        assert isinstance(tried, TriedWeights) and "not finite on the probe inputs" in tried.problem
        assert not sub.update(policy) and sub.refusals == {"tensors": 1} and policy.version == -1  # version 0 was replaced by 1
        put_reliable(learner, keys.learner_weights(RUN), signer.sign(_weights(model, 2)))
        assert wait_until(lambda: sub._pending is not None, timeout=5)
        assert sub.update(policy) and policy.version == 2 and _same_weights(policy, model)
        sub.close()


def test_bf16_weights_drive_within_its_rounding_in_the_policys_own_parameters(router, run_dir, signer):
    full = ModelSettings(policy="subgoal")
    policy = LearnedPolicy(full)
    model = build_model(full)
    params = [(p, p.data_ptr()) for p in policy.model.parameters()]
    with open_session(router.client_options()) as actor:
        sub = WeightSubscriber(actor, RUN, "subgoal", key_path=public_key_path(run_dir))
        narrow = signer.sign(_weights(model, 0, bf16=True))
        assert len(narrow) < 0.51 * len(signer.sign(_weights(model, 0)))
        with open_session(router.client_options()) as learner:
            put_reliable(learner, keys.learner_weights(RUN), narrow)
            assert wait_until(lambda: sub._pending is not None, timeout=5)
        assert isinstance(sub._pending.message, WeightsMessage)  # signature checked and decoded off the actor's loop, before update
        assert sub.update(policy) and policy.version == 0
        for got, want in zip(policy.model.state_dict().values(), model.state_dict().values()):
            assert got.dtype == torch.float32 and torch.equal(got, want.to(torch.bfloat16).float())
        assert [(p, p.data_ptr()) for p in policy.model.parameters()] == params  # copied in place
        assert not _deliver(router, sub, policy, signer.sign(_weights(model, 1, scale=1e6, bf16=True)))
        assert sub.refusals == {"tensors": 1} and policy.version == 0
        assert _deliver(router, sub, policy, signer.sign(_weights(model, 2)))  # float32 again: exact
        assert policy.version == 2 and _same_weights(policy, model)
        assert [(p, p.data_ptr()) for p in policy.model.parameters()] == params
        sub.close()


def test_a_learner_set_to_bf16_publishes_weights_that_actors_take(router, tmp_path):
    experiment = ExperimentSettings(run=RUN, runs_dir=str(tmp_path), learner=LearnerSettings(threads=1))
    with open_session(router.client_options()) as session, open_session(router.client_options()) as actor:
        learner = LearnerService(session, LearnerServiceSettings(experiment=experiment, weights_bf16=True))
        policy = LearnedPolicy(learner.learner.model.settings)
        sub = WeightSubscriber(actor, RUN, learner.s.policy, key_path=public_key_path(learner.run_dir))
        learner.learner.publish()
        learner.publish_weights()
        assert learner.weights_bytes is not None
        tensors = decode_weights(learner.weights_bytes[HEADER_BYTES:]).payload["tensors"]
        assert {t["dtype"] for t in tensors} == {"bfloat16"} and len(learner.weights_bytes) < 3.3e6  # 6.5 MB as float32
        assert wait_until(lambda: sub._pending is not None, timeout=5) and sub.update(policy) and policy.version == 0
        for got, want in zip(policy.model.state_dict().values(), learner.learner.model.state_dict().values()):
            assert torch.equal(got, want.to(torch.bfloat16).float())
        sub.close()
        learner.close()


def test_no_public_key_yet_refuses_weights_until_the_learner_has_made_it(router, tmp_path):
    policy = LearnedPolicy(SMALL)
    model = build_model(SMALL)
    run_dir = tmp_path / "later"
    with open_session(router.client_options()) as actor:
        sub = WeightSubscriber(actor, RUN, "branched", key_path=public_key_path(run_dir))
        early = WeightsSigner.for_run(tmp_path / "elsewhere", RUN).sign(_weights(model, 0))
        assert not _deliver(router, sub, policy, early)
        assert sub.refusals == {"signature": 1}
        signer = WeightsSigner.for_run(run_dir, RUN)  # the learner starts and makes the run's key
        assert _deliver(router, sub, policy, signer.sign(_weights(model, 0)))
        sub.close()
