"""The project's one geometry: SE(3), pinhole projection, the depth warp and its occlusion rule, pose errors,
rotation parametrisations, rigidity checks; for numpy and JAX alike.

Frame convention (docs/architecture.md, convention 7): `T_b_a` is a 4x4 matrix mapping points of frame a into frame b,
`x_b = R x_a + t`; `T_cam_obj` maps the object frame into the camera frame (OnePose `poses_ba`). Matrices act
on column vectors; point arrays are row-major `[..., N, 3]`; pixels are `(x, y)` with OpenCV's convention
(integer coordinates at pixel centres). Every function broadcasts over leading batch dimensions.

numpy and JAX: a function given only numpy arrays (or lists) computes in numpy float64 and returns numpy, for
file-level code (captures, metrics, evaluation) that must not depend on JAX's dtype settings; given any JAX
array it computes in JAX, keeps the input dtype and runs under `jit`/`vmap`/`grad`. Both paths are the same
code (`xp` is numpy or jax.numpy), so numpy and JAX results agree to the dtype's rounding. The axis-angle
maps at the end are JAX only (they exist for differentiable pose refinement).
"""

from __future__ import annotations

import contextlib
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

#: an array of either kind (see the module docstring); lists are accepted where numpy is
AnyArray = Array | np.ndarray


def _xp(*xs):
    """jax.numpy if any argument is a JAX array (tracers included), else numpy."""
    return jnp if any(isinstance(x, jax.Array) for x in xs) else np


def _as(xp, x):
    """`x` as an array of `xp`: numpy float64, or a JAX array of its own dtype."""
    return np.asarray(x, np.float64) if xp is np else jnp.asarray(x)


def _out(xp, x):
    """numpy results as arrays (0-d for one value, not numpy scalars), so they match the annotations."""
    return np.asarray(x) if xp is np else x


def _quiet(xp):
    """numpy: silence divide/invalid warnings (masked values are computed and then discarded, as in JAX)."""
    return np.errstate(divide="ignore", invalid="ignore") if xp is np else contextlib.nullcontext()


# ----------------------------------------------------------------------------------------------- SE(3)


def _check_T(T, name: str) -> None:
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must be a 4x4 rigid transform [..., 4, 4], got shape {tuple(T.shape)}")


def _check_K(K) -> None:
    if K.ndim < 2 or K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be 3x3 intrinsics [..., 3, 3], got shape {tuple(K.shape)}")


def _check_last(x, size: int, name: str, what: str) -> None:
    if x.ndim < 1 or x.shape[-1] != size:
        raise ValueError(f"{name} must have shape [..., {size}] ({what}), got {tuple(x.shape)}")


def make_transform(R: Float[AnyArray, "*b 3 3"], t: Float[AnyArray, "*b 3"]) -> Float[AnyArray, "*b 4 4"]:
    """Assemble `T = [[R, t], [0, 0, 0, 1]]` from a rotation `[..., 3, 3]` and a translation `[..., 3]`."""
    xp = _xp(R, t)
    R, t = _as(xp, R), _as(xp, t)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape [..., 3, 3], got {tuple(R.shape)}")
    _check_last(t, 3, "t", "a translation")
    batch = tuple(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]))
    dtype = xp.result_type(R, t)
    top = xp.concatenate(
        [xp.broadcast_to(R, batch + (3, 3)).astype(dtype), xp.broadcast_to(t, batch + (3,))[..., None].astype(dtype)],
        -1,
    )
    bottom = xp.broadcast_to(xp.asarray([0.0, 0.0, 0.0, 1.0], dtype), batch + (1, 4))
    return xp.concatenate([top, bottom], axis=-2)


def compose(T_c_b: Float[AnyArray, "*b 4 4"], T_b_a: Float[AnyArray, "*b 4 4"]) -> Float[AnyArray, "*b 4 4"]:
    """`T_c_a = T_c_b @ T_b_a` (apply a -> b first, then b -> c)."""
    xp = _xp(T_c_b, T_b_a)
    T_c_b, T_b_a = _as(xp, T_c_b), _as(xp, T_b_a)
    _check_T(T_c_b, "T_c_b")
    _check_T(T_b_a, "T_b_a")
    return T_c_b @ T_b_a


def invert(T_b_a: Float[AnyArray, "*b 4 4"]) -> Float[AnyArray, "*b 4 4"]:
    """Closed-form inverse of a rigid transform: `T_a_b = [[R^T, -R^T t], [0, 1]]` (no general matrix inverse)."""
    xp = _xp(T_b_a)
    T_b_a = _as(xp, T_b_a)
    _check_T(T_b_a, "T_b_a")
    R, t = T_b_a[..., :3, :3], T_b_a[..., :3, 3]
    Rt = xp.swapaxes(R, -1, -2)
    return make_transform(Rt, -xp.einsum("...ij,...j->...i", Rt, t))


def relative_pose(
    T_cam1_obj: Float[AnyArray, "*b 4 4"], T_cam0_obj: Float[AnyArray, "*b 4 4"]
) -> Float[AnyArray, "*b 4 4"]:
    """Camera 0 -> camera 1 transform of two views of one object: `T_cam1_cam0 = T_cam1_obj @ inv(T_cam0_obj)`."""
    return compose(T_cam1_obj, invert(T_cam0_obj))


def transform_points(
    T_b_a: Float[AnyArray, "*b 4 4"], points_a: Float[AnyArray, "*b N 3"]
) -> Float[AnyArray, "*b N 3"]:
    """Map points `[..., N, 3]` of frame a into frame b: `x_b = R x_a + t`."""
    xp = _xp(T_b_a, points_a)
    T_b_a, points_a = _as(xp, T_b_a), _as(xp, points_a)
    _check_T(T_b_a, "T_b_a")
    _check_last(points_a, 3, "points_a", "3D points")
    R, t = T_b_a[..., :3, :3], T_b_a[..., :3, 3]
    return xp.einsum("...ij,...nj->...ni", R, points_a) + t[..., None, :]


def camera_center(T_cam_obj: Float[AnyArray, "*b 4 4"]) -> Float[AnyArray, "*b 3"]:
    """Camera centre in the object frame, `C = -R^T t` (SPEC 2.1, pairs from poses)."""
    return invert(T_cam_obj)[..., :3, 3]


# -------------------------------------------------------------------------------------- pinhole camera


def project(
    K: Float[AnyArray, "*b 3 3"], points_cam: Float[AnyArray, "*b N 3"], *, z_eps: float = 0.0
) -> tuple[Float[AnyArray, "*b N 2"], Float[AnyArray, "*b N"]]:
    """Pinhole projection of camera-frame points to pixels.

    Returns `(uv, z)`: `uv = (K p)[:2] / ((K p)[2] + z_eps)` `[..., N, 2]` and the camera depth `z` `[..., N]`.
    `z_eps=0` is the exact projection; the reference adds 1e-4 (LoFTR `warp_kpts`, SfM residuals and
    reprojection, SPEC 2.4) or 1e-6 (training GT, SPEC 3) to the denominator, reproduced by passing it here.
    Points behind the camera are projected anyway; the caller masks them with `z`.
    """
    xp = _xp(K, points_cam)
    K, points_cam = _as(xp, K), _as(xp, points_cam)
    _check_K(K)
    _check_last(points_cam, 3, "points_cam", "camera-frame 3D points")
    uvw = xp.einsum("...ij,...nj->...ni", K, points_cam)
    with _quiet(xp):
        return uvw[..., :2] / (uvw[..., 2:3] + z_eps), points_cam[..., 2]


def project_points(
    K: Float[AnyArray, "*b 3 3"], T_cam_obj: Float[AnyArray, "*b 4 4"], points_obj: Float[AnyArray, "*b N 3"]
) -> Float[AnyArray, "*b N 2"]:
    """Pixels `[..., N, 2]` of object-frame points under `T_cam_obj` and `K` (exact projection).

    `project(K, transform_points(T_cam_obj, points_obj))[0]`: box corners (`reproj_box/`), crops, Proj2D. No
    check that the points lie in front of the camera; callers that need it use `project`'s depth.
    """
    return project(K, transform_points(T_cam_obj, points_obj))[0]


def backproject(
    K: Float[AnyArray, "*b 3 3"], uv: Float[AnyArray, "*b N 2"], depth: Float[AnyArray, "*b N"]
) -> Float[AnyArray, "*b N 3"]:
    """Camera-frame points from pixels and depth (z along the optical axis): `K^-1 [u d, v d, d]`.

    The homogeneous pixel is scaled by the depth before `K^-1`, in LoFTR `warp_kpts`'s order. `uv` `[..., N, 2]`,
    `depth` `[..., N]`; returns `[..., N, 3]` with third coordinate equal to `depth` (for `K[2] = [0, 0, 1]`).
    """
    xp = _xp(K, uv, depth)
    K, uv, depth = _as(xp, K), _as(xp, uv), _as(xp, depth)
    _check_K(K)
    _check_last(uv, 2, "uv", "pixel coordinates (x, y)")
    if depth.shape != uv.shape[:-1]:
        raise ValueError(
            f"depth must have shape {tuple(uv.shape[:-1])} (one per pixel of uv), got {tuple(depth.shape)}"
        )
    uv1 = xp.concatenate([uv, xp.ones_like(uv[..., :1])], axis=-1) * depth[..., None]
    return xp.einsum("...ij,...nj->...ni", xp.linalg.inv(K), uv1)


# ------------------------------------------------------------------------------- depth warp, occlusion

Lookup = Literal["round", "floor"]


def grid_index(
    kpts: Float[AnyArray, "*b 2"], hw: tuple[int, int], lookup: Lookup = "round"
) -> tuple[Int[AnyArray, "*b"], Int[AnyArray, "*b"], Bool[AnyArray, "*b"]]:
    """Integer cell `(x, y)` of continuous positions `kpts` `[..., 2]` on an `(H, W)` grid, and whether it is on
    the grid: `(x [...], y [...], inside [...])`, x and y clipped to the grid (so they always index it).

    `lookup`: the rounded position (half to even, as `torch.round`) or the truncated one (`floor`, LoFTR's
    `.long()` of a positive coordinate). Non-finite positions count as outside.
    """
    if lookup not in ("round", "floor"):
        raise ValueError(f"lookup must be 'round' or 'floor', got {lookup!r}")
    xp = _xp(kpts)
    kpts = _as(xp, kpts)
    pick = xp.round if lookup == "round" else xp.floor
    h, w = hw

    def to_int(v, hi):  # clip before the cast (NaN and inf -> -1), so the cast is defined
        v = pick(v)
        return xp.clip(xp.where(xp.isfinite(v), v, -1), -1, hi).astype(xp.int32)

    x, y = to_int(kpts[..., 0], w), to_int(kpts[..., 1], h)
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    return xp.clip(x, 0, w - 1), xp.clip(y, 0, h - 1), inside


def sample_depth(
    depth: Float[AnyArray, "H W"], kpts: Float[AnyArray, "N 2"], lookup: Lookup = "round"
) -> tuple[Float[AnyArray, " N"], Bool[AnyArray, " N"]]:
    """Depth at pixels `kpts` `[N, 2]` (x, y): `(value [N], inside [N])`, value 0 outside the map; the pixel
    read is `grid_index(kpts, depth.shape, lookup)`."""
    xp = _xp(depth, kpts)
    depth, kpts = _as(xp, depth), _as(xp, kpts)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a depth map [H, W], got shape {tuple(depth.shape)}")
    _check_last(kpts, 2, "kpts", "pixel coordinates (x, y)")
    x, y, inside = grid_index(kpts, depth.shape, lookup)
    value = depth[y, x]
    return xp.where(inside, value, xp.zeros_like(value)), inside


def inside_image(kpts: Float[AnyArray, "*b N 2"], hw: tuple[int, int]) -> Bool[AnyArray, "*b N"]:
    """Strictly inside an `(H, W)` image, `0 < x < W - 1` and `0 < y < H - 1` (LoFTR's covisibility test)."""
    x, y = kpts[..., 0], kpts[..., 1]
    return (x > 0) & (x < hw[1] - 1) & (y > 0) & (y < hw[0] - 1)


def depth_consistent(
    depth: Float[AnyArray, "H W"], kpts: Float[AnyArray, "N 2"], z: Float[AnyArray, " N"], *,
    rel_thr: float = 0.2, lookup: Lookup = "round",
) -> Bool[AnyArray, " N"]:
    """The occlusion rule: a point at pixel `kpts` with camera depth `z` is seen by the view whose depth map is
    `depth` when that map has a depth `d > 0` there and `|d - z| / d < rel_thr` (LoFTR's `warp_kpts` test).

    A nearer surface (occluder) or a farther one (the point is hidden behind the silhouette edge, or the pixel
    is background, `d = 0`) both fail. Every warp and visibility test of the project uses this rule.
    """
    xp = _xp(depth, kpts, z)
    d, _ = sample_depth(depth, kpts, lookup)
    z = _as(xp, z)
    rel = (d - z) / xp.where(d > 0, d, xp.ones_like(d))
    return (d > 0) & (xp.abs(rel) < rel_thr)


def warp_with_depth(
    kpts0: Float[AnyArray, "N 2"],
    depth0: Float[AnyArray, "H0 W0"],
    K0: Float[AnyArray, "3 3"],
    K1: Float[AnyArray, "3 3"],
    T_cam1_cam0: Float[AnyArray, "4 4"],
    depth1: Float[AnyArray, "H1 W1"] | None = None,
    *,
    image_hw1: tuple[int, int] | None = None,
    rel_thr: float | None = 0.2,
    z_eps: float = 0.0,
    lookup: Lookup = "round",
) -> tuple[Float[AnyArray, "N 2"], Bool[AnyArray, " N"]]:
    """Warp pixels of view 0 into view 1 with view 0's depth (LoFTR `warp_kpts`): `(kpts1 [N, 2], valid [N])`.

    `kpts0` `[N, 2]` pixels (x, y), depth0 read at the rounded pixel (0 = no depth); `T_cam1_cam0` maps camera
    0 to camera 1; `kpts1 = (K1 X)[:2] / ((K1 X)[2] + z_eps)`, computed for every point. `valid`: depth at
    kpts0, in front of camera 1 (`z > 0`), strictly inside view 1 (`inside_image`, of size `image_hw1`, by
    default depth1's; no bounds test when neither is given) and, when `depth1` is given and `rel_thr` is not
    None, seen by view 1 under the occlusion rule `depth_consistent` (depth1 read with `lookup`).
    """
    xp = _xp(kpts0, depth0, K0, K1, T_cam1_cam0, depth1)
    kpts0 = _as(xp, kpts0)
    if kpts0.ndim != 2 or kpts0.shape[-1] != 2:
        raise ValueError(f"kpts0 must have shape [N, 2] (pixel x, y), got {tuple(kpts0.shape)}")
    d0, _ = sample_depth(depth0, kpts0, "round")
    pts_cam1 = transform_points(T_cam1_cam0, backproject(K0, kpts0, d0))
    kpts1, z = project(K1, pts_cam1, z_eps=z_eps)
    valid = (d0 > 0) & (z > 0)
    if image_hw1 is None and depth1 is not None:
        image_hw1 = tuple(depth1.shape[-2:])
    if image_hw1 is not None:
        valid = valid & inside_image(kpts1, image_hw1)
    if depth1 is not None and rel_thr is not None:
        valid = valid & depth_consistent(depth1, kpts1, z, rel_thr=rel_thr, lookup=lookup)
    return kpts1, valid


def points_visible(
    points_obj: Float[AnyArray, "N 3"], T_cam_obj: Float[AnyArray, "4 4"], K: Float[AnyArray, "3 3"],
    depth: Float[AnyArray, "H W"], *, rel_thr: float = 0.2, lookup: Lookup = "round",
) -> tuple[Float[AnyArray, "N 2"], Bool[AnyArray, " N"]]:
    """Projections `[N, 2]` of object points into a view with a depth map and whether the view sees them:
    in front of the camera, strictly inside the image, and `depth_consistent` (the one occlusion rule)."""
    uv, z = project(K, transform_points(T_cam_obj, points_obj))
    seen = (z > 0) & inside_image(uv, tuple(depth.shape[-2:]))
    return uv, seen & depth_consistent(depth, uv, z, rel_thr=rel_thr, lookup=lookup)


# --------------------------------------------------------------------------------------------- errors


def rotation_error_deg(
    R_pred: Float[AnyArray, "*bp 3 3"], R_gt: Float[AnyArray, "*bg 3 3"]
) -> Float[AnyArray, "*b"]:
    """Geodesic angle in degrees between two rotations, the reference's metric (SPEC 4).

    `deg(arccos((min(trace(R_pred R_gt^T), 3) - 1) / 2))`; the cosine is also clipped at -1 (the reference
    does not), so a rounding excursion of the trace below -1 gives 180 instead of NaN. A metric, not a loss:
    the gradient is infinite at zero error. Also the relative rotation angle of two poses (pair selection).
    The batch dimensions of the two broadcast against each other (`*b` is their broadcast).
    """
    xp = _xp(R_pred, R_gt)
    R_pred, R_gt = _as(xp, R_pred), _as(xp, R_gt)
    tr = xp.einsum("...ij,...ij->...", R_pred, R_gt)  # trace(R_pred @ R_gt^T)
    cos = xp.clip((xp.minimum(tr, 3.0) - 1.0) / 2.0, -1.0, None)
    return _out(xp, xp.degrees(xp.arccos(cos)))


def translation_error(t_pred: Float[AnyArray, "*b 3"], t_gt: Float[AnyArray, "*b 3"]) -> Float[AnyArray, "*b"]:
    """Euclidean distance `||t_pred - t_gt||` in the inputs' units (the reference's x100 to cm is the caller's)."""
    xp = _xp(t_pred, t_gt)
    t_pred, t_gt = _as(xp, t_pred), _as(xp, t_gt)
    _check_last(t_pred, 3, "t_pred", "a translation")
    _check_last(t_gt, 3, "t_gt", "a translation")
    return _out(xp, xp.linalg.norm(t_pred - t_gt, axis=-1))


def pose_errors(
    T_pred: Float[AnyArray, "*b 4 4"], T_gt: Float[AnyArray, "*b 4 4"]
) -> tuple[Float[AnyArray, "*b"], Float[AnyArray, "*b"]]:
    """`(rotation error in degrees, translation error in input units)` of two `T_cam_obj` poses (SPEC 4)."""
    xp = _xp(T_pred, T_gt)
    T_pred, T_gt = _as(xp, T_pred), _as(xp, T_gt)
    _check_T(T_pred, "T_pred")
    _check_T(T_gt, "T_gt")
    return (
        rotation_error_deg(T_pred[..., :3, :3], T_gt[..., :3, :3]),
        translation_error(T_pred[..., :3, 3], T_gt[..., :3, 3]),
    )


# ---------------------------------------------------------------------------------- rigidity checks


def is_rigid(T: object, tol: float = 1e-4) -> Bool[AnyArray, ...]:
    """Whether `T` (any array-like; a transform is `[..., 4, 4]`) is a proper rigid transform: finite, `R^T R = I`, `det R = +1`, last row `0 0 0 1`.

    Each condition is checked entry-wise to within `tol`. numpy input (or nested lists) gives a numpy bool
    array (0-d for one transform), a JAX array gives a JAX bool array, so the check also runs under `jit`. A
    wrong trailing shape is False, not an error, so data readers can report the file themselves.
    """
    xp = _xp(T)
    T = xp.asarray(T)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        return _out(xp, xp.zeros(T.shape[:-2] if T.ndim >= 2 else (), bool))
    finite = xp.all(xp.isfinite(T), axis=(-2, -1))
    Ts = xp.where(finite[..., None, None], T, xp.eye(4, dtype=T.dtype))  # keep det/products NaN-free
    R = Ts[..., :3, :3]
    ortho = xp.max(xp.abs(xp.swapaxes(R, -1, -2) @ R - xp.eye(3, dtype=T.dtype)), axis=(-2, -1)) <= tol
    proper = xp.abs(xp.linalg.det(R) - 1.0) <= tol
    bottom = xp.max(xp.abs(Ts[..., 3, :] - xp.asarray([0.0, 0.0, 0.0, 1.0], T.dtype)), axis=-1) <= tol
    return _out(xp, finite & ortho & proper & bottom)


def assert_rigid(
    T: object, *, tol: float = 1e-4, name: str = "pose", error: type[ValueError] = ValueError,
    allow_3x4: bool = False,
) -> Float[np.ndarray, "4 4"]:
    """Return `T` as a float64 numpy `[4, 4]` array or raise `error` naming `name` and what is wrong with it.

    The project's one rigidity check with messages (numpy; capture readers, metrics and the object model call
    it with their own error types): orthonormal R, det +1, last row 0 0 0 1, each to within `tol` entry-wise.
    `allow_3x4`: also accept `[R | t]` without the last row (poses written by some tools).
    """
    T = np.asarray(T, dtype=np.float64)
    if allow_3x4 and T.shape == (3, 4):
        T = np.concatenate([T, [[0.0, 0.0, 0.0, 1.0]]])
    if T.shape != (4, 4):
        raise error(f"{name}: expected a 4x4{' or 3x4' if allow_3x4 else ''} rigid transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise error(f"{name}: pose has non-finite entries")
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > tol:
        raise error(f"{name}: pose last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    ortho = np.abs(R @ R.T - np.eye(3)).max()
    if ortho > tol:
        raise error(f"{name}: rotation is not orthonormal (max |R R^T - I| = {ortho:.3g} > {tol:g})")
    det = np.linalg.det(R)
    if abs(det - 1.0) > tol:
        raise error(f"{name}: rotation has determinant {det:.6g}, not +1 (a reflection?)")
    return T


# ------------------------------------------------------------------------------ rotation parametrisations


def hat(w: Float[Array, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """Skew-symmetric cross-product matrix `[w]_x` with `[w]_x v = w x v`."""
    w = jnp.asarray(w)
    _check_last(w, 3, "w", "a 3-vector")
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


def axis_angle_to_matrix(axis_angle: Float[Array, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """Rodrigues: rotation by angle `|w|` about `w/|w|`, `R = I + A [w]_x + B [w]_x^2`.

    `A = sin(t)/t`, `B = (1 - cos t)/t^2` written as `0.5 (sin(t/2)/(t/2))^2` so float32 keeps its precision at
    small angles; below t = 1e-3 both use their Taylor series. Values and gradients are finite at w = 0 (the
    angle's square root never sees 0: double-`where`).
    """
    w = jnp.asarray(axis_angle)
    _check_last(w, 3, "axis_angle", "axis * angle in radians")
    th2 = jnp.sum(w * w, axis=-1)
    small = th2 < 1e-6
    th = jnp.sqrt(jnp.where(small, jnp.ones_like(th2), th2))
    half = 0.5 * th
    sinc_half = jnp.sin(half) / half
    A = jnp.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, jnp.sin(th) / th)
    B = jnp.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, 0.5 * sinc_half * sinc_half)
    Wx = hat(w)
    eye = jnp.eye(3, dtype=Wx.dtype)
    return eye + A[..., None, None] * Wx + B[..., None, None] * (Wx @ Wx)


def _vee_antisym(R: Array) -> Array:
    """`vee((R - R^T) / 2)`, equal to `sin(t) * axis` for a rotation by t about axis."""
    return 0.5 * jnp.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )


def matrix_to_axis_angle(R: Float[Array, "*b 3 3"]) -> Float[Array, "*b 3"]:
    """Inverse Rodrigues (SO(3) log): axis * angle with angle in [0, pi].

    Angle `t = atan2(|v|, c)` with `v = vee(R - R^T)/2 = sin(t) axis`, `c = (tr R - 1)/2`. Three regimes, each
    evaluated on inputs sanitised for the others so values and gradients stay finite everywhere:
    near 0 (`|v| < 1e-3`) `w = v asin(|v|)/|v|` by its series; in between `w = v t / |v|`; near pi (`c < -0.5`),
    where `v` loses the axis, the axis comes from the symmetric part `(R + R^T)/2 - c I = (1 - c) axis axis^T`
    (column of the largest diagonal entry) with its sign taken from `v`. At exactly pi either sign is valid.
    """
    R = jnp.asarray(R)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"R must be a rotation matrix [..., 3, 3], got shape {tuple(R.shape)}")
    eye = jnp.eye(3, dtype=R.dtype)
    c_all = jnp.clip((jnp.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    near_pi = c_all < -0.5
    # Regular and small-angle regimes, on R replaced by the identity where the near-pi regime is used.
    Rg = jnp.where(near_pi[..., None, None], eye, R)
    v = _vee_antisym(Rg)
    s2 = jnp.sum(v * v, axis=-1)
    small = s2 < 1e-6
    s = jnp.sqrt(jnp.where(small, jnp.ones_like(s2), s2))
    cg = jnp.clip((jnp.trace(Rg, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    f_series = 1.0 + s2 / 6.0 + 3.0 * s2 * s2 / 40.0  # asin(s)/s
    f = jnp.where(small, f_series, jnp.arctan2(s, cg) / s)
    w_regular = v * f[..., None]
    # Near-pi regime, on R replaced by a rotation by pi about x where it is not used.
    flip = jnp.diag(jnp.asarray([1.0, -1.0, -1.0], R.dtype))
    Rp = jnp.where(near_pi[..., None, None], R, flip)
    cp = jnp.clip((jnp.trace(Rp, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    vp = _vee_antisym(Rp)
    S = 0.5 * (Rp + jnp.swapaxes(Rp, -1, -2)) - cp[..., None, None] * eye  # (1 - c) a a^T, 1 - c >= 1.5
    aaT = S / (1.0 - cp)[..., None, None]
    diag = jnp.diagonal(aaT, axis1=-2, axis2=-1)
    k = jnp.argmax(diag, axis=-1)
    col = jnp.take_along_axis(aaT, k[..., None, None], axis=-1)[..., 0]  # a * a_k
    a_k = jnp.sqrt(jnp.maximum(jnp.take_along_axis(diag, k[..., None], -1)[..., 0], 1.0 / 3.0 - 1e-3))
    axis = col / a_k[..., None]
    axis = jnp.where(jnp.sum(axis * vp, -1, keepdims=True) < 0, -axis, axis)
    sp2 = jnp.sum(vp * vp, axis=-1)
    sp = jnp.sqrt(jnp.where(sp2 > 0, sp2, jnp.ones_like(sp2)))
    sp = jnp.where(sp2 > 0, sp, jnp.zeros_like(sp))
    w_pi = axis * jnp.arctan2(sp, cp)[..., None]
    return jnp.where(near_pi[..., None], w_pi, w_regular)


def quat_wxyz_to_matrix(q: Float[AnyArray, "*b 4"]) -> Float[AnyArray, "*b 3 3"]:
    """Rotation matrix of a quaternion `(w, x, y, z)` (COLMAP `qvec` and ARKit order); `q` is normalised first.

    numpy input with a zero or non-finite norm raises ValueError (JAX input gives NaN there).
    """
    xp = _xp(q)
    q = _as(xp, q)
    _check_last(q, 4, "q", "a quaternion (w, x, y, z)")
    norm = xp.linalg.norm(q, axis=-1, keepdims=True)
    if xp is np and not np.all(np.isfinite(norm) & (norm > 1e-6)):
        raise ValueError(f"quaternion {q.tolist()!r} has zero or non-finite norm")
    q = q / norm
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(r, -1) for r in rows], -2)


def matrix_to_quat_wxyz(R: Float[AnyArray, "*b 3 3"]) -> Float[AnyArray, "*b 4"]:
    """Unit quaternion `(w, x, y, z)` with `w >= 0` of a rotation matrix (Shepperd's branch on the largest of
    `4w^2, 4x^2, 4y^2, 4z^2`, always >= 1, so the division is well conditioned)."""
    xp = _xp(R)
    R = _as(xp, R)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"R must be a rotation matrix [..., 3, 3], got shape {tuple(R.shape)}")
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    t = xp.stack([1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1)
    k = xp.argmax(t, axis=-1)
    # Every branch sees a safe square root; only the chosen one (t_k >= 1) is kept.
    h = 0.5 * xp.sqrt(xp.where(xp.arange(4) == k[..., None], t, xp.ones_like(t)))  # |q_k| per branch
    i4 = 1.0 / (4.0 * h)
    cands = xp.stack(
        [
            xp.stack([h[..., 0], d21 * i4[..., 0], d02 * i4[..., 0], d10 * i4[..., 0]], -1),
            xp.stack([d21 * i4[..., 1], h[..., 1], s01 * i4[..., 1], s02 * i4[..., 1]], -1),
            xp.stack([d02 * i4[..., 2], s01 * i4[..., 2], h[..., 2], s12 * i4[..., 2]], -1),
            xp.stack([d10 * i4[..., 3], s02 * i4[..., 3], s12 * i4[..., 3], h[..., 3]], -1),
        ],
        -2,
    )
    q = xp.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    return xp.where(q[..., :1] < 0, -q, q)


def relative_rotation_deg(T_cam_obj: Float[np.ndarray, "N 4 4"]) -> Float[np.ndarray, "N N"]:
    """Relative rotation angle in degrees between every two poses `[N, N]` (symmetric, zero diagonal)."""
    T = np.asarray(T_cam_obj, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_cam_obj must be poses [N, 4, 4], got shape {T.shape}")
    return rotation_error_deg(T[:, None, :3, :3], T[None, :, :3, :3])


def pairs_by_rotation(T_cam_obj: Float[np.ndarray, "N 4 4"], min_deg: float, max_deg: float
                      ) -> Int[np.ndarray, "P 2"]:
    """Ordered frame pairs `(i, j)`, `i != j`, whose relative rotation lies in `[min_deg, max_deg]`, `[P, 2]`
    in row-major order of `(i, j)` (both directions of a pair are listed)."""
    if not 0 <= min_deg <= max_deg <= 180:
        raise ValueError(f"need 0 <= min_deg <= max_deg <= 180, got {min_deg}, {max_deg}")
    ang = relative_rotation_deg(T_cam_obj)
    ok = (ang >= min_deg) & (ang <= max_deg)
    np.fill_diagonal(ok, False)
    i, j = np.nonzero(ok)
    return np.stack([i, j], 1).astype(np.int64)


def _squared_reprojection(points_obj, pixels, K, T_cam_obj) -> np.ndarray:
    """Squared pixel distance [k] (numpy float64) of each point's projection under T_cam_obj from its pixel;
    inf for a point at or behind the camera."""
    points_obj = np.asarray(points_obj, np.float64).reshape(-1, 3)
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    if len(points_obj) != len(pixels):
        raise ValueError(f"{len(points_obj)} matched points but {len(pixels)} matched pixels")
    uv, z = project(np.asarray(K, np.float64), transform_points(np.asarray(T_cam_obj, np.float64), points_obj))
    return np.where(z > 0, np.sum((uv - pixels) ** 2, axis=-1), np.inf)


def reprojection_errors(points_obj: Float[np.ndarray, "k 3"], pixels: Float[np.ndarray, "k 2"],
                        K: Float[np.ndarray, "3 3"], T_cam_obj: Float[np.ndarray, "4 4"]) -> Float[np.ndarray, " k"]:
    """Pixel distance `[k]` (float64) between each object point's projection under `T_cam_obj` and its matched
    pixel; infinite for a point at or behind the camera. The one reprojection error of matches: match
    correctness (`eval.match_2d3d`), PnP refits and the refinement's check (`ops.pnp`, `pose.estimate`)."""
    return np.sqrt(_squared_reprojection(points_obj, pixels, K, T_cam_obj))


def rms_reprojection_error(points_obj: Float[np.ndarray, "k 3"], pixels: Float[np.ndarray, "k 2"],
                           K: Float[np.ndarray, "3 3"], T_cam_obj: Float[np.ndarray, "4 4"]) -> float:
    """Root-mean-square of `reprojection_errors` (px); inf where a point is at or behind the camera."""
    return float(np.sqrt(np.mean(_squared_reprojection(points_obj, pixels, K, T_cam_obj))))
