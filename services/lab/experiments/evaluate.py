"""A driver scored on the fixed test bank: `lfi evaluate RUN|CHECKPOINT` and every iteration of `lfi experiment`.

The bank (`common.bank.TestBank`) is a few episodes, each reset with its own seed of
`common.seeding.bank_seed` (a range no demonstration or iteration ever uses), driven
under the run's own overseer and world; a learned policy's steering is held to the
limit the experiment holds it to (`services.actor.steering_limit`). Each episode gets a
fresh actor and overseer, and the overseer's delay draws are seeded from the episode's
seed and a fixed overseer seed (`BANK_OVERSEER_SEED`, not the run's), so episode j is
the same traffic for every driver, run and seed, whatever was driven before it, and two
drivers' scores on it can be compared pair by pair.

Per episode and pooled over the bank: time and distance without intervention
(`common.metrics`), takeovers, takeovers per minute the policy drove, interventions per
km (pooled: takeovers over the policy's kilometres in all episodes), failures past the
overseer (crashes and departures), takeovers by cause (the danger reason p_c gave at
the start of the streak that triggered each: "departure", the steering's doing, or
"collision", a gap the brake must keep or a vehicle alongside; `Overseer.takeover_cause`),
and lane-change command success (completed / (completed + abandoned): commands still
under way when an episode ends are not counted).

The reference drivers (`Driver`) are scored on the same bank: the constant (straight,
never brakes), straight with the expert's brake, and the overseer's expert itself
(held to the policy's steering limit unless told otherwise). The experiment keeps their
scores per (world, overseer, bank) in ``<runs-dir>/bank-references.json`` under
`bank_key`, so every cell of a sweep shares one computation::

    score = score_bank(settings, TestBank(episodes=2, episode_seconds=30.0), ZeroPolicy())
    score["pooled"]["interventions_per_km"], [e["takeovers"] for e in score["episodes"]]
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import hashlib
import json
import logging
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from common.bank import TestBank
from common.oversight import OverseerSettings
from common.seeding import bank_seed
from common.settings import only

if TYPE_CHECKING:  # numpy comes with them: a command line's --help loads none of it
    from common.metrics import RolloutMetrics

log = logging.getLogger(__name__)

ACTOR_ID = "bank"
BANK_OVERSEER_SEED = 0
"""The overseer's seed on the bank (its delay draws also depend on each episode's seed)."""
CAUSES = ("departure", "collision")
"""p_c's danger reasons (services/overseer/danger.py), the causes a takeover is counted by."""
CAUSE_NAMES = {"departure": "steer", "collision": "brake"}
"""How the tables name them: what the expert's takeover had to do."""
REFERENCE_FILE = "bank-references.json"
"""The reference drivers' bank scores, in a runs dir: bank key -> settings and scores per driver."""
SUMMED = ("steps", "sim_time", "distance", "autonomous_time", "autonomous_distance", "takeovers", "takeover_steps", "crashes", "departures")
"""The `RolloutMetrics` counts an episode adds to the pool."""


class Driver(enum.StrEnum):
    """A reference driver scored on the bank instead of a learned policy."""

    constant = "constant"
    """Straight ahead, never braking (the zero policy)."""
    expert_brake = "expert-brake"
    """Straight ahead, braking when the overseer's expert would."""
    expert = "expert"
    """The overseer's expert driving."""


@dataclass
class EvaluateSettings:
    """`lfi evaluate`: one driver on the fixed test bank, under a run's overseer and world."""

    bank: TestBank = field(default_factory=TestBank, metadata=only(renamed={"episodes": "episodes", "episode_seconds": "episode-seconds"}))
    """The test bank: how many episodes, how long each."""
    driver: Driver | None = None
    """A reference driver instead of the run's policy: constant (straight, never brakes), expert-brake
    (straight, the expert's brake) or expert (the overseer's expert); without a run, on the default world and overseer."""
    version: int | None = None
    """The policy version to score, from the run's checkpoints (default: its latest; only the newest few are kept)."""
    hold_expert: bool = True
    """Hold the expert reference driver's steering to the policy's steering limit, as a learned policy's is."""


# -- one driver on the bank ---------------------------------------------------------------


def bank_overseer(overseer: OverseerSettings, control_hz: float) -> OverseerSettings:
    """The run's overseer as the bank runs it: at the vehicle's step rate, seeded by the bank, not the run."""
    return dataclasses.replace(overseer, policy_hz=control_hz, seed=BANK_OVERSEER_SEED)


def bank_backend(s, bank: TestBank):
    """The run's vehicle (`BackendSettings`) with the world's episodes as long as the bank's."""
    from services.actor.backends import BackendSettings

    return BackendSettings(backend=s.backend, world=dataclasses.replace(s.world, episode_seconds=bank.episode_seconds), truck_scenario=s.truck_scenario)


def bank_key(s, bank: TestBank) -> str:
    """A hash of what decides the bank's episodes for a run `s` (an `ExperimentSettings`): its vehicle,
    world and overseer as the bank drives them, and the bank: equal for every seed of a sweep's group."""
    from services.actor.backends import backend_info

    backend = bank_backend(s, bank)
    what = {
        "backend": str(s.backend),
        "truck_scenario": str(s.truck_scenario),
        "world": dataclasses.asdict(backend.world.resolved()),
        "overseer": dataclasses.asdict(bank_overseer(s.overseer, backend_info(backend).control_hz)),
        "bank": dataclasses.asdict(bank),
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:16]


def reference_policy(driver: Driver, overseer: OverseerSettings):
    """The policy of a reference driver (the expert's from the overseer's settings)."""
    from services.actor.policies import CleanExpert, ExpertBrake, ZeroPolicy
    from services.overseer.expert import Expert

    if driver == Driver.constant:
        return ZeroPolicy()
    return (ExpertBrake if driver == Driver.expert_brake else CleanExpert)(Expert(overseer.expert))


def score_bank(
    s,
    bank: TestBank,
    policy,
    held: bool = True,
    indices: Iterable[int] | None = None,
    on_episode: Callable[[dict], None] | None = None,
    on_step: Callable[[dict], None] | None = None,
) -> dict:
    """`policy` on the bank's episodes (`indices`, default all) under `s`'s overseer and world; its steering
    held to the policy's limit unless not `held`. {"episodes": [per episode], "pooled": `pooled`}."""
    from services.actor.backends import make_vehicle
    from services.actor.steering_limit import policy_steering_limit

    vehicle = make_vehicle(bank_backend(s, bank), seed=bank_seed(0))
    vehicle.connect()
    try:
        overseer = bank_overseer(s.overseer, vehicle.control_hz)
        limit = policy_steering_limit(overseer.danger.policy_jerk_mps3, vehicle.control_hz) if held else None
        episodes = []
        for i in range(bank.episodes) if indices is None else indices:
            episode = {"episode": i, **score_episode(vehicle, policy, bank_seed(i), bank.episode_seconds, overseer, limit, on_step)}
            episodes.append(episode)
            if on_episode is not None:
                on_episode(episode)
    finally:
        vehicle.disconnect()
    return {"episodes": episodes, "pooled": pooled(episodes)}


def score_episode(vehicle, policy, seed: int, seconds: float, overseer_settings: OverseerSettings, limit, on_step=None) -> dict:
    """One bank episode, reset with `seed`, a fresh actor and overseer; its numbers (`episode_numbers`)."""
    from common.driving import DRIVER_EXPERT
    from services.actor.actor import Actor, LocalOverseerLink
    from services.overseer.overseer import Overseer

    overseer = Overseer(overseer_settings)
    causes = dict.fromkeys(CAUSES, 0)
    previous: list[int | None] = [None]

    def count(info: dict) -> None:
        step = info["step"]
        if step.step == 0:
            previous[0] = None  # as `MetricsTracker` counts: a takeover at an episode's first step is one
        if step.driver == DRIVER_EXPERT and previous[0] != DRIVER_EXPERT:
            cause = overseer.takeover_cause(ACTOR_ID) or "unknown"
            causes[cause] = causes.get(cause, 0) + 1
        previous[0] = step.driver
        if on_step is not None:
            on_step(info)

    hook = policy.watching(count) if hasattr(policy, "watching") else count
    actor = Actor(ACTOR_ID, vehicle, policy, LocalOverseerLink(overseer, ACTOR_ID), on_step=hook, steering_limit=limit)
    actor.run_episode(max_seconds=seconds, seed=seed)
    return episode_numbers(seed, actor.metrics.result(), actor.last_end_reason, causes, vehicle.lane_changes())


# -- the numbers (pure) ----------------------------------------------------------------------


def rate(count: float, amount: float) -> float | None:
    """count / amount, or None where there is nothing to divide by."""
    return count / amount if amount > 0 else None


def lane_change_success(lane_changes: dict[str, int] | None) -> float | None:
    """Completed over decided (completed + abandoned) lane-change commands; None without any."""
    if not lane_changes:
        return None
    return rate(lane_changes["completed"], lane_changes["completed"] + lane_changes["abandoned"])


def episode_numbers(seed: int | None, m: RolloutMetrics, end_reason: str | None, causes: dict, lane_changes: dict[str, int] | None) -> dict:
    """One episode's numbers: its `RolloutMetrics` (no kept frames), why it ended, the rates, causes and commands."""
    numbers = {k: v for k, v in m.to_dict().items() if k not in ("kept", "episodes")}
    return {
        "seed": seed,
        "end_reason": end_reason,
        **numbers,
        "takeovers_per_min": rate(m.takeovers, m.autonomous_time / 60.0),
        "interventions_per_km": rate(m.takeovers, m.autonomous_distance / 1000.0),
        "takeovers_by_cause": dict(causes),
        "lane_changes": lane_changes,
        "lane_change_success": lane_change_success(lane_changes),
    }


def pooled(episodes: list[dict]) -> dict:
    """The bank's episodes as one drive: the counts summed, `common.metrics`' measures and the rates of the sums."""
    from common.metrics import RolloutMetrics

    m = RolloutMetrics(**{k: sum(e[k] for e in episodes) for k in SUMMED}, episodes=len(episodes))
    causes: dict[str, int] = {}
    for e in episodes:
        for cause, n in e["takeovers_by_cause"].items():
            causes[cause] = causes.get(cause, 0) + n
    commands = [e["lane_changes"] for e in episodes if e["lane_changes"] is not None]
    lane_changes = {k: sum(c[k] for c in commands) for k in commands[0]} if commands else None
    return episode_numbers(None, m, None, causes, lane_changes) | {"episodes": len(episodes)}


def bank_fields(score: dict, key: str) -> dict:
    """What a metrics.jsonl line gains from a version's bank score: the pooled numbers as ``bank_*``, and per
    episode the counts a paired comparison needs (same episodes, same order, for every version and cell)."""
    p, episodes = score["pooled"], score["episodes"]
    fields = {"bank_key": key, "bank_episodes": len(episodes)}
    for name in (
        "distance_without_intervention",
        "time_without_intervention",
        "distance_without_intervention_or_failure",
        "time_without_intervention_or_failure",
        "autonomous_distance",
        "autonomous_time",
        "takeovers",
        "takeovers_per_min",
        "interventions_per_km",
        "failures",
        "takeovers_by_cause",
        "lane_change_success",
    ):
        fields[f"bank_{name}"] = p[name]
    for name in ("distance_without_intervention", "autonomous_distance", "takeovers", "failures"):
        fields[f"bank_episode_{name}"] = [e[name] for e in episodes]
    return fields


# -- the reference drivers' cache ------------------------------------------------------------


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive lock on `path` (created), for the processes of a sweep sharing one runs dir."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def read_references(runs_dir: Path) -> dict:
    """bank key -> {"settings": ..., "drivers": {driver: score}} from a runs dir ({} where none is kept)."""
    path = runs_dir / REFERENCE_FILE
    return json.loads(path.read_text()) if path.exists() else {}


def reference_scores(s, bank: TestBank, runs_dir: Path, say: Callable[[str], None] = log.info) -> dict[str, dict]:
    """Every reference driver's score on the bank for run `s`'s world and overseer: kept in
    ``runs_dir/bank-references.json``, or scored now (once for all the processes sharing the folder) and kept."""
    key = bank_key(s, bank)
    with _locked(runs_dir / (REFERENCE_FILE + ".lock")):
        missing = missing_references(s, bank, runs_dir)
        scores = {}
        for driver in missing:
            say(f"bank {key}: scoring the reference driver {driver} on {bank.episodes} episodes of {bank.episode_seconds:g} s")
            scores[driver.value] = score_bank(s, bank, reference_policy(driver, s.overseer))
        return _keep(s, bank, runs_dir, scores)


def missing_references(s, bank: TestBank, runs_dir: Path) -> list[Driver]:
    """The reference drivers whose scores on this bank (for run `s`) are not kept in `runs_dir` yet."""
    kept = read_references(runs_dir).get(bank_key(s, bank), {}).get("drivers", {})
    return [d for d in Driver if d.value not in kept]


def keep_references(s, bank: TestBank, runs_dir: Path, scores: dict[str, dict]) -> dict[str, dict]:
    """Add reference drivers' scores (driver name -> `score_bank`'s result, scored elsewhere) to the kept ones; returns all kept."""
    with _locked(runs_dir / (REFERENCE_FILE + ".lock")):
        return _keep(s, bank, runs_dir, scores)


def _keep(s, bank: TestBank, runs_dir: Path, scores: dict[str, dict]) -> dict[str, dict]:
    """`keep_references` with the lock held."""
    path = runs_dir / REFERENCE_FILE
    cache = read_references(runs_dir)
    entry = cache.setdefault(bank_key(s, bank), {"settings": {"world": s.world_name, "bank": dataclasses.asdict(bank)}, "drivers": {}})
    new = {driver: score for driver, score in scores.items() if driver not in entry["drivers"]}
    if new:
        entry["drivers"].update(new)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(cache, indent=1, sort_keys=True) + "\n")
        os.replace(tmp, path)
    return entry["drivers"]


# -- a run's policy ------------------------------------------------------------------------


def run_settings(run_dir: Path):
    """The resolved `ExperimentSettings` of a run, from its config.toml (`lfi experiment`'s, or `lfi learner`'s)."""
    from common.settings import CONFIG_NAME, build, load_toml
    from services.learner.settings import ExperimentSettings, LearnerServiceSettings

    config = run_dir / CONFIG_NAME
    if isinstance(load_toml(config).get("experiment"), dict):
        return build(LearnerServiceSettings, config=config).experiment.resolved()
    return build(ExperimentSettings, config=config).resolved()


def checkpoint_path(target: Path, version: int | None) -> tuple[Path, Path]:
    """(run folder, checkpoint file) for a run folder (its latest checkpoint, or `version`'s) or a checkpoint file."""
    from services.learner.checkpoints import LATEST, checkpoint_name, checkpoints

    if target.is_file():
        if version is not None:
            raise ValueError(f"{target} is one checkpoint: --version applies to a run folder")
        return target.resolve().parent.parent, target.resolve()
    folder = target / "checkpoints"
    path = folder / (LATEST if version is None else checkpoint_name(version))
    if not path.exists():
        kept = [v for v, _ in checkpoints(folder)] if folder.is_dir() else []
        raise FileNotFoundError(f"{path}: no such checkpoint (kept: versions {kept or 'none'})")
    return target, path.resolve()


def learned_policy(target: Path, version: int | None = None):
    """(the run's settings, its policy version on the weights of the checkpoint, the checkpoint file)."""
    import torch

    from common.models import build_model
    from common.weights import to_named_tensors
    from services.actor.policies import LearnedPolicy
    from services.learner.checkpoints import load_checkpoint

    run_dir, path = checkpoint_path(target, version)
    s = run_settings(run_dir)
    state = load_checkpoint(path)
    if state["policy"] != s.policy:
        raise ValueError(f"{path} holds a {state['policy']} policy; {run_dir}'s config says {s.policy}")
    with torch.random.fork_rng(devices=[]):
        model = build_model(s.learner.model)
    model.load_state_dict(state["model"])
    return s, LearnedPolicy(s.learner.model, to_named_tensors(model, int(state["version"]))), path


# -- the table ---------------------------------------------------------------------------------


COLUMNS = ("episode", "end", "dist w/o int. m", "time w/o int. s", "takeovers", "per min", "per km", "failures", "steer", "brake", "lane changes")


def _f(x: float | None, digits: int = 1) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def table_row(name: str, e: dict) -> list[str]:
    lc, causes = e["lane_changes"], e["takeovers_by_cause"]
    commands = "–" if not lc else f"{lc['completed']}/{lc['completed'] + lc['abandoned']}"
    return [
        name,
        e["end_reason"] or "",
        _f(e["distance_without_intervention"]),
        _f(e["time_without_intervention"]),
        str(e["takeovers"]),
        _f(e["takeovers_per_min"], 2),
        _f(e["interventions_per_km"], 2),
        str(e["failures"]),
        str(causes.get("departure", 0)),
        str(causes.get("collision", 0)),
        commands,
    ]


def format_score(score: dict, title: str) -> str:
    """The per-episode rows and the pooled one, as `lfi evaluate` prints them."""
    rows = [table_row(str(e["episode"]), e) for e in score["episodes"]] + [table_row("all", score["pooled"])]
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(COLUMNS)]
    lines = [title, " | ".join(c.rjust(w) for c, w in zip(COLUMNS, widths))]
    lines += [" | ".join(v.rjust(w) for v, w in zip(r, widths)) for r in rows]
    p = score["pooled"]
    lines.append(
        "takeovers by cause: steer = p_c's departure, brake = its collision (a gap ahead or a vehicle alongside); "
        f"lane changes: completed/decided, {_f(None if p['lane_change_success'] is None else 100 * p['lane_change_success'], 0)} % pooled"
    )
    return "\n".join(lines)


def describe_episode(e: dict, total: int) -> str:
    """A progress line for one scored episode."""
    causes = e["takeovers_by_cause"]
    return (
        f"bank episode {e['episode'] + 1}/{total}: {e['distance_without_intervention']:.0f} m without intervention, "
        f"{e['takeovers']} takeovers (steer {causes.get('departure', 0)}, brake {causes.get('collision', 0)}), "
        f"{e['failures']} failures, ended by {e['end_reason'] or 'the bank'}"
    )


# -- a run's versions, after it ended ----------------------------------------------------------


def score_versions(run_dir: Path, bank: TestBank, lines: list[dict], say: Callable[[str], None] = log.info) -> list[dict]:
    """`lines` (a run's metrics) each with the ``bank_*`` fields of its policy version on `bank`, driven from the
    run's checkpoints (a line whose version's checkpoint is no longer kept stays as it is)."""
    from services.learner.checkpoints import CheckpointError

    scored = []
    for line in lines:
        version = int(line["policy_version"])
        try:
            s, policy, _ = learned_policy(run_dir, version)
        except (FileNotFoundError, CheckpointError) as e:
            say(f"version {version}: not scored on the test bank ({e})")
            scored.append(line)
            continue
        score = score_bank(s, bank, policy)
        say(f"version {version}: {score['pooled']['distance_without_intervention']:.1f} m without intervention on the test bank")
        scored.append(line | bank_fields(score, bank_key(s, bank)))
    return scored


def format_references(references: dict[str, dict]) -> str:
    """One line per reference driver: its pooled distance without intervention, interventions per km and lane changes on the bank."""
    out = []
    for name, score in references.items():
        p = score["pooled"]
        success = p.get("lane_change_success")
        changes = "-" if success is None else f"{100 * success:.0f} %"
        out.append(
            f"reference {name:>12}: {p['distance_without_intervention']:8.1f} m w/o int. | {_f(p['interventions_per_km'], 2):>6} /km | lane changes {changes}"
        )
    return "\n".join(out)
