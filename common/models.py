"""The policies: the image encoder ψ, Codevilla's branched policy and the paper's
hierarchical sub-goal policy (top level φ̂_k, goal encoder φ, bottom level π).

Everything here is pure torch. The learner builds a model with
``build_model(ModelSettings(...))`` (its settings: common/model_settings.py), trains it
on uint8 frame stacks that it first passes through `random_shift`, and publishes its weights (`common.weights`); an
actor builds the same model from the same settings, loads the weights and drives
with ``act(model, frames, speed, command)``::

    model = build_model(ModelSettings(policy="subgoal"))
    steer, brake_logit = model(frames, speed, command)        # training, batched
    action = act(model, obs_stack, speed=12.0, command=0)     # inference, one step

A command c_t ∈ {0 … n_commands − 1} (`common.driving.COMMAND_*`) switches between
branches: every branch runs, and `torch.gather` picks the one each sample asked
for, so only that branch receives gradient.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.driving import validate_action
from common.model_settings import ModelSettings


def mlp(in_dim: int, hidden: int, out_dim: int, dropout: float) -> nn.Sequential:
    """Three fully-connected layers, ELU and dropout after each hidden one (paper, Implementation details)."""
    return nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.ELU(),
        nn.Dropout(dropout),
        nn.Linear(hidden, hidden),
        nn.ELU(),
        nn.Dropout(dropout),
        nn.Linear(hidden, out_dim),
    )


def _steer_brake(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # Steer is bounded like the action space; brake stays a logit so the loss can use
    # the numerically stable BCE-with-logits.
    return torch.tanh(out[..., 0]), out[..., 1]


# ---------------------------------------------------------------------------- ψ


class _Contiguous(nn.Module):
    """Puts a channels-last activation back in [B, C, H, W] memory order (a no-op if it is already).

    Flatten needs that order; done before the last ELU rather than by Flatten after it,
    the ELU's forward and backward see one layout (its backward on mixed layouts was
    10x slower). It has no parameters, so the state-dict names stay as they were.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous()


class SmallTrunk(nn.Module):
    """Nature-DQN convolutions: 32 8×8/4, 64 4×4/2, 64 3×3/1."""

    def __init__(self, frame_stack: int, frame_size: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(frame_stack, 32, 8, stride=4),
            nn.ELU(),
            nn.Conv2d(32, 64, 4, stride=2),
            nn.ELU(),
            nn.Conv2d(64, 64, 3, stride=1),
            _Contiguous(),
            nn.ELU(),
            nn.Flatten(),
        )
        side = ((frame_size - 8) // 4 + 1 - 4) // 2 + 1 - 2
        if frame_size < 8 or side < 1:
            raise ValueError(f"the small encoder needs frame_size >= 36, got {frame_size}")
        self.out_dim = 64 * side * side

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.convs(x)


class ResidualBlock(nn.Module):
    """Two 3×3 convolutions with an identity (or 1×1 projection) shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(8, out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(8, out_ch)
        self.shortcut = (
            nn.Identity() if stride == 1 and in_ch == out_ch else nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.GroupNorm(8, out_ch))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.elu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.elu(y + self.shortcut(x))


class ResidualTrunk(nn.Module):
    """A ResNet-18-like trunk, narrower, sized for 84×84 inputs.

    Stands in for the paper's ResNet-50 without torchvision. GroupNorm, not
    BatchNorm: the actor runs at batch 1 on a different state distribution from the
    learner's batches, and GroupNorm behaves the same in both (and has no buffers).
    """

    def __init__(self, frame_stack: int, frame_size: int, widths: tuple[int, ...] = (64, 128, 256)) -> None:
        super().__init__()
        layers: list[nn.Module] = [
            nn.Conv2d(frame_stack, 32, 5, stride=2, padding=2, bias=False),
            nn.GroupNorm(8, 32),
            nn.ELU(),
        ]
        in_ch = 32
        for width in widths:
            layers += [ResidualBlock(in_ch, width, stride=2), ResidualBlock(width, width, stride=1)]
            in_ch = width
        layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten()]
        self.body = nn.Sequential(*layers)
        self.out_dim = in_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


TRUNKS: dict[str, type[SmallTrunk | ResidualTrunk]] = {"small": SmallTrunk, "resnet": ResidualTrunk}


# ψ's input is (v / 255 − 0.5) / 0.25 for a pixel v: centred and scaled, because the
# picture is mostly uniform road grey and raw 0..1 inputs left the first few hundred
# steps predicting a constant (measured: 3x slower).


def frames_to_input(frames: torch.Tensor, dtype: torch.dtype = torch.float32, channels_last: bool = False) -> torch.Tensor:
    """ψ's input from frames [B, S, H, W] (uint8, or float on the same 0–255 scale): (v / 255 − 0.5) / 0.25.

    Computed in float32, then rounded once to ``dtype`` (float32 or bfloat16, as
    autocast would); ``channels_last`` lays the result out as [B, H, W, S] in memory
    (same shape), so a channels-last convolution need not copy it. Values do not depend
    on the layout or the device. On the CPU this is four vectorised passes in place,
    4-7x faster than the 256-entry table lookup it replaced (which numpy did through
    an int64 index the size of the batch).
    """
    if dtype not in (torch.float32, torch.bfloat16):
        raise ValueError(f"dtype must be float32 or bfloat16, got {dtype}")
    layout = torch.channels_last if channels_last else torch.contiguous_format
    # uint8 → float32 straight into the target layout; a uint8 transpose or a uint8 →
    # bfloat16 cast would each cost more than the whole formula.
    x = frames.to(torch.float32, memory_format=layout, copy=True)
    x.div_(255.0).sub_(0.5).div_(0.25)
    return x if dtype == torch.float32 else x.to(dtype)


class Encoder(nn.Module):
    """ψ: frame stack [B, S, H, W] (uint8, or float on the same 0–255 scale) and speed [B] → s_t [B, feature_dim].

    The input is built in the dtype and layout the first convolution will use (bfloat16
    under a bfloat16 autocast, channels-last when the weights are), so neither autocast
    nor the convolution copies the largest tensor of the step again.
    """

    def __init__(self, settings: ModelSettings) -> None:
        super().__init__()
        self.settings = settings
        self.trunk = TRUNKS[settings.encoder](settings.frame_stack, settings.frame_size)
        # Speed joins after the convolutions: it is a scalar, not an image feature.
        self.project = nn.Linear(self.trunk.out_dim + 1, settings.feature_dim)

    def forward(self, frames: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        return self.with_speed(self.image_features(frames), speed)

    def image_features(self, frames: torch.Tensor) -> torch.Tensor:
        """The trunk's features of the frames [B, trunk.out_dim], before the speed joins."""
        s = self.settings
        expected = (s.frame_stack, s.frame_size, s.frame_size)
        if frames.dim() != 4 or tuple(frames.shape[1:]) != expected:
            raise ValueError(f"frames must be [B, {expected[0]}, {expected[1]}, {expected[2]}], got {list(frames.shape)}")
        return self.trunk(frames_to_input(frames, self._input_dtype(frames.device), self._channels_last()))

    def with_speed(self, features: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """s_t from the trunk's `image_features` and the speed [B]."""
        v = speed.to(device=features.device, dtype=torch.float32).reshape(-1, 1) * self.settings.speed_scale
        return F.elu(self.project(torch.cat([features, v], dim=1)))

    def _input_dtype(self, device: torch.device) -> torch.dtype:
        if torch.is_autocast_enabled(device.type) and torch.get_autocast_dtype(device.type) == torch.bfloat16:
            return torch.bfloat16
        return torch.float32

    def _channels_last(self) -> bool:
        weight = next(self.trunk.parameters())
        return weight.dim() == 4 and not weight.is_contiguous() and weight.is_contiguous(memory_format=torch.channels_last)


# ------------------------------------------------------------ branches by command


class Branches(nn.Module):
    """One MLP per command; each sample gets the output of the branch its command selects."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, n_branches: int, dropout: float) -> None:
        super().__init__()
        self.branches = nn.ModuleList(mlp(in_dim, hidden, out_dim, dropout) for _ in range(n_branches))

    def forward(self, x: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        out = torch.stack([branch(x) for branch in self.branches], dim=1)  # [B, n, out]
        index = command.to(device=out.device, dtype=torch.long).reshape(-1, 1, 1).expand(-1, 1, out.shape[2])
        return out.gather(1, index).squeeze(1)


class BranchedPolicy(nn.Module):
    """Codevilla et al.'s branched conditional imitation: ψ, then a (steer, brake) MLP per command."""

    def __init__(self, settings: ModelSettings) -> None:
        super().__init__()
        self.settings = settings
        self.encoder = Encoder(settings)
        self.heads = Branches(settings.feature_dim, settings.hidden, 2, settings.n_commands, settings.dropout)

    def forward(self, frames: torch.Tensor, speed: torch.Tensor, command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(steer [B] in [-1, 1], brake logit [B])."""
        return self.outputs_from(self.encoder(frames, speed), command)

    def outputs_from(self, state: torch.Tensor, command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every output of the network from an encoded state s_t: (steer, brake logit)."""
        return _steer_brake(self.heads(state, command))


# ---------------------------------------------------------------- the hierarchy


class TopPolicy(nn.Module):
    """φ̂_k(s_t, c_t) → ĝ_{t+k}: the sub-goal k steps ahead, one MLP branch per command."""

    def __init__(self, settings: ModelSettings) -> None:
        super().__init__()
        self.net = Branches(settings.feature_dim, settings.hidden, settings.goal_dim, settings.n_commands, settings.dropout)

    def forward(self, state: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        return self.net(state, command)


class GoalEncoder(nn.Module):
    """φ(s_{t+k}) → g_{t+k}: the goal embedding of a state actually reached (hindsight)."""

    def __init__(self, settings: ModelSettings) -> None:
        super().__init__()
        self.net = mlp(settings.feature_dim, settings.hidden, settings.goal_dim, settings.dropout)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state)


class BottomPolicy(nn.Module):
    """π(s_t, g) → (steer, brake logit): the inverse-dynamics policy that reaches a sub-goal."""

    def __init__(self, settings: ModelSettings) -> None:
        super().__init__()
        self.net = mlp(settings.feature_dim + settings.goal_dim, settings.hidden, 2, settings.dropout)

    def forward(self, state: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return _steer_brake(self.net(torch.cat([state, goal], dim=1)))


class SubgoalPolicy(nn.Module):
    """π(o_t, c_t) = π(ψ(o_t), φ̂_k(ψ(o_t), c_t)) (paper Eq. 1–2); φ is used only in training."""

    def __init__(self, settings: ModelSettings) -> None:
        super().__init__()
        self.settings = settings
        self.encoder = Encoder(settings)
        self.top = TopPolicy(settings)
        self.goal_encoder = GoalEncoder(settings)
        self.bottom = BottomPolicy(settings)

    def forward(self, frames: torch.Tensor, speed: torch.Tensor, command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The inference path ψ → φ̂_k → π: (steer [B] in [-1, 1], brake logit [B])."""
        state = self.encoder(frames, speed)
        return self.bottom(state, self.top(state, command))

    def subgoal(self, frames: torch.Tensor, speed: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        """ĝ_{t+k} = φ̂_k(ψ(o_t), c_t), [B, goal_dim]."""
        return self.top(self.encoder(frames, speed), command)

    def goal(self, frames: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """g = φ(ψ(o)), [B, goal_dim]."""
        return self.goal_encoder(self.encoder(frames, speed))

    def act_from(self, state: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """π(s_t, g) for an already encoded state and any goal embedding."""
        return self.bottom(state, goal)

    def forward_with_goals(self, frames: torch.Tensor, speed: torch.Tensor, command: torch.Tensor):
        """The inference path plus, from the same ψ(o_t), ĝ_{t+k} and g_t = φ(ψ(o_t)):
        (steer, brake logit, ĝ_{t+k}, g_t). The actor keeps ĝ to compare with the g it reaches k steps later."""
        return self.outputs_from(self.encoder(frames, speed), command)

    def outputs_from(self, state: torch.Tensor, command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every output of the network from an encoded state s_t: (steer, brake logit, ĝ_{t+k}, g_t)."""
        g_hat = self.top(state, command)
        steer, brake_logit = self.bottom(state, g_hat)
        return steer, brake_logit, g_hat, self.goal_encoder(state)


Policy = BranchedPolicy | SubgoalPolicy
"""Either policy network: both hold their `settings` and map (frames, speed, command) to (steer, brake logit)."""

POLICIES: dict[str, type[Policy]] = {"branched": BranchedPolicy, "subgoal": SubgoalPolicy}


def build_model(settings: ModelSettings) -> Policy:
    """The policy that ``settings.policy`` names, freshly initialised (seed torch first for reproducibility)."""
    return POLICIES[settings.policy](settings)


@torch.no_grad()
def act(model: Policy, frames: np.ndarray, speed: float, command: int) -> np.ndarray:
    """One step of inference: uint8 frames [S, H, W] → float32 ``[steer, brake]``.

    Runs in eval mode (no dropout) and puts the model's previous mode back, so a
    learner can call it on the model it is training. Brake is 1 where
    sigmoid(logit) ≥ 0.5, i.e. logit ≥ 0.
    """
    return _infer_one(model, frames, speed, command, model)[0]


@torch.no_grad()
def act_with_goals(model: SubgoalPolicy, frames: np.ndarray, speed: float, command: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`act` for a sub-goal policy, plus ĝ_{t+k} and g_t of this step (one encoder pass)."""
    action, g_hat, g = _infer_one(model, frames, speed, command, model.forward_with_goals)
    return action, g_hat[0].numpy(), g[0].numpy()


def _infer_one(model: Policy, frames: np.ndarray, speed: float, command: int, fn):
    n = model.settings.n_commands
    if not isinstance(command, (int, np.integer)) or isinstance(command, bool) or not 0 <= int(command) < n:
        raise ValueError(f"command must be an int in [0, {n}), got {command!r}")
    device = next(model.parameters()).device
    x = torch.from_numpy(np.ascontiguousarray(frames)).unsqueeze(0).to(device)
    v = torch.tensor([float(speed)], dtype=torch.float32, device=device)
    c = torch.tensor([int(command)], dtype=torch.long, device=device)
    if model.training:  # a learner's model: eval for this step, then back (an actor's stays in eval: no walk over its modules)
        model.eval()
        try:
            steer, brake_logit, *rest = fn(x, v, c)
        finally:
            model.train()
    else:
        steer, brake_logit, *rest = fn(x, v, c)
    steer_value = float(np.clip(steer.item(), -1.0, 1.0))
    brake_value = 1.0 if brake_logit.item() >= 0.0 else 0.0
    # NaN survives the clip; validate_action turns it into an error rather than a command.
    return (validate_action([steer_value, brake_value]), *[r.cpu() for r in rest])


def _replicate_pad(x: torch.Tensor, pad: int, dim: int) -> torch.Tensor:
    first, last = x.narrow(dim, 0, 1), x.narrow(dim, x.shape[dim] - 1, 1)
    sizes = list(x.shape)
    sizes[dim] = pad
    return torch.cat([first.expand(sizes), x, last.expand(sizes)], dim=dim)


def random_shift(frames: torch.Tensor, pad: int = 4, generator: torch.Generator | None = None) -> torch.Tensor:
    """Random-shift augmentation: replicate-pad each frame by ``pad`` pixels, crop back at a random offset.

    Shifts are drawn per sample and shared by all S frames of that sample, so the
    motion between stacked frames is unchanged. Works on any dtype ([B, S, H, W], on
    any device) and returns the same dtype. ``generator`` must live on the CPU.
    """
    if pad < 0:
        raise ValueError(f"pad must be >= 0, got {pad}")
    if frames.dim() != 4:
        raise ValueError(f"frames must be [B, S, H, W], got {list(frames.shape)}")
    if pad == 0:
        return frames
    b, _, h, w = frames.shape
    shifts = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator).tolist()
    # Replicate padding by concatenating repeated edges: torch.cat works for every
    # dtype on every device, which F.pad's replicate mode does not promise, and it
    # is much faster than index_select on uint8.
    padded = _replicate_pad(_replicate_pad(frames, pad, dim=2), pad, dim=3)
    # The crops are views, so the only other copy is the stack; a gather with
    # per-pixel index tensors was ~10x slower on the CPU.
    return torch.stack([padded[i, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(shifts)])
