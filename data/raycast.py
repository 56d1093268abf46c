"""CPU ray casting through pixel centres: an OpenGL-independent reference for the rendered depth (tests)."""

from __future__ import annotations

import numpy as np


def raycast_depth(K: np.ndarray, T_cam_world: np.ndarray, triangles_world: np.ndarray,
                  pixels: np.ndarray) -> np.ndarray:
    """CPU reference: camera z (m) of the nearest triangle hit by the ray through each pixel centre.

    K [3,3], T_cam_world [4,4]; triangles_world [F,3,3] (world points); pixels [n,2] (x, y), OpenCV
    convention. Returns [n] float64, 0 where a ray hits nothing. Moller-Trumbore, independent of OpenGL:
    tests use it to check the rasterised depth.
    """
    tri = np.asarray(triangles_world, np.float64) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    p = np.asarray(pixels, np.float64)
    rays = np.c_[p, np.ones(len(p))] @ np.linalg.inv(K).T  # z component 1: the ray parameter is camera z
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    out = np.zeros(len(p))
    for start in range(0, len(p), 64):
        d = rays[start:start + 64, None, :]  # [m,1,3]
        h = np.cross(d, e2[None])
        a = np.einsum("mfk,fk->mf", h, e1)
        ok = np.abs(a) > 1e-15
        inv = np.where(ok, 1.0 / np.where(ok, a, 1.0), 0.0)
        s = -v0[None]  # ray origin is the camera centre (0, 0, 0)
        u = inv * np.einsum("mfk,mfk->mf", np.broadcast_to(s, h.shape), h)
        q = np.cross(np.broadcast_to(s, h.shape), e1[None])
        v = inv * np.einsum("mfk,mfk->mf", np.broadcast_to(d, q.shape), q)
        t = inv * np.einsum("fk,mfk->mf", e2, q)
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        t = np.where(hit, t, np.inf)
        best = t.min(axis=1)
        out[start:start + 64] = np.where(np.isfinite(best), best, 0.0)
    return out
