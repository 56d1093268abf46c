"""Rigid-body and pinhole-camera geometry: SE(3), projection, rotation parametrisations, pose errors.

Frame convention (DESIGN.md convention 7): `T_b_a` is a 4x4 matrix mapping points of frame a into frame b,
`x_b = R x_a + t`; `T_cam_obj` maps the object frame into the camera frame (OnePose `poses_ba`). Matrices act
on column vectors; point arrays are row-major `[..., N, 3]`. Every function broadcasts over leading batch
dimensions and keeps the input dtype (float64 works when the caller enables x64).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

# ----------------------------------------------------------------------------------------------- SE(3)


def _check_T(T: Array, name: str) -> None:
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must be a 4x4 rigid transform [..., 4, 4], got shape {tuple(T.shape)}")


def _check_K(K: Array) -> None:
    if K.ndim < 2 or K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be 3x3 intrinsics [..., 3, 3], got shape {tuple(K.shape)}")


def _check_last(x: Array, size: int, name: str, what: str) -> None:
    if x.ndim < 1 or x.shape[-1] != size:
        raise ValueError(f"{name} must have shape [..., {size}] ({what}), got {tuple(x.shape)}")


def make_transform(R: Float[Array, "*b 3 3"], t: Float[Array, "*b 3"]) -> Float[Array, "*b 4 4"]:
    """Assemble `T = [[R, t], [0, 0, 0, 1]]` from a rotation `[..., 3, 3]` and a translation `[..., 3]`."""
    R, t = jnp.asarray(R), jnp.asarray(t)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape [..., 3, 3], got {tuple(R.shape)}")
    _check_last(t, 3, "t", "a translation")
    batch = jnp.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    dtype = jnp.result_type(R, t)
    top = jnp.concatenate(
        [jnp.broadcast_to(R, batch + (3, 3)), jnp.broadcast_to(t, batch + (3,))[..., None]], -1
    )
    bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], dtype), batch + (1, 4))
    return jnp.concatenate([top.astype(dtype), bottom], axis=-2)


def compose(T_c_b: Float[Array, "*b 4 4"], T_b_a: Float[Array, "*b 4 4"]) -> Float[Array, "*b 4 4"]:
    """`T_c_a = T_c_b @ T_b_a` (apply a -> b first, then b -> c)."""
    T_c_b, T_b_a = jnp.asarray(T_c_b), jnp.asarray(T_b_a)
    _check_T(T_c_b, "T_c_b")
    _check_T(T_b_a, "T_b_a")
    return T_c_b @ T_b_a


def invert(T_b_a: Float[Array, "*b 4 4"]) -> Float[Array, "*b 4 4"]:
    """Closed-form inverse of a rigid transform: `T_a_b = [[R^T, -R^T t], [0, 1]]` (no general matrix inverse)."""
    T_b_a = jnp.asarray(T_b_a)
    _check_T(T_b_a, "T_b_a")
    R, t = T_b_a[..., :3, :3], T_b_a[..., :3, 3]
    Rt = jnp.swapaxes(R, -1, -2)
    return make_transform(Rt, -jnp.einsum("...ij,...j->...i", Rt, t))


def relative_pose(
    T_cam1_obj: Float[Array, "*b 4 4"], T_cam0_obj: Float[Array, "*b 4 4"]
) -> Float[Array, "*b 4 4"]:
    """Camera 0 -> camera 1 transform of two views of one object: `T_cam1_cam0 = T_cam1_obj @ inv(T_cam0_obj)`."""
    return compose(T_cam1_obj, invert(T_cam0_obj))


def transform_points(
    T_b_a: Float[Array, "*b 4 4"], points_a: Float[Array, "*b N 3"]
) -> Float[Array, "*b N 3"]:
    """Map points `[..., N, 3]` of frame a into frame b: `x_b = R x_a + t`."""
    T_b_a, points_a = jnp.asarray(T_b_a), jnp.asarray(points_a)
    _check_T(T_b_a, "T_b_a")
    _check_last(points_a, 3, "points_a", "3D points")
    R, t = T_b_a[..., :3, :3], T_b_a[..., :3, 3]
    return jnp.einsum("...ij,...nj->...ni", R, points_a) + t[..., None, :]


def camera_center(T_cam_obj: Float[Array, "*b 4 4"]) -> Float[Array, "*b 3"]:
    """Camera centre in the object frame, `C = -R^T t` (SPEC 2.1, pairs from poses)."""
    return invert(T_cam_obj)[..., :3, 3]


# -------------------------------------------------------------------------------------- pinhole camera


def project(
    K: Float[Array, "*b 3 3"], points_cam: Float[Array, "*b N 3"], *, z_eps: float = 0.0
) -> tuple[Float[Array, "*b N 2"], Float[Array, "*b N"]]:
    """Pinhole projection of camera-frame points to pixels.

    Returns `(uv, z)`: `uv = (K p)[:2] / ((K p)[2] + z_eps)` `[..., N, 2]` and the camera depth `z` `[..., N]`.
    `z_eps=0` is the exact projection; the reference adds 1e-4 (LoFTR `warp_kpts`, SfM residuals and
    reprojection, SPEC 2.4) or 1e-6 (training GT, SPEC 3) to the denominator, reproduced by passing it here.
    Points behind the camera are projected anyway; the caller masks them with `z`.
    """
    K, points_cam = jnp.asarray(K), jnp.asarray(points_cam)
    _check_K(K)
    _check_last(points_cam, 3, "points_cam", "camera-frame 3D points")
    uvw = jnp.einsum("...ij,...nj->...ni", K, points_cam)
    return uvw[..., :2] / (uvw[..., 2:3] + z_eps), points_cam[..., 2]


def backproject(
    K: Float[Array, "*b 3 3"], uv: Float[Array, "*b N 2"], depth: Float[Array, "*b N"]
) -> Float[Array, "*b N 3"]:
    """Camera-frame points from pixels and depth (z along the optical axis): `K^-1 [u d, v d, d]`.

    The homogeneous pixel is scaled by the depth before `K^-1`, in LoFTR `warp_kpts`'s order. `uv` `[..., N, 2]`,
    `depth` `[..., N]`; returns `[..., N, 3]` with third coordinate equal to `depth` (for `K[2] = [0, 0, 1]`).
    """
    K, uv, depth = jnp.asarray(K), jnp.asarray(uv), jnp.asarray(depth)
    _check_K(K)
    _check_last(uv, 2, "uv", "pixel coordinates (x, y)")
    if depth.shape != uv.shape[:-1]:
        raise ValueError(
            f"depth must have shape {tuple(uv.shape[:-1])} (one per pixel of uv), got {tuple(depth.shape)}"
        )
    uv1 = jnp.concatenate([uv, jnp.ones_like(uv[..., :1])], axis=-1) * depth[..., None]
    return jnp.einsum("...ij,...nj->...ni", jnp.linalg.inv(K), uv1)


# --------------------------------------------------------------------------------------------- errors


def rotation_error_deg(R_pred: Float[Array, "*b 3 3"], R_gt: Float[Array, "*b 3 3"]) -> Float[Array, "*b"]:
    """Geodesic angle in degrees between two rotations, the reference's metric (SPEC 4).

    `deg(arccos((min(trace(R_pred R_gt^T), 3) - 1) / 2))`; the cosine is also clipped at -1 (the reference
    does not), so a rounding excursion of the trace below -1 gives 180 instead of NaN. A metric, not a loss:
    the gradient is infinite at zero error.
    """
    R_pred, R_gt = jnp.asarray(R_pred), jnp.asarray(R_gt)
    tr = jnp.einsum("...ij,...ij->...", R_pred, R_gt)  # trace(R_pred @ R_gt^T)
    cos = jnp.clip((jnp.minimum(tr, 3.0) - 1.0) / 2.0, -1.0, None)
    return jnp.degrees(jnp.arccos(cos))


def translation_error(t_pred: Float[Array, "*b 3"], t_gt: Float[Array, "*b 3"]) -> Float[Array, "*b"]:
    """Euclidean distance `||t_pred - t_gt||` in the inputs' units (the reference's x100 to cm is the caller's)."""
    t_pred, t_gt = jnp.asarray(t_pred), jnp.asarray(t_gt)
    _check_last(t_pred, 3, "t_pred", "a translation")
    _check_last(t_gt, 3, "t_gt", "a translation")
    return jnp.linalg.norm(t_pred - t_gt, axis=-1)


def pose_errors(
    T_pred: Float[Array, "*b 4 4"], T_gt: Float[Array, "*b 4 4"]
) -> tuple[Float[Array, "*b"], Float[Array, "*b"]]:
    """`(rotation error in degrees, translation error in input units)` of two `T_cam_obj` poses (SPEC 4)."""
    T_pred, T_gt = jnp.asarray(T_pred), jnp.asarray(T_gt)
    _check_T(T_pred, "T_pred")
    _check_T(T_gt, "T_gt")
    return (
        rotation_error_deg(T_pred[..., :3, :3], T_gt[..., :3, :3]),
        translation_error(T_pred[..., :3, 3], T_gt[..., :3, 3]),
    )


# ---------------------------------------------------------------------------------- rigidity checks


def is_rigid(
    T: Float[Array, "*b 4 4"] | Float[np.ndarray, "*b 4 4"], tol: float = 1e-4
) -> Bool[Array, "*b"] | Bool[np.ndarray, "*b"]:
    """Whether `T` `[..., 4, 4]` is a proper rigid transform: finite, `R^T R = I`, `det R = +1`, last row `0 0 0 1`.

    Each condition is checked entry-wise to within `tol`. numpy input (or nested lists) gives a numpy bool
    (array for batched input), a JAX array gives a JAX bool array, so the check also runs under `jit`. A
    wrong trailing shape is False, not an error, so data readers can report the file themselves.
    """
    xp = jnp if isinstance(T, jax.Array) else np
    T = xp.asarray(T)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        return xp.zeros(T.shape[:-2] if T.ndim >= 2 else (), bool)
    finite = xp.all(xp.isfinite(T), axis=(-2, -1))
    Ts = xp.where(finite[..., None, None], T, xp.eye(4, dtype=T.dtype))  # keep det/products NaN-free
    R = Ts[..., :3, :3]
    ortho = xp.max(xp.abs(xp.swapaxes(R, -1, -2) @ R - xp.eye(3, dtype=T.dtype)), axis=(-2, -1)) <= tol
    proper = xp.abs(xp.linalg.det(R) - 1.0) <= tol
    bottom = xp.max(xp.abs(Ts[..., 3, :] - xp.asarray([0.0, 0.0, 0.0, 1.0], T.dtype)), axis=-1) <= tol
    return finite & ortho & proper & bottom


def assert_rigid(
    T: Float[np.ndarray, "4 4"], *, tol: float = 1e-4, name: str = "pose", error: type[ValueError] = ValueError
) -> Float[np.ndarray, "4 4"]:
    """Return `T` as a float64 numpy `[4, 4]` array or raise `error` naming `name` and what is wrong with it.

    The project's one rigidity check with messages (numpy; `data.validate.check_pose` calls it with the
    capture reader's error type): orthonormal R, det +1, last row 0 0 0 1, each to within `tol` entry-wise.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise error(f"{name}: expected a 4x4 rigid transform, got shape {T.shape}")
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


def quat_wxyz_to_matrix(q: Float[Array, "*b 4"]) -> Float[Array, "*b 3 3"]:
    """Rotation matrix of a quaternion `(w, x, y, z)` (COLMAP `qvec` order); `q` is normalised first."""
    q = jnp.asarray(q)
    _check_last(q, 4, "q", "a quaternion (w, x, y, z)")
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def matrix_to_quat_wxyz(R: Float[Array, "*b 3 3"]) -> Float[Array, "*b 4"]:
    """Unit quaternion `(w, x, y, z)` with `w >= 0` of a rotation matrix (Shepperd's branch on the largest of
    `4w^2, 4x^2, 4y^2, 4z^2`, always >= 1, so the division is well conditioned)."""
    R = jnp.asarray(R)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"R must be a rotation matrix [..., 3, 3], got shape {tuple(R.shape)}")
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    t = jnp.stack([1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1)
    k = jnp.argmax(t, axis=-1)
    # Every branch sees a safe square root; only the chosen one (t_k >= 1) is kept.
    h = 0.5 * jnp.sqrt(jnp.where(jax.nn.one_hot(k, 4, dtype=bool), t, jnp.ones_like(t)))  # |q_k| per branch
    i4 = 1.0 / (4.0 * h)
    cands = jnp.stack(
        [
            jnp.stack([h[..., 0], d21 * i4[..., 0], d02 * i4[..., 0], d10 * i4[..., 0]], -1),
            jnp.stack([d21 * i4[..., 1], h[..., 1], s01 * i4[..., 1], s02 * i4[..., 1]], -1),
            jnp.stack([d02 * i4[..., 2], s01 * i4[..., 2], h[..., 2], s12 * i4[..., 2]], -1),
            jnp.stack([d10 * i4[..., 3], s02 * i4[..., 3], s12 * i4[..., 3], h[..., 3]], -1),
        ],
        -2,
    )
    q = jnp.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    return jnp.where(q[..., :1] < 0, -q, q)
