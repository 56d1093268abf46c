"""A trainer `DataSource` over one fixed batch, for the overfitting checks of the task tests."""

import numpy as np


class FixedBatch:
    """Example i of the source is row i of `batch` (a dict of arrays with one leading example axis); an
    update whose batch size equals that axis sees every example, so the loss must fall if the task learns."""

    def __init__(self, batch: dict):
        sizes = {len(v) for v in batch.values()}
        if len(sizes) != 1:
            raise ValueError(f"arrays of the batch differ in length: {sorted(sizes)}")
        self.batch = batch
        self.size = sizes.pop()

    def __len__(self):
        return self.size

    def load(self, indices, seeds):
        return {k: v[np.asarray(indices)] for k, v in self.batch.items()}


def optimiser_flags(optim, batch_size: int) -> list[str]:
    """`onepose train` flags giving `optim` (an OptimConfig with a constant schedule, so no milestones enter)
    and `batch_size`: a CLI test passing its loss-falls test's optimiser gets that test's step program, which the
    persistent compilation cache (tests/conftest.py) then hands over instead of compiling it again."""
    if optim.schedule != "constant":
        raise ValueError("only a constant schedule is spelled out here")
    flags = ["--batch-size", str(batch_size), "--schedule", "constant"]
    for field in ("lr", "weight_decay", "b1", "b2", "eps", "warmup_steps", "warmup_ratio", "clip_norm", "accum_steps"):
        flags += ["--" + field.replace("_", "-"), repr(getattr(optim, field))]
    return flags
