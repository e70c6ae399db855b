"""The learner's pure core: a data set of segments, a policy, and the training step.

`Learner` ingests segments into its `SegmentStore` (exactly once, durably), samples
batches from them (`Sampler`), trains the chosen policy with the paper's losses and
publishes versioned weights as named tensors; its settings are declared with the run's
(services/learner/settings.py). In Acme's terms::

    learner = Learner(LearnerSettings(policy="subgoal", k=5), SegmentStore(run_dir / "dataset"))
    learner.add(segment)                 # for every segment that arrives
    terms = learner.train(steps=800)     # mean loss terms of the round
    payload = learner.publish()          # version += 1; named tensors for the actors
    learner.save(run_dir / "checkpoints")

Training is bit-reproducible on the CPU for a fixed seed, thread count and precision,
whatever the order segments arrived in (batches are drawn over the segments in a
canonical order): every random draw (batches, augmentation shifts, dropout) comes from
generators the learner owns, deterministic algorithms are switched on, and checkpoints
carry the generators' states so a restored learner continues exactly where the saved
one stopped. On a GPU `train` prepares the next batches in a background thread while
the current one trains (`services.learner.batches`, `prefetch_depth`), with the same
draws as `step` makes one at a time; on the CPU it draws them in the loop by default.
It trains on the CPU or a GPU (`device`), in float32 or under bfloat16 autocast
(`precision`, `services.learner.device`), its convolutions channels-last.

Choice of optimiser settings: the paper fine-tunes a pretrained ResNet-50 with Adam at
lr 1e-5. Our small encoder starts from scratch, where 1e-5 barely moves it in a few
hundred steps; Adam at 3e-4 with batch 64 and random-shift augmentation is what made
behaviour cloning generalise on this task.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch

from common.losses import LOSSES
from common.models import build_model
from common.segment import Segment
from common.weights import to_named_tensors
from services.learner.batches import BatchRecipe, Prefetcher, draw_batch
from services.learner.checkpoints import LATEST, CheckpointError, load_latest, save_checkpoint
from services.learner.dataset import Sampler, SegmentStore
from services.learner.device import (
    autocast,
    configure_determinism,
    precision_name,
    resolve_device,
    resolve_precision,
)
from services.learner.sample_classes import describe
from services.learner.settings import LearnerSettings
from services.learner.weighting import parse_weighting

log = logging.getLogger(__name__)

MIN_STEER_VARIANCE = 1e-6
"""Below this variance of the steering labels (full lock²) the automatic steer weight stays 1: nothing to balance."""


class Learner:
    """Trains one policy from the segments it is given; see the module docstring."""

    def __init__(self, settings: LearnerSettings, store: SegmentStore):
        self.settings = settings.resolved()
        s = self.settings
        torch.set_num_threads(s.threads)
        self.device = resolve_device(s.device)
        self.dtype = resolve_precision(s.precision, self.device)
        configure_determinism(self.device)
        torch.manual_seed(s.seed)
        # Built on the CPU, then moved: the initial weights are the same on every device.
        self.model = build_model(s.model).to(self.device)
        # Channels-last convolutions everywhere: the fast kernels' layout on a GPU and under
        # bfloat16, and in fp32 on the CPU too (oneDNN's channels-last kernels: +10-15 %
        # samples/s for the small trunk on a CPU without bf16, docs/benchmarks.md; they sum
        # in another order than the [B, C, H, W] ones did before, so fp32 weights are not
        # bit-identical to those of versions before this one, only reproducible from here on).
        # Module.to takes memory_format at run time (it parses its arguments as Tensor.to does); its typed overloads leave it out.
        self.model = self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.optimizer = adam(self.model.parameters(), s.lr)
        self.recipe = BatchRecipe(
            s.policy,
            s.batch_size,
            s.k,
            s.augment_pad,
            s.negatives,
            pin_memory=self.device.type == "cuda",
            command_balance=s.command_balance,
            weighting=parse_weighting(s.sample_weights),
        )
        self.prefetch = prefetch_depth(s.prefetch, self.device)
        log.info("learner trains on %s in %s", self.device, precision_name(self.dtype))
        self.store = store
        self.sampler = canonical_sampler(store)
        self._sampler_stale = False
        self._steer_weight: float | None = None
        self.rng = np.random.default_rng(s.seed)
        self.augment_rng = torch.Generator().manual_seed(s.seed)
        self.version = -1
        """Version of the last published weights; -1 before the first."""
        self.gradient_steps = 0
        self.last_terms: dict[str, float] = {}
        """Mean loss terms of the last training round (the one that made the current version)."""

    # -- data --------------------------------------------------------------------------
    def add(self, segment: Segment) -> bool:
        """Store a segment (durably, once) and make its steps sampleable; False if it was a duplicate."""
        added = self.store.add(segment)
        self._sampler_stale |= added
        return added

    # -- training ----------------------------------------------------------------------
    def step(self) -> dict[str, float]:
        """One gradient step on one batch, drawn here; returns its loss terms."""
        self._refresh_sampler()
        return self._train_on(self._draw())

    def _train_on(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        batch = {name: t.to(self.device, non_blocking=True) for name, t in batch.items()}
        self.model.train()
        with autocast(self.device, self.dtype):
            total, terms = LOSSES[self.settings.policy](self.model, batch, steer_weight=self.steer_weight)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.gradient_steps += 1
        return terms

    def on_stored(self, segment: Segment, added: bool) -> None:
        """A segment reached the store another way (the bus's ingest server): sample it from the next step on."""
        self._sampler_stale |= added

    def train(self, steps: int, progress_every: int = 200, between_steps=None, on_step=None, on_refresh=None, max_s: float | None = None) -> dict[str, float]:
        """`steps` gradient steps (fewer with `max_s`); returns the mean of each loss term, plus samples/s.

        `between_steps` is called before each step (a service answers the bus there);
        `on_refresh()` when a step is about to draw from a sampler rebuilt over new segments;
        `on_step(i, terms)` after step i (1-based) with its loss terms (a loss curve's hook).
        With `max_s`, no step starts once that many seconds have passed (the first always
        does): the steps not taken are exactly the next call's first ones, so splitting a
        round into calls trains the same weights (`gradient_steps` counts what was done)."""
        torch.set_num_threads(self.settings.threads)  # an actor in this process may have changed it
        sums: dict[str, float] = {}
        start = time.perf_counter()
        batches = None
        done = 0
        try:
            for i in range(1, steps + 1):
                if max_s is not None and i > 1 and time.perf_counter() - start >= max_s:
                    break
                if between_steps is not None:
                    between_steps()
                if self._refresh_sampler():
                    if batches is not None:
                        batches.close()  # drawn from the old sampler: rewound, and drawn again from the new one
                        batches = None
                    if on_refresh is not None:
                        on_refresh()
                if batches is None and self.prefetch:
                    batches = self._prefetcher(steps - i + 1)
                terms = self._train_on(self._draw() if batches is None else batches.next())
                done = i
                for name, value in terms.items():
                    sums[name] = sums.get(name, 0.0) + value
                if on_step is not None:
                    on_step(i, terms)
                if progress_every and (i % progress_every == 0 or i == steps):
                    rate = i * self.settings.batch_size / (time.perf_counter() - start)
                    log.info("train %d/%d  loss %.4f  (%.0f samples/s)", i, steps, sums["loss"] / i, rate)
        finally:
            if batches is not None:
                batches.close()
        means = {name: total / max(done, 1) for name, total in sums.items()}
        elapsed = time.perf_counter() - start
        means["samples_per_s"] = done * self.settings.batch_size / elapsed if elapsed > 0 else 0.0
        means["train_s"] = elapsed
        self.last_terms = means
        return means

    def publish(self) -> dict:
        """A new version of the weights, as named tensors (what goes on the wire)."""
        self.version += 1
        return self.weights()

    def weights(self, bf16: bool = False) -> dict:
        """The current version's weights as named tensors (float32 ones as bfloat16 if ``bf16``)."""
        if self.version < 0:
            raise RuntimeError("no version published yet")
        return to_named_tensors(self.model, self.version, bf16=bf16)

    # -- checkpoints ---------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> Path:
        """Write a checkpoint of everything training depends on and keep the newest `checkpoints_kept`; returns its path.

        Raises `common.durable.DiskFull` if there is no room for it (the previous checkpoint stays the latest)."""
        state = {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "version": self.version,
            "gradient_steps": self.gradient_steps,
            "torch_rng": torch.get_rng_state(),
            **({"cuda_rng": torch.cuda.get_rng_state(self.device)} if self.device.type == "cuda" else {}),
            "augment_rng": self.augment_rng.get_state(),
            "numpy_rng": _bit_generator_state(self.rng),
            "policy": str(self.settings.policy),  # a plain string: a weights-only load refuses an enum
            "last_terms": dict(self.last_terms),
        }
        return save_checkpoint(directory, self.version, state, keep=self.settings.checkpoints_kept)

    def restore(self, directory: str | os.PathLike) -> bool:
        """Load the latest checkpoint in `directory`; False if there is none at all.

        Raises `services.learner.checkpoints.CheckpointError` for one that cannot be
        resumed from (latest.pt dangling or missing, a checkpoint damaged)."""
        state = load_latest(directory)
        if state is None:
            return False
        path = Path(directory) / LATEST
        missing = sorted(_STATE_KEYS - state.keys())
        if missing:
            raise CheckpointError(f"{path} is not a learner checkpoint: it lacks {', '.join(missing)}")
        if state["policy"] != self.settings.policy:
            raise ValueError(f"checkpoint {path} is of a {state['policy']} policy, not {self.settings.policy}")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.version = int(state["version"])
        self.gradient_steps = int(state["gradient_steps"])
        self.last_terms = dict(state["last_terms"])
        torch.set_rng_state(state["torch_rng"])
        if self.device.type == "cuda" and "cuda_rng" in state:  # dropout draws from the GPU's generator there
            torch.cuda.set_rng_state(state["cuda_rng"], self.device)
        self.augment_rng.set_state(state["augment_rng"])
        self.rng.bit_generator.state = _restore_bit_generator_state(state["numpy_rng"])
        log.info("restored %s (version %d, %d gradient steps)", path.resolve().name, self.version, self.gradient_steps)
        return True

    # -- internals ---------------------------------------------------------------------
    def _refresh_sampler(self) -> bool:
        """Rebuild the sampler if segments arrived since it was built; True if it was."""
        if not self._sampler_stale:
            return False
        self.sampler, self._sampler_stale = canonical_sampler(self.store), False
        self._steer_weight = None
        weighting = self.recipe.weighting
        if weighting is not None and not weighting.uniform:
            log.info("%s", describe(weighting, self.sampler.class_counts(self.settings.k if self.settings.policy == "subgoal" else 0)))
        return True

    @property
    def steer_weight(self) -> float:
        """The steering term's weight: `LearnerSettings.steer_weight`, or where that is 0 one over the variance of
        the data set's steering labels (computed once per sampler; 1 while they do not vary)."""
        if self.settings.steer_weight > 0:
            return self.settings.steer_weight
        if self._steer_weight is None:
            variance = self.sampler.steer_variance()
            self._steer_weight = 1.0 / variance if variance > MIN_STEER_VARIANCE else 1.0
        return self._steer_weight

    def _draw(self) -> dict[str, torch.Tensor]:
        return draw_batch(self.recipe, self.sampler, self.rng, self.augment_rng)

    def _prefetcher(self, count: int) -> Prefetcher:
        """`count` batches drawn ahead, in a thread, from the sampler of now."""
        draw = functools.partial(draw_batch, self.recipe, self.sampler, self.rng, self.augment_rng)
        return Prefetcher(draw, count, self._draw_state, self._set_draw_state, depth=self.prefetch)

    def _draw_state(self) -> tuple:
        return self.rng.bit_generator.state, self.augment_rng.get_state()

    def _set_draw_state(self, state: tuple) -> None:
        self.rng.bit_generator.state, augment = state
        self.augment_rng.set_state(augment)


def prefetch_depth(prefetch: int | None, device: torch.device) -> int:
    """Batches drawn ahead: as set, or unset 2 on a GPU (it waits for nothing but batches) and 0 on the CPU.

    On the CPU the drawing thread competes with torch's threads for the same cores;
    on this project's 2-core machine it cost 20-30 % of the samples/s (both policies)."""
    if prefetch is not None:
        return prefetch
    return 2 if device.type == "cuda" else 0


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam, fused: one pass over each tensor, on every device and in every precision.

    On the CPU in fp32 it costs 4 ms a step for the sub-goal model against 14-21 ms for
    the foreach kernels used before (one kernel per operation over all tensors), which
    summed bit-identically to the per-tensor loop; fused rounds differently (by ~1e-7),
    so fp32 weights are reproducible from this version on, not equal to earlier ones.
    """
    return torch.optim.Adam(params, lr=lr, fused=True)


def canonical_sampler(store: SegmentStore) -> Sampler:
    """A sampler over the store's segments in a fixed order (actor, episode, first step).

    Batches then depend on which segments arrived, not on the order they arrived in,
    so a learner fed over the bus trains exactly as one fed in process."""
    return Sampler(sorted(store.segments(), key=lambda seg: (seg.actor_id, seg.episode, int(seg.steps[0]))))


_STATE_KEYS = {"model", "optimizer", "version", "gradient_steps", "torch_rng", "augment_rng", "numpy_rng", "policy", "last_terms"}
"""What `Learner.save` writes and `Learner.restore` needs."""


def _bit_generator_state(rng: np.random.Generator) -> dict:
    """numpy's generator state with its 128-bit integers as strings (safe for weights_only loading)."""
    state = rng.bit_generator.state
    return {
        "bit_generator": state["bit_generator"],
        "state": {k: str(v) for k, v in state["state"].items()},
        "has_uint32": int(state["has_uint32"]),
        "uinteger": int(state["uinteger"]),
    }


def _restore_bit_generator_state(saved: dict) -> dict:
    return {
        "bit_generator": saved["bit_generator"],
        "state": {k: int(v) for k, v in saved["state"].items()},
        "has_uint32": saved["has_uint32"],
        "uinteger": saved["uinteger"],
    }
