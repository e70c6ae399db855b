"""The paper's iteration protocol in one process (`lfi experiment`): the serial mode.

Iteration 0 is behaviour cloning: the expert demonstrates (with injected steering
noise, labelled with its clean actions) for `bc_minutes` of simulated time, and the
learner trains on it; that policy is version 0. Iteration i then lets version i
drive for `minutes_per_iteration` under the delayed overseer; the steps its collection
mode keeps join the data set; the learner trains on the grown set and publishes
version i + 1, which drives iteration i + 1 (the last iteration's data is kept but
not trained on). Each iteration appends one line to
``runs/<run>/metrics.jsonl`` about version i: the losses of the training round that
made it and the metrics of its drive. A checkpoint is saved after every training
round, so `resume` continues a stopped run where it was. For `lfi report`, each drive
also leaves ``steps/iter-<i>.npz`` (who drove each step, takeovers, failures, the live
sub-goal distance) and each training round ``losses/v<version>.jsonl`` (its loss curve);
see `services.lab.experiments.recording`. Unless ``bank_episodes`` is 0, each version is then also
scored on the fixed test bank (`services.lab.experiments.evaluate`): the line gains ``bank_*``
fields beside its drive's, and the reference drivers' bank scores are kept once per
world, overseer and bank in ``<runs-dir>/bank-references.json``.

The vehicle is highway-env (``backend="highway"``) or the pybullet truck
(``backend="truck-sim"``, the paper's four pedestrian scenarios).

The actor drives with its own copy of the network, loaded from the learner's named
tensors exactly as an actor on the bus would be; the same seeds give the same
segments, so a resumed run re-collects an interrupted iteration identically (and the
data set drops the duplicates). The frames and segments an iteration added are counted
from what its drive produced, not from the growth of the store, so a repeated drive
reports what the interrupted one would have.

It composes the actor, the overseer and the learner in one process, so it lives above
them; its settings and the run's files are the learner's (services/learner/run.py),
which `lfi learner` writes the same way.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

from common.metrics import RolloutMetrics
from common.seeding import demonstration_seed, iteration_seed
from common.settings import CONFIG_NAME, dump
from services.actor.actor import Actor, LocalOverseerLink
from services.actor.backends import BackendSettings, make_vehicle
from services.actor.backtracker import Backtracker
from services.actor.noise import SteeringNoise
from services.actor.policies import LearnedPolicy, ZeroPolicy
from services.actor.steering_limit import policy_steering_limit
from services.lab.experiments.evaluate import bank_fields, bank_key, describe_episode, reference_scores, score_bank
from services.lab.experiments.recording import LossLog, StepLog
from services.learner.dataset import SegmentStore
from services.learner.learner import Learner
from services.learner.run import append_metrics, iteration_line, read_metrics, store_frames
from services.learner.sample_classes import expert_labels
from services.learner.settings import ExperimentSettings
from services.overseer.overseer import Overseer

log = logging.getLogger(__name__)

ACTOR_ID = "car-0"
SIMULATED = ("highway", "truck-sim")
"""The backends an experiment can drive on its own (the real truck needs a person)."""


def run_experiment(settings: ExperimentSettings, resume: bool = False) -> list[dict]:
    """Run (or, with `resume`, continue) the protocol; returns the metrics lines."""
    s = settings.resolved()
    check_simulated(s)
    run_dir = s.run_dir
    metrics_path = run_dir / "metrics.jsonl"
    if metrics_path.exists() and not resume:
        raise FileExistsError(f"{run_dir} already holds a run; pass resume to continue it or choose another run name")
    run_dir.mkdir(parents=True, exist_ok=True)
    dump(s, run_dir / CONFIG_NAME)
    lines = read_metrics(metrics_path)
    if s.bank.episodes > 0 and len(lines) < s.iterations:
        reference_scores(s, s.bank, Path(s.runs_dir))
    with SegmentStore(run_dir / "dataset") as store:
        learner = Learner(s.learner, store)
        if resume:
            learner.restore(run_dir / "checkpoints")
        if learner.version < 0:
            behaviour_cloning(s, learner)
            learner.save(run_dir / "checkpoints")
        for iteration in range(len(lines), s.iterations):
            if learner.version < iteration:  # the last drive's data is not trained on yet
                frames = store_frames(learner)
                steps = s.learner.round_steps(frames)
                log.info("training %d steps on %d frames for version %d", steps, frames, iteration)
                train_round(s, learner, steps)
                learner.save(run_dir / "checkpoints")
            line = run_iteration(s, learner, iteration)
            if s.bank.episodes > 0:
                line |= bank_score(s, learner, iteration)
            append_metrics(metrics_path, line)
            lines.append(line)
    return lines


def check_simulated(s: ExperimentSettings) -> None:
    """Refuse what one process cannot drive, before anything is written."""
    if s.backend not in SIMULATED:
        raise ValueError(f"an experiment drives a simulator: backend must be one of {SIMULATED}, not {s.backend!r}")
    if s.backend == "truck-sim":
        from services.actor.truck_sim_settings import SCENARIOS, TruckSimSettings

        if s.truck_scenario not in SCENARIOS:
            raise ValueError(f"unknown truck scenario {s.truck_scenario!r}; choose one of {SCENARIOS}")
        truck_hz = TruckSimSettings().policy_hz
        if s.world.policy_hz != truck_hz:
            raise ValueError(f"the simulated truck steps at {truck_hz:g} Hz; policy_hz {s.world.policy_hz:g} applies to highway-env only")


def train_round(s: ExperimentSettings, learner: Learner, steps: int) -> None:
    """`steps` gradient steps and a new version; its loss curve goes to losses/v<version>.jsonl."""
    losses = LossLog(s.loss_log_every)
    learner.train(steps, on_step=losses.on_step)
    learner.publish()
    losses.save(s.run_dir / "losses" / f"v{learner.version}.jsonl")


def behaviour_cloning(s: ExperimentSettings, learner: Learner) -> None:
    """Iteration 0's data and training: noisy expert demonstrations, then BC; publishes version 0."""
    start = time.perf_counter()
    log.info("iteration 0: the expert demonstrates for %.1f simulated minutes", s.bc_minutes)
    demo = dataclasses.replace(s.backtrack, mode="demo")
    metrics, kept = drive(
        s,
        learner,
        ZeroPolicy(),
        seed=demonstration_seed(s.seed),
        minutes=s.bc_minutes,
        backtrack=demo,
        overseer=s.overseer,
        noise=SteeringNoise(s.noise, seed=s.seed),
    )
    log.info(
        "iteration 0: %d demonstration frames (%d episodes, %d ended in a failure); training %d steps",
        kept.frames,
        metrics.episodes,
        metrics.crashes + metrics.departures,
        s.learner.bc_steps,
    )
    train_round(s, learner, s.learner.bc_steps)
    log.info("iteration 0: version 0 ready in %.0f s", time.perf_counter() - start)


def run_iteration(s: ExperimentSettings, learner: Learner, iteration: int) -> dict:
    """Version `iteration` drives under oversight; the steps its collection mode keeps join the data set."""
    start = time.perf_counter()
    version = learner.version
    policy = LearnedPolicy(s.learner.model, learner.weights())
    steps = StepLog(policy) if s.record_steps else None
    if steps is not None:
        policy.track_subgoals(s.k)
    log.info("iteration %d: version %d drives for %.1f simulated minutes (%s)", iteration, version, s.minutes_per_iteration, s.collect)
    lfd = s.collect == "lfd"  # the reference: the expert demonstrates, as at iteration 0, and the policy is only scored
    metrics, kept = drive(
        s,
        learner,
        ZeroPolicy() if lfd else policy,
        seed=iteration_seed(s.seed, iteration),
        minutes=s.minutes_per_iteration,
        backtrack=s.backtrack,
        overseer=s.overseer,
        noise=SteeringNoise(s.noise, seed=iteration_seed(s.seed, iteration)) if lfd else None,
        on_step=None if steps is None else steps.on_step,
    )
    if steps is not None:
        steps.save(s.run_dir / "steps" / f"iter-{iteration}.npz")
    frames_added = kept.frames
    log.info(
        "iteration %d: %.1f m and %.1f s without intervention, %d takeovers, %d frames kept",
        iteration,
        metrics.distance_without_intervention,
        metrics.time_without_intervention,
        metrics.takeovers,
        frames_added,
    )
    return iteration_line(iteration, version, metrics, frames_added, kept.segments, kept.expert_frames, learner, time.perf_counter() - start)


def bank_score(s: ExperimentSettings, learner: Learner, iteration: int) -> dict:
    """The ``bank_*`` fields of version `iteration`'s line: its score on the fixed test bank."""
    start = time.perf_counter()
    policy = LearnedPolicy(s.learner.model, learner.weights())
    score = score_bank(s, s.bank, policy, on_episode=lambda e: log.info("iteration %d: %s", iteration, describe_episode(e, s.bank.episodes)))
    p = score["pooled"]
    log.info(
        "iteration %d: on the test bank %.1f m without intervention, %.2f interventions per km, %d failures",
        iteration,
        p["distance_without_intervention"],
        p["interventions_per_km"] or 0.0,
        p["failures"],
    )
    return bank_fields(score, bank_key(s, s.bank)) | {"bank_s": time.perf_counter() - start}


class Kept:
    """The learner's sink for one drive, counting the segments and labelled frames the drive
    produced (stored now, or already stored by the interrupted drive a resumed run repeats)."""

    def __init__(self, learner: Learner):
        self.learner, self.segments, self.frames, self.expert_frames = learner, 0, 0, 0

    def __call__(self, segment) -> None:
        self.segments += 1
        self.frames += segment.n_labelled
        self.expert_frames += expert_labels(segment)
        self.learner.add(segment)


def drive(s, learner, policy, seed, minutes, backtrack, overseer, noise=None, on_step=None) -> tuple[RolloutMetrics, Kept]:
    """One actor drives `minutes` under the overseer; every segment goes straight into the learner."""
    vehicle = make_vehicle(BackendSettings(backend=s.backend, world=s.world, truck_scenario=s.truck_scenario), seed)
    kept = Kept(learner)
    adder = Backtracker(backtrack, sink=kept, actor_id=ACTOR_ID)
    limit = policy_steering_limit(overseer.danger.policy_jerk_mps3, vehicle.control_hz)
    link = LocalOverseerLink(Overseer(overseer), ACTOR_ID)
    ask = backtrack.mode == "dagger"
    actor = Actor(ACTOR_ID, vehicle, policy, link, [adder], on_step=on_step, demonstration=noise, steering_limit=limit, ask_expert=ask)
    try:
        return actor.run(minutes * 60.0), kept
    finally:
        vehicle.disconnect()
