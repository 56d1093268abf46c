"""Point filters of the SfM post-processing (SPEC 2.5); the box filter here, the others with the SfM stages.

`inside_box`: a point is kept when it lies in the annotated box, tested along the box's three edges from
corner 4 (the corner order of `box3d_corners.txt`, `data.arkit.box_corners_from_extents`: corner 4 is
(-x, +y, -z) and its edges run to corners 5 (+x), 0 (-y) and 7 (+z)), so boxes of any orientation in the
object frame work, not only axis-aligned ones.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float

#: corner 4 and the corners at the other end of its three edges
_ORIGIN, _EDGE_ENDS = 4, (5, 0, 7)


def inside_box(points: Float[np.ndarray, "N 3"], corners: Float[np.ndarray, "8 3"], *,
               margin: float = 0.0) -> Bool[np.ndarray, " N"]:
    """Whether each point lies in the box of `corners` `[8, 3]` (object frame), widened by `margin` (same
    unit) on every side: `0 <= (p - c4) . e_k / |e_k| <= |e_k|` for the three edges `e_k` from corner 4."""
    points, corners = np.asarray(points, np.float64), np.asarray(corners, np.float64)
    if corners.shape != (8, 3):
        raise ValueError(f"box corners must be [8, 3], got shape {corners.shape}")
    keep = np.ones(len(points), bool)
    for end in _EDGE_ENDS:
        edge = corners[end] - corners[_ORIGIN]
        length = np.linalg.norm(edge)
        if length <= 0:
            raise ValueError("box corners are degenerate (an edge of length 0)")
        t = (points - corners[_ORIGIN]) @ (edge / length)
        keep &= (t >= -margin) & (t <= length + margin)
    return keep
