"""Frozen configs of the one trainer (optimiser, schedule, loop) and the reference's presets.

Both networks train through the same `TrainConfig` (docs/architecture.md, convention 10); the presets below
carry the torch reference's optimisation settings (SPEC 2.0 table for LoFTR, SPEC 3 for the
2D-3D matcher). Steps are *optimiser updates*: with gradient accumulation one step consumes
`accum_steps` micro-batches. Every training preset by name, the CPU runs' `LOFTR_TINY_TRAIN` /
`MATCHER_TINY_TRAIN` (the `onepose train` defaults) included: `TRAIN_PRESETS` (end of the file).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from onepose_jax.ops.files import require_at_least


@dataclass(frozen=True)
class OptimConfig:
    """AdamW + learning-rate schedule + clipping + accumulation.

    lr: peak learning rate (the reference's TRUE_LR, already scaled for the batch size).
    schedule: "multistep" (torch MultiStepLR), "cosine" (to `cosine_final_ratio * lr`) or "constant",
        applied after the warm-up.
    milestones_epochs: MultiStep milestones in epochs; converted to steps with steps_per_epoch
        (the reference steps its MultiStepLR once per epoch, SPEC 3).
    milestones_steps: milestones given directly in steps (used instead of the epochs when set).
    warmup_steps / warmup_ratio: linear warm-up from `warmup_ratio * lr` at step 0 to `lr` at
        step `warmup_steps` (LoFTR's optimizer_step formula); 0 steps = no warm-up.
    clip_norm: clip the (accumulated, averaged) gradient by global norm; None = no clipping.
    accum_steps: micro-batches averaged per update (Lightning's accumulate_grad_batches).
    """

    lr: float = 8e-4
    weight_decay: float = 0.1
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    schedule: Literal["multistep", "cosine", "constant"] = "multistep"
    milestones_epochs: tuple[int, ...] = (3, 6, 9, 12)
    milestones_steps: tuple[int, ...] | None = None
    gamma: float = 0.5
    cosine_final_ratio: float = 0.0
    warmup_steps: int = 0
    warmup_ratio: float = 0.1
    clip_norm: float | None = 0.5
    accum_steps: int = 1

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"OptimConfig.lr must be positive, got {self.lr}")
        if self.accum_steps < 1:
            raise ValueError(f"OptimConfig.accum_steps must be >= 1, got {self.accum_steps}")
        if self.warmup_steps < 0 or not 0.0 <= self.warmup_ratio <= 1.0:
            raise ValueError(
                f"warm-up needs warmup_steps >= 0 and 0 <= warmup_ratio <= 1, got "
                f"{self.warmup_steps}, {self.warmup_ratio}"
            )
        if self.schedule not in ("multistep", "cosine", "constant"):
            raise ValueError(f"unknown schedule {self.schedule!r} (multistep, cosine, constant)")
        if self.clip_norm is not None and self.clip_norm <= 0:
            raise ValueError(f"clip_norm must be positive or None, got {self.clip_norm}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything the loop needs besides the model and the task.

    batch_size: global micro-batch size (all devices and hosts together); must divide evenly
        over the data-parallel devices. One update sees batch_size * optim.accum_steps samples.
    epochs / max_steps: run length; max_steps (updates) wins when set.
    seed: drives the data order (a pure function of seed and epoch), the per-step PRNG keys
        (fold_in(key(seed), step)) and the model init done by the caller.
    workdir: where checkpoints/, metrics.jsonl, config.json and tensorboard/ are written.
    ckpt_every / keep_last: checkpoint period in steps and how many recent ones to keep; the best
        checkpoint by `best_metric` (from the validation callback) is kept in addition.
    val_every: run the validation callback every this many steps (0 = never).
    prefetch: host batches prepared ahead by the background thread.
    train_mode: split the model in train mode (BatchNorm on batch statistics, its running
        statistics updated and checkpointed); False trains with frozen (eval-mode) norms.
    """

    optim: OptimConfig = field(default_factory=OptimConfig)
    batch_size: int = 4
    epochs: int = 1
    max_steps: int | None = None
    seed: int = 12345
    workdir: str = "runs/train"
    log_every: int = 10
    ckpt_every: int = 500
    keep_last: int = 3
    val_every: int = 0
    best_metric: str | None = None
    best_mode: Literal["min", "max"] = "min"
    prefetch: int = 2
    progress: bool = True
    tensorboard: bool = True
    async_checkpointing: bool = True
    train_mode: bool = True

    def __post_init__(self) -> None:
        require_at_least(self, 1, "batch_size", "epochs", "log_every", "ckpt_every", "keep_last", "prefetch")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"TrainConfig.max_steps must be >= 1 or None, got {self.max_steps}")
        if self.best_mode not in ("min", "max"):
            raise ValueError(f"best_mode must be 'min' or 'max', got {self.best_mode!r}")


def scaled_lr_and_warmup(
    canonical_lr: float, canonical_bs: int, true_bs: int, canonical_warmup: int
) -> tuple[float, int]:
    """LoFTR's linear batch-size scaling: lr * (bs/canonical_bs), warm-up steps / the same factor.

    (zju3dv/LoFTR train.py; OnePose++ uses the lr part only, SPEC 3.)
    """
    scaling = true_bs / canonical_bs
    return canonical_lr * scaling, math.floor(canonical_warmup / scaling)


# LoFTR outdoor (SPEC 2.0): canonical lr 8e-3 at batch 64, warm-up 1875 steps from 0.1*lr,
# MultiStep [8,12,16,20,24] x0.5 per epoch, AdamW decay 0.1; clip 0.5 is LoFTR's default
# TRAINER.GRADIENT_CLIPPING. `lr`/`warmup_steps` here are for the canonical batch of 64; use
# scaled_lr_and_warmup for another batch size.
LOFTR_OPTIM = OptimConfig(
    lr=8e-3,
    weight_decay=0.1,
    schedule="multistep",
    milestones_epochs=(8, 12, 16, 20, 24),
    gamma=0.5,
    warmup_steps=1875,
    warmup_ratio=0.1,
    clip_norm=0.5,
)

# OnePose++ 2D-3D matcher (SPEC 3): 1e-4 * (8 GPUs * 4) / 4 = 8e-4, no warm-up, MultiStep
# [3,6,9,12] x0.5 per epoch, accumulate 2, clip 0.5, 25 epochs, seed 12345.
ONEPOSE_PLUS_OPTIM = OptimConfig(
    lr=8e-4,
    weight_decay=0.1,
    schedule="multistep",
    milestones_epochs=(3, 6, 9, 12),
    gamma=0.5,
    warmup_steps=0,
    clip_norm=0.5,
    accum_steps=2,
)
ONEPOSE_PLUS_TRAIN = TrainConfig(optim=ONEPOSE_PLUS_OPTIM, batch_size=32, epochs=25, seed=12345)

# Trainable on a CPU in seconds: for smoke runs and tests of the plumbing.
TINY_TRAIN = TrainConfig(
    optim=OptimConfig(lr=1e-3, milestones_epochs=(2,), clip_norm=1.0),
    batch_size=4,
    epochs=3,
    log_every=1,
    ckpt_every=2,
    keep_last=2,
    progress=False,
    tensorboard=False,
)


# ------------------------------------------------------------------------------------- training presets

#: The TINY LoFTR run's schedule on a CPU (`onepose train loftr`'s defaults): lr 1e-3 (AdamW) after 200
#: warm-up steps from 0.1 lr, halved at 20k and 30k steps; LoFTR's own recipe (lr 8e-3 at batch 64, 1875
#: warm-up steps) is `LOFTR_OPTIM`.
LOFTR_TINY_TRAIN = TrainConfig(
    optim=OptimConfig(lr=1e-3, weight_decay=0.1, schedule="multistep", milestones_steps=(20_000, 30_000),
                      gamma=0.5, warmup_steps=200, warmup_ratio=0.1, clip_norm=0.5),
    batch_size=4, max_steps=40_000, seed=12345, workdir="runs/loftr_sfm_tiny", log_every=10, ckpt_every=50,
    keep_last=3, val_every=200, best_metric="rendered_correct_per_pair", best_mode="max", progress=False,
)
#: The matcher's smoke-level schedule (`onepose train matcher`'s defaults): SPEC 3's optimiser at lr 8e-4,
#: accumulate 2; short run.
MATCHER_TINY_TRAIN = TrainConfig(
    optim=OptimConfig(lr=8e-4, weight_decay=0.1, schedule="multistep", milestones_steps=(3000, 6000),
                      gamma=0.5, clip_norm=0.5, accum_steps=2),
    batch_size=2, max_steps=10_000, seed=12345, workdir="runs/matcher_tiny", log_every=10, ckpt_every=100,
    keep_last=3, val_every=200, best_metric="val_correct_per_frame", best_mode="max", progress=False,
)

#: Every training preset by name; `train_preset(name)` looks one up.
TRAIN_PRESETS: dict[str, TrainConfig] = {
    "loftr_tiny": LOFTR_TINY_TRAIN,
    "matcher_tiny": MATCHER_TINY_TRAIN,
    "onepose_plus": ONEPOSE_PLUS_TRAIN,
    "tiny": TINY_TRAIN,
}


def train_preset(name: str) -> TrainConfig:
    """The training preset `name` (a key of `TRAIN_PRESETS`); ValueError naming the valid ones otherwise."""
    if name not in TRAIN_PRESETS:
        raise ValueError(f"unknown training preset {name!r}; presets: {', '.join(TRAIN_PRESETS)}")
    return TRAIN_PRESETS[name]
