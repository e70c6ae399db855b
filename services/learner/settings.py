"""The settings of a run, declared once: how the learner trains (`LearnerSettings`), the
paper's protocol (`ExperimentSettings`: `lfi experiment` runs it in one process, `lfi
learner` on the bus, `lfi up` hands it to the learner) and the learner process on the
bus (`LearnerServiceSettings`).

Each field is one option of those commands (common/options.py), its docstring the
option's `--help` line, its default the one `deploy/up.sh` has always run with. What
`resolved()` derives from the top-level choices (the learner's policy, k and seed, the
model's command branches and frame shape, the overseer's step rate and seed, the
collection mode) is no option. Every run writes its resolved settings to
``runs/<run>/config.toml`` (`common.settings.dump`); ``--config`` on the command that
wrote it reads the file back and reruns the run exactly. Nothing here loads torch, so
`lfi --help` stays instant::

    s = build(ExperimentSettings, given={("iterations",): 2}).resolved()
    s.learner.model.n_commands      # 3: follow, left, right, the highway's commands
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field
from pathlib import Path

from common import keys
from common.backends import BackendName, TruckScenario, backend_kind
from common.bank import TestBank
from common.bus import BusSettings
from common.collection import IN_PROCESS_MODES, BacktrackSettings, CollectionMode, NoiseSettings
from common.model_settings import ModelSettings
from common.oversight import OverseerSettings, overseer_profile
from common.policy_kind import PolicyKind
from common.settings import ADVANCED, BUS, HIDDEN, LEARNING, RUN, WORLD, flag, only, panel, without
from common.world import WorldSettings
from services.learner.device_choices import Device, Precision
from services.learner.weighting import parse_weighting

BUS_RUN = "default"
"""The run every service on the bus joins when no --run names one."""


class NegativeSampling(enum.StrEnum):
    """Which steps the triplet's random frame o_r may be (the paper asks only τ ≠ t + k)."""

    NEAR = "near"
    """Not within ±k steps of t + k in the same episode: a frame a few steps from the
    sub-goal looks like it, and pushing it away fights the positive pair (the default)."""
    TARGET = "target"
    """Not t + k itself: the paper's τ ≠ t + k, read literally."""
    ANY = "any"
    """Any step of the data set, t + k included (uniform)."""


@dataclass
class LearnerSettings:
    """How the learner trains."""

    policy: PolicyKind = field(default=PolicyKind.subgoal, metadata=HIDDEN)
    """branched (Codevilla et al.) or subgoal (the paper's hierarchy); the experiment's --policy."""
    k: int = field(default=5, metadata=HIDDEN)
    """Sub-goal horizon: the goal is the observation k steps ahead; the experiment's --k."""
    batch_size: int = 64
    """Steps sampled per gradient step."""
    lr: float = 3e-4
    """Adam learning rate (the paper's 1e-5 barely moves our small encoder trained from scratch)."""
    bc_steps: int = 400
    """Gradient steps of iteration 0 (behaviour cloning on the demonstrations)."""
    steps_per_iteration: int = field(default=250, metadata=flag("train-steps"))
    """Gradient steps after each later iteration's data joins the set."""
    train_epochs: float = field(default=0.0, metadata=panel(ADVANCED))
    """When above 0, each later round trains this many passes over the labelled frames
    (batches of `batch_size`) if that is more than `train-steps`, so the training grows with
    the data set; 0 keeps the fixed `train-steps` whatever the data size."""
    steer_weight: float = field(default=0.0, metadata=panel(ADVANCED))
    """Weight of the steering term in L_Bottom = BCE(brake) + w·(steer − ŝteer)² (the paper's 1); 0: one over the
    variance of the data set's steering labels, so that the steering term starts near 1 like the brake's
    cross-entropy (on the highway the labels vary by ~0.003 full lock², so at 1 the steering barely trains)."""
    command_balance: float = field(default=0.5, metadata=panel(ADVANCED))
    """The share of each batch drawn with every command equally likely (then a step of that command uniformly);
    the rest uniformly over all steps. Lane changes are ~3 % of the highway's steps each; 0: uniform (the paper)."""
    sample_weights: str = field(default="uniform", metadata=panel(ADVANCED))
    """How likely each sample class is drawn (services/learner/sample_classes.py): uniform (every labelled step alike,
    the paper's), iwr (interventions half of every batch, Mandlekar et al. 2020), sirius (demonstrations keep their
    share, interventions 50 %, the 0.75 s of policy steps before a takeover 0.2 %, the rest the policy's other steps;
    Liu et al. 2023), or class=weight,... with classes demonstration, intervention, pre_intervention, backtracked,
    post_intervention, policy (relative weights per sample; a class left out weighs 1)."""
    augment_pad: int = field(default=0, metadata=panel(ADVANCED))
    """Random-shift augmentation, pixels (0 turns it off; this project's default before: 4, which is ±1 m across
    the road at 4 px/m, more than the offsets the expert steers by)."""
    negatives: NegativeSampling = field(default=NegativeSampling.NEAR, metadata=panel(ADVANCED))
    """The triplet's random frame o_r: near keeps it more than k steps from o_{t+k} in the
    same episode, target only excludes o_{t+k} (the paper's τ ≠ t + k), any allows any step."""
    seed: int = field(default=0, metadata=HIDDEN)
    """Seed of sampling, augmentation, dropout and the initial weights; the experiment's --seed."""
    threads: int = field(default=2, metadata=panel(RUN))
    """torch CPU threads (fixed, for reproducibility)."""
    device: Device = field(default=Device.auto, metadata=panel(RUN))
    """Where to train: auto (a GPU if torch sees one), cpu or cuda (an error without one)."""
    precision: Precision = field(default=Precision.auto, metadata=panel(RUN))
    """fp32, or bf16 (autocast; weights stay float32); auto: bf16 where the device computes it natively (AMX/AVX-512 BF16 CPUs, recent GPUs)."""
    prefetch: int | None = field(default=None, metadata=panel(ADVANCED))
    """Batches prepared ahead in a background thread while one trains; 0: none, drawn in the training loop; unset: 2 on
    a GPU, 0 on the CPU (where that thread takes cores from torch's own: 20-30 % fewer samples/s on 2 cores)."""
    checkpoints_kept: int = field(default=3, metadata=panel(ADVANCED))
    """Checkpoints kept in <run>/checkpoints, the newest (each holds the model and Adam's moments: ~20 MB for the small encoder)."""
    model: ModelSettings = field(default_factory=ModelSettings, metadata=only("encoder", "dropout") | panel(ADVANCED))
    """The network; its shape follows the policy, the backend's commands and the world's frames."""

    def round_steps(self, labelled_frames: int) -> int:
        """Gradient steps of a round after iteration 0 on a data set of `labelled_frames`."""
        return max(self.steps_per_iteration, math.ceil(self.train_epochs * labelled_frames / self.batch_size))

    def __post_init__(self):
        if self.batch_size < 1 or self.threads < 1 or self.checkpoints_kept < 1:
            raise ValueError(f"batch_size, threads and checkpoints_kept must be at least 1, got {self.batch_size}, {self.threads} and {self.checkpoints_kept}")
        if min(self.bc_steps, self.steps_per_iteration, self.augment_pad, self.prefetch or 0, self.train_epochs) < 0:
            raise ValueError("bc_steps, steps_per_iteration (train steps), train_epochs, augment_pad and prefetch cannot be negative")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if not self.steer_weight >= 0:
            raise ValueError(f"steer_weight must be positive, or 0 for one over the labels' variance, got {self.steer_weight}")
        parse_weighting(self.sample_weights)  # a ValueError naming the presets and classes
        if not 0.0 <= self.command_balance <= 1.0:
            raise ValueError(f"command_balance must be a share in [0, 1], got {self.command_balance}")

    def resolved(self) -> LearnerSettings:
        """The model settings follow the learner's policy choice."""
        return dataclasses.replace(self, model=dataclasses.replace(self.model, policy=self.policy))


@dataclass
class ExperimentSettings:
    """One run of the paper's protocol: behaviour cloning at iteration 0, then drive under the overseer, collect, retrain."""

    run: str | None = field(default=None, metadata=panel(RUN))
    """Run name: the folder <runs-dir>/<run> and, on the bus, the key space lfi/<run> (unset: lfi experiment
    <world>-<policy>-<collect>-k<k>-s<seed>, lfi up <world>-<policy>-<collect>-<date>-<time>)."""
    runs_dir: str = field(default="runs", metadata=panel(RUN))
    """Where runs are written."""
    policy: PolicyKind = field(default=PolicyKind.subgoal, metadata=panel(LEARNING))
    """subgoal (the paper's hierarchy) or branched (Codevilla et al.)."""
    collect: CollectionMode = field(default=CollectionMode.lbb, metadata=panel(LEARNING))
    """Collection mode after iteration 0: demo, col or lbb (learning by backtracking); references, one process only: dagger, lfd."""
    k: int = field(default=5, metadata=panel(LEARNING))
    """Sub-goal horizon k, steps (the paper's best: 5); also the look-ahead kept in every segment."""
    iterations: int = field(default=4, metadata=panel(RUN))
    """Iterations, counting iteration 0 (behaviour cloning); each evaluates one policy version."""
    minutes_per_iteration: float = field(default=1.5, metadata=panel(RUN))
    """Simulated minutes the policy drives under oversight per iteration (each actor, on the bus)."""
    bc_minutes: float = field(default=3.0, metadata=panel(RUN))
    """Simulated minutes of expert demonstration for iteration 0 (each actor, on the bus; the paper: 30)."""
    seed: int = field(default=0, metadata=panel(RUN))
    """Seed of the worlds, the overseer, sampling and the initial weights."""
    backend: BackendName = field(default=BackendName.highway, metadata=panel(WORLD))
    """What the actors drive: highway (highway-env), truck-sim or truck; sets the policy's command branches."""
    truck_scenario: TruckScenario = field(default=TruckScenario.mixed, metadata=panel(WORLD))
    """truck-sim: mixed (each episode draws one of the four commands' scenarios) or one command's name."""
    loss_log_every: int = field(default=25, metadata=panel(ADVANCED))
    """Gradient steps per line of losses/v<version>.jsonl (the mean of the window; one process only)."""
    record_steps: bool = field(default=True, metadata=panel(ADVANCED))
    """Write steps/iter-<i>.npz for each drive and compute the live sub-goal distance (one process only)."""
    bank: TestBank = field(default_factory=TestBank, metadata=only(renamed={"episodes": "bank-episodes", "episode_seconds": "bank-seconds"}) | panel(ADVANCED))
    """The fixed test bank each version is also scored on after its drive (services/lab/experiments/evaluate.py; one process only):
    its episodes (0: none) and their length; the reference drivers' scores are kept in <runs-dir>/bank-references.json."""
    world: WorldSettings = field(default_factory=WorldSettings, metadata=only("scenario", "traffic", "policy_hz") | panel(WORLD))
    """The highway-env world (its scenario, traffic and step rate as options, the rest in a config file)."""
    overseer: OverseerSettings = field(
        default_factory=OverseerSettings, metadata=only(renamed={"delay.seconds": "delay", "delay.jitter": "jitter"}) | panel(WORLD)
    )
    """The simulated overseer (its reaction delay as options, the rest in a config file)."""
    backtrack: BacktrackSettings = field(default_factory=BacktrackSettings, metadata=only("m", "m_post") | panel(LEARNING))
    """How steps become segments (M and M' as options; the mode and k follow --collect and --k)."""
    learner: LearnerSettings = field(default_factory=LearnerSettings, metadata=panel(LEARNING))
    """How the learner trains."""
    noise: NoiseSettings = field(default_factory=NoiseSettings, metadata=HIDDEN)
    """Steering noise of the demonstrations (a config file's)."""

    def __post_init__(self):
        if self.run is not None:
            keys.validate_name(self.run, "run")  # the folder <runs-dir>/<run>; on the bus, the key space lfi/<run>
        if self.iterations < 1:
            raise ValueError(f"iterations must be at least 1, got {self.iterations}")
        for name in ("minutes_per_iteration", "bc_minutes"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.k < 0:
            raise ValueError(f"k must be >= 0, got {self.k}")

    def rebase(self, base: ExperimentSettings | None = None) -> ExperimentSettings:
        """The defaults for this backend (`common.settings.build`): `base` (default
        `ExperimentSettings()`) with the overseer profile that suits the backend's scale."""
        base = ExperimentSettings() if base is None else base
        return dataclasses.replace(base, overseer=overseer_profile(backend_kind(self.backend).overseer_profile))

    @property
    def world_name(self) -> str:
        """The world driven, as run names spell it: the highway-env scenario, or truck-<truck scenario>."""
        return str(self.world.scenario) if self.backend == BackendName.highway else f"truck-{self.truck_scenario}"

    def resolved(self) -> ExperimentSettings:
        """Copy with the run named and the top-level choices pushed into the component settings."""
        commands = backend_kind(self.backend).commands
        world = self.world.resolved()
        model = dataclasses.replace(self.learner.model, n_commands=len(commands), frame_stack=world.frame_stack, frame_size=world.frame_size)
        return dataclasses.replace(
            self,
            run=self.run or f"{self.world_name}-{self.policy}-{self.collect}-k{self.k}-s{self.seed}",
            world=world,
            overseer=dataclasses.replace(self.overseer, policy_hz=world.policy_hz, seed=self.seed),
            backtrack=dataclasses.replace(self.backtrack, mode=self.collect, k=self.k),
            learner=dataclasses.replace(self.learner, policy=self.policy, k=self.k, seed=self.seed, model=model).resolved(),
        )

    @property
    def run_dir(self) -> Path:
        return Path(self.runs_dir) / str(self.run)


@dataclass
class IngestSettings:
    """What the learner admits into its data set, per segment and per actor (services/learner/admission.py)."""

    max_segment_steps: int = 3000
    """Longest segment taken, steps (a segment never spans episodes, 600 steps at the default 120 s and 5 Hz); with the
    data set's frame shape it sets the byte cap a segment is refused by before it is parsed (21 MB for 84x84 frames)."""
    quota_window_s: float = 60.0
    """The window each actor's quota counts over, s."""
    quota_segments: int = 1000
    """Segments one actor may send per window (re-sends included); past it the actor is told to retry later."""
    quota_mb: float = 512.0
    """Megabytes one actor may send per window (the fastest simulator here, demonstrating, sends about 170)."""

    def __post_init__(self):
        if self.max_segment_steps < 1 or self.quota_segments < 1 or not (self.quota_window_s > 0 and self.quota_mb > 0):
            raise ValueError(f"ingest settings must be positive: {self}")


class Schedule(enum.StrEnum):
    """How the learner paces the actors."""

    sync = "sync"
    """The paper's protocol: every actor drives iteration i with version i; the learner waits for all, then trains."""
    async_ = "async"
    """Actors drive continuously and take weights as they come; the learner trains continuously."""


@dataclass
class LearnerServiceSettings:
    """The learner process (`lfi learner`): the experiment's protocol plus how to run it on the bus."""

    experiment: ExperimentSettings = field(
        default_factory=lambda: ExperimentSettings(run=BUS_RUN), metadata=without("loss_log_every", "record_steps", "bank", "world.policy_hz")
    )
    """The protocol (run name default: the bus's `default`); what only one process uses, and the
    actors' step rate (their own), stay settings of the file."""
    schedule: Schedule = field(default=Schedule.sync, metadata=panel(LEARNING))
    """sync (the paper's iteration barrier) or async (actors and learner never wait for each other)."""
    min_actors: int = field(default=1, metadata=panel(RUN))
    """Actors that must be alive before the first phase starts."""
    phase_timeout_s: float = field(default=900.0, metadata=flag("phase-timeout") | panel(ADVANCED))
    """Drop an actor from a phase when it has not reported this long after the phase began, s; with no report at all, announce the phase again."""
    phase_attempts: int = field(default=3, metadata=panel(ADVANCED))
    """Phase timeouts in a row with no report at all before the learner gives up (exit status 3; --resume continues)."""
    publish_every: int = field(default=200, metadata=panel(ADVANCED))
    """async: gradient steps trained after each batch of the actors' reports (a round); at most this many between published versions."""
    publish_interval_s: float = field(default=5.0, metadata=flag("publish-interval") | panel(ADVANCED))
    """async: also publish a version whenever a round has trained this long, s, before its publish-every steps are done
    (the same gradient steps, published sooner); 0: only after every publish-every steps."""
    weights_bf16: bool = field(default=False, metadata=panel(ADVANCED))
    """Publish the weights as bfloat16: half the bytes to every actor, each weight rounded to 8 significant bits (actors widen them to float32 again)."""
    disk_full_wait_s: float = field(default=30.0, metadata=flag("disk-full-wait") | panel(ADVANCED))
    """While the disk is full the run pauses: a checkpoint or metrics line is tried again this often, s (ingest answers "disk full" meanwhile)."""
    ingest: IngestSettings = field(default_factory=IngestSettings, metadata=panel(ADVANCED))
    """What the learner admits: the longest segment and each actor's quota."""
    bus: BusSettings = field(default_factory=BusSettings, metadata=panel(BUS))
    """How the learner joins the bus."""

    def __post_init__(self):
        if self.experiment.run is not None:
            keys.validate_name(self.experiment.run, "run")  # the bus's key space lfi/<run>
        refuse_on_the_bus(self.experiment.collect)
        if self.min_actors < 0 or self.publish_every < 1 or not self.phase_timeout_s > 0 or not self.disk_full_wait_s > 0 or self.phase_attempts < 1:
            raise ValueError("min_actors must be >= 0, publish_every >= 1, phase_timeout_s and disk_full_wait_s positive and phase_attempts >= 1")
        if not (self.publish_interval_s >= 0 and math.isfinite(self.publish_interval_s)):
            raise ValueError(f"publish_interval_s must be >= 0 (0: publish by steps only), got {self.publish_interval_s}")

    def rebase(self, base: LearnerServiceSettings | None = None) -> LearnerServiceSettings:
        """The defaults for the experiment's backend (its overseer profile, as `ExperimentSettings.rebase`)."""
        base = LearnerServiceSettings() if base is None else base
        return dataclasses.replace(base, experiment=self.experiment.rebase(base.experiment))

    def resolved(self) -> LearnerServiceSettings:
        return dataclasses.replace(self, experiment=self.experiment.resolved())


def refuse_on_the_bus(collect: str) -> None:
    """The reference modes run in one process only (`common.collection.IN_PROCESS_MODES`): a clear error on the bus."""
    if collect in IN_PROCESS_MODES:
        raise ValueError(f"--collect {collect} is a reference mode of lfi experiment and lfi sweep (one process); on the bus choose demo, col or lbb")


def resolves(settings: ExperimentSettings | LearnerServiceSettings, _chosen: frozenset[str]) -> None:
    """A command's check, before anything is created: the settings resolve (a world whose
    rates divide), and the learner's device and precision are to be had here."""
    from services.learner.device import check_available  # torch: only once a command runs

    resolved = settings.resolved()
    learner = resolved.learner if isinstance(resolved, ExperimentSettings) else resolved.experiment.learner
    check_available(learner.device, learner.precision)


@dataclass
class DatasetCheckSettings:
    """Where `lfi dataset check` and `lfi dataset repair` find a run's store."""

    runs_dir: str = "runs"
    """Where runs are written: the store is <runs-dir>/<run>/dataset, its checkpoints <runs-dir>/<run>/checkpoints."""
