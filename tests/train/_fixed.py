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
