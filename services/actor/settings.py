"""The settings of one actor process (`lfi actor`), apart from the service that runs by
them (services/actor/service.py), so that the command line offers them without loading
torch or a simulator. Each field is one option of `lfi actor` (its docstring the
`--help` line) and one key of its `--config FILE.toml`; the steering noise and the
spool folder are set in the file only::

    settings = build(ActorServiceSettings, given={("vehicle", "backend"): "truck-sim"})
    ActorService(session, settings).run(stop)
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common import keys
from common.bus import BusSettings
from common.collection import NoiseSettings
from common.model_settings import Encoder
from common.policy_kind import PolicyKind
from common.settings import ADVANCED, BUS, HIDDEN, LEARNING, RUN, WORLD, flag, panel
from services.actor.backends import BackendSettings


@dataclass
class LinkSettings:
    """How the actor waits for its verdicts."""

    verdict_wait_log_s: float = 2.0
    """Say that the car is waiting for an overseer after this long without a verdict, s."""
    resend_s: float = 0.5
    """Lockstep: send a state again when its verdict has not come for this long, s (the wait doubles, up to 4 s)."""
    verdict_timeout_s: float = 120.0
    """Lockstep: with no verdict for one state for this long, resends and all, the actor ends with an error, s."""

    def __post_init__(self):
        if not (0 < self.resend_s <= self.verdict_timeout_s and self.verdict_wait_log_s > 0):
            raise ValueError(f"verdict waits need 0 < resend_s <= verdict_timeout_s and verdict_wait_log_s > 0: {self}")


@dataclass
class ActorServiceSettings:
    """One actor process."""

    run: str = field(default="default", metadata=panel(RUN))
    """Run name: the key space lfi/<run> and the folder <runs-dir>/<run>."""
    actor_id: str = field(default="car-0", metadata=flag("id") | panel(RUN))
    """This actor's id (unique within the run)."""
    seed: int = field(default=0, metadata=panel(RUN))
    """World seed of this actor (give each actor its own)."""
    vehicle: BackendSettings = field(default_factory=BackendSettings, metadata=panel(WORLD))
    """What this actor drives: highway-env, the pybullet truck, or the real truck."""
    noise: NoiseSettings = field(default_factory=NoiseSettings, metadata=HIDDEN)
    policy: PolicyKind = field(default=PolicyKind.subgoal, metadata=panel(LEARNING))
    """Policy kind of the run's weights (the weights message says it too; a mismatch is refused)."""
    encoder: Encoder = field(default=Encoder.small, metadata=panel(LEARNING))
    """ψ's trunk of the run's weights: small or resnet (the learner's --encoder)."""
    runs_dir: str = field(default="runs", metadata=panel(RUN))
    """Where <runs-dir>/<run>/spool/<id> (its unacknowledged segments) lives."""
    spool_dir: str | None = field(default=None, metadata=HIDDEN)
    """Where unacknowledged segments wait (default <runs-dir>/<run>/spool/<id>)."""
    weights_key: str | None = field(default=None, metadata=panel(BUS))
    """The learner's public key, which every weights message must be signed by (default <runs-dir>/<run>/signing/weights.pub;
    another host's actors get a copy of that file)."""
    max_version_jump: int = field(default=100, metadata=panel(ADVANCED))
    """Refuse weights more than this many versions ahead of the ones driving until the learner's next version confirms them
    (one version per sync iteration, or per publish-every gradient steps in async: no stream of them skips 100 between two steps)."""
    link: LinkSettings = field(default_factory=LinkSettings, metadata=panel(ADVANCED))
    """How it waits for verdicts: when it says so, when it sends a state again, when it gives up."""
    camera_every_s: float = field(default=0.5, metadata=panel(ADVANCED))
    """Send the monitor a camera frame this often (driving time, s); 0 sends none."""
    silence_s: float = field(default=0.4, metadata=panel(ADVANCED))
    """Real time: stop the vehicle when no verdict has come for this long, s."""
    bus: BusSettings = field(default_factory=BusSettings, metadata=panel(BUS))
    """How this actor joins the bus."""

    def __post_init__(self):
        keys.validate_name(self.run, "run")  # a key chunk and the folder <runs-dir>/<run>
        keys.validate_name(self.actor_id, "actor id")  # and the folder of its spool
        if self.max_version_jump < 1:
            raise ValueError(f"max_version_jump must be at least 1, got {self.max_version_jump}")


@dataclass
class EstopSettings:
    """An emergency stop sent to one actor (`lfi estop ACTOR`)."""

    run: str = "default"
    """Run name: the key space lfi/<run>."""
    reason: str = "operator"
    """Why: it goes to the actor's log."""
    timeout_s: float = field(default=2.0, metadata=flag("timeout"))
    """How long to wait for the actor's acknowledgement (that it has braked), s."""
    bus: BusSettings = field(default_factory=BusSettings)
    """How the stop reaches the bus."""

    def __post_init__(self):
        keys.validate_name(self.run, "run")
        if not self.timeout_s > 0:
            raise ValueError(f"--timeout must be > 0, got {self.timeout_s}")
