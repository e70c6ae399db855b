"""L_Bottom, the triplet distances and L_Triplet on hand-computed numbers; why the
paper prefers the triplet loss to direct minimisation, on a tiny sub-goal policy."""

import copy
import math

import pytest
import torch
from torch import nn

from common.losses import LOSSES, bottom_loss, branched_loss, subgoal_loss, triplet_distances, triplet_loss
from common.models import ModelSettings, build_model

pytestmark = pytest.mark.usefixtures("one_thread")


def test_bottom_loss_is_bce_plus_squared_steer_error_per_sample():
    steer = torch.tensor([0.5, 0.0, -1.0])
    brake_logit = torch.tensor([0.0, math.log(3.0), 0.0])  # sigmoid(ln 3) = 0.75
    target = torch.tensor([[0.2, 1.0], [0.0, 0.0], [1.0, 0.0]])
    got = bottom_loss(steer, brake_logit, target)
    # 0.3² + ln 2;  0 + (−ln(1 − 0.75)) = ln 4;  2² + ln 2
    want = torch.tensor([0.09 + math.log(2.0), math.log(4.0), 4.0 + math.log(2.0)])
    torch.testing.assert_close(got, want)


def test_triplet_distances_are_euclidean():
    g_hat = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    d_plus, d_minus = triplet_distances(g_hat, torch.tensor([[3.0, 4.0], [1.0, 1.0]]), torch.tensor([[1.0, 0.0], [-2.0, 5.0]]))
    torch.testing.assert_close(d_plus, torch.tensor([5.0, 0.0]))
    torch.testing.assert_close(d_minus, torch.tensor([1.0, 5.0]))


def test_triplet_loss_values():
    e = math.e
    got = triplet_loss(torch.tensor([2.0, 1.0, 0.0]), torch.tensor([2.0, 0.0, 1.0]))
    torch.testing.assert_close(got, torch.tensor([0.25, (e / (e + 1)) ** 2, (1 / (e + 1)) ** 2]))


def test_triplet_loss_is_stable_at_large_distances():
    d_plus = torch.tensor([1000.0, 0.0], requires_grad=True)
    d_minus = torch.tensor([0.0, 1000.0], requires_grad=True)
    loss = triplet_loss(d_plus, d_minus)
    torch.testing.assert_close(loss.detach(), torch.tensor([1.0, 0.0]))
    loss.sum().backward()
    assert torch.isfinite(d_plus.grad).all() and torch.isfinite(d_minus.grad).all()


def test_gradient_of_a_collapsed_embedding_is_finite():
    g = torch.zeros(3, 4, requires_grad=True)
    d_plus, d_minus = triplet_distances(g, g.detach().clone(), g.detach().clone())
    triplet_loss(d_plus, d_minus).sum().backward()
    assert torch.isfinite(g.grad).all()


def test_optimising_the_triplet_loss_pulls_the_positive_in_and_pushes_the_negative_out():
    torch.manual_seed(0)
    # Toy dynamics: x_{t+k} = A x_t; the negative is an unrelated state.
    a = torch.randn(8, 8) / 8**0.5
    x_t = torch.randn(256, 8)
    x_tk, x_r = x_t @ a.T, torch.randn(256, 8)
    top, goal = nn.Linear(8, 4), nn.Linear(8, 4)
    optimiser = torch.optim.Adam([*top.parameters(), *goal.parameters()], lr=1e-2)

    def distances():
        return triplet_distances(top(x_t), goal(x_tk), goal(x_r))

    with torch.no_grad():
        d_plus0, d_minus0 = (d.mean().item() for d in distances())
    for _ in range(200):
        loss = triplet_loss(*distances()).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        d_plus1, d_minus1 = distances()
        final = triplet_loss(d_plus1, d_minus1).mean().item()
    assert d_plus1.mean().item() < d_plus0
    assert d_minus1.mean().item() > d_minus0
    assert final < 0.05  # from ≈ 0.25 at initialisation


# ------------------------------------------------ direct minimisation vs. triplet

TINY = ModelSettings(policy="subgoal", frame_stack=2, frame_size=36, feature_dim=32, goal_dim=8, hidden=32, dropout=0.0)


def bar_frames(columns: torch.Tensor) -> torch.Tensor:
    """A vertical bright bar at each column: [B, 2, 36, 36] uint8, both frames alike."""
    f = torch.zeros(len(columns), TINY.frame_stack, TINY.frame_size, TINY.frame_size, dtype=torch.uint8)
    for i, c in enumerate(columns.tolist()):
        f[i, :, :, max(c - 2, 0) : c + 2] = 255
    return f


def toy_batch(n=32):
    g = torch.Generator().manual_seed(1)
    x = torch.randint(2, 30, (n,), generator=g)
    steer = (x.float() - 16) / 16
    return {
        "frames_t": bar_frames(x),
        "speed_t": torch.full((n,), 10.0),
        "command_t": torch.randint(0, 3, (n,), generator=g),
        "label_t": torch.stack([steer, (x > 20).float()], dim=1),
        "frames_tk": bar_frames(x + 4),  # k steps later the bar has moved right
        "speed_tk": torch.full((n,), 10.0),
        "frames_r": bar_frames(torch.randint(2, 34, (n,), generator=g)),
        "speed_r": torch.full((n,), 10.0),
    }


def collapse_goals(model):
    """Make φ̂_k and φ output the same constant, whatever the input."""
    with torch.no_grad():
        last_goal = model.goal_encoder.net[-1]
        last_goal.weight.zero_()
        for branch in model.top.net.branches:
            branch[-1].weight.zero_()
            branch[-1].bias.copy_(last_goal.bias)
    return model


def direct_objective(model, batch):
    """The naive ‖φ̂_k(s_t, c_t) − φ(s_{t+k})‖ the paper critiques."""
    g_hat = model.subgoal(batch["frames_t"], batch["speed_t"], batch["command_t"])
    return torch.linalg.vector_norm(g_hat - model.goal(batch["frames_tk"], batch["speed_tk"]), dim=-1).mean().item()


def test_constant_goal_embedding_solves_direct_minimisation_but_not_the_joint_loss():
    torch.manual_seed(0)
    batch = toy_batch()
    model = build_model(TINY)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(60):
        total, _ = subgoal_loss(model, batch)
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
    model.eval()
    collapsed = collapse_goals(copy.deepcopy(model))
    with torch.no_grad():
        trained_total, trained = subgoal_loss(model, batch)
        collapsed_total, constant = subgoal_loss(collapsed, batch)
        # Direct minimisation is perfectly happy with the collapse...
        assert direct_objective(collapsed, batch) == 0.0
        assert direct_objective(model, batch) > 0.0
    # ...the triplet term is stuck at its worst-of-chance value, d+ = d− gives 0.25...
    assert constant["d_plus"] == constant["d_minus"] == 0.0
    assert constant["triplet"] == pytest.approx(0.25, abs=1e-7)
    # ...and the trained, non-constant embedding scores better on the joint objective.
    assert trained["triplet"] < 0.1
    assert trained_total.item() < collapsed_total.item()


def test_subgoal_loss_terms_add_up():
    torch.manual_seed(0)
    model = build_model(TINY)
    total, terms = subgoal_loss(model, toy_batch(8))
    assert set(terms) == {"loss", "bottom_subgoal", "bottom_goal", "triplet", "d_plus", "d_minus"}
    assert all(isinstance(v, float) for v in terms.values())
    assert terms["loss"] == pytest.approx(terms["bottom_subgoal"] + terms["bottom_goal"] + terms["triplet"], rel=1e-6)
    assert total.item() == pytest.approx(terms["loss"])


def test_branched_loss_matches_bottom_loss_of_the_forward_pass():
    torch.manual_seed(0)
    model = build_model(ModelSettings(frame_stack=2, frame_size=36, feature_dim=32, hidden=32, dropout=0.0))
    batch = toy_batch(8)
    total, terms = branched_loss(model, batch)
    steer, brake_logit = model(batch["frames_t"], batch["speed_t"], batch["command_t"])
    assert total.item() == pytest.approx(bottom_loss(steer, brake_logit, batch["label_t"]).mean().item())
    assert terms["bottom"] == pytest.approx(total.item())
    assert LOSSES["branched"] is branched_loss and LOSSES["subgoal"] is subgoal_loss
