"""Object pose from 2D-3D matches: the reference's PnP-RANSAC, and a differentiable refinement on its inliers.

`ransac_pnp` is OnePose++'s default (SPEC 4, `metric_utils.ransac_PnP`): OpenCV's EPnP inside RANSAC on the
object points scaled by 1000 (metres to millimetres), zero distortion, 10000 iterations, confidence 0.99, a
reprojection threshold of 3.3 px (OnePose), 8 px (OnePose_LowTexture) or 5 px (training-time validation), and
the translation scaled back. Unlike the reference, a failure (too few matches, no solution, an OpenCV error)
is returned as a failure with its reason; the reference's identity pose on failure is the named option
`identity_on_failure`. OpenCV's RANSAC draws from its global generator, seeded here before each call, so a
result is reproducible.

Two other solvers sit behind the same interface (`PnPConfig.method`), for the cases the reference's EPnP serves
badly (few inliers, inliers on one planar face, where EPnP's final refit on all inliers leaves the consensus):
"colmap", COLMAP's P3P inside LO-RANSAC followed by a non-linear refinement of the inliers' reprojection error
(`pycolmap.estimate_and_refine_absolute_pose`), and "magsac", OpenCV's USAC with MAGSAC++ scoring and sigma
local optimisation, refit by SQPnP on its inliers (kept only where it lowers their error). "reference" is the
reference's EPnP-RANSAC exactly, what `onepose bench pose` compares with the torch reference.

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
from onepose_jax.ops.geometry import axis_angle_to_matrix, rms_reprojection_error

#: the reference's PnP reprojection thresholds (px) by dataset (SPEC 4)
PNP_THRESHOLDS = {"onepose": 3.3, "lowtexture": 8.0, "val": 5.0}


#: the solvers of `PnPConfig.method` (module docstring)
PNP_METHODS = ("reference", "colmap", "magsac")


@dataclass(frozen=True)
class PnPConfig:
    """threshold_px: RANSAC inlier threshold; iterations / confidence: the RANSAC's; scale: the object points are
    multiplied by it for the OpenCV solves (the reference's 1000); seed: the RANSAC's seed before each solve;
    min_matches: fewer matches are a failure without a solve (EPnP needs 4; OpenCV's RANSAC wants 5 or more);
    identity_on_failure: return the identity pose (the reference's behaviour) instead of None; method: the
    solver, "reference" (EPnP-RANSAC), "colmap" (P3P LO-RANSAC + refinement) or "magsac" (USAC MAGSAC++ +
    SQPnP refit)."""

    method: Literal["reference", "colmap", "magsac"] = "reference"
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
        if self.method not in PNP_METHODS:
            raise ValueError(f"method must be one of {PNP_METHODS}, got {self.method!r}")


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
    """The RANSAC pose (`config.method`; the reference's EPnP by default) of matched object points [k, 3]
    (metres) and pixels [k, 2] (OpenCV centres) under intrinsics K; see the module docstring."""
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
    solve = {"reference": _solve_epnp, "colmap": _solve_colmap, "magsac": _solve_magsac}[config.method]
    try:
        found = solve(X[rows], x[rows], K, config)
    except cv2.error as err:
        return failure(f"opencv-error: {str(err).strip().splitlines()[-1]}")
    if found is None:
        return failure("no-solution")
    T, idx = found
    if not np.all(np.isfinite(T)):
        return failure("no-solution")
    inliers = none.copy()
    inliers[rows[idx.reshape(-1)]] = True
    if _collinear(X[inliers]):  # a pose that only a line of points supports is free to turn about it
        return failure("degenerate-inliers")
    return PnPResult(T, inliers, "ok")


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.reshape(t, 3)
    return T


def _solve_epnp(X: np.ndarray, x: np.ndarray, K: np.ndarray, config: PnPConfig):
    """The reference's EPnP-RANSAC: (T [4, 4], inlier rows) or None."""
    import cv2

    cv2.setRNGSeed(config.seed)
    ok, rvec, tvec, idx = cv2.solvePnPRansac(X * config.scale, x, K, np.zeros(8),
                                             reprojectionError=config.threshold_px,
                                             iterationsCount=config.iterations, confidence=config.confidence,
                                             flags=cv2.SOLVEPNP_EPNP)
    if not ok or idx is None:
        return None
    return _pose(cv2.Rodrigues(rvec)[0], tvec / config.scale), idx.reshape(-1)


def _solve_colmap(X: np.ndarray, x: np.ndarray, K: np.ndarray, config: PnPConfig):
    """COLMAP's P3P LO-RANSAC and non-linear refinement (one thread, seeded): (T, inlier rows) or None. The
    camera is K as a pinhole; COLMAP's +0.5 pixel-centre shift cancels, as the pixels and K's principal point
    are both OpenCV's."""
    import pycolmap

    w, h = max(1, int(round(2 * K[0, 2] + 1))), max(1, int(round(2 * K[1, 2] + 1)))
    camera = pycolmap.Camera(model="PINHOLE", width=w, height=h, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = config.threshold_px
    options.ransac.max_num_trials = config.iterations
    options.ransac.confidence = config.confidence
    options.ransac.random_seed = config.seed
    options.ransac.num_threads = 1
    found = pycolmap.estimate_and_refine_absolute_pose(x, X, camera, options)
    if found is None:
        return None
    T = np.eye(4)
    T[:3, :4] = found["cam_from_world"].matrix()
    return T, np.flatnonzero(np.asarray(found["inlier_mask"], bool))


def _solve_magsac(X: np.ndarray, x: np.ndarray, K: np.ndarray, config: PnPConfig):
    """OpenCV's USAC (MAGSAC++ score, sigma local optimisation and polish), then SQPnP on its inliers where that
    lowers their RMS reprojection error: (T, inlier rows) or None."""
    import cv2

    params = cv2.UsacParams()
    params.sampler = cv2.SAMPLING_UNIFORM
    params.score = cv2.SCORE_METHOD_MAGSAC
    params.loMethod = cv2.LOCAL_OPTIM_SIGMA
    params.final_polisher = cv2.MAGSAC
    params.threshold = config.threshold_px
    params.confidence = config.confidence
    params.maxIterations = config.iterations
    params.randomGeneratorState = config.seed
    ok, _, rvec, tvec, idx = cv2.solvePnPRansac(X * config.scale, x, K, np.zeros(5), params=params)
    if not ok or idx is None or len(idx) == 0:
        return None
    idx = idx.reshape(-1)
    T = _pose(cv2.Rodrigues(rvec)[0], tvec / config.scale)
    if len(idx) >= 4:
        ok, rvec2, tvec2 = cv2.solvePnP(X[idx] * config.scale, x[idx], K, np.zeros(5), flags=cv2.SOLVEPNP_SQPNP)
        if ok:
            T2 = _pose(cv2.Rodrigues(rvec2)[0], tvec2 / config.scale)
            if rms_reprojection_error(X[idx], x[idx], K, T2) < rms_reprojection_error(X[idx], x[idx], K, T):
                T = T2
    return T, idx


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
