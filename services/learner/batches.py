"""Training batches: drawn from the `Sampler`, augmented, and prepared ahead in a background thread.

`draw_batch` makes one batch of uint8 frame tensors and their labels (pinned for a
GPU, so the copy to it can be asynchronous; frames become floats only inside ψ).
`Prefetcher` runs `draw_batch` in a thread while the current batch trains, a bounded
number ahead, and hands the batches out in the order drawn. It is the only user of
the random generators while it runs, so batch i comes from exactly the draws a serial
loop would make; and `close` rewinds the generators to before the first batch it
drew but did not hand out. The batch sequence therefore depends on the seed alone,
never on thread timing, and stopping early (new data, an error) loses no draw::

    with Prefetcher(lambda: draw_batch(recipe, sampler, rng, augment_rng), count=steps,
                    snapshot=states, restore=set_states) as batches:
        for _ in range(steps):
            train_on(batches.next())
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from common.models import random_shift
from services.learner.dataset import NegativeSampling, Sampler
from services.learner.weighting import Weighting


@dataclass(frozen=True)
class BatchRecipe:
    """What one batch is: the policy's arrays, how many samples, the augmentation."""

    policy: str
    batch_size: int
    k: int
    augment_pad: int
    negatives: NegativeSampling = NegativeSampling.NEAR
    """Which steps the triplet's negative o_r may not be (`NegativeSampling`)."""
    pin_memory: bool = False
    """Page-locked tensors, for non-blocking copies to a GPU."""
    command_balance: float = 0.0
    """The share of the batch drawn with every command equally likely (`LearnerSettings.command_balance`)."""
    weighting: Weighting | None = None
    """How likely each sample class is (`LearnerSettings.sample_weights`); None: every labelled step alike."""


def draw_batch(recipe: BatchRecipe, sampler: Sampler, rng: np.random.Generator, augment_rng: torch.Generator) -> dict[str, torch.Tensor]:
    """One batch as CPU tensors: frames uint8 (randomly shifted when ``augment_pad``), the rest as sampled."""
    if recipe.policy == "subgoal":
        arrays = sampler.sample_subgoal(recipe.batch_size, recipe.k, rng, recipe.negatives, recipe.command_balance, recipe.weighting)
    else:
        arrays = sampler.sample_branched(recipe.batch_size, rng, recipe.command_balance, recipe.weighting)
    out = {}
    # The sampler's key order fixes the order of the augmentation draws (t, then t+k, then r).
    for name, value in arrays.items():
        if not isinstance(value, np.ndarray) or value.dtype.kind not in "uif":
            continue
        t = torch.from_numpy(np.ascontiguousarray(value))
        if name.startswith("frames_") and recipe.augment_pad:
            t = random_shift(t, recipe.augment_pad, generator=augment_rng)
        out[name] = t.pin_memory() if recipe.pin_memory else t
    return out


class Prefetcher:
    """Up to ``depth`` batches of ``draw()`` made ahead in a thread; ``count`` in all. See the module docstring.

    ``snapshot()`` returns the random generators' state and ``restore(state)`` puts it
    back; both are called with the drawing thread stopped or about to draw.
    """

    def __init__(self, draw: Callable[[], Any], count: int, snapshot: Callable[[], Any], restore: Callable[[Any], None], depth: int = 2):
        if count < 0 or depth < 1:
            raise ValueError(f"count must be >= 0 and depth >= 1, got {count} and {depth}")
        self._draw, self._snapshot, self._restore = draw, snapshot, restore
        self._count, self._depth = count, depth
        self._ready: collections.deque = collections.deque()  # (state before the draw, batch, error)
        self._cond = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="batch-prefetch", daemon=True)
        self._thread.start()

    def next(self) -> Any:
        """The next batch, in draw order (waits for it); re-raises an error of its draw."""
        with self._cond:
            while not self._ready:
                if not self._thread.is_alive():
                    raise RuntimeError(f"all {self._count} prefetched batches were handed out")
                self._cond.wait(0.1)
            state, batch, error = self._ready.popleft()
            self._cond.notify_all()
        if error is not None:
            self._restore(state)  # as if the failed draw had not been tried
            raise error
        return batch

    def close(self) -> None:
        """Stop drawing; the generators go back to before the first batch not handed out."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join()
        if self._ready:
            self._restore(self._ready[0][0])
            self._ready.clear()

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        for _ in range(self._count):
            with self._cond:
                while len(self._ready) >= self._depth and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
            state = self._snapshot()
            item: tuple[Any, Any, BaseException | None]
            try:
                item = (state, self._draw(), None)
            except BaseException as e:  # handed to the consumer, which re-raises it
                item = (state, None, e)
            with self._cond:
                self._ready.append(item)
                self._cond.notify_all()
            if item[2] is not None:
                return
