"""Does bfloat16 training learn as well as fp32? Behaviour-cloning validation loss, per precision, over seeds.

Collects iteration 0's data the way `lfi experiment` does (the expert demonstrating
with steering noise, labelled with its clean actions) for a training set and, from
other episodes, a validation set; then, for each seed and precision, behaviour-clones
a fresh learner on the training set and scores it on the validation set: the policy's
loss in eval mode (no dropout, no augmentation), always computed in fp32 so that only
the training differs. Prints one line per run and the mean ± standard deviation per
precision::

    python -m services.lab.experiments.bc_equivalence --policy subgoal --steps 300 --seeds 0 1 2

Validation batches are drawn once with a fixed generator, so every run is scored on
the same samples (and the same triplet negatives).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
import types
from pathlib import Path

import numpy as np
import torch

from common.losses import LOSSES
from common.policy_kind import PolicyKind
from services.learner.batches import BatchRecipe, draw_batch
from services.learner.dataset import SegmentStore
from services.learner.device_choices import Device, Precision
from services.learner.learner import Learner, LearnerSettings, canonical_sampler


def collect(directory: Path, minutes: float, seed: int) -> int:
    """`minutes` of noisy expert demonstration on the racetrack into a data set at `directory`; returns labelled steps."""
    from common.world import Scenario, WorldSettings
    from services.actor.noise import SteeringNoise
    from services.actor.policies import ZeroPolicy
    from services.lab.experiments.experiment import drive
    from services.learner.settings import ExperimentSettings

    s = ExperimentSettings(seed=seed, world=WorldSettings(scenario=Scenario.racetrack)).resolved()
    with SegmentStore(directory) as store:
        sink = types.SimpleNamespace(add=store.add)  # all that drive() asks of a learner
        demo = dataclasses.replace(s.backtrack, mode="demo")
        drive(s, sink, ZeroPolicy(), seed=seed, minutes=minutes, backtrack=demo, overseer=s.overseer, noise=SteeringNoise(s.noise, seed=seed))
        return store.n_labelled()


def validation_batches(directory: Path, policy: str, k: int, n: int, batch_size: int = 128) -> list[dict[str, torch.Tensor]]:
    """`n` unaugmented batches of the validation set, drawn with a fixed generator."""
    with SegmentStore(directory) as store:
        sampler = canonical_sampler(store)
        recipe = BatchRecipe(policy, batch_size, k, augment_pad=0)
        rng = np.random.default_rng(12345)
        return [draw_batch(recipe, sampler, rng, torch.Generator()) for _ in range(n)]


@torch.no_grad()
def score(learner: Learner, batches: list[dict[str, torch.Tensor]]) -> dict[str, float]:
    """Mean loss terms over the batches, eval mode, fp32."""
    learner.model.eval()
    sums: dict[str, float] = {}
    for batch in batches:
        _, terms = LOSSES[learner.settings.policy](learner.model, batch)
        for name, value in terms.items():
            sums[name] = sums.get(name, 0.0) + value
    learner.model.train()
    return {name: total / len(batches) for name, total in sums.items()}


def run(train_dir: Path, val: list, policy: str, precision: str, seed: int, steps: int, threads: int) -> dict:
    settings = LearnerSettings(policy=PolicyKind(policy), seed=seed, threads=threads, device=Device.cpu, precision=Precision(precision))
    with SegmentStore(train_dir) as store:
        learner = Learner(settings, store)
        start = time.process_time()
        train = learner.train(steps, progress_every=0)
        cpu_s = time.process_time() - start
    return {
        "policy": policy,
        "precision": precision,
        "seed": seed,
        "steps": steps,
        "train_loss": train["loss"],
        "cpu_s": cpu_s,
        **{f"val_{k}": v for k, v in score(learner, val).items()},
    }


def summary(rows: list[dict], key: str) -> str:
    out = []
    for precision in dict.fromkeys(r["precision"] for r in rows):
        values = [r[key] for r in rows if r["precision"] == precision]
        spread = statistics.stdev(values) if len(values) > 1 else 0.0
        out.append(f"{precision}: {key} {statistics.mean(values):.4f} ± {spread:.4f} (n={len(values)}, min {min(values):.4f}, max {max(values):.4f})")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", default="subgoal", choices=("branched", "subgoal"))
    p.add_argument("--steps", type=int, default=300, help="Behaviour-cloning gradient steps per run.")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    p.add_argument("--train-minutes", type=float, default=4.0, help="Simulated minutes of demonstration to train on.")
    p.add_argument("--val-minutes", type=float, default=1.5, help="Simulated minutes of other episodes to validate on.")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", help="Also write every run as JSON lines here.")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as d:
        train_dir, val_dir = Path(d) / "train", Path(d) / "val"
        print(
            f"demonstrations: {collect(train_dir, a.train_minutes, seed=0)} labelled steps to train on, "
            f"{collect(val_dir, a.val_minutes, seed=50_000)} to validate on",
            flush=True,
        )
        val = validation_batches(val_dir, a.policy, k=5, n=8)
        rows = []
        for seed in a.seeds:
            for precision in a.precisions:
                rows.append(run(train_dir, val, a.policy, precision, seed, a.steps, a.threads))
                print(json.dumps(rows[-1]), flush=True)
                if a.out:
                    with open(a.out, "a") as f:
                        f.write(json.dumps(rows[-1]) + "\n")
    for key in ("val_loss", "val_bottom_subgoal" if a.policy == "subgoal" else "val_bottom", "train_loss"):
        print(summary(rows, key))


if __name__ == "__main__":
    main()
