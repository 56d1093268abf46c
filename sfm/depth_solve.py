"""The depth-only track refinement (SPEC 2.4 step 3): one depth per track, reprojection residuals in float64.

Each track has a reference observation (pixel `ref_xy` in camera `K_ref`, `T_ref`) whose ray carries the
point: `X(d) = R_ref^T (K_ref^-1 [u, v, 1] d - t_ref)` in the object frame. Its other observations j pull it
towards their fine-matched pixels `target_xy[j]`: residual `r_j = pi(K_j (R_j X + t_j)) - target_xy[j]` with
`pi(p) = p[:2] / (p[2] + 1e-4)` (the reference's guard). The cost is `sum_j 1/2 |r_j|^2` over the valid
observations. Poses and intrinsics are constants.

The solve is `optimistix.least_squares` (Levenberg-Marquardt, or Gauss-Newton) on one scalar, `jax.vmap`ped
over tracks. Tracks are padded to fixed sizes (observations per track and tracks per call rounded up to
buckets) so that a new object reuses the compiled program; padded observations have zero residual. Each
track's solver status stays as data (`DepthSolution.status`: 0 = converged, else the optimistix result code),
so one bad track does not stop the others. Gradients of the refined depths (and points) with respect to the
matched pixels flow through optimistix's implicit adjoint: `refined_points` is differentiable.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float
from onepose_jax.ops.geometry import backproject, invert, project, transform_points
from onepose_jax.sfm.config import DepthSolveConfig


class Tracks(NamedTuple):
    """Padded tracks, T of them with up to J other observations each (float64 numpy or JAX arrays).

    ref_xy [T, 2], K_ref [T, 3, 3], T_ref [T, 4, 4]: the reference observation; target_xy [T, J, 2], K [T, J, 3, 3],
    T_cam_obj [T, J, 4, 4], valid [T, J]: the other observations; depth0 [T]: the starting depths.
    """

    ref_xy: Float[Array, "T 2"]
    K_ref: Float[Array, "T 3 3"]
    T_ref: Float[Array, "T 4 4"]
    target_xy: Float[Array, "T J 2"]
    K: Float[Array, "T J 3 3"]
    T_cam_obj: Float[Array, "T J 4 4"]
    valid: Bool[Array, "T J"]
    depth0: Float[Array, " T"]


class DepthSolution(NamedTuple):
    """depth [T]: refined depth along each reference ray; status [T]: 0 converged, else optimistix's result
    code (the depth is then the last iterate); cost0 / cost [T]: the cost before and after."""

    depth: np.ndarray
    status: np.ndarray
    cost0: np.ndarray
    cost: np.ndarray


def point_on_ray(ref_xy, K_ref, T_ref, depth):
    """The object-frame point at `depth` along the reference pixel's ray: `[..., 3]` (`ops.geometry`'s
    back-projection, then camera -> object)."""
    cam = backproject(K_ref, ref_xy[..., None, :], depth[..., None])
    return transform_points(invert(T_ref), cam)[..., 0, :]


def residuals(depth, track):
    """Reprojection residuals [J, 2] of one track at `depth` (zeros at padded observations), with the
    reference's 1e-4 guard in the projection's denominator (`ops.geometry.project`)."""
    ref_xy, K_ref, T_ref, target_xy, K, T, valid = track
    X = point_on_ray(ref_xy, K_ref, T_ref, depth)
    uv, _ = project(K, transform_points(T, jnp.broadcast_to(X, (T.shape[0], 1, 3))), z_eps=1e-4)
    return jnp.where(valid[:, None], uv[:, 0] - target_xy, 0.0)


def _solver(config: DepthSolveConfig):
    from onepose_jax.ops.solvers import least_squares_solver

    return least_squares_solver(config.solver, config.rtol, config.atol)


def solve_depths_jax(tracks: Tracks, config: DepthSolveConfig = DepthSolveConfig()):
    """The vmapped solve on JAX arrays (differentiable with respect to every field but `valid`):
    (depth [T], status [T] int32). Call under float64 (`jax.enable_x64`) for the reference's precision."""
    import optimistix as optx

    solver = _solver(config)

    def one(d0, ref_xy, K_ref, T_ref, target_xy, K, T, valid):
        track = (ref_xy, K_ref, T_ref, target_xy, K, T, valid)
        sol = optx.least_squares(lambda d, args: residuals(d, args), solver, d0, args=track,
                                 max_steps=config.max_steps, throw=False)
        return sol.value, sol.result._value  # noqa: SLF001 (the int code of optimistix's RESULTS)

    return jax.vmap(one)(tracks.depth0, tracks.ref_xy, tracks.K_ref, tracks.T_ref, tracks.target_xy, tracks.K,
                         tracks.T_cam_obj, tracks.valid)


@functools.cache
def _compiled(config: DepthSolveConfig):
    def run(tracks: Tracks):
        depth, status = solve_depths_jax(tracks, config)
        cost = jax.vmap(lambda d, *tr: 0.5 * jnp.sum(residuals(d, tr) ** 2))
        fields = (tracks.ref_xy, tracks.K_ref, tracks.T_ref, tracks.target_xy, tracks.K, tracks.T_cam_obj,
                  tracks.valid)
        return depth, status, cost(tracks.depth0, *fields), cost(depth, *fields)

    return jax.jit(run)


def bucket(n: int, sizes: tuple[int, ...]) -> int:
    """The smallest size in `sizes` that holds `n` (the largest when none does)."""
    for s in sorted(sizes):
        if n <= s:
            return s
    return max(sizes)


def solve_depths(tracks: Tracks, config: DepthSolveConfig = DepthSolveConfig()) -> DepthSolution:
    """Refine every track's depth (numpy in, numpy out, float64), padded to the config's buckets so that
    objects of other sizes reuse the compiled solve. Padded observations and tracks are dropped again."""
    n, j = np.asarray(tracks.valid).shape
    if n == 0:
        empty = np.zeros(0)
        return DepthSolution(empty, np.zeros(0, np.int32), empty, empty)
    jb = bucket(j, config.obs_buckets)
    tb = -(-n // config.track_bucket) * config.track_bucket
    eye4, eye3 = np.eye(4), np.eye(3)

    def pad(x, obs_axis: bool, fill):
        x = np.asarray(x)
        if obs_axis:
            x = x[:, :jb]
            widths = [(0, tb - n), (0, jb - x.shape[1])] + [(0, 0)] * (x.ndim - 2)
        else:
            widths = [(0, tb - n)] + [(0, 0)] * (x.ndim - 1)
        out = np.pad(x, widths)
        if fill is not None:  # padded cameras are the identity camera, so every row stays well defined
            mask = np.ones(out.shape[: 2 if obs_axis else 1], bool)
            mask[(slice(0, n), slice(0, x.shape[1])) if obs_axis else slice(0, n)] = False
            out[mask] = fill
        return out

    padded = Tracks(
        ref_xy=pad(tracks.ref_xy, False, None), K_ref=pad(tracks.K_ref, False, eye3), T_ref=pad(tracks.T_ref, False, eye4),
        target_xy=pad(tracks.target_xy, True, None), K=pad(tracks.K, True, eye3), T_cam_obj=pad(tracks.T_cam_obj, True, eye4),
        valid=pad(tracks.valid, True, None).astype(bool), depth0=pad(tracks.depth0, False, 1.0),
    )
    with jax.enable_x64(True):
        as64 = Tracks(*(jnp.asarray(np.asarray(x, bool if k == "valid" else np.float64))
                        for k, x in zip(Tracks._fields, padded, strict=True)))
        depth, status, cost0, cost = (np.asarray(a) for a in _compiled(config)(as64))
    return DepthSolution(depth[:n], status[:n].astype(np.int32), cost0[:n], cost[:n])
