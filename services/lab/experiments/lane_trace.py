"""How drivers hold their lane on a test-bank episode: the lateral offset step by step.

R² on held-out frames says how well steering is fitted, not whether the car stays in its
lane once its own errors feed back. This drives a run's policy version and the expert
(held to the policy's steering rate, as the policy is) on the same bank episode under the
overseer, plus the expert made worse in two ways a cloned policy is worse (steering
noise of a given s.d. every step; acting on the state one step late), and reports the
offset from the commanded lane's centre on follow-lane steps where the driver itself
drove: mean |offset|, its 95th percentile, the share of steps more than 0.5 m off, and
takeovers. With ``--png`` it draws the traces::

    python -m services.lab.experiments.lane_trace runs/ladder/bc-branched --episode 0 --png docs/results/lane/trace.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common.bank import TestBank
from common.driving import COMMAND_FOLLOW, DRIVER_POLICY, STEER


class NoisyExpert:
    """The clean expert with Gaussian steering noise of s.d. `std` (full-lock units) every step."""

    def __init__(self, expert, std: float, seed: int = 0):
        from services.actor.policies import CleanExpert

        self.inner, self.std, self.rng = CleanExpert(expert), std, np.random.default_rng(seed)
        self.version = 0

    def reset(self) -> None:
        self.inner.reset()

    def act(self, observation: dict) -> np.ndarray:
        action = self.inner.act(observation)
        action[STEER] = float(np.clip(action[STEER] + self.std * self.rng.standard_normal(), -1.0, 1.0))
        return action

    def watching(self, on_step=None):
        return self.inner.watching(on_step)


class LateExpert:
    """The clean expert acting on the features of `late` steps before (its steering and brake that late)."""

    def __init__(self, expert, late: int = 1):
        from services.actor.policies import CleanExpert

        self.inner, self.late = CleanExpert(expert), late
        self.queue: list[np.ndarray] = []
        self.version = 0

    def reset(self) -> None:
        self.inner.reset()
        self.queue = []

    def act(self, observation: dict) -> np.ndarray:
        self.queue.append(self.inner.act(observation))
        return self.queue.pop(0) if len(self.queue) > self.late else np.zeros(2, dtype=np.float32)

    def watching(self, on_step=None):
        return self.inner.watching(on_step)


def trace(s, bank: TestBank, policy, episode: int) -> dict:
    """Drive `policy` on bank episode `episode`; the per-step offset, command and driver, and the summary (`summary`)."""
    from services.lab.experiments.evaluate import score_bank

    steps: list[tuple[float, int, int]] = []

    def record(info: dict) -> None:
        f = info["features"]
        steps.append((f.lateral_offset, f.command, info["step"].driver))

    score = score_bank(s, bank, policy, indices=[episode], on_step=record)  # it hands an expert its features itself
    array = np.array(steps, dtype=np.float64).reshape(-1, 3)
    return {"offset": array[:, 0], "command": array[:, 1].astype(int), "driver": array[:, 2].astype(int), "score": score["pooled"]}


def summary(t: dict) -> dict:
    """Mean and 95th percentile of |offset| on the follow-lane steps the driver itself drove, the share over 0.5 m, takeovers."""
    own = (t["command"] == COMMAND_FOLLOW) & (t["driver"] == DRIVER_POLICY)
    off = np.abs(t["offset"][own])
    return {
        "mean_abs_offset_m": float(off.mean()) if off.size else float("nan"),
        "p95_abs_offset_m": float(np.percentile(off, 95)) if off.size else float("nan"),
        "share_over_half_m": float((off > 0.5).mean()) if off.size else float("nan"),
        "takeovers": int(t["score"]["takeovers"]),
        "distance_without_intervention": float(t["score"]["distance_without_intervention"]),
    }


def draw(traces: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4))
    for name, t in traces.items():
        time = np.arange(len(t["offset"])) * 0.2
        follow = np.where(t["command"] == COMMAND_FOLLOW, t["offset"], np.nan)
        ax.plot(time, follow, lw=1, label=f"{name}: {summary(t)['mean_abs_offset_m']:.2f} m mean |offset|, {summary(t)['takeovers']} takeovers")
    ax.axhline(0.5, color="grey", lw=0.5, ls="--")
    ax.axhline(-0.5, color="grey", lw=0.5, ls="--")
    ax.set_xlabel("time, s (follow-lane steps; lane changes left out)")
    ax.set_ylabel("offset from the lane's centre, m")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> None:
    from services.lab.experiments.evaluate import learned_policy
    from services.overseer.expert import Expert

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a run folder (its latest checkpoint drives)")
    parser.add_argument("--episode", type=int, default=0, help="the bank episode")
    parser.add_argument("--seconds", type=float, default=120.0)
    parser.add_argument("--noise", type=float, default=0.1, help="the noisy expert's steering noise, s.d.")
    parser.add_argument("--png", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    s, policy, _ = learned_policy(args.run)
    bank = TestBank(episodes=args.episode + 1, episode_seconds=args.seconds)
    expert = Expert(s.overseer.expert)
    drivers = {
        "behaviour cloning": policy,
        "expert": NoisyExpert(expert, 0.0),
        f"expert + noise s.d. {args.noise:g}": NoisyExpert(expert, args.noise, seed=args.episode),
        "expert one step late": LateExpert(expert, 1),
    }
    traces = {name: trace(s, bank, p, args.episode) for name, p in drivers.items()}
    for name, t in traces.items():
        print(f"{name:28s} " + "  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in summary(t).items()), flush=True)
    if args.png:
        draw(traces, args.png)
    if args.json:
        args.json.write_text(json.dumps({name: summary(t) for name, t in traces.items()}, indent=1))


if __name__ == "__main__":
    main()
