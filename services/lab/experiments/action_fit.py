"""How well a run's latest policy fits the expert's actions on its own data set, term by
term: the steering's R² (the share of the labels' variance it explains) and the brake's
cross-entropy against the base rate's and its accuracy.

The training loss adds the two terms of L_Bottom, BCE(brake) + w·(steer − ŝteer)², and
on the highway the brake term is about twenty times the steering's, so a falling loss
can hide a policy that has learned nothing about steering. This reads the run's data set
and latest checkpoint (copies of both: the run is never written), draws unaugmented
batches with a fixed generator and scores the policy in eval mode::

    python -m services.lab.experiments.action_fit runs/mainB/subgoal-lbb-s0 runs/steerw/*/

One line per run: its version, brake rate, brake BCE (base rate's BCE), brake accuracy,
steering MSE, the labels' variance and R².
"""

from __future__ import annotations

import argparse
import math
import shutil
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from common.driving import BRAKE, STEER
from common.policy_kind import PolicyKind
from services.learner.batches import BatchRecipe, draw_batch
from services.learner.dataset import SegmentStore
from services.learner.learner import Learner, LearnerSettings, canonical_sampler


def action_fit(run_dir: Path, batches: int = 8, batch_size: int = 256) -> dict:
    """The fit of `run_dir`'s latest policy to the labels of its own data set (see the module docstring)."""
    config = tomllib.loads((run_dir / "config.toml").read_text())
    policy, k = PolicyKind(config["policy"]), int(config["learner"]["k"])
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copytree(run_dir / "dataset", Path(tmp) / "dataset")
        shutil.copytree(run_dir / "checkpoints", Path(tmp) / "checkpoints", symlinks=True)
        with SegmentStore(Path(tmp) / "dataset") as store:
            learner = Learner(LearnerSettings(policy=policy, k=k, threads=1), store)
            if not learner.restore(Path(tmp) / "checkpoints"):
                raise FileNotFoundError(f"{run_dir}: no checkpoint to score")
            recipe = BatchRecipe(policy, batch_size, k, augment_pad=0)
            sampler, rng = canonical_sampler(store), np.random.default_rng(0)
            drawn = [draw_batch(recipe, sampler, rng, torch.Generator()) for _ in range(batches)]
            steer, logit = _predict(learner.model, drawn)
    label = torch.cat([b["label_t"] for b in drawn])
    return fit_terms(label, steer, logit) | {"run": run_dir.name, "version": learner.version}


@torch.no_grad()
def _predict(model, batches: list[dict[str, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    model.eval()
    out = [model(b["frames_t"], b["speed_t"], b["command_t"]) for b in batches]
    return torch.cat([s for s, _ in out]), torch.cat([logit for _, logit in out])


def fit_terms(label: torch.Tensor, steer: torch.Tensor, brake_logit: torch.Tensor) -> dict:
    """Steering MSE, variance and R²; brake rate, BCE, the base rate's BCE and accuracy."""
    rate = float(label[:, BRAKE].mean())
    base = -(rate * math.log(rate) + (1 - rate) * math.log(1 - rate)) if 0 < rate < 1 else 0.0
    mse, variance = float(((label[:, STEER] - steer) ** 2).mean()), float(label[:, STEER].var(unbiased=False))
    return {
        "brake_rate": rate,
        "brake_bce": float(F.binary_cross_entropy_with_logits(brake_logit, label[:, BRAKE])),
        "brake_base_bce": base,
        "brake_accuracy": float(((brake_logit > 0).float() == label[:, BRAKE]).float().mean()),
        "steer_mse": mse,
        "steer_variance": variance,
        "steer_r2": 1.0 - mse / variance if variance > 0 else math.nan,
    }


def describe(fit: dict) -> str:
    return (
        f"{fit['run']}: version {fit['version']}; brake rate {fit['brake_rate']:.3f}, BCE {fit['brake_bce']:.3f} "
        f"(base rate {fit['brake_base_bce']:.3f}), accuracy {fit['brake_accuracy']:.3f}; steer MSE {fit['steer_mse']:.4f} "
        f"of variance {fit['steer_variance']:.4f} (R² {fit['steer_r2']:.2f})"
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="Run folders (each with config.toml, dataset/ and checkpoints/).")
    p.add_argument("--batches", type=int, default=8, help="Batches of 256 steps drawn from each data set.")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    for run_dir in a.runs:
        print(describe(action_fit(run_dir, a.batches)), flush=True)


if __name__ == "__main__":
    main()
