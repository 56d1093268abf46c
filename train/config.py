"""Frozen configs of the one trainer (optimiser, schedule, loop) and the reference's presets.

Both networks train through the same `TrainConfig` (DESIGN convention 10); the presets below
carry the torch reference's optimisation settings (SPEC 2.0 table for LoFTR, SPEC 3 for the
2D-3D matcher). Steps are *optimiser updates*: with gradient accumulation one step consumes
`accum_steps` micro-batches.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal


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
        for name in ("batch_size", "epochs", "log_every", "ckpt_every", "keep_last", "prefetch"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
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


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Nested dataclass -> plain JSON-able dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _coerce(tp: Any, value: Any) -> Any:
    """Rebuild one field value of declared type `tp` from its JSON form."""
    if dataclasses.is_dataclass(tp) and isinstance(value, dict):
        return config_from_dict(tp, value)
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(args[0], value) if len(args) == 1 else value
    if origin is tuple and isinstance(value, list):
        return tuple(value)
    return value


def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Inverse of config_to_dict for the dataclass `cls`; unknown keys are an error."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    return cls(**{k: _coerce(hints[k], v) for k, v in data.items()})
