"""Training data of the 2D-2D LoFTR matcher: `data.view_pairs.ViewPairs` with photometric augmentation, as the
trainer's DataSource.

Pairs are `data.pair.Pair` values (rendered view pairs and homography-warped photographs, `data/view_pairs.py`);
a batch is a dict of `BATCH_KEYS` arrays with leading axis B, so
`train.supervision.coarse_supervision` computes the GT of every kind of pair unchanged. Each batch is a pure
function of (source seed, run seed, step), so a resumed run continues with identical data.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from onepose_jax.data.view_pairs import PairConfig, ViewPairs
from onepose_jax.train.augment import DEFAULT as DEFAULT_AUGMENT
from onepose_jax.train.augment import AugmentConfig, augment_pair
from onepose_jax.train.loop import step_indices


class LoftrPairs(ViewPairs):
    """Deterministic source of LoFTR training pairs (`ViewPairs`) implementing the trainer's `DataSource`
    (`__len__`, `load(indices, seeds)`), with augmentation drawn from the per-example seeds, and `batches`.

    augment: photometric augmentation applied in `load` (None = off).
    """

    def __init__(self, capture_dirs: Sequence[str | Path] = (), config: PairConfig | None = None,
                 seed: int = 0, augment: AugmentConfig | None = DEFAULT_AUGMENT) -> None:
        super().__init__(capture_dirs, PairConfig() if config is None else config, seed)
        self.augment = augment

    def load(self, indices: np.ndarray, seeds: np.ndarray) -> dict:
        """Pairs `indices` [n] stacked (leading axis n); images augmented with `default_rng(seeds[k])`, [n, 3]."""
        indices, seeds = np.asarray(indices), np.asarray(seeds)
        if indices.ndim != 1 or seeds.shape[:1] != indices.shape:
            raise ValueError(f"load needs indices [n] and seeds [n, k], got {indices.shape} and {seeds.shape}")
        rows = []
        for idx, sd in zip(indices, seeds, strict=True):
            row = self.pair(int(idx)).arrays()
            if self.augment is not None:
                rng = np.random.default_rng(np.asarray(sd, np.int64).tolist())
                row["image0"], row["image1"] = augment_pair(row["image0"], row["image1"], rng, self.augment)
            rows.append(row)
        return {k: np.stack([r[k] for r in rows]) for k in rows[0]}

    def batch(self, seed: int, step: int, batch_size: int) -> dict:
        """The batch of update `step` in the trainer's order (`train.loop.step_indices`), leaves [B, ...]."""
        idx, seeds = step_indices(seed, step, len(self), batch_size)
        return self.load(idx, seeds)

    def batches(self, seed: int, batch_size: int, start_step: int = 0) -> Iterator[tuple[int, dict]]:
        """Endless `(step, batch)` for steps `start_step, start_step + 1, ...`; each batch a pure function of
        (source seed, `seed`, step), so a resumed run continues with identical data."""
        step = int(start_step)
        while True:
            yield step, self.batch(seed, step, batch_size)
            step += 1

