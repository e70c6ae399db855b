"""Model shapes, command branching (gradient reaches only the selected branch),
inference at batch 1 and the random-shift augmentation."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from common.driving import COMMAND_FOLLOW, COMMAND_LEFT, COMMAND_RIGHT
from common.models import (
    BranchedPolicy,
    Encoder,
    ModelSettings,
    SubgoalPolicy,
    act,
    build_model,
    random_shift,
)

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = dict(frame_stack=2, frame_size=36, feature_dim=32, goal_dim=8, hidden=16)


def inputs(settings, commands, seed=0):
    g = torch.Generator().manual_seed(seed)
    b = len(commands)
    frames = torch.randint(0, 256, (b, settings.frame_stack, settings.frame_size, settings.frame_size), generator=g, dtype=torch.uint8)
    return frames, torch.rand(b, generator=g) * 30, torch.tensor(commands)


def grad_norm(module):
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


@pytest.mark.parametrize("policy", ["branched", "subgoal"])
def test_forward_shapes_and_ranges(policy):
    torch.manual_seed(0)
    s = ModelSettings(policy=policy, **SMALL)
    model = build_model(s)
    steer, brake_logit = model(*inputs(s, [0, 1, 2, 1, 0]))
    assert steer.shape == brake_logit.shape == (5,)
    assert steer.abs().max() <= 1.0


def test_default_settings_build_the_nature_dqn_sizes():
    torch.manual_seed(0)
    model = build_model(ModelSettings())
    assert isinstance(model, BranchedPolicy)
    assert model.encoder.trunk.out_dim == 64 * 7 * 7
    assert len(model.heads.branches) == 3
    steer, _ = model(*inputs(model.settings, [0, 1]))
    assert steer.shape == (2,)


def test_subgoal_methods():
    torch.manual_seed(0)
    s = ModelSettings(policy="subgoal", **SMALL)
    model = build_model(s)
    model.eval()
    frames, speed, command = inputs(s, [0, 2, 1])
    g_hat = model.subgoal(frames, speed, command)
    g = model.goal(frames, speed)
    assert g_hat.shape == g.shape == (3, s.goal_dim)
    state = model.encoder(frames, speed)
    steer, brake_logit = model(frames, speed, command)
    steer2, brake_logit2 = model.act_from(state, g_hat)
    torch.testing.assert_close(steer, steer2)
    torch.testing.assert_close(brake_logit, brake_logit2)
    assert model.act_from(state, g)[0].shape == (3,)


@pytest.mark.parametrize("policy", ["branched", "subgoal"])
def test_outputs_from_the_trunk_features_of_each_frame_once_equal_the_full_forward_pass(policy):
    """What the weights' probe computes (services/actor/policies.py::probe_problem): each frame through the trunk once, its
    features then joined with every speed and command, gives the network's outputs on every case."""
    torch.manual_seed(0)
    s = ModelSettings(policy=policy, **SMALL)
    model = build_model(s).eval()
    frames, speed, command = inputs(s, [0, 1, 2, 0, 1, 2])
    frame_of = torch.tensor([0, 0, 0, 1, 1, 1])
    with torch.no_grad():
        state = model.encoder.with_speed(model.encoder.image_features(frames[:2])[frame_of], speed)
        probed = model.outputs_from(state, command)
        full = model.forward_with_goals(frames[frame_of], speed, command) if policy == "subgoal" else model(frames[frame_of], speed, command)
    assert len(probed) == len(full) == (4 if policy == "subgoal" else 2)
    for a, b in zip(probed, full):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_branched_command_selects_the_branch():
    torch.manual_seed(0)
    s = ModelSettings(**SMALL)
    model = build_model(s)
    steer, brake_logit = model(*inputs(s, [COMMAND_LEFT, COMMAND_LEFT, COMMAND_LEFT]))
    (steer.sum() + brake_logit.sum()).backward()
    branches = model.heads.branches
    assert grad_norm(branches[COMMAND_LEFT]) > 0
    assert grad_norm(branches[COMMAND_FOLLOW]) == 0 and grad_norm(branches[COMMAND_RIGHT]) == 0
    assert grad_norm(model.encoder) > 0


def test_branched_mixed_commands_use_each_samples_branch():
    torch.manual_seed(0)
    s = ModelSettings(dropout=0.0, **SMALL)
    model = build_model(s)
    model.eval()
    frames, speed, _ = inputs(s, [0, 0, 0])
    state = model.encoder(frames, speed)
    steer, brake_logit = model(frames, speed, torch.tensor([2, 0, 1]))
    for i, c in enumerate([2, 0, 1]):
        out = model.heads.branches[c](state[i : i + 1])[0]
        torch.testing.assert_close(steer[i], torch.tanh(out[0]))
        torch.testing.assert_close(brake_logit[i], out[1])
    model.zero_grad()
    model(frames[:2], speed[:2], torch.tensor([COMMAND_FOLLOW, COMMAND_RIGHT]))[0].sum().backward()
    assert grad_norm(model.heads.branches[COMMAND_LEFT]) == 0
    assert grad_norm(model.heads.branches[COMMAND_FOLLOW]) > 0 and grad_norm(model.heads.branches[COMMAND_RIGHT]) > 0


def test_subgoal_command_selects_the_top_branch():
    torch.manual_seed(0)
    s = ModelSettings(policy="subgoal", n_commands=4, **SMALL)
    model = build_model(s)
    model.subgoal(*inputs(s, [3, 3])).sum().backward()
    branches = model.top.net.branches
    assert len(branches) == 4
    assert grad_norm(branches[3]) > 0
    assert all(grad_norm(branches[c]) == 0 for c in range(3))
    # Inference uses ψ, φ̂_k and π only: φ gets no gradient from the action.
    model.zero_grad()
    model(*inputs(s, [1]))[0].sum().backward()
    assert grad_norm(model.goal_encoder) == 0 and grad_norm(model.bottom) > 0
    assert grad_norm(branches[1]) > 0 and grad_norm(branches[0]) == 0


def test_build_model_registry_and_settings_validation():
    assert isinstance(build_model(ModelSettings(policy="subgoal", **SMALL)), SubgoalPolicy)
    with pytest.raises(ValueError, match="policy"):
        ModelSettings(policy="flat")
    with pytest.raises(ValueError, match="encoder"):
        ModelSettings(encoder="resnet50")
    with pytest.raises(ValueError, match="dropout"):
        ModelSettings(dropout=1.0)
    with pytest.raises(ValueError, match="frame_size"):
        Encoder(ModelSettings(frame_size=32))


def test_encoder_checks_input_shape_and_accepts_float_frames():
    torch.manual_seed(0)
    s = ModelSettings(**SMALL)
    enc = Encoder(s)
    frames, speed, _ = inputs(s, [0, 0])
    torch.testing.assert_close(enc(frames, speed), enc(frames.float(), speed))
    with pytest.raises(ValueError, match="frames must be"):
        enc(frames[:, :1], speed)


def test_resnet_encoder_shapes():
    torch.manual_seed(0)
    s = ModelSettings(encoder="resnet", policy="subgoal", frame_stack=2, frame_size=48, feature_dim=32, goal_dim=8, hidden=16)
    model = build_model(s)
    steer, brake_logit = model(*inputs(s, [0, 1]))
    assert steer.shape == brake_logit.shape == (2,)
    assert not any(name.endswith("running_mean") for name in model.state_dict())


def test_act_returns_a_legal_action_and_keeps_the_training_mode():
    torch.manual_seed(0)
    s = ModelSettings(**SMALL)
    model = build_model(s)
    model.train()
    frames = np.random.default_rng(0).integers(0, 256, (2, 36, 36), dtype=np.uint8)
    a = act(model, frames, speed=12.0, command=COMMAND_RIGHT)
    assert a.dtype == np.float32 and a.shape == (2,)
    assert -1.0 <= a[0] <= 1.0 and a[1] in (0.0, 1.0)
    assert model.training
    np.testing.assert_array_equal(a, act(model, frames, 12.0, COMMAND_RIGHT))  # eval: no dropout
    model.eval()
    with torch.no_grad():
        steer, brake_logit = model(torch.from_numpy(frames)[None], torch.tensor([12.0]), torch.tensor([COMMAND_RIGHT]))
    assert a[0] == pytest.approx(steer.item()) and a[1] == float(brake_logit.item() >= 0)
    with pytest.raises(ValueError, match="command"):
        act(model, frames, 12.0, 3)


def test_act_brake_threshold():
    torch.manual_seed(0)
    model = build_model(ModelSettings(**SMALL))
    last = model.heads.branches[0][-1]
    frames = np.zeros((2, 36, 36), np.uint8)
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.3, 0.0]))  # logit 0 ⇒ sigmoid 0.5 ⇒ brake
        assert act(model, frames, 0.0, 0).tolist() == pytest.approx([np.tanh(0.3), 1.0])
        last.bias.copy_(torch.tensor([0.3, -1e-3]))
        assert act(model, frames, 0.0, 0)[1] == 0.0


def reference_shift(frame, dy, dx, pad):
    """Replicate-pad then crop [dy, dx] ∈ [0, 2·pad]², done the obvious way."""
    h, w = frame.shape[-2:]
    padded = F.pad(frame[None, None], (pad, pad, pad, pad), mode="replicate")[0, 0]
    return padded[dy : dy + h, dx : dx + w]


def test_random_shift_is_a_padded_crop_shared_across_the_stack():
    pad = 4
    base = torch.arange(20 * 24, dtype=torch.float32).reshape(20, 24)  # every pixel distinct
    frames = torch.stack([torch.stack([base + 1000 * s for s in range(3)]) for _ in range(16)])  # [16, 3, 20, 24]
    out = random_shift(frames, pad=pad, generator=torch.Generator().manual_seed(0))
    assert out.shape == frames.shape and out.dtype == frames.dtype
    found = []
    for b in range(16):
        # The crop's top-left pixel tells the shift; it must be the same for every stacked frame.
        offsets = [(dy, dx) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1) if torch.equal(out[b, 0], reference_shift(base, dy, dx, pad))]
        assert len(offsets) == 1
        dy, dx = offsets[0]
        for s in range(3):
            torch.testing.assert_close(out[b, s], reference_shift(base + 1000 * s, dy, dx, pad), rtol=0, atol=0)
        found.append(offsets[0])
    assert len(set(found)) > 4  # shifts are per sample


def test_random_shift_uint8_is_reproducible_with_a_generator():
    frames = torch.randint(0, 256, (8, 4, 84, 84), dtype=torch.uint8)
    a = random_shift(frames, generator=torch.Generator().manual_seed(3))
    b = random_shift(frames, generator=torch.Generator().manual_seed(3))
    assert a.dtype == torch.uint8 and a.shape == frames.shape
    assert torch.equal(a, b)
    assert torch.equal(random_shift(frames, pad=0), frames)
    with pytest.raises(ValueError):
        random_shift(frames[0])
