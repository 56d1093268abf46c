"""Query views of pose estimation: the frames of a query sequence as the matcher sees them.

`query_views(seq, side)` gives, per frame of a OnePose-layout sequence, its `color/` crop (the reference's
gt-box protocol: the crop of the projected 3D box under the true pose) resized to `side` (`data.crop.
resize_square`) with the K of that resized image (the resize's pixel map times `intrin_ba/`'s K) and the
true pose. The `--crop detect` queries are cut from the full frames in `pose.estimate.estimate_sequence_detect`.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np


class QueryView(NamedTuple):
    """name: the frame; image [side, side] float32 in [0, 1]; K [3, 3] of that image; T_cam_obj [4, 4] the
    sequence's true pose (its `poses_ba/`)."""

    name: str
    image: np.ndarray
    K: np.ndarray
    T_cam_obj: np.ndarray


def query_views(seq_dir: str | Path, side: int) -> Iterator[QueryView]:
    """Each frame of a OnePose-layout sequence as a `QueryView` at `side` (module docstring); a crop that is
    not square, cannot be decoded or does not fit its `intrin_ba/` K is a `data.onepose.CaptureError`."""
    import cv2
    from onepose_jax.data.crop import resize_square
    from onepose_jax.data.onepose import CaptureError, read_sequence
    from onepose_jax.ops.side import check_side

    check_side(side)
    seq = read_sequence(seq_dir)
    for i, name in enumerate(seq.names):
        crop = cv2.imread(str(seq.image_paths[i]), cv2.IMREAD_GRAYSCALE)
        if crop is None:
            raise CaptureError(f"{seq.image_paths[i]}: image cannot be decoded")
        if crop.shape[0] != crop.shape[1]:
            raise CaptureError(f"{seq.image_paths[i]}: color/ crops must be square, got {crop.shape}")
        image, A = resize_square(crop, side)
        yield QueryView(name, image.astype(np.float32) / 255.0, A @ seq.K_crop[i], seq.T_cam_obj[i])
