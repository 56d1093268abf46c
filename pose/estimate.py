"""Object pose estimation (SPEC 4): each query frame matched to an object model, the reference's PnP-RANSAC,
and an optional refinement of the pose on the inliers.

The query of a frame (the reference's evaluation protocol, `--crop gt-box`): the sequence's `color/` crop (cut
by the projected 3D box under the true pose, as the reference's parser makes it) with its `intrin_ba/` K,
resized to the object model's side (`pose.query.query_views`; the resize's pixel map goes into K). Any
`pose.matchers.Matcher2D3D` (the OnePose++ matcher against an object model, the SIFT baseline of
`eval.sift`) gives the 2D-3D matches; `ops.pnp.ransac_pnp` the pose (a failure is recorded with its reason,
never an identity pose); `ops.pnp.refine_pose` refines it on the inliers (points padded to size buckets, so
every frame reuses one compiled solve per bucket). The pose `T_cam_obj` does not depend on the crop: it is the
camera's pose.

The side: queries are matched at the side the object model was built at (`sfm.ObjectModel.side`, carried by
the matcher as `Matcher2D3D.side`); `EstimateConfig.side` left at None takes it, and a side that differs from
the model's is refused (`resolve_side`), never matched silently at the wrong scale.

Each frame gives a `FrameRecord`: frame, status ("ok" or the failure), matches, inliers, T_cam_obj (or None),
seconds per stage (match, pnp, refine; crop with `--crop detect`), where refined error_px (the inliers' RMS
reprojection error under PnP's and the refined pose and which one was kept: the refined one only where it is
not worse), and with `--crop detect` how the crop was found and its box. Estimation only yields records;
`write_estimates` writes them (`<out>/<sequence>/estimates.json` and each solved pose as
`<out>/<sequence>/poses/<frame>.txt`, the 4x4 text format of `poses_ba/`), and scoring and drawing read them
(`eval.pose_eval`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from onepose_jax.ops.geometry import rms_reprojection_error
from onepose_jax.ops.pnp import PnPConfig, PnPResult, RefineConfig, ransac_pnp
from onepose_jax.ops.side import check_side
from onepose_jax.pose.matchers import Matcher2D3D, PerImage, as_matcher_2d3d, resolve_side
from onepose_jax.pose.query import query_views
from tyro.conf import Suppress as tyro_suppress
from tyro.conf import arg as tyro_arg

#: the PnP of pose estimation, chosen on the validation objects (docs/pose.md, "PnP and match choice"): COLMAP's
#: P3P LO-RANSAC with refinement at 5 px of the query crop (the reference's EPnP at 3.3 px is
#: `PnPConfig(method="reference")`, `--pnp reference --pnp-threshold 3.3`)
ESTIMATE_PNP = PnPConfig(method="colmap", threshold_px=5.0)


@dataclass(frozen=True)
class EstimateConfig:
    """The estimation settings; `onepose estimate` takes its `--side`, `--batch`, `--crop` and `--no-refine` from
    these fields. pnp: the PnP-RANSAC settings (default `ESTIMATE_PNP`; the reference's EPnP threshold is
    3.3 px on OnePose data, 8 px on OnePose_LowTexture, `ops.pnp.PNP_THRESHOLDS`; the command's `--pnp` and
    `--pnp-threshold`); refine_config: the refinement's solve."""

    side: Annotated[int | None, tyro_arg(aliases=("--size",))] = None
    """side of the query crops the matcher sees (None: the object model's own, the side it was built at; another
    side is refused)"""
    batch: int = 4
    """query frames per call of the matcher (padded to a power of two; the poses do not depend on it)"""
    crop: Literal["gt-box", "detect"] = "gt-box"
    """gt-box: the `color/` crops of the true pose (the reference's protocol); detect: the full frames of
    `color_full/` with `intrin/`, the object found by matching reference views with LoFTR, then tracked by the
    previous pose (no true pose needed)"""
    pnp: Annotated[PnPConfig, tyro_suppress] = ESTIMATE_PNP
    """the PnP-RANSAC settings"""
    refine: bool = True
    """refine each solved pose on its inliers (off: keep PnP's pose)"""
    refine_config: Annotated[RefineConfig, tyro_suppress] = field(default_factory=RefineConfig)
    """the refinement's solve"""
    matches: Literal["matcher", "loftr", "both"] = "matcher"
    """the 2D-3D matches PnP sees: matcher = the 2D-3D matcher's (the reference's), loftr = LoFTR's matches against
    the reference views nearest a first pose, lifted to the model's points (`pose.lifted`), both = the two
    together"""

    def __post_init__(self) -> None:
        if self.side is not None:
            check_side(self.side)
        if self.crop not in ("gt-box", "detect"):
            raise ValueError(f"crop must be 'gt-box' or 'detect', got {self.crop!r}")
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")
        if self.matches not in ("matcher", "loftr", "both"):
            raise ValueError(f"matches must be 'matcher', 'loftr' or 'both', got {self.matches!r}")


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """What estimation says of one query frame (module docstring); `to_json` / `from_json` give the dict of
    `estimates.json`."""

    frame: str
    status: str
    matches: int = 0
    inliers: int = 0
    T_cam_obj: np.ndarray | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    error_px: dict[str, Any] | None = None
    crop: str | None = None
    box: tuple[int, int, int, int] | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"frame": self.frame, "status": self.status, "matches": int(self.matches),
                               "inliers": int(self.inliers),
                               "T_cam_obj": None if self.T_cam_obj is None else np.asarray(self.T_cam_obj).tolist(),
                               "seconds": dict(self.seconds)}
        if self.error_px is not None:
            out["error_px"] = dict(self.error_px)
        if self.crop is not None:
            out.update(crop=self.crop, box=None if self.box is None else [int(v) for v in self.box])
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> FrameRecord:
        T = d.get("T_cam_obj")
        box = d.get("box")
        return cls(frame=str(d["frame"]), status=str(d["status"]), matches=int(d.get("matches", 0)),
                   inliers=int(d.get("inliers", 0)), T_cam_obj=None if T is None else np.asarray(T, np.float64),
                   seconds=dict(d.get("seconds", {})), error_px=d.get("error_px"), crop=d.get("crop"),
                   box=None if box is None else tuple(int(v) for v in box))


@functools.cache
def _refine_program(config: RefineConfig):
    import jax
    from onepose_jax.ops.pnp import refine_pose

    return jax.jit(lambda T0, X, x, K, w: refine_pose(T0, X, x, K, w, config))


#: the smallest point bucket of `refine_padded`: one compiled solve for up to 256 inliers (a frame's usual
#: count); the solve's cost at this size is well under a millisecond, its compilation a few seconds
REFINE_MIN_BUCKET = 256


def refine_padded(T0: np.ndarray, points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray,
                  config: RefineConfig | None = None) -> tuple[np.ndarray, int]:
    """`ops.pnp.refine_pose` of k matches, padded to a size bucket (`nets.points.point_bucket`, at least
    `REFINE_MIN_BUCKET`) with zero weights; returns (pose [4, 4] float64, optimistix result code)."""
    import jax.numpy as jnp
    from onepose_jax.nets.points import point_bucket

    config = RefineConfig() if config is None else config
    k = len(points3d)
    n = point_bucket(k, minimum=REFINE_MIN_BUCKET)
    X = np.zeros((n, 3), np.float32)
    x = np.zeros((n, 2), np.float32)
    w = np.zeros(n, bool)
    X[:k], x[:k], w[:k] = points3d, points2d, True
    X[k:] = points3d[:1]  # padding rows repeat a real point (finite projections), weight 0
    x[k:] = points2d[:1]
    T, code = _refine_program(config)(jnp.asarray(T0, jnp.float32), jnp.asarray(X), jnp.asarray(x),
                                      jnp.asarray(K, jnp.float32), jnp.asarray(w))
    return np.asarray(T, np.float64), int(code)


def solve_frame(frame: str, pts3d: np.ndarray, pts2d: np.ndarray, K: np.ndarray, config: EstimateConfig,
                match_seconds: float, pnp: PnPResult | None = None) -> FrameRecord:
    """PnP-RANSAC and the optional refinement of one frame's matches -> the frame's record; `pnp`: the PnP of
    these matches under `config.pnp` where the caller has it already (its time is then not counted)."""
    t1 = time.perf_counter()
    pnp = ransac_pnp(pts3d, pts2d, K, config.pnp) if pnp is None else pnp
    t2 = time.perf_counter()
    T, status = pnp.T_cam_obj, pnp.status
    seconds = {"match": match_seconds, "pnp": t2 - t1}
    error_px = None
    if pnp.ok and config.refine and pnp.inliers.sum() >= 3:
        X, x = pts3d[pnp.inliers], pts2d[pnp.inliers]
        T_ref, _ = refine_padded(pnp.T_cam_obj, X, x, K, config.refine_config)
        before, after = rms_reprojection_error(X, x, K, pnp.T_cam_obj), rms_reprojection_error(X, x, K, T_ref)
        # the refinement never leaves a pose with a larger error than PnP's (a float32 solve can end there)
        if np.isfinite(after) and after <= before:
            T = T_ref
        error_px = {"pnp": _finite(before), "refined": _finite(after), "kept": "refined" if T is T_ref else "pnp"}
        seconds["refine"] = time.perf_counter() - t2
    return FrameRecord(frame, status, int(len(pts3d)), int(pnp.inliers.sum()), T, seconds, error_px)


def _finite(v: float) -> float | None:
    return v if np.isfinite(v) else None


def _warm_refine(K: np.ndarray, config: RefineConfig) -> None:
    """Compile the refinement's smallest bucket on a made-up frame (4 points in front of the camera)."""
    X = np.array([[0, 0, 1.0], [0.1, 0, 1], [0, 0.1, 1], [0.1, 0.1, 1.1]])
    x = X[:, :2] / X[:, 2:] * K[0, 0] + K[:2, 2]
    refine_padded(np.eye(4), X, x, K, config)


def _with_lifted(pts: np.ndarray, pix: np.ndarray, image: np.ndarray, K: np.ndarray, config: EstimateConfig,
                 lifter, T_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, float]:
    """The frame's matches per `config.matches`: the matcher's, LoFTR's lifted ones (`pose.lifted.LoftrLifter`,
    views picked by the matcher's own PnP pose, else `T_prev`), or both; and the seconds the lifting took."""
    if config.matches == "matcher":
        return pts, pix, 0.0
    if lifter is None:
        raise ValueError(f"matches {config.matches!r} needs a LoFTR lifter (pose.lifted.LoftrLifter)")
    t0 = time.perf_counter()
    first = ransac_pnp(pts, pix, K, config.pnp)
    lp, lx = lifter(image, first.T_cam_obj if first.ok else T_prev)
    if config.matches == "both":
        lp, lx = np.concatenate([np.reshape(pts, (-1, 3)), lp]), np.concatenate([np.reshape(pix, (-1, 2)), lx])
    return lp, lx, time.perf_counter() - t0


def _timed(rec: FrameRecord, lift_seconds: float, config: EstimateConfig) -> FrameRecord:
    if config.matches == "matcher":
        return rec
    return dataclasses.replace(rec, seconds={**rec.seconds, "lift": lift_seconds})


def estimate_sequence(match: Matcher2D3D | PerImage, seq_dir: str | Path, config: EstimateConfig = EstimateConfig(), *,
                      warmup: bool = True, lifter=None) -> list[FrameRecord]:
    """Per-frame records of a query sequence (see the module docstring), the `color/` crops at the model's side
    (`resolve_side` of `match.side` and `config.side`).

    The matcher gets the frames `config.batch` at a time (`Matcher2D3D.batch`), and each frame's match seconds
    are its share of its batch's. With `warmup`, the matcher first runs once, untimed, on the first batch, and
    the refinement once on a made-up frame (their compilation), so the seconds are steady-state ones. With
    `config.matches` other than "matcher", `lifter` (a `pose.lifted.LoftrLifter`) adds LoFTR's lifted matches,
    frame by frame (a frame without a first pose of its own takes the previous frame's).
    """
    match = as_matcher_2d3d(match)
    side = resolve_side(match.side, config.side)
    views = list(query_views(seq_dir, side))
    matches: list[tuple[np.ndarray, np.ndarray, float]] = []
    if warmup and views and config.refine:
        _warm_refine(views[0].K, config.refine_config)
    images = np.stack([v.image for v in views]) if views else np.zeros((0, side, side), np.float32)
    if warmup and len(images):
        match.batch(images[:config.batch])
        if lifter is not None and config.matches != "matcher":
            lifter(images[0], None)
    for start in range(0, len(images), config.batch):
        chunk = images[start:start + config.batch]
        t0 = time.perf_counter()
        found = match.batch(chunk)
        share = (time.perf_counter() - t0) / len(chunk)
        matches += [(p, x, share) for p, x in found]
    records, T_prev = [], None
    for v, (p, x, sec) in zip(views, matches, strict=True):
        p, x, lift_s = _with_lifted(p, x, v.image, v.K, config, lifter, T_prev)
        rec = _timed(solve_frame(v.name, p, x, v.K, config, sec), lift_s, config)
        records.append(rec)
        T_prev = rec.T_cam_obj if rec.T_cam_obj is not None else T_prev
    return records


def estimate_sequence_detect(match: Matcher2D3D | PerImage, seq_dir: str | Path, detector, corners_obj: np.ndarray,
                             config: EstimateConfig = EstimateConfig(), *, warmup: bool = True,
                             lifter=None) -> list[FrameRecord]:
    """Per-frame records of a query sequence found without ground truth (`--crop detect`, `pose.detect`): the
    full frames of `color_full/` with `intrin/`, the first frame (and any after a frame without a pose or with
    fewer PnP inliers than `detector.config.redetect_inliers`) placed by `detector` (a `pose.detect.Detector`),
    the others cropped by the object's 3D box `corners_obj` [8, 3] projected under the previous frame's pose.
    Each crop follows the reference's rule (`data.crop.plan_box_crop`) at the model's side (`resolve_side`).
    Records carry crop ("detect" or "track") and box (or None); a frame where the detector places nothing is
    the failure "not-detected". Frames go one at a time (each crop needs the previous pose). With `warmup`, the
    detector and the matcher run once untimed on the first frame.
    """
    import cv2
    from onepose_jax.data.crop import plan_box_crop
    from onepose_jax.data.onepose import CaptureError, read_full_frames
    from onepose_jax.pose.detect import track_box

    match = as_matcher_2d3d(match)
    side = resolve_side(match.side, config.side)
    names, paths, K_full = read_full_frames(seq_dir)

    def gray(i: int) -> np.ndarray:
        im = cv2.imread(str(paths[i]), cv2.IMREAD_GRAYSCALE)
        if im is None:
            raise CaptureError(f"{paths[i]}: image cannot be decoded")
        return im

    def crop(frame: np.ndarray, box: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = plan_box_crop(box, side)
        return c.image(frame).astype(np.float32) / 255.0, c.intrinsics(K)

    if warmup and names:
        if config.refine:
            _warm_refine(K_full[0], config.refine_config)
        first = gray(0)
        found = detector.detect(first)
        match(crop(first, found.box if found is not None else np.array([0, 0, 8, 8]), K_full[0])[0])
    records: list[FrameRecord] = []
    T_prev, inliers_prev = None, 0
    for i, name in enumerate(names):
        t0 = time.perf_counter()
        frame = gray(i)
        box = None
        how = "track"
        if T_prev is not None and inliers_prev >= detector.config.redetect_inliers:
            box = track_box(corners_obj, T_prev, K_full[i])
        if box is None:
            how = "detect"
            found = detector.detect(frame)
            box = None if found is None else found.box
        if box is None:
            records.append(FrameRecord(name, "not-detected", seconds={"crop": time.perf_counter() - t0}, crop=how))
            T_prev, inliers_prev = None, 0
            continue
        image, K = crop(frame, box, K_full[i])
        t1 = time.perf_counter()
        pts3d, pts2d = match(image)
        t_match = time.perf_counter() - t1
        pts3d, pts2d, lift_s = _with_lifted(pts3d, pts2d, image, K, config, lifter, T_prev)
        rec = _timed(solve_frame(name, pts3d, pts2d, K, config, t_match), lift_s, config)
        rec = dataclasses.replace(rec, seconds={"crop": t1 - t0, **rec.seconds}, crop=how,
                                  box=tuple(int(v) for v in box))
        records.append(rec)
        T_prev, inliers_prev = rec.T_cam_obj, rec.inliers
    return records


def write_estimates(out: str | Path, sequence: str, records: Sequence[FrameRecord]) -> Path:
    """`<out>/<sequence>/estimates.json` and `poses/<frame>.txt` for each solved frame; returns the folder."""
    from onepose_jax.ops.files import atomic_write_text

    folder = Path(out) / sequence
    (folder / "poses").mkdir(parents=True, exist_ok=True)
    for r in records:
        if r.T_cam_obj is not None:
            text = "\n".join(" ".join(f"{v:.10g}" for v in row) for row in np.asarray(r.T_cam_obj).tolist()) + "\n"
            atomic_write_text(folder / "poses" / f"{r.frame}.txt", text)
    atomic_write_text(folder / "estimates.json", json.dumps([r.to_json() for r in records], indent=1) + "\n")
    return folder


def read_estimates(folder: str | Path) -> list[FrameRecord]:
    """The records of `<folder>/estimates.json` (`write_estimates`)."""
    path = Path(folder) / "estimates.json"
    return [FrameRecord.from_json(d) for d in json.loads(path.read_text())]
