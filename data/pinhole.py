"""Pinhole projection in numpy (float64), shared by the capture readers, the renderer's captures and the metrics.

`ops.geometry.project` is the jittable JAX counterpart; this one serves file-level numpy code (box corners
written to ``reproj_box/``, crops, Proj2D) without importing JAX.
"""

from __future__ import annotations

import numpy as np


def project_points(K: np.ndarray, T_cam_obj: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pixels [n, 2] of object points X [n, 3] under T_cam_obj [4, 4] (object -> camera) and K [3, 3].

    No check that the points lie in front of the camera (callers that need it check the depth). The products
    are taken in the order of the reference's ``reproj`` (``[K | 0] @ T @ X_h``) so projected boxes match it.
    """
    K_homo = np.concatenate([np.asarray(K, np.float64), np.zeros((3, 1))], axis=1)
    X = np.asarray(X, np.float64)
    x = (K_homo @ np.asarray(T_cam_obj, np.float64)) @ np.concatenate([X, np.ones((len(X), 1))], axis=1).T
    return (x[:2] / x[2:]).T
