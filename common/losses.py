"""The training losses, named as in the paper: L_Bottom (Eq. 3), the triplet
distances d+ and d− and L_Triplet (Eq. 4), and the joint sub-goal objective (Eq. 5);
plus the branched baseline's loss.

The learner picks the loss by policy name and steps on its first return value::

    total, terms = LOSSES[settings.policy](model, batch)
    total.backward()
    log({f"losses/{name}": value for name, value in terms.items()})

``batch`` is a dict of tensors: ``frames_t`` [B, S, H, W], ``speed_t`` [B],
``command_t`` [B] (int), ``label_t`` [B, 2] (``[steer, brake]``); the sub-goal loss
also reads ``frames_tk``/``speed_tk`` (the observation k steps later) and
``frames_r``/``speed_r`` (a random observation, the triplet's negative). Augment
frames before they go in; nothing here is random.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from common.driving import BRAKE, STEER

if TYPE_CHECKING:
    from common.models import BranchedPolicy, SubgoalPolicy


def bottom_loss(steer_pred: torch.Tensor, brake_logit: torch.Tensor, target: torch.Tensor, steer_weight: float = 1.0) -> torch.Tensor:
    """L_Bottom(â, a) = BCE(brake) + w·(steer − ŝteer)², per sample [B] (the paper: w = 1)."""
    bce = F.binary_cross_entropy_with_logits(brake_logit, target[:, BRAKE], reduction="none")
    return bce + steer_weight * (target[:, STEER] - steer_pred) ** 2


def triplet_distances(g_hat: torch.Tensor, g_pos: torch.Tensor, g_neg: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """d+ = ‖ĝ_{t+k} − g_{t+k}‖ and d− = ‖ĝ_{t+k} − g_r‖ (Euclidean), each [B]."""
    # vector_norm's gradient at a zero difference is 0, not NaN, so a collapsed
    # embedding is a bad point of the loss, not a broken one.
    return torch.linalg.vector_norm(g_hat - g_pos, dim=-1), torch.linalg.vector_norm(g_hat - g_neg, dim=-1)


def triplet_loss(d_plus: torch.Tensor, d_minus: torch.Tensor) -> torch.Tensor:
    """L_Triplet = (exp(d+) / (exp(d+) + exp(d−)))², per sample.

    The softmax ratio equals sigmoid(d+ − d−), which never overflows for large distances.
    """
    return torch.sigmoid(d_plus - d_minus) ** 2


def _floats(named: dict[str, torch.Tensor]) -> dict[str, float]:
    # One device→host copy for all the logged terms, not one per term.
    values = torch.stack([v.detach().float() for v in named.values()]).tolist()
    return dict(zip(named, values))


def branched_loss(model: BranchedPolicy, batch: dict[str, torch.Tensor], steer_weight: float = 1.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean L_Bottom of the branched policy's action for each sample's command."""
    steer, brake_logit = model(batch["frames_t"], batch["speed_t"], batch["command_t"])
    per_sample = bottom_loss(steer, brake_logit, batch["label_t"], steer_weight)
    total = per_sample.mean()
    return total, _floats({"loss": total, "bottom": total})


def subgoal_loss(model: SubgoalPolicy, batch: dict[str, torch.Tensor], steer_weight: float = 1.0) -> tuple[torch.Tensor, dict[str, float]]:
    """The paper's joint objective (Eq. 5), averaged over the batch.

    L_Bottom(π(s_t, ĝ_{t+k}), a_t) + L_Bottom(π(s_t, g_{t+k}), a_t) + L_Triplet, with
    ĝ_{t+k} = φ̂_k(s_t, c_t), g_{t+k} = φ(ψ(o_{t+k})) and g_r = φ(ψ(o_r)). Gradients
    reach ψ through all three observations, as in the paper.
    """
    frames_t, frames_tk, frames_r = batch["frames_t"], batch["frames_tk"], batch["frames_r"]
    n = frames_t.shape[0]
    # One encoder pass over the three observations: fewer, larger convolutions are
    # faster, and ψ has no batch statistics, so the result is the same as three passes.
    states = model.encoder(
        torch.cat([frames_t, frames_tk, frames_r]),
        torch.cat([batch["speed_t"], batch["speed_tk"], batch["speed_r"]]),
    )
    s_t, s_tk, s_r = states.split(n)
    g_hat = model.top(s_t, batch["command_t"])
    g_tk, g_r = model.goal_encoder(torch.cat([s_tk, s_r])).split(n)
    label = batch["label_t"]
    bottom_subgoal = bottom_loss(*model.act_from(s_t, g_hat), label, steer_weight).mean()
    bottom_goal = bottom_loss(*model.act_from(s_t, g_tk), label, steer_weight).mean()
    d_plus, d_minus = triplet_distances(g_hat, g_tk, g_r)
    triplet = triplet_loss(d_plus, d_minus).mean()
    total = bottom_subgoal + bottom_goal + triplet
    terms = _floats(
        {
            "loss": total,
            "bottom_subgoal": bottom_subgoal,
            "bottom_goal": bottom_goal,
            "triplet": triplet,
            "d_plus": d_plus.mean(),
            "d_minus": d_minus.mean(),
        }
    )
    return total, terms


# Each loss takes the policy network its name builds (`common.models.POLICIES`).
LOSSES: dict[str, Callable[..., tuple[torch.Tensor, dict[str, float]]]] = {
    "branched": branched_loss,
    "subgoal": subgoal_loss,
}
"""The training loss for each `ModelSettings.policy`."""
