"""The learning ladder's offline rung (L1): how well behaviour cloning fits the expert on
demonstrations it never trained on, per action component and per command.

A falling training loss says little: the brake's cross-entropy can fall while the net
memorises noise, and a steering R² over all frames is carried by the lane changes while
lane keeping stays unlearnt. `fit` collects demonstrations (the expert drives with the
demonstrations' steering noise, labelled with its clean actions) for training and, from
episodes of their own, for scoring; trains behaviour cloning; and every `every` steps
scores the policy on every held-out labelled frame::

    python -m services.lab.experiments.ladder --policy branched --minutes 15 --held-out-minutes 5 --steps 2000

One line per evaluation: brake balanced accuracy, steering R² on follow-lane frames and
on lane-change frames, and R² over all. Demonstrations are kept under ``--cache`` by their
settings, so fits of the same world reuse them.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.driving import BRAKE, COMMAND_FOLLOW, STEER
from common.policy_kind import PolicyKind
from services.learner.dataset import SegmentStore
from services.learner.settings import ExperimentSettings

log = logging.getLogger(__name__)

HELD_OUT_EPISODES = 50_000
"""Held-out demonstrations start this many episodes after the training demonstrations' first
(within iteration 0's range of seeds, far past the few episodes the training minutes use)."""


def demonstrations(s: ExperimentSettings, minutes: float, first_seed: int, directory: Path) -> SegmentStore:
    """A store of `minutes` of noisy expert demonstrations from episode `first_seed` on (made once per `directory`)."""
    from services.actor.noise import SteeringNoise
    from services.actor.policies import ZeroPolicy
    from services.lab.experiments.experiment import drive
    from services.learner.learner import Learner

    done = directory / "complete"
    if done.exists():  # read only: fits beside each other share their demonstrations
        return SegmentStore(directory / "dataset", read_only=True)
    store = SegmentStore(directory / "dataset")
    learner = Learner(dataclasses.replace(s.learner, threads=1), store)
    demo = dataclasses.replace(s.backtrack, mode="demo")
    metrics, kept = drive(s, learner, ZeroPolicy(), first_seed, minutes, demo, s.overseer, noise=SteeringNoise(s.noise, seed=first_seed))
    log.info("%d demonstration frames from episode %d (%d failures)", kept.frames, first_seed, metrics.failures)
    done.write_text(json.dumps({"frames": kept.frames, "failures": metrics.failures}))
    return store


def held_out_arrays(store: SegmentStore) -> dict[str, np.ndarray]:
    """Every labelled step of `store`: frames, speed, command and label."""
    frames, speed, command, label = [], [], [], []
    for seg in store.segments():
        for i in np.flatnonzero(seg.labelled):
            frames.append(seg.observation(int(i)))
        speed.append(seg.speed[seg.labelled])
        command.append(seg.command[seg.labelled])
        label.append(seg.label[seg.labelled])
    return {"frames": np.stack(frames), "speed": np.concatenate(speed), "command": np.concatenate(command), "label": np.concatenate(label)}


@torch.no_grad()
def predict(model, arrays: dict[str, np.ndarray], chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(steer, brake logit) of `model` in eval mode on every held-out step."""
    was_training = model.training
    model.eval()
    steer, logit = [], []
    for i in range(0, len(arrays["speed"]), chunk):
        out = model(
            torch.from_numpy(arrays["frames"][i : i + chunk]),
            torch.from_numpy(arrays["speed"][i : i + chunk]),
            torch.from_numpy(arrays["command"][i : i + chunk].astype(np.int64)),
        )
        steer.append(out[0].float().numpy())
        logit.append(out[1].float().numpy())
    model.train(was_training)
    return np.concatenate(steer), np.concatenate(logit)


def r2(target: np.ndarray, predicted: np.ndarray) -> float:
    """The share of the target's variance the prediction explains (NaN without variance)."""
    variance = float(target.var()) if target.size > 1 else 0.0
    return 1.0 - float(((target - predicted) ** 2).mean()) / variance if variance > 0 else float("nan")


def balanced_accuracy(target: np.ndarray, predicted: np.ndarray) -> float:
    """The mean of the true-positive and true-negative rates of binary predictions (NaN without both classes)."""
    positive, negative = target >= 0.5, target < 0.5
    if not positive.any() or not negative.any():
        return float("nan")
    return 0.5 * float((predicted[positive] >= 0.5).mean() + (predicted[negative] < 0.5).mean())


def fit_terms(command: np.ndarray, label: np.ndarray, steer: np.ndarray, brake_logit: np.ndarray) -> dict[str, float]:
    """L1's numbers: brake balanced accuracy and rate; steering R² overall, on follow-lane and on lane-change frames."""
    follow = command == COMMAND_FOLLOW
    brake = (brake_logit >= 0).astype(np.float32)
    return {
        "brake_balanced_accuracy": balanced_accuracy(label[:, BRAKE], brake),
        "brake_rate": float(label[:, BRAKE].mean()),
        "steer_r2": r2(label[:, STEER], steer),
        "steer_r2_follow": r2(label[follow, STEER], steer[follow]),
        "steer_r2_change": r2(label[~follow, STEER], steer[~follow]),
        "change_share": float((~follow).mean()),
    }


def settings_key(s: ExperimentSettings, minutes: float, first_seed: int) -> str:
    """What demonstrations depend on, hashed: the world, the overseer's expert, the noise, the length and the seed."""
    described = json.dumps([repr(s.world), repr(s.overseer.expert), repr(s.noise), minutes, first_seed, s.backtrack.k])
    return hashlib.sha256(described.encode()).hexdigest()[:12]


def fit(
    s: ExperimentSettings, minutes: float, held_out_minutes: float, steps: int, every: int, cache: Path, bank_episodes: int = 0, references: bool = True
) -> list[dict]:
    """Behaviour cloning on `minutes` of demonstrations, scored on held-out ones every `every` steps (see the module
    docstring). The policy is then saved as version 0 of the run `s.run_dir` (`lfi evaluate` drives it) and, with
    `bank_episodes`, driven on that many episodes of the test bank (L2), its numbers in the last line."""
    from common.settings import CONFIG_NAME, dump
    from services.learner.learner import Learner

    train_seed = s.seed
    held_seed = s.seed + HELD_OUT_EPISODES
    train_dir = cache / f"demo-{settings_key(s, minutes, train_seed)}"
    held_dir = cache / f"demo-{settings_key(s, held_out_minutes, held_seed)}"
    with demonstrations(s, minutes, train_seed, train_dir) as store, demonstrations(s, held_out_minutes, held_seed, held_dir) as held:
        arrays = held_out_arrays(held)
        learner = Learner(s.learner, store)
        lines, done, start = [], 0, time.perf_counter()
        while done < steps:
            n = min(every, steps - done)
            terms = learner.train(n, progress_every=0)
            done += n
            line: dict[str, Any] = {"steps": done, "loss": terms["loss"], "steer_weight": learner.steer_weight, "train_s": time.perf_counter() - start}
            line |= fit_terms(arrays["command"], arrays["label"], *predict(learner.model, arrays))
            lines.append(line)
            print(describe(line), flush=True)
        learner.publish()
        s.run_dir.mkdir(parents=True, exist_ok=True)
        dump(s, s.run_dir / CONFIG_NAME)
        learner.save(s.run_dir / "checkpoints")
        if bank_episodes:
            lines[-1]["bank"] = closed_loop(s, learner, bank_episodes, references)
    return lines


def closed_loop(s: ExperimentSettings, learner, episodes: int, references: bool = True) -> dict:
    """L2: the cloned policy on the test bank's first `episodes`, printed beside the reference drivers (unless not `references`)."""
    from common.bank import TestBank
    from services.actor.policies import LearnedPolicy
    from services.lab.experiments.evaluate import format_score, reference_scores, score_bank

    bank = dataclasses.replace(TestBank(), episodes=episodes)
    score = score_bank(s, bank, LearnedPolicy(s.learner.model, learner.weights()))
    print(format_score(score, "behaviour cloning"), flush=True)
    for name, reference in reference_scores(s, bank, Path(s.runs_dir)).items() if references else ():
        print(format_score(reference, name), flush=True)
    return score


def describe(line: dict) -> str:
    return (
        f"{line['steps']:5d} steps  loss {line['loss']:.4f}  brake bal.acc {line['brake_balanced_accuracy']:.3f} (rate {line['brake_rate']:.2f})"
        f"  steer R² all {line['steer_r2']:.3f} follow {line['steer_r2_follow']:.3f} change {line['steer_r2_change']:.3f}  {line['train_s']:.0f} s"
    )


def with_setting(settings, path: list[str], value: str):
    """A copy of the settings dataclass with the field at the dotted `path` set to `value`, read as that field's
    current type (a float for an unset number); ValueError for a path that names no field."""
    name, rest = path[0], path[1:]
    if name not in {f.name for f in dataclasses.fields(settings)}:
        raise ValueError(f"{type(settings).__name__} has no setting {name!r}")
    current = getattr(settings, name)
    if rest:
        return dataclasses.replace(settings, **{name: with_setting(current, rest, value)})
    return dataclasses.replace(settings, **{name: parse_like(current, value, name)})


def parse_like(current, value: str, name: str):
    """`value` read as `current`'s type: a bool from 1/true/yes, a tuple from comma-separated items of the
    same count and types (``3,8``), a float for an unset number; ValueError for a tuple of the wrong length."""
    if isinstance(current, tuple):
        items = [v.strip() for v in value.split(",")]
        if len(items) != len(current):
            raise ValueError(f"{name} takes {len(current)} comma-separated values, got {value!r}")
        return tuple(parse_like(c, v, name) for c, v in zip(current, items))
    kind = float if current is None else type(current)
    return value.lower() in ("1", "true", "yes") if kind is bool else kind(value)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", choices=[p.value for p in PolicyKind], default="branched")
    parser.add_argument("--minutes", type=float, default=15.0, help="simulated minutes of training demonstrations")
    parser.add_argument("--held-out-minutes", type=float, default=5.0, help="simulated minutes of held-out demonstrations")
    parser.add_argument("--steps", type=int, default=2000, help="gradient steps of behaviour cloning")
    parser.add_argument("--every", type=int, default=500, help="score on the held-out frames every this many steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="an experiment setting by its dotted path, e.g. learner.steer_weight=1",
    )
    parser.add_argument("--no-references", action="store_true", help="do not score (or print) the reference drivers on the bank")
    parser.add_argument("--cache", type=Path, default=Path("runs/ladder"), help="where demonstrations are kept")
    parser.add_argument("--bank", type=int, default=0, metavar="EPISODES", help="then drive the policy on this many test-bank episodes (L2)")
    parser.add_argument("--run", default="ladder-bc", help="the run folder (under --cache) the policy is saved in, for lfi evaluate")
    parser.add_argument("--out", type=Path, help="write the lines as JSON here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    s = ExperimentSettings(policy=PolicyKind(args.policy), seed=args.seed, run=args.run, runs_dir=str(args.cache))
    s = dataclasses.replace(s, learner=dataclasses.replace(s.learner, threads=args.threads))
    for item in args.set:
        path, _, value = item.partition("=")
        s = with_setting(s, path.split("."), value)
    lines = fit(s.resolved(), args.minutes, args.held_out_minutes, args.steps, args.every, args.cache, args.bank, not args.no_references)
    if args.out:
        args.out.write_text(json.dumps(lines, indent=1))


if __name__ == "__main__":
    main()
