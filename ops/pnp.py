"""Object pose from 2D-3D matches: the reference's PnP-RANSAC, and a differentiable refinement on its inliers.

`ransac_pnp` is OnePose++'s default (SPEC 4, `metric_utils.ransac_PnP`): OpenCV's EPnP inside RANSAC on the
object points scaled by 1000 (metres to millimetres), zero distortion, 10000 iterations, confidence 0.99, a
reprojection threshold of 3.3 px (OnePose), 8 px (OnePose_LowTexture) or 5 px (training-time validation), and
the translation scaled back. Unlike the reference, a failure (too few matches, no solution, an OpenCV error)
is returned as a failure with its reason; the reference's identity pose on failure is the named option
`identity_on_failure`. OpenCV's RANSAC draws from its global generator, seeded here before each call, so a
result is reproducible.

`refine_pose` minimises the inliers' reprojection error over the 6 pose parameters (an axis-angle increment
and a translation increment of the initial pose) with `optimistix.least_squares` (Levenberg-Marquardt, or
Gauss-Newton) in the dtype of its inputs. The optimum is differentiable: optimistix's implicit adjoint gives
the gradient of the refined pose with respect to the 2D keypoints, the 3D points and the intrinsics (the
implicit function theorem at the solution), so a pose loss back-propagates into whatever produced the matches.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float
from onepose_jax.ops.geometry import axis_angle_to_matrix

#: the reference's PnP reprojection thresholds (px) by dataset (SPEC 4)
PNP_THRESHOLDS = {"onepose": 3.3, "lowtexture": 8.0, "val": 5.0}


@dataclass(frozen=True)
class PnPConfig:
    """threshold_px: RANSAC inlier threshold; iterations / confidence: OpenCV's RANSAC; scale: the object points
    are multiplied by it for the solve (the reference's 1000); seed: OpenCV's RNG seed before each solve;
    min_matches: fewer matches are a failure without a solve (EPnP needs 4; OpenCV's RANSAC wants 5 or more);
    identity_on_failure: return the identity pose (the reference's behaviour) instead of None."""

    threshold_px: float = PNP_THRESHOLDS["onepose"]
    iterations: int = 10000
    confidence: float = 0.99
    scale: float = 1000.0
    seed: int = 0
    min_matches: int = 6
    identity_on_failure: bool = False

    def __post_init__(self) -> None:
        if self.threshold_px <= 0 or self.iterations < 1 or not 0 < self.confidence < 1 or self.scale <= 0:
            raise ValueError(f"PnPConfig needs threshold_px > 0, iterations >= 1, 0 < confidence < 1 and scale > 0, "
                             f"got {self}")
        if self.min_matches < 4:
            raise ValueError(f"min_matches must be >= 4 (EPnP's minimum), got {self.min_matches}")


class PnPResult(NamedTuple):
    """T_cam_obj [4, 4] float64 (None on failure unless identity_on_failure), inliers [k] bool, and status:
    "ok", "too-few-matches" (fewer finite matches than `min_matches`; NaN or inf rows are dropped),
    "degenerate-points" / "degenerate-inliers" (all points / the inliers on one line: the rotation about it is
    free), "no-solution" or "opencv-error: <message>"."""

    T_cam_obj: np.ndarray | None
    inliers: np.ndarray
    status: str

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def ransac_pnp(points3d: Float[np.ndarray, "k 3"], points2d: Float[np.ndarray, "k 2"], K: Float[np.ndarray, "3 3"],
               config: PnPConfig = PnPConfig()) -> PnPResult:
    """The reference's EPnP-RANSAC pose of matched object points [k, 3] (metres) and pixels [k, 2] (OpenCV
    centres) under intrinsics K; see the module docstring."""
    import cv2

    X = np.asarray(points3d, np.float64).reshape(-1, 3)
    x = np.asarray(points2d, np.float64).reshape(-1, 2)
    if len(X) != len(x):
        raise ValueError(f"{len(X)} object points but {len(x)} pixels")
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("K has non-finite entries")
    none = np.zeros(len(X), bool)

    def failure(status: str) -> PnPResult:
        return PnPResult(np.eye(4) if config.identity_on_failure else None, none, status)

    finite = np.isfinite(X).all(1) & np.isfinite(x).all(1)  # a NaN or inf match is no match
    rows = np.flatnonzero(finite)
    if len(rows) < config.min_matches:
        return failure("too-few-matches")
    if _collinear(X[rows]):
        return failure("degenerate-points")
    cv2.setRNGSeed(config.seed)
    try:
        ok, rvec, tvec, idx = cv2.solvePnPRansac(X[rows] * config.scale, x[rows], K, np.zeros(8),
                                                 reprojectionError=config.threshold_px,
                                                 iterationsCount=config.iterations, confidence=config.confidence,
                                                 flags=cv2.SOLVEPNP_EPNP)
    except cv2.error as err:
        return failure(f"opencv-error: {str(err).strip().splitlines()[-1]}")
    if not ok or idx is None:
        return failure("no-solution")
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3) / config.scale
    if not np.all(np.isfinite(T)):
        return failure("no-solution")
    inliers = none.copy()
    inliers[rows[idx.reshape(-1)]] = True
    if _collinear(X[inliers]):  # a pose that only a line of points supports is free to turn about it
        return failure("degenerate-inliers")
    return PnPResult(T, inliers, "ok")


def _collinear(X: np.ndarray, rel: float = 1e-6) -> bool:
    """Whether points [k, 3] lie on one line (or one point): the second singular value of the centred set is
    under `rel` of the first."""
    if len(X) < 3:
        return True
    s = np.linalg.svd(X - X.mean(0), compute_uv=False)
    return bool(s[1] <= rel * max(s[0], 1e-300))


# ------------------------------------------------------------------------------------- refinement


@dataclass(frozen=True)
class RefineConfig:
    """solver: "lm" (Levenberg-Marquardt) or "gauss-newton"; max_steps; rtol / atol: optimistix's step and
    residual tolerances."""

    solver: Literal["lm", "gauss-newton"] = "lm"
    max_steps: int = 30
    rtol: float = 1e-8
    atol: float = 1e-8


def pose_residuals(delta: Float[Array, " 6"], T0: Float[Array, "4 4"], points3d: Float[Array, "k 3"],
                   points2d: Float[Array, "k 2"], K: Float[Array, "3 3"], weights: Float[Array, " k"]) -> Array:
    """Weighted reprojection residuals [k, 2] of the pose `exp(delta[:3]) R0, t0 + delta[3:]`."""
    R = axis_angle_to_matrix(delta[:3]) @ T0[:3, :3]
    t = T0[:3, 3] + delta[3:]
    cam = points3d @ R.T + t
    uvw = cam @ K.T
    uv = uvw[:, :2] / uvw[:, 2:3]
    return (uv - points2d) * weights[:, None]


def refine_pose(T0: Float[Array, "4 4"], points3d: Float[Array, "k 3"], points2d: Float[Array, "k 2"],
                K: Float[Array, "3 3"], inliers: Bool[Array, " k"] | None = None,
                config: RefineConfig = RefineConfig()) -> tuple[Array, Array]:
    """The pose [4, 4] minimising the inliers' squared reprojection error, started at T0, and optimistix's
    result code (0 = converged). Differentiable in points3d, points2d and K (implicit adjoint); T0 only sets
    the linearisation point (a converged solve does not depend on it). Runs under `jax.jit`."""
    import optimistix as optx
    from onepose_jax.ops.solvers import least_squares_solver

    dtype = jnp.result_type(points3d, points2d, K, jnp.float32)
    T0 = jax.lax.stop_gradient(jnp.asarray(T0, dtype))
    points3d, points2d, K = (jnp.asarray(a, dtype) for a in (points3d, points2d, K))
    w = jnp.ones(points3d.shape[0], dtype) if inliers is None else jnp.asarray(inliers, dtype)
    solver = least_squares_solver(config.solver, config.rtol, config.atol)

    def fn(delta, args):
        return pose_residuals(delta, T0, *args)

    sol = optx.least_squares(fn, solver, jnp.zeros(6, dtype), args=(points3d, points2d, K, w),
                             max_steps=config.max_steps, throw=False)
    d = sol.value
    T = jnp.eye(4, dtype=dtype).at[:3, :3].set(axis_angle_to_matrix(d[:3]) @ T0[:3, :3]).at[:3, 3].set(T0[:3, 3] + d[3:])
    return T, sol.result._value  # noqa: SLF001 (the int code of optimistix's RESULTS)
