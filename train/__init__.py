"""onepose_jax.train: the one trainer (train step, loop, checkpoints, data parallel) and the training tasks of
both networks (LoFTR on 2D-2D pairs, the 2D-3D matcher on object models)."""

from onepose_jax.ops._exports import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "config": ("OptimConfig", "TRAIN_PRESETS", "TrainConfig", "train_preset"),
    "loop": ("Task", "TrainingInterrupted", "train"),
    "loftr_task": ("LoftrTaskConfig",),
    "loftr_data": ("LoftrPairs",),
    "matcher_task": ("MatcherSamples", "MatcherTaskConfig"),
})
