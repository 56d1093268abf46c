"""Matching quality of 2D-2D matchers on pairs with exact geometry: precision, matches per pair, pose AUC.

The protocol (docs/match_quality.md): a matcher `match(image0, image1) -> (kpts0 [M, 2], kpts1 [M, 2],
conf [M])` (numpy, pixels (x, y), images [H, W] float32 grayscale in [0, 1]) runs on `data.pair.Pair` values
(`data/view_pairs.py`). (i) A match is correct when the true position of kpts0 in image 1 is within
`precision_px` (3 px) of kpts1: the true position is kpts0 warped by H (homography pairs) or back-projected
with depth0 and projected into camera 1 (every other pair), by the project's one depth warp
(`ops.geometry.warp_with_depth`). A match whose kpts0 has no depth, lands behind camera 1 or outside image 1,
or is not seen by view 1 under the one occlusion rule (depth1 there differs from the point's depth by
`occlusion_rel` or more of it, or is 0; pairs without depth1 skip that test) has no true position and counts
as wrong. Precision is per pair (0 for a pair without matches), then averaged over
pairs, as LoFTR's `epidist_prec`. (ii) Relative pose as LoFTR `compute_pose_errors`: matches normalised by
K, `cv2.findEssentialMat` RANSAC (threshold `ransac_px` / mean focal, prob 0.99999), `cv2.recoverPose` on
every returned E keeping the one with most inliers; error = max(rotation angle, translation direction angle
folded to [0, 90]), inf for fewer than 5 matches or no E; AUC at 5/10/20 degrees by LoFTR/SuperGlue's
`error_auc`. Pose is scored on pairs whose GT has a translation (not homography pairs).
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from onepose_jax.data.homography import EVAL_PHOTOS, HomographyConfig
from onepose_jax.data.pair import Pair
from onepose_jax.data.view_pairs import PairConfig, ViewPairs
from onepose_jax.eval.sift import to_uint8
from onepose_jax.ops.geometry import rotation_error_deg, warp_with_depth
from onepose_jax.pose.matchers import Matcher2D2D as Matcher


@dataclass(frozen=True)
class MatchQualityConfig:
    """precision_px: reprojection error (px) below which a match is correct; strict_px: the tighter bound of
    `precision_strict` (sub-pixel quality of the matches, what a 0.5 px RANSAC needs); occlusion_rel: relative depth
    margin of the occlusion test (None = no test); ransac_px / ransac_conf: essential-matrix RANSAC (LoFTR
    0.5 px, 0.99999); auc_thresholds: pose AUC thresholds (deg); seed: cv2's RNG seed, set before each
    RANSAC so results do not depend on the order pairs are evaluated in."""

    precision_px: float = 3.0
    strict_px: float = 1.0
    occlusion_rel: float | None = 0.2
    ransac_px: float = 0.5
    ransac_conf: float = 0.99999
    auc_thresholds: tuple[float, ...] = (5.0, 10.0, 20.0)
    seed: int = 0


DEFAULT = MatchQualityConfig()


# ------------------------------------------------------------------------------------------------- errors


def match_errors(pair: Pair, kpts0: np.ndarray, kpts1: np.ndarray,
                 config: MatchQualityConfig = DEFAULT) -> np.ndarray:
    """Reprojection error [M] (px) of each match of `pair`; inf where kpts0 has no true position in image 1."""
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    if kpts0.shape != kpts1.shape:
        raise ValueError(f"kpts0 and kpts1 must both be [M, 2], got {kpts0.shape} and {kpts1.shape}")
    if len(kpts0) == 0:
        return np.zeros(0)
    if pair.is_homography:
        q = np.concatenate([kpts0, np.ones_like(kpts0[:, :1])], 1) @ pair.H_0to1.T
        with np.errstate(divide="ignore", invalid="ignore"):
            true1 = q[:, :2] / q[:, 2:]
        valid = q[:, 2] > 0
    else:
        true1, valid = true_positions(pair, kpts0, config.occlusion_rel)
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(true1 - kpts1, axis=1)
    return np.where(valid & np.isfinite(err), err, np.inf)


def true_positions(pair: Pair, kpts0: np.ndarray, occlusion_rel: float | None = 0.2):
    """True positions in image 1 of pixels kpts0 [N, 2] of image 0 from depth0 and the poses of `pair`.

    Returns (kpts1 [N, 2], valid [N]): the project's one depth warp (`ops.geometry.warp_with_depth`, exact
    projection): depth at the rounded kpts0, in front of camera 1, strictly inside image 1 and, when the pair
    has depth1 and `occlusion_rel` is not None, seen by view 1 under the one occlusion rule
    (`ops.geometry.depth_consistent`: depth1 there within `occlusion_rel` of the point's depth).
    """
    if pair.depth0 is None:
        raise ValueError(f"pair {pair.name!r} has no depth0: its matches cannot be verified")
    return warp_with_depth(kpts0, pair.depth0, pair.K0, pair.K1, pair.T_cam1_cam0, pair.depth1,
                           image_hw1=pair.image1.shape, rel_thr=occlusion_rel)


# ------------------------------------------------------------------------------------------------- pose


def estimate_relative_pose(kpts0, kpts1, K0, K1, thresh_px: float = 0.5, conf: float = 0.99999,
                           seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Relative pose camera 0 -> camera 1 from matches (LoFTR `estimate_pose`): (R [3, 3], unit t [3],
    inliers [M] bool), or None with fewer than 5 matches or when no essential matrix is found."""
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    if len(kpts0) < 5:
        return None
    K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
    n0 = (kpts0 - K0[[0, 1], [2, 2]]) / K0[[0, 1], [0, 1]]
    n1 = (kpts1 - K1[[0, 1], [2, 2]]) / K1[[0, 1], [0, 1]]
    thr = thresh_px / np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])  # LoFTR's mean of focal lengths
    cv2.setRNGSeed(int(seed))
    try:
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), threshold=thr, prob=conf, method=cv2.RANSAC)
    except cv2.error:  # OpenCV 5 asserts inside its 5-point solver on degenerate samples: a failed estimate
        return None
    if E is None or mask is None:
        return None
    best, best_n = None, 0
    for E_k in np.split(E, len(E) // 3):  # findEssentialMat may return several stacked solutions
        n, R, t, _ = cv2.recoverPose(E_k, n0, n1, np.eye(3), 1e9, mask=mask.copy())
        if n > best_n:
            best, best_n = (R, t[:, 0], mask.ravel() > 0), n
    return best


def relative_pose_error(T_cam1_cam0: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """(translation direction error, rotation error) in degrees of an estimate (R, t) against the GT
    T_cam1_cam0 [4, 4]; the direction error is folded to [0, 90] (E fixes t only up to sign)."""
    T = np.asarray(T_cam1_cam0, np.float64)
    t_gt = T[:3, 3]
    n = np.linalg.norm(t) * np.linalg.norm(t_gt)
    t_err = float(np.degrees(np.arccos(np.clip(np.dot(t, t_gt) / n, -1.0, 1.0))))
    t_err = min(t_err, 180.0 - t_err)
    return t_err, float(rotation_error_deg(R, T[:3, :3]))


def error_auc(errors: Sequence[float], thresholds: Sequence[float] = (5.0, 10.0, 20.0)) -> dict[str, float]:
    """Area under the recall-vs-error curve up to each threshold, normalised to [0, 1] (SuperGlue / LoFTR).

    The curve goes through (0, 0) and (e_k, k / N) for the sorted errors e_k, is flat after the last error
    below the threshold, and is integrated with the trapezoid rule; inf errors never count as recalled.
    """
    e = np.sort(np.asarray(list(errors), np.float64))
    if e.size == 0:
        return {f"auc@{t:g}": float("nan") for t in thresholds}
    e = np.concatenate([[0.0], e])
    recall = np.linspace(0.0, 1.0, len(e))
    out = {}
    for thr in thresholds:
        last = int(np.searchsorted(e, thr))
        x = np.concatenate([e[:last], [thr]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        out[f"auc@{thr:g}"] = float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2) / thr)
    return out


# ---------------------------------------------------------------------------------------------- matchers


def heldout_pairs(capture_dirs: Sequence[str | Path], n: int, seed: int, min_deg: float = 10.0,
                  max_deg: float = 40.0, size: int = 256, wide_prob: float = 0.0) -> list[Pair]:
    """`n` rendered pairs of held-out captures, `min_deg`-`max_deg` apart, object-centric crops (SfM-like)
    at `size`, no augmentation; pair k is `ViewPairs(...).pair(k)`, so the set is fixed by its arguments."""
    cfg = PairConfig(size=size, min_deg=min_deg, max_deg=max_deg, wide_prob=wide_prob, homography_prob=0.0)
    src = ViewPairs(capture_dirs, cfg, seed=seed)
    return [src.pair(k) for k in range(n)]


def homography_eval_pairs(n: int, seed: int, size: int = 256, photos: Sequence[str] = EVAL_PHOTOS,
                          config: HomographyConfig | None = None) -> list[Pair]:
    """`n` homography pairs of held-out photographs (`EVAL_PHOTOS`, not used for training), no augmentation;
    pair k is `ViewPairs((), ...).pair(k)` with only homography pairs, so the set is fixed by its arguments."""
    cfg = PairConfig(size=size, photos=tuple(photos), homography_prob=1.0, homography=config or HomographyConfig())
    src = ViewPairs((), cfg, seed=seed)
    return [src.pair(k) for k in range(n)]


# Middlebury 2014 "Motorcycle", down-sampled 4x by scikit-image; calibration from skimage.data's docstring.
MOTORCYCLE = {"focal": 994.978, "cx": 311.193, "cy": 254.877, "doffs": 31.086, "baseline_m": 0.193001}


def stereo_pairs() -> list[Pair]:
    """The scikit-image rectified stereo pair with ground-truth disparity (`skimage.data.stereo_motorcycle`).

    Left pixel (x, y) matches right (x - disp, y) (checked photometrically in the tests; skimage's docstring
    example reads the other way). Written as depth + poses: depth0 = f B / (disp + doffs) (Middlebury), 0
    where disp is not finite; K1 = K0 shifted by doffs in x; T_cam1_obj = translation (-B, 0, 0); no depth1
    (so no occlusion test: the right view's disparity is not given).
    Images cropped at the bottom/right to multiples of 8 (no K change).
    """
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    c = MOTORCYCLE
    h, w = (disp.shape[0] // 8) * 8, (disp.shape[1] // 8) * 8
    gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)[:h, :w].astype(np.float32) / 255.0 for im in (left, right)]
    disp = disp[:h, :w].astype(np.float64)
    ok = np.isfinite(disp)
    depth0 = np.where(ok, c["focal"] * c["baseline_m"] / np.where(ok, disp + c["doffs"], 1.0), 0.0)
    K0 = np.array([[c["focal"], 0, c["cx"]], [0, c["focal"], c["cy"]], [0, 0, 1.0]])
    K1 = K0.copy()
    K1[0, 2] += c["doffs"]
    T1 = np.eye(4)
    T1[0, 3] = -c["baseline_m"]
    return [Pair(image0=gray[0], image1=gray[1], depth0=depth0, K0=K0, K1=K1, T_cam0_obj=np.eye(4),
                 T_cam1_obj=T1, name="middlebury2014:motorcycle")]


def standard_pair_sets(capture_dirs: Sequence[str | Path], n_rendered: int = 100, n_homography: int = 30,
                       seed: int = 0, size: int = 256, stereo: bool = True) -> dict[str, list[Pair]]:
    """The issue's pair sets: "rendered" (`heldout_pairs`, 10-40 degrees; skipped without captures),
    "homography" (`homography_eval_pairs` of held-out photos) and "stereo" (`stereo_pairs`)."""
    sets = {}
    if capture_dirs:
        sets["rendered"] = heldout_pairs(capture_dirs, n_rendered, seed, size=size)
    sets["homography"] = homography_eval_pairs(n_homography, seed, size=size)
    if stereo:
        sets["stereo"] = stereo_pairs()
    return sets


# ------------------------------------------------------------------------------------------------ running


def evaluate_pair(match: Matcher, pair: Pair, config: MatchQualityConfig = DEFAULT) -> dict:
    """One pair: matches, precision and (pairs with a GT translation) pose errors; a JSON-ready record."""
    t0 = time.perf_counter()
    kpts0, kpts1, conf = match(pair.image0, pair.image1)
    seconds = time.perf_counter() - t0
    kpts0, kpts1 = np.asarray(kpts0, np.float64).reshape(-1, 2), np.asarray(kpts1, np.float64).reshape(-1, 2)
    err = match_errors(pair, kpts0, kpts1, config)
    rec = {"name": pair.name, "n_matches": int(len(err)),
           "n_correct": int(np.sum(err < config.precision_px)), "n_unverifiable": int(np.sum(~np.isfinite(err))),
           "n_correct_strict": int(np.sum(err < config.strict_px)), "seconds": seconds}
    rec["precision"] = rec["n_correct"] / rec["n_matches"] if rec["n_matches"] else 0.0
    rec["precision_strict"] = rec["n_correct_strict"] / rec["n_matches"] if rec["n_matches"] else 0.0
    T10 = pair.T_cam1_cam0
    if not pair.is_homography and np.linalg.norm(T10[:3, 3]) > 0:
        est = estimate_relative_pose(kpts0, kpts1, pair.K0, pair.K1, config.ransac_px, config.ransac_conf,
                                     config.seed)
        t_err, R_err = (np.inf, np.inf) if est is None else relative_pose_error(T10, est[0], est[1])
        rec.update(t_err_deg=t_err, R_err_deg=R_err, pose_err_deg=max(t_err, R_err),
                   n_inliers=0 if est is None else int(est[2].sum()))
    return rec


def summarize(records: Sequence[dict], config: MatchQualityConfig = DEFAULT) -> dict:
    """Figures of a pair set from its per-pair records: precision (mean over pairs, and pooled over all
    matches), matches per pair (mean, median), pose AUCs over the posed pairs, seconds per pair."""
    n = len(records)
    m = np.array([r["n_matches"] for r in records], np.float64)
    out = {"n_pairs": n,
           "precision": float(np.mean([r["precision"] for r in records])) if n else float("nan"),
           "precision_pooled": float(sum(r["n_correct"] for r in records) / max(m.sum(), 1)),
           "precision_strict": float(np.mean([r["precision_strict"] for r in records])) if n else float("nan"),
           "matches_per_pair": float(m.mean()) if n else float("nan"),
           "median_matches": float(np.median(m)) if n else float("nan"),
           "seconds_per_pair": float(np.mean([r["seconds"] for r in records])) if n else float("nan")}
    posed = [r["pose_err_deg"] for r in records if "pose_err_deg" in r]
    out["n_pose_pairs"] = len(posed)
    if posed:
        out.update(error_auc(posed, config.auc_thresholds))
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None  # JSON has no inf / NaN: null
    if isinstance(x, np.integer):
        return int(x)
    return x


def evaluate_matchers(matchers: Mapping[str, Matcher], pair_sets: Mapping[str, Sequence[Pair]],
                      out_json: str | Path | None = None, config: MatchQualityConfig = DEFAULT) -> dict:
    """Every matcher on every pair set in one run: {"protocol", "results": {matcher: {set: figures}},
    "per_pair": {matcher: {set: [records]}}}; written atomically to `out_json` when given (inf/NaN -> null)."""
    results: dict = {}
    per_pair: dict = {}
    for name, match in matchers.items():
        results[name], per_pair[name] = {}, {}
        for set_name, pairs in pair_sets.items():
            recs = [evaluate_pair(match, p, config) for p in pairs]
            per_pair[name][set_name] = recs
            results[name][set_name] = summarize(recs, config)
    report = {"protocol": asdict(config), "results": results, "per_pair": per_pair}
    if out_json is not None:
        write_report(report, out_json)
    return report


def write_report(report: Mapping, path: str | Path) -> None:
    """`report` as strict JSON (inf / NaN -> null, sorted keys), written atomically to `path`."""
    from onepose_jax.ops.files import atomic_write_bytes

    text = json.dumps(_jsonable(report), indent=1, sort_keys=True, allow_nan=False)
    atomic_write_bytes(path, (text + "\n").encode())


def draw_pair_matches(pair: Pair, kpts0: np.ndarray, kpts1: np.ndarray,
                      config: MatchQualityConfig = DEFAULT) -> np.ndarray:
    """RGB picture of a pair's matches (image1 to the right): green where the reprojection error is below
    `config.precision_px`, red otherwise (unverifiable matches are red), as `match_errors` decides."""
    from onepose_jax.eval.pictures import draw_matches_2d2d

    err = match_errors(pair, kpts0, kpts1, config)
    img0, img1 = to_uint8(pair.image0), to_uint8(pair.image1)
    return draw_matches_2d2d(img0, img1, kpts0, kpts1, correct=err < config.precision_px)


# ------------------------------------------------------------------------------------------ breakdowns


def object_of(record: Mapping) -> str:
    """Object folder of a rendered pair's record (its name is "<object dir>/<sequence>:<frames>:<views>")."""
    return str(record["name"]).split("/", 1)[0]


def texture_classes(capture_dirs: Sequence[str | Path]) -> dict[str, str]:
    """{object folder name: "textured" | "low-texture"} from each object's render.json (`data/synth.py`)."""
    classes = {}
    for d in capture_dirs:
        meta_path = Path(d) / "render.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{meta_path}: not a rendered object folder (no render.json)")
        classes[Path(d).name] = "textured" if json.loads(meta_path.read_text())["textured"] else "low-texture"
    return classes


def breakdown(records: Sequence[dict], classes: Mapping[str, str],
              config: MatchQualityConfig = DEFAULT) -> dict[str, dict]:
    """Figures of rendered-pair records per object and per texture class: {"objects": {object: figures},
    "classes": {"textured" | "low-texture": figures}} (`summarize` of each group; classes from
    `texture_classes`). A record of an object missing from `classes` is an error, not a silent drop."""
    by_object: dict[str, list] = {}
    for r in records:
        by_object.setdefault(object_of(r), []).append(r)
    unknown = sorted(set(by_object) - set(classes))
    if unknown:
        raise KeyError(f"records of objects without a texture class: {unknown}")
    by_class: dict[str, list] = {}
    for obj, recs in by_object.items():
        by_class.setdefault(classes[obj], []).extend(recs)
    return {"objects": {k: summarize(v, config) for k, v in sorted(by_object.items())},
            "classes": {k: summarize(v, config) for k, v in sorted(by_class.items())}}
